"""A video's frames decoded ahead in processes of their own, for ``evls replay``.

Decoding a 1080p MJPEG frame (~5 ms) is most of a replay's work, and the pipeline is Python:
in a thread of the same process the decoder waits for the GIL every time it comes back from
OpenCV (measured: 5.0 → 7.4 ms per frame beside a replaying pipeline). Here child processes
read and decode the video with :class:`evls.video.VideoReader` — the same decoder, so the same
pixels — into rings of frame slots in shared memory, and the parent copies each frame out, in
order. The children are started with ``spawn`` (a fork of a process with threads is unsafe).
Measured (``python benchmarks/replay.py``): a replay past its start-up runs at the rate of
decoding alone.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import multiprocessing.connection
import os
import signal
import time
from collections.abc import Iterator
from multiprocessing import shared_memory
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from evls.video import VideoReader

Image = npt.NDArray[np.uint8]


class DecoderError(OSError):
    """The decoding process failed (it died, or could not start)."""


def _serve(path: str, shm_name: str, slot_bytes: int, depth: int, part: int, parts: int,
           conn: multiprocessing.connection.Connection) -> None:
    """A child: decode frames ``part``, ``part + parts``, … of ``path`` into its slots,
    announcing each; a slot is reused only after the parent has said it took the frame out
    ("free"); "stop" ends it."""
    # Ctrl-C reaches the whole process group: the parent handles it (and stops us).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cv2.setNumThreads(1)
    shm = shared_memory.SharedMemory(name=shm_name)
    cap = VideoReader(path)
    try:
        if not cap.isOpened():
            conn.send(("unopened",))
            return
        free, slot = depth, 0
        for _ in range(part):  # the frames before this child's first
            if not cap.skip():
                break
        while True:
            while free == 0 or conn.poll():
                msg = conn.recv()
                if msg == "stop":
                    return
                free += 1
            img, jpeg = cap.read()
            for _ in range(parts - 1):  # the other children's frames, undecoded
                cap.skip()
            if img is None and jpeg is None:
                conn.send(("end",))
                return
            if img is None:
                conn.send(("undecodable", jpeg))
                continue
            if img.nbytes <= slot_bytes:
                view = np.ndarray(img.shape, np.uint8, buffer=shm.buf,
                                  offset=slot * slot_bytes)
                view[...] = img
                del view  # no export of shm.buf may outlive it
                conn.send(("slot", slot, img.shape, jpeg))
                slot, free = (slot + 1) % depth, free - 1
            else:  # a frame of another size than the first: through the pipe
                conn.send(("image", img, jpeg))
    except (BrokenPipeError, EOFError):
        return  # the parent is gone
    finally:
        cap.release()
        shm.close()


def _probe(path: str) -> tuple[int, bool]:
    """From the video's header: bytes of one BGR frame (0 if it does not say), and whether it
    is MJPEG (only then can a child pass over a frame without decoding it)."""
    cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
    try:
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fourcc = int(cap.get(cv2.CAP_PROP_FOURCC))
    finally:
        cap.release()
    codec = bytes((fourcc >> (8 * i)) & 0xFF for i in range(4)).upper()
    return max(w, 0) * max(h, 0) * 3, codec in (b"MJPG", b"AVRN", b"LJPG", b"JPGL")


def _shm_free() -> int:
    """Bytes free for shared memory (``/dev/shm``); unlimited where it is not a folder."""
    try:
        st = os.statvfs("/dev/shm")
    except OSError:
        return 1 << 62
    return st.f_bavail * st.f_frsize


def _in_process(path: str) -> Iterator[tuple[Image | None, bytes | None]]:
    """The same frames, read and decoded in this process."""
    cap = VideoReader(path)
    try:
        if not cap.isOpened():
            raise DecoderError("OpenCV cannot open the video")
        yield from cap.frames()
    finally:
        cap.release()


def decoded_frames(path: str, depth: int = 4, workers: int = 2,
                   ) -> Iterator[tuple[Image | None, bytes | None]]:
    """What :meth:`VideoReader.read` gives, frame by frame, decoded ahead in child processes.

    Frame ``k`` is decoded by child ``k mod workers`` (each reads past the others' packets
    undecoded; a video that is not MJPEG has one child), ``depth`` frames ahead each: copying
    a frame through shared memory costs ~1 ms a side, so one child would fall behind its ~5 ms
    of decoding; two keep up with a replay on two cores. Yields ``(image, jpeg)`` per frame,
    ``(None, jpeg)`` for a packet that does not decode, and ends where the video ends
    (``VideoReader`` would return ``(None, None)``).

    Raises:
        DecoderError: OpenCV cannot open the video, or a decoding process died.
    """
    slot_bytes, mjpeg = _probe(path)
    if not mjpeg:
        workers = 1  # a child would decode the others' frames too, to pass over them
    if not slot_bytes or _shm_free() < 2 * workers * depth * slot_bytes:
        # The header does not say the size, or /dev/shm is too small (a container's 64 MB):
        # a child writing past what it can hold would die of SIGBUS. Decode here instead.
        yield from _in_process(path)
        return
    ctx = mp.get_context("spawn")
    shms: list[shared_memory.SharedMemory] = []
    conns: list[multiprocessing.connection.Connection] = []
    procs: list[Any] = []
    try:
        for part in range(workers):
            shm = shared_memory.SharedMemory(create=True, size=slot_bytes * depth)
            shms.append(shm)
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_serve, args=(path, shm.name, slot_bytes, depth, part,
                                                    workers, child),
                               name=f"evls-decoder-{part}", daemon=True)
            proc.start()
            child.close()
            conns.append(parent)  # with its process, so the two lists pair up below
            procs.append(proc)
        k = 0
        while True:
            part = k % workers
            conn, shm, proc = conns[part], shms[part], procs[part]
            try:
                msg: tuple[Any, ...] = conn.recv()
            except EOFError:
                raise DecoderError(f"the decoding process died (exit code {proc.exitcode})"
                                   ) from None
            kind = msg[0]
            if kind == "slot":
                _, slot, shape, jpeg = msg
                img = np.ndarray(shape, np.uint8, buffer=shm.buf,
                                 offset=slot * slot_bytes).copy()
                with contextlib.suppress(OSError):  # it has gone on to the end, and left
                    conn.send("free")
                yield img, jpeg
            elif kind == "image":
                yield msg[1], msg[2]
            elif kind == "undecodable":
                yield None, msg[1]
            elif kind == "unopened":
                raise DecoderError("OpenCV cannot open the video")
            else:  # "end"
                return
            k += 1
    finally:
        for conn in conns:
            with contextlib.suppress(OSError):  # the child may be gone already
                conn.send("stop")
        for conn, proc in zip(conns, procs, strict=True):
            # A child may be blocked sending a frame nobody will take: take what it sends
            # until it has seen "stop" and left.
            deadline = time.monotonic() + 5.0
            while proc.is_alive() and time.monotonic() < deadline:
                try:
                    if conn.poll(0.05):
                        conn.recv()
                except (EOFError, OSError):
                    break
            proc.join(1.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
        for conn in conns:
            conn.close()
        for shm in shms:
            shm.close()
            shm.unlink()
