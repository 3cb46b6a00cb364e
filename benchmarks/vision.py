"""Benchmark of the LED tracker (evls.vision.leds) against the source paper's full-frame search.

Renders N 1080p frames of a simulated dive once (default: the "naraha" scenario — ripple,
moving glare, the red-and-white tape), then times, single-threaded (``cv2.setNumThreads(1)``):

* **track**: :class:`~evls.vision.leds.LedTracker` on the sequence (small windows around the
  prediction; the frames it had to search are reported separately);
* **re-acquire**: the same with the track forced lost on every frame (whole-frame search);
* **paper**: the source paper's method (§3.1) — the whole frame to HSV, ``inRange`` for red,
  the red mask's moments (its centroid), then ``inRange`` for green within a radius of it and
  that mask's centroid; and the variant with both masks over the whole frame;
* **replay**: the frames as a 1080p MJPEG ``.avi`` (what a cheap USB camera records), read back
  with ``cv2.VideoCapture`` alone and with tracking, to show what tracking adds to decoding.

Each of track, re-acquire and paper runs ``--passes`` times, the passes interleaved, and keeps
its fastest pass (lowest median): load on a shared machine then slows all methods alike.

It also scores each method against the renderer's truth (``Renderer.led_centres_px``), so the
speed comparison is not between a right and a wrong answer.

Run from the repository root::

    .venv/bin/python benchmarks/vision.py [--frames 100] [--scenario naraha] [--seed 1] [--passes 3]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import numpy.typing as npt

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, too

from evls.sim.render import Renderer, VehicleLook
from evls.sim.scene import SCENARIOS, make_scene
from evls.sim.simulate import sim_camera
from evls.sim.trajectory import Trajectory
from evls.vision.leds import Detections, LedTracker

U8Image = npt.NDArray[np.uint8]
FloatArray = npt.NDArray[np.float64]

PAPER_RADIUS_PX = 60
"""The paper's user-set search radius for the green around the red centroid, px (1080p)."""


Truth = tuple[FloatArray, FloatArray]
P = TypeVar("P", bound=tuple[Any, ...])  # one pass of a method: (ms per frame, ...)


def render_frames(scenario: str, seed: int, n: int, fps: float,
                  t0: float) -> tuple[list[U8Image], list[float], list[Truth]]:
    """N frames (BGR uint8), their times (s) and the true red/green pixels."""
    sc = SCENARIOS[scenario]
    renderer = Renderer(make_scene(sc, seed), sc, sim_camera(sc), VehicleLook(), seed)
    traj = Trajectory(seed, 60.0)
    times = [t0 + k / fps for k in range(n)]
    poses = traj.poses(np.array(times))
    frames, truth = [], []
    for k, t in enumerate(times):
        pose = (poses.x[k], poses.y[k], poses.z[k], poses.yaw[k], poses.roll[k],
                poses.pitch[k])
        frames.append(renderer.render(t, pose))
        truth.append(renderer.led_centres_px(pose))
    return frames, times, truth


def paper_search(image: U8Image, green_in_radius: bool = True) -> tuple[FloatArray | None,
                                                                        FloatArray | None]:
    """The source paper's LED search: HSV thresholds and mask centroids (binary moments).

    Args:
        image: BGR frame.
        green_in_radius: look for green only within ``PAPER_RADIUS_PX`` of the red centroid
            (the paper's method); False thresholds green over the whole frame too.

    Returns:
        Red and green centroids (px), None where the mask is empty.
    """
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    red = cv2.bitwise_or(cv2.inRange(hsv, (0, 80, 60), (10, 255, 255)),
                         cv2.inRange(hsv, (170, 80, 60), (180, 255, 255)))
    m = cv2.moments(red, binaryImage=True)
    if m["m00"] == 0:
        return None, None
    r = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
    x0, y0 = 0, 0
    roi = hsv
    if green_in_radius:
        H, W = image.shape[:2]
        x0, y0 = max(int(r[0]) - PAPER_RADIUS_PX, 0), max(int(r[1]) - PAPER_RADIUS_PX, 0)
        x1 = min(int(r[0]) + PAPER_RADIUS_PX + 1, W)
        y1 = min(int(r[1]) + PAPER_RADIUS_PX + 1, H)
        roi = hsv[y0:y1, x0:x1]
    green = cv2.inRange(roi, (45, 80, 60), (85, 255, 255))
    m = cv2.moments(green, binaryImage=True)
    g = None if m["m00"] == 0 else np.array([m["m10"] / m["m00"] + x0, m["m01"] / m["m00"] + y0])
    return r, g


def ms_since(t: float) -> float:
    """Milliseconds since ``time.perf_counter()`` read ``t``."""
    return (time.perf_counter() - t) * 1e3


def stats(ms: list[float]) -> str:
    if not ms:
        return "      —        —"
    return f"{statistics.median(ms):8.3f} {float(np.percentile(ms, 95)):8.3f}"


def errors(dets: list[Detections], truth: list[Truth]) -> tuple[float, float, float]:
    """Share of frames with both LEDs, and the median / max error of what was reported (px)."""
    both = sum(d.both for d in dets) / max(len(dets), 1)
    e = [float(np.hypot(*(np.asarray(b.px) - tr)))
         for d, (r, g) in zip(dets, truth, strict=True)
         for b, tr in ((d.red, r), (d.green, g)) if b is not None]
    return both, (statistics.median(e) if e else math.nan), (max(e) if e else math.nan)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100, help="frames to render (default 100)")
    ap.add_argument("--scenario", default="naraha", choices=sorted(SCENARIOS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--t0", type=float, default=16.0, help="dive time of the first frame, s")
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--passes", type=int, default=3,
                    help="passes of each method, interleaved; each keeps its fastest (default 3)")
    ap.add_argument("--avi", type=Path,
                    default=Path(tempfile.gettempdir()) / "evls_bench_vision.avi")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)

    print(f"rendering {args.frames} frames of '{args.scenario}' (seed {args.seed}, 1080p) …",
          flush=True)
    frames, times, truth = render_frames(args.scenario, args.seed, args.frames, args.fps,
                                         args.t0)
    for f in frames[:3]:  # warm caches and lazy initialisation
        LedTracker().detect(0.0, f)
        paper_search(f)

    # Each method's pass is repeated, the passes of the methods interleaved, and each method
    # keeps its fastest pass (the lowest median): a shared machine's load then slows the
    # methods alike, and what is compared is what each costs when not disturbed.
    def track_pass() -> tuple[list[float], list[float], list[Detections]]:
        """(a) tracking, in sequence: ms of the tracked frames, of the searched ones."""
        tracker = LedTracker()
        track_ms: list[float] = []
        first_ms: list[float] = []
        dets: list[Detections] = []
        for t, f in zip(times, frames, strict=True):
            t1 = time.perf_counter()
            det = tracker.detect(t, f)
            (track_ms if det.mode == "track" else first_ms).append(ms_since(t1))
            dets.append(det)
        return track_ms, first_ms, dets

    def acquire_pass() -> tuple[list[float], list[Detections]]:
        """(b) re-acquisition on every frame."""
        tracker = LedTracker()
        acq_ms: list[float] = []
        acq_dets: list[Detections] = []
        for t, f in zip(times, frames, strict=True):
            tracker.reset()
            t1 = time.perf_counter()
            acq_dets.append(tracker.detect(t, f))
            acq_ms.append(ms_since(t1))
        return acq_ms, acq_dets

    def paper_pass(green_in_radius: bool) -> tuple[list[float], list[tuple[FloatArray | None,
                                                                         FloatArray | None]]]:
        """(c) the paper's full-frame search."""
        paper_ms: list[float] = []
        res: list[tuple[FloatArray | None, FloatArray | None]] = []
        for f in frames:
            t1 = time.perf_counter()
            res.append(paper_search(f, green_in_radius))
            paper_ms.append(ms_since(t1))
        return paper_ms, res

    def best(passes: list[P]) -> P:
        """The pass with the lowest median time (its first item)."""
        return min(passes, key=lambda p: statistics.median(p[0]))

    runs = [(track_pass(), paper_pass(True), paper_pass(False), acquire_pass())
            for _ in range(args.passes)]
    track_ms, first_ms, dets = best([r[0] for r in runs])
    paper_ms, paper_res = best([r[1] for r in runs])
    paper_full_ms = best([r[2] for r in runs])[0]
    acq_ms, acq_dets = best([r[3] for r in runs])
    paper_err = [float(np.hypot(*(p - tr))) for (r, g), tru in zip(paper_res, truth, strict=True)
                 for p, tr in ((r, tru[0]), (g, tru[1])) if p is not None]

    # (d) MJPEG replay: decode alone, and decode + tracking
    H, W = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(args.avi), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*"MJPG"),
                             args.fps, (W, H))
    if not writer.isOpened():
        print("cannot write MJPEG (no FFmpeg backend); skipping the replay part")
        replay = None
    else:
        for f in frames:
            writer.write(f)
        writer.release()
        # Decode and track interleaved, frame by frame, timed separately in the same pass:
        # the shared machine's load then hits both alike (separate passes would compare two
        # different moments), and tracking pays for the cache the decoder has just flushed,
        # as it will in a live replay. Best of three passes.
        replay = None
        for _ in range(3):
            cap = cv2.VideoCapture(str(args.avi))
            rt = LedTracker()
            dec: list[float] = []
            trk: list[float] = []
            found = 0
            while True:
                t1 = time.perf_counter()
                ok, img = cap.read()
                if not ok:
                    break
                dec.append(ms_since(t1))
                t1 = time.perf_counter()
                found += rt.detect(times[len(trk)], np.asarray(img, dtype=np.uint8)).both
                trk.append(ms_since(t1))
            cap.release()
            if replay is None or sum(dec) + sum(trk) < sum(replay[0]) + sum(replay[1]):
                replay = (dec, trk, found)

    both, med, mx = errors(dets, truth)
    a_both, a_med, a_mx = errors(acq_dets, truth)
    print()
    print(f"\n(each method: the fastest of {args.passes} interleaved passes)")
    print(f"{'method (1 thread, 1920×1080)':38s} {'median':>8s} {'p95':>8s}  ms/frame   "
          f"both found   error median / max px")
    print("-" * 104)
    print(f"{'track (both LEDs, small windows)':38s} {stats(track_ms)}             "
          f"{100 * both:5.1f} %     {med:6.3f} / {mx:.3f}")
    if first_ms:
        print(f"{'  frames searched in that run':38s} {stats(first_ms)}   ({len(first_ms)} "
              f"frames)")
    print(f"{'re-acquire (lost on every frame)':38s} {stats(acq_ms)}             "
          f"{100 * a_both:5.1f} %     {a_med:6.3f} / {a_mx:.3f}")
    pb = sum(r is not None and g is not None for r, g in paper_res) / len(paper_res)
    pm = statistics.median(paper_err) if paper_err else math.nan
    print(f"{'paper: HSV+inRange, green in radius':38s} {stats(paper_ms)}             "
          f"{100 * pb:5.1f} %     {pm:6.3f} / {max(paper_err, default=math.nan):.3f}")
    print(f"{'paper, both masks full-frame':38s} {stats(paper_full_ms)}")
    print("-" * 104)
    ratio = statistics.median(paper_ms) / statistics.median(track_ms) if track_ms else math.nan
    ratio_full = (statistics.median(paper_full_ms) / statistics.median(track_ms)
                  if track_ms else math.nan)
    print(f"full-frame / tracking (medians): {ratio:.1f}×  (both masks full-frame: "
          f"{ratio_full:.1f}×)   target ≥ 25×")
    if replay is not None:
        dec, trk, found = replay
        n = len(dec)
        add = 100 * sum(trk[1:]) / sum(dec[1:])  # the first frame is a full-frame search
        print(f"MJPEG replay of {n} frames ({args.avi.stat().st_size / 1e6:.1f} MB): decode "
              f"{statistics.median(dec):.2f} ms/frame median ({1e3 * n / sum(dec):.0f} fps); "
              f"tracking right after each decode {statistics.median(trk):.3f} ms median "
              f"(cold caches); tracking adds {add:.1f} % to decoding (target ≤ 15 %); both "
              f"LEDs on {100 * found / n:.1f} % of the decoded frames")
    print(f"(cv2 {cv2.__version__}, numpy {np.__version__}, {os.cpu_count()} CPUs, "
          f"cv2 threads {cv2.getNumThreads()})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
