"""Frames decoded ahead in child processes (evls.decode_ahead) are the frames VideoReader reads,
bit for bit and in order, whatever the number of children; a packet that does not decode
comes through as such; leaving early or a missing file leaves no process behind."""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path

import cv2
import numpy as np
import pytest

from evls import decode_ahead
from evls.decode_ahead import DecoderError, decoded_frames
from evls.video import MjpegAviWriter, VideoReader, encode_jpeg

pytestmark = pytest.mark.timeout(120)


def _video(path: Path, n: int = 23, bad: int | None = None) -> Path:
    """An MJPEG AVI of ``n`` noisy 320×240 frames (frame ``bad``: bytes that are no JPEG)."""
    rng = np.random.default_rng(1)
    w = MjpegAviWriter(path, 15.0, (320, 240))
    for k in range(n):
        img = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
        w.write(b"\xff\xd8 not a jpeg \xff\xd9" if k == bad else encode_jpeg(img))
    w.close()
    return path


def _decoders() -> list[str]:
    """Our decoding children still running."""
    return [c.name for c in mp.active_children() if c.name.startswith("evls-decoder")]


def _read_all(path: Path) -> list[tuple[np.ndarray | None, bytes | None]]:
    cap = VideoReader(str(path))
    try:
        return list(cap.frames())
    finally:
        cap.release()


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_the_same_frames_in_the_same_order(tmp_path: Path, workers: int) -> None:
    video = _video(tmp_path / "v.avi", bad=7)
    want = _read_all(video)
    got = list(decoded_frames(str(video), depth=2, workers=workers))
    assert len(got) == len(want) == 23
    for k, ((gi, gj), (wi, wj)) in enumerate(zip(got, want, strict=True)):
        assert gj == wj, k
        if k == 7:
            assert gi is None and wi is None  # the packet that does not decode
        else:
            assert gi is not None and wi is not None and np.array_equal(gi, wi), k


def test_a_video_that_is_not_mjpeg_has_one_child(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    rng = np.random.default_rng(2)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), 15.0, (320, 240))
    for _ in range(12):
        w.write(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    w.release()
    want = _read_all(path)
    frames = decoded_frames(str(path), depth=2, workers=2)
    try:
        got = [next(frames)]
        # One child decodes them all: two would each decode every frame to pass over half.
        assert _decoders() == ["evls-decoder-0"]
        got.extend(frames)
    finally:
        frames.close()
    assert len(got) == len(want) == 12
    assert all(np.array_equal(g, w) for (g, _), (w, _) in zip(got, want, strict=True))


def test_leaving_early_stops_the_children(tmp_path: Path) -> None:
    video = _video(tmp_path / "v.avi", n=40)
    want = _read_all(video)
    frames = decoded_frames(str(video), depth=2, workers=2)
    try:
        first = [next(frames) for _ in range(3)]
        assert all(g[1] == w[1] for g, w in zip(first, want, strict=False))
        assert len(_decoders()) == 2  # both still decoding ahead
    finally:
        frames.close()
    assert _decoders() == []


def test_too_little_shared_memory_decodes_in_process(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    video = _video(tmp_path / "v.avi", bad=3)
    monkeypatch.setattr(decode_ahead, "_shm_free", lambda: 10_000)  # a tiny /dev/shm
    frames = decoded_frames(str(video), depth=2, workers=2)
    first = next(frames)
    assert _decoders() == []  # no child started
    got = [first, *frames]
    want = _read_all(video)
    assert [j for _, j in got] == [j for _, j in want]
    assert all((g is None and w is None) or np.array_equal(g, w)
               for (g, _), (w, _) in zip(got, want, strict=True))


def test_a_missing_video_is_a_decoder_error(tmp_path: Path) -> None:
    with pytest.raises(DecoderError, match="cannot open"):
        list(decoded_frames(str(tmp_path / "none.avi")))
    assert _decoders() == []
