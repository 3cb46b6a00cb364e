"""Throughput of ``evls replay`` against decode-only reading of the same video.

    .venv/bin/python benchmarks/replay.py [--dive DIR] [--duration 60] [--passes 2]

Without ``--dive`` it simulates a clean 1920×1080 dive once into ``$EVLS_CACHE``. Each pass
times, side by side on the same file:

* **decode only**: every frame of ``camera.avi`` read and decoded (:class:`evls.video.VideoReader`,
  the decoder the replay uses), one thread;
* **replay**: :func:`evls.replay.replay` of the whole dive (its config.toml), the way
  ``evls replay`` runs it (frames decoded ahead on a thread of their own, the pipeline on this
  one). Reported as a whole, and in *steady state*: from the first frame fed after the
  start-up work (the eight marker discs refined over the first frames, the static background
  built at 10 s) to the end.

Each method keeps its fastest pass. The ratio steady-state replay / decode-only is the figure
the issue asks for (≥ 0.85); the start-up is a one-off cost per replay, reported apart.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))

from load import ensure_dive  # noqa: E402

from evls.config import load_config  # noqa: E402
from evls.divefiles import find_video  # noqa: E402
from evls.pipeline import Pipeline  # noqa: E402
from evls.replay import replay  # noqa: E402
from evls.video import VideoReader  # noqa: E402


def decode_only(video: Path) -> tuple[int, float]:
    """(frames, seconds) to read and decode every frame."""
    cap = VideoReader(str(video))
    n = 0
    t0 = time.perf_counter()
    while True:
        img, jpeg = cap.read()
        if img is None and jpeg is None:
            break
        n += 1
    dt = time.perf_counter() - t0
    cap.release()
    return n, dt


def replay_pass(dive: Path, out: Path) -> tuple[float, int, float, int]:
    """(total s, frames, steady-state s, steady-state frames) of one replay."""
    stamps: list[float] = []
    ready: list[int] = []  # the frame count when the start-up work was done
    pipe: list[Pipeline] = []

    def progress(_: int) -> None:
        stamps.append(time.perf_counter())
        if not ready and not pipe[0].starting_up:
            ready.append(len(stamps))

    t0 = time.perf_counter()
    replay(dive, dive / "calib", load_config(str(dive / "config.toml")), out,
           progress=progress, on_pipeline=pipe.append)
    total = time.perf_counter() - t0
    k = ready[0] if ready else 1
    # From the first frame fed after the start-up work to the last.
    return total, len(stamps), stamps[-1] - stamps[k], len(stamps) - 1 - k


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dive", help="dive folder (default: a simulated clean 1080p dive)")
    ap.add_argument("--duration", type=float, default=60.0, help="simulated dive length, s")
    ap.add_argument("--passes", type=int, default=2)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    dive = ensure_dive(args.dive, args.duration, "1920x1080")
    video = find_video(dive)
    assert video is not None, f"{dive}: no video"
    best_dec: tuple[int, float] | None = None
    best_rep: tuple[float, int, float, int] | None = None
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.passes):
            d = decode_only(video)
            r = replay_pass(dive, Path(tmp) / f"r{k}")
            if best_dec is None or d[1] < best_dec[1]:
                best_dec = d
            if best_rep is None or r[2] / max(r[3], 1) < best_rep[2] / max(best_rep[3], 1):
                best_rep = r
    assert best_dec is not None and best_rep is not None
    n, dec_s = best_dec
    total, frames, steady_s, steady_n = best_rep
    dec_fps = n / dec_s
    steady_fps = steady_n / steady_s
    print(f"{dive.name}: {n} frames, 1 decoder thread (cv2 threads {cv2.getNumThreads()})")
    print(f"decode only      {dec_s:6.2f} s   {dec_fps:6.1f} frames/s")
    print(f"replay, whole    {total:6.2f} s   {frames / total:6.1f} frames/s   "
          f"(start-up: {total - steady_s:.1f} s before the steady state)")
    print(f"replay, steady   {steady_s:6.2f} s   {steady_fps:6.1f} frames/s over {steady_n} "
          f"frames: {steady_fps / dec_fps:.2f}× decode-only (target ≥ 0.85×)")


if __name__ == "__main__":
    main()
