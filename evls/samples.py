"""The sample records that flow from sources into the pipeline.

Frozen and slotted; ``t`` is seconds on the host's monotonic clock, stamped where the sample was
read (INTERFACES.md §1). Nothing downstream reads a clock: these stamps are the only time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera frame.

    Attributes:
        t: receive time, s.
        index: frame number in its stream (0-based).
        image: (H, W, 3) uint8 BGR raw image, as captured (not undistorted).
        jpeg: the compressed bytes the image was decoded from (MJPEG cameras and videos), which
            the recorder stores unchanged; None for a camera that sends raw frames.
    """

    t: float
    index: int
    image: npt.NDArray[np.uint8]
    jpeg: bytes | None = None


@dataclass(frozen=True, slots=True)
class Line:
    """One line from the serial port, as received, without CR/LF.

    Attributes:
        t: receive time, s.
        raw: the bytes of the line (may be garbage: the parser decides).
    """

    t: float
    raw: bytes


@dataclass(frozen=True, slots=True)
class Chunk:
    """What one read from the sonar socket returned.

    Attributes:
        t: receive time, s.
        data: the bytes (any part of one or more packets).
    """

    t: float
    data: bytes


Sample = Frame | Line | Chunk
