"""The recorder: every raw input of a live run, as it arrives, into a dive folder (§4).

``camera.avi`` (the camera's own JPEG bytes, unchanged) + ``camera.csv``, ``serial.log``,
``sonar.bin``, ``dive.toml`` with the settings in force, and ``controls.log``: the operator's map
controls, one per line, ``<n> <t> <name> <value>`` — applied after the first ``n`` samples of
the run in time order (the order the replay merges them in; ``t`` is the stamp of the n-th, for
people), so that ``evls replay`` applies them at the same place. :meth:`Recorder.flush` is called at
least once a second by the daemon, so a crash loses at most the last second; every file stays
readable up to its last flush (the AVI header is rewritten at each flush).
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import BinaryIO, TextIO

from evls import __version__
from evls.config import Config, config_to_toml
from evls.divefiles import format_serial_record, format_sonar_record
from evls.samples import Chunk, Frame, Line
from evls.video import MjpegAviWriter, encode_jpeg


def new_dive_folder(root: Path, now: dt.datetime | None = None) -> Path:
    """A fresh, dated folder under ``root`` (``2026-12-14T20-31-05``, suffixed if taken)."""
    now = now or dt.datetime.now()
    base = Path(root) / now.strftime("%Y-%m-%dT%H-%M-%S")
    path, k = base, 1
    while path.exists():
        k += 1
        path = base.with_name(f"{base.name}-{k}")
    path.mkdir(parents=True)
    return path


class Recorder:
    """Writes the raw samples of one run into ``folder``.

    Args:
        folder: the dive folder (created if needed).
        cfg: the settings in force (written to ``dive.toml``).
        fps: the camera's nominal frame rate (AVI header only; true times are in camera.csv).
    """

    def __init__(self, folder: Path, cfg: Config, fps: float) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.fps = fps
        (self.folder / "dive.toml").write_text(
            f'# Recorded by evls run {__version__} on {dt.datetime.now().isoformat(" ", "seconds")}'
            "\n# The settings in force:\n" + config_to_toml(cfg))
        self._video: MjpegAviWriter | None = None
        self._csv: TextIO = open(self.folder / "camera.csv", "w")  # noqa: SIM115 — see close()
        self._csv.write("frame,t\n")
        self._serial: BinaryIO = open(self.folder / "serial.log", "wb")  # noqa: SIM115
        self._sonar: BinaryIO = open(self.folder / "sonar.bin", "wb")  # noqa: SIM115
        self._controls: TextIO = open(self.folder / "controls.log", "w")  # noqa: SIM115
        self.frames = self.lines = self.chunks = 0

    def frame(self, f: Frame) -> None:
        """Record one frame (its JPEG bytes as received, or encoded if the camera sent raw)."""
        if self._video is None:
            h, w = f.image.shape[:2]
            self._video = MjpegAviWriter(self.folder / "camera.avi", self.fps, (w, h))
        self._video.write(f.jpeg if f.jpeg is not None else encode_jpeg(f.image))
        self._csv.write(f"{self.frames},{f.t:.6f}\n")
        self.frames += 1

    def line(self, line: Line) -> None:
        """Record one serial line."""
        self._serial.write(format_serial_record(line.t, line.raw))
        self.lines += 1

    def chunk(self, c: Chunk) -> None:
        """Record one sonar socket read."""
        self._sonar.write(format_sonar_record(c.t, c.data))
        self.chunks += 1

    def control(self, n: int, t: float, name: str, value: float) -> None:
        """Record one map control, applied after the first ``n`` samples (the n-th stamped
        ``t``)."""
        self._controls.write(f"{n} {t:.6f} {name} {value!r}\n")

    def flush(self) -> None:
        """Everything received so far reaches the OS (called ≥ 1 Hz)."""
        if self._video is not None:
            self._video.flush()
        for f in (self._csv, self._serial, self._sonar, self._controls):
            f.flush()

    def close(self) -> None:
        """Finish the files."""
        if self._video is not None:
            self._video.close()
        for f in (self._csv, self._serial, self._sonar, self._controls):
            f.close()
