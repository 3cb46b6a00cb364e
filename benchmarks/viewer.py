"""What :meth:`evls.viewer.Viewer.tick` costs the daemon's loop with a big cloud.

Usage::

    .venv/bin/python benchmarks/viewer.py [--ticks 100] [--totals 1000000 5000000]

For each cloud size and with / without one websocket client, a fresh process fills the viewer's
cloud to that size, then runs ``--ticks`` ticks at 10 Hz, each adding 2,000 points, moving the
vehicle and updating the status panel, as the daemon does. It prints the tick cost (mean / p99 /
max, ms: the time our loop is blocked), the process RSS, and for the client run what the client
received. Wall time is what blocks the loop; it includes waiting for a CPU on a loaded machine
and for the GIL (viser's thread wakes up at the end of every tick), so the tick's own CPU time is
printed too. The client is a separate process reading raw frames, like a browser tab on another
machine: in-process it would compete for our GIL and blur the figure. Target: ≤ 3 ms at 5M.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PER_TICK = 2_000
PERIOD_S = 0.1


def _rss_mb() -> tuple[float, float]:
    """(current, peak) resident set size of this process, MB."""
    fields = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines()
                  if ":" in line)
    return (int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024)


def _points(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Points spread through the tank (r 2.5 m, 5 m deep), as a voxel map would emit them."""
    r = 2.5 * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    xyz = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(-5, 0, n)])
    return xyz.astype(np.float32), rng.uniform(0, 1, n).astype(np.float32)


async def _client(url: str, seconds: float) -> None:
    """Stand in for a browser tab: connect, send the camera message, count what arrives."""
    from viser_tab import open_tab

    t0 = time.perf_counter()
    async with await open_tab(url) as ws:
        frames = nbytes = 0
        first_quiet: float | None = None
        last = time.perf_counter()
        try:
            async with asyncio.timeout(seconds):
                async for frame in ws:
                    now = time.perf_counter()
                    # The backlog (the whole cloud) arrives first; the ticks start 3 s after we
                    # connect, so the first long gap marks its end.
                    if first_quiet is None and frames and now - last > 0.3:
                        first_quiet = last - t0
                    last = now
                    frames += 1
                    nbytes += len(frame)
        except TimeoutError:
            pass
    print(json.dumps({"frames": frames, "mb": nbytes / 1e6,
                      "sync_s": first_quiet if first_quiet is not None else float("nan")}),
          flush=True)


async def _scenario(total: int, ticks: int, with_client: bool) -> dict[str, float]:
    from evls.config import ViewerConfig
    from evls.fusion import Pose
    from evls.viewer import Viewer

    rng = np.random.default_rng(0)
    v = Viewer(ViewerConfig(port=0))
    t0 = time.perf_counter()
    while v.points_shown < total:
        v.add_points(*_points(rng, min(250_000, total - v.points_shown)))
        v.tick()
    fill_s = time.perf_counter() - t0

    client: subprocess.Popen[str] | None = None
    if with_client:
        seconds = 3.0 + ticks * PERIOD_S + 5.0
        client = subprocess.Popen([sys.executable, __file__, "--client", v.url, str(seconds)],
                                  stdout=subprocess.PIPE, text=True, cwd=ROOT)
        while not v.server.get_clients():  # until it has sent its camera message
            await asyncio.sleep(0.05)
        await asyncio.sleep(3.0)  # let the initial sync of the whole cloud go by

    costs: list[float] = []
    cpu: list[float] = []
    next_t = time.perf_counter()
    for i in range(ticks):
        v.add_points(*_points(rng, PER_TICK))
        v.update_pose(Pose(0.1 * i, np.cos(0.05 * i), np.sin(0.05 * i), -1.5, 0.05 * i, 0.0, 0.0,
                           "ok"))
        v.set_status({"fix": "ok", "frame": str(i), "points": f"{v.points_shown:,}"})
        t, c = time.perf_counter(), time.thread_time()
        v.tick()
        costs.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.thread_time() - c) * 1e3)
        next_t += PERIOD_S
        await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
    rss, peak = _rss_mb()
    await v.aclose()

    out: dict[str, float] = {
        "total": float(total), "client": float(with_client), "fill_s": fill_s,
        "mean_ms": float(np.mean(costs)), "p99_ms": float(np.percentile(costs, 99)),
        "max_ms": float(np.max(costs)), "cpu_mean_ms": float(np.mean(cpu)),
        "cpu_p99_ms": float(np.percentile(cpu, 99)), "rss_mb": rss, "peak_mb": peak,
        "shown": float(v.points_shown), "chunks": float(len(v.chunk_names)),
    }
    if client is not None:
        stdout, _ = client.communicate(timeout=60)
        stats = json.loads(stdout.strip().splitlines()[-1])
        out.update({"client_mb": stats["mb"], "client_frames": stats["frames"],
                    "sync_s": stats["sync_s"]})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ticks", type=int, default=100)
    p.add_argument("--totals", type=int, nargs="+", default=[1_000_000, 5_000_000])
    p.add_argument("--scenario", nargs=2, metavar=("TOTAL", "CLIENT"), help=argparse.SUPPRESS)
    p.add_argument("--client", nargs=2, metavar=("URL", "SECONDS"), help=argparse.SUPPRESS)
    args = p.parse_args()

    if args.client:
        asyncio.run(_client(args.client[0], float(args.client[1])))
        return
    if args.scenario:
        res = asyncio.run(_scenario(int(args.scenario[0]), args.ticks, args.scenario[1] == "1"))
        print("RESULT " + json.dumps(res), flush=True)
        return

    print(f"viewer tick(): {args.ticks} ticks at 10 Hz, {PER_TICK} new points per tick "
          f"(fresh process per row)")
    print(f"load average {Path('/proc/loadavg').read_text().split()[0]} on "
          f"{len(os.sched_getaffinity(0))} CPUs: wall times include waiting for a CPU and for the "
          f"GIL (viser's thread); cpu = this thread's CPU time")
    print(f"{'cloud':>10} {'client':>6} {'fill s':>7} {'mean ms':>8} {'p99 ms':>7} "
          f"{'max ms':>7} {'cpu mean':>8} {'cpu p99':>7} {'RSS MB':>7} {'peak MB':>8} "
          f"{'chunks':>6}  client received")
    for total in args.totals:
        for with_client in (False, True):
            r = subprocess.run([sys.executable, __file__, "--ticks", str(args.ticks),
                                "--scenario", str(total), "1" if with_client else "0"],
                               capture_output=True, text=True, cwd=ROOT, check=True)
            line = next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT "))
            res = json.loads(line[len("RESULT "):])
            extra = ""
            if with_client:
                extra = (f"{res['client_mb']:.0f} MB in {res['client_frames']} frames, "
                         f"initial sync {res['sync_s']:.1f} s")
            print(f"{int(res['shown']):>10,} {'yes' if with_client else 'no':>6} "
                  f"{res['fill_s']:>7.1f} {res['mean_ms']:>8.2f} {res['p99_ms']:>7.2f} "
                  f"{res['max_ms']:>7.2f} {res['cpu_mean_ms']:>8.2f} {res['cpu_p99_ms']:>7.2f} "
                  f"{res['rss_mb']:>7.0f} {res['peak_mb']:>8.0f} "
                  f"{int(res['chunks']):>6}  {extra}", flush=True)


if __name__ == "__main__":
    main()
