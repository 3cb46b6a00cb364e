"""Video in and out, with **one JPEG decoder** for every path.

Cheap cameras send MJPEG, our simulator writes MJPEG, and the recorder stores what the camera
sent. OpenCV's FFmpeg decoder and ``cv2.imdecode`` (libjpeg) do not produce identical pixels
(up to 34 DN apart on the same frame), so a live run that decoded with one and a replay that
decoded with the other could not agree bit for bit. Here MJPEG streams are read as raw packets
(``CAP_PROP_FORMAT = -1``) and every frame is decoded by :func:`decode_jpeg`, live and in replay;
the packet bytes travel with the frame so the recorder writes them unchanged (no re-encoding).

:class:`MjpegAviWriter` writes those bytes into an AVI (RIFF, ``MJPG``) that OpenCV/FFmpeg and
every player read. Its header is rewritten at each :meth:`~MjpegAviWriter.flush`, so after a crash
the file is valid up to the last flush.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np
import numpy.typing as npt

Image = npt.NDArray[np.uint8]


def decode_jpeg(data: bytes) -> Image | None:
    """JPEG bytes → BGR image (None if they do not decode)."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if img is None else img  # type: ignore[return-value]


def encode_jpeg(image: Image, quality: int = 95) -> bytes:
    """BGR image → JPEG bytes."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


class VideoReader:
    """A video file, URL or camera index; frames as ``(image, jpeg bytes or None)``.

    MJPEG sources give their packets (decoded with :func:`decode_jpeg`); anything else is
    decoded by OpenCV and has no packet bytes.
    """

    def __init__(self, source: str | int, params: list[int] | None = None) -> None:
        self.source = source
        self._raw = False
        self.cap = self._open(True, params or [])
        if self.cap.isOpened():
            ok, packet = self.cap.read()
            if ok and packet is not None and packet.size > 3 and bytes(packet.ravel()[:2]) == (
                    b"\xff\xd8"):
                self._raw = True
                self._first: npt.NDArray[np.uint8] | None = packet
            else:  # not MJPEG (or a device): open again, decoding normally
                self.cap.release()
                self.cap = self._open(False, params or [])
                self._first = None

    def _open(self, raw: bool, params: list[int]) -> cv2.VideoCapture:
        if isinstance(self.source, int):
            return cv2.VideoCapture(self.source, cv2.CAP_ANY, params)
        cap = cv2.VideoCapture(self.source, cv2.CAP_FFMPEG, params)
        if raw and cap.isOpened():
            cap.set(cv2.CAP_PROP_FORMAT, -1)
        return cap

    def isOpened(self) -> bool:
        """Whether the source opened."""
        return bool(self.cap.isOpened())

    def set(self, prop: int, value: float) -> bool:
        """Pass a property to the capture (size, fps of a device)."""
        return bool(self.cap.set(prop, value))

    def read(self) -> tuple[Image | None, bytes | None]:
        """The next frame: ``(image, jpeg)``; ``(None, None)`` at the end or on a failed read;
        ``(None, jpeg)`` for a packet that does not decode."""
        if self._raw:
            if self._first is not None:
                packet, self._first = self._first, None
            else:
                ok, packet = self.cap.read()
                if not ok or packet is None:
                    return None, None
            data = packet.tobytes()
            return decode_jpeg(data), data
        ok, image = self.cap.read()
        return (image if ok else None), None

    def frames(self) -> Iterator[tuple[Image | None, bytes | None]]:
        """:meth:`read` until the end (the ``(None, None)`` that ends it is not yielded)."""
        while True:
            image, jpeg = self.read()
            if image is None and jpeg is None:
                return
            yield image, jpeg

    def skip(self) -> bool:
        """Pass over the next frame (an MJPEG packet is not even decoded); False at the end."""
        if self._raw and self._first is not None:
            self._first = None
            return True
        return bool(self.cap.grab())

    def release(self) -> None:
        """Close the source."""
        self.cap.release()


_AVIH = struct.Struct("<10I16x")
_STRH = struct.Struct("<4s4sIHHIIIIIIIIhhhh")
_STRF = struct.Struct("<IiiHH4sIiiII")


class MjpegAviWriter:
    """Appends JPEG frames to an MJPEG AVI, as received (no re-encoding).

    Args:
        path: the ``.avi`` to create.
        fps: nominal frame rate written in the header, Hz (the true times are in camera.csv).
        size: ``(width, height)`` px.
    """

    def __init__(self, path: Path, fps: float, size: tuple[int, int]) -> None:
        self.path = Path(path)
        self.fps = fps
        self.size = size
        self._f: BinaryIO = open(self.path, "wb")  # noqa: SIM115 — closed in close()
        self._index: list[tuple[int, int]] = []  # (offset from 'movi', size)
        self._max = 0
        self._movi_bytes = 0
        self._f.write(self._header())
        self._movi_start = self._f.tell() - 4  # position of the 'movi' fourcc
        self.frames = 0

    def _header(self) -> bytes:
        w, h = self.size
        n = len(self._index)
        movi_size = 4 + self._movi_bytes
        us = round(1e6 / self.fps)
        avih = _AVIH.pack(us, 0, 0, 0x10, n, 0, 1, self._max, w, h)
        strh = _STRH.pack(b"vids", b"MJPG", 0, 0, 0, 0, 1000, round(self.fps * 1000), 0, n,
                          self._max, 0xFFFFFFFF, 0, 0, 0, w, h)
        strf = _STRF.pack(40, w, h, 1, 24, b"MJPG", w * h * 3, 0, 0, 0, 0)
        strl = b"strl" + b"strh" + struct.pack("<I", len(strh)) + strh + b"strf" + struct.pack(
            "<I", len(strf)) + strf
        hdrl = b"hdrl" + b"avih" + struct.pack("<I", len(avih)) + avih + b"LIST" + struct.pack(
            "<I", len(strl)) + strl
        riff_size = 4 + 8 + len(hdrl) + 8 + movi_size + (8 + 16 * n)
        return (b"RIFF" + struct.pack("<I", riff_size) + b"AVI " + b"LIST" + struct.pack(
            "<I", len(hdrl)) + hdrl + b"LIST" + struct.pack("<I", movi_size) + b"movi")

    def write(self, jpeg: bytes) -> None:
        """Append one frame."""
        offset = self._f.tell() - self._movi_start
        self._f.write(b"00dc" + struct.pack("<I", len(jpeg)) + jpeg + (b"\0" if len(jpeg) & 1
                                                                       else b""))
        self._index.append((offset, len(jpeg)))
        self._movi_bytes += 8 + len(jpeg) + (len(jpeg) & 1)  # kept, not summed at each flush
        self._max = max(self._max, len(jpeg))
        self.frames += 1

    def flush(self) -> None:
        """Make the file valid up to here (header rewritten) and push it to the OS."""
        end = self._f.tell()
        self._f.seek(0)
        self._f.write(self._header())
        self._f.seek(end)
        self._f.flush()

    def close(self) -> None:
        """Write the index and the final header."""
        if self._f.closed:
            return
        self._f.write(b"idx1" + struct.pack("<I", 16 * len(self._index)))
        for off, size in self._index:
            self._f.write(b"00dc" + struct.pack("<III", 0x10, off, size))
        self._f.seek(0)
        self._f.write(self._header())
        self._f.close()
