"""The live daemon against the emulators: frame → pose latency, CPU, event-loop lag, viewer cost.

Usage::

    .venv/bin/python benchmarks/live.py [--seconds 40] [--cases 15:0 30:0 30:1000000 30:5000000]
                                        [--baseline]

Each case ``FPS:POINTS`` runs in a fresh process: the Naraha dive at FPS frames/s (simulated once
into ``$EVLS_CACHE``, 60 s, 1920×1080 — the demo's scene), its devices stood up by the emulator
in a *separate* process (a pty, an 831L TCP head; the video is played by the daemon's file
camera at its recorded pace, as in ``evls demo``), the daemon (``evls run``'s :class:`Daemon`)
against them for ``--seconds``, and one viewer client connected the whole time: a websocket
client in a third process that reads every frame, as a browser tab would. POINTS points are put
into the viewer's cloud before the run, so a tick is timed with a cloud that size.

Printed per case:

* frame → pose latency p50 / p99 / max, ms: from a frame's read stamp to its quick pose handed
  to the viewer's server (``summary.json`` ``frame_to_pose_ms``; frames read while the markers
  were being refined at start-up are left out, as in the daemon);
* frames shed: dropped at intake because the pipeline had 3 frames in hand (a machine, or a
  moment, too slow for the camera's rate);
* CPU of the daemon's process, % of one core (all its threads: camera decode, pipeline, loop,
  viser), over the run after calibration;
* event-loop lag p50 / p99 / max, ms: how late a 10 ms sleep on the daemon's loop wakes;
* the viewer's tick (mean / p99, ms: what blocks our loop each 0.1 s) and ``update_pose``
  (mean / p99, ms, once per frame) with the cloud at POINTS.

``--baseline`` adds the 30 fps case with the reorder rule before the source horizons (a
stream's newest stamp, or one second of silence): what the serial line's 2 s drop-out in this
dive does to the latency then. The machine's load average is printed: on a shared machine
every wall time includes waiting for a CPU.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENARIO, SEED, DURATION_S = "naraha", 1, 60.0


def _cache() -> Path:
    return Path(os.environ.get("EVLS_CACHE", Path.home() / ".cache" / "evls"))


def dive_for(fps: int) -> Path:
    """The benchmark dive at ``fps``, simulated on first use."""
    folder = _cache() / f"live-{SCENARIO}-s{SEED}-{fps}fps-{DURATION_S:.0f}s"
    if not (folder / "sonar.bin").exists():
        print(f"simulating {folder} (once) ...", flush=True)
        subprocess.run([sys.executable, "-m", "evls", "simulate", "--out", str(folder),
                        "--scenario", SCENARIO, "--seed", str(SEED), "--duration",
                        str(DURATION_S), "--fps", str(fps), "--force"], check=True, cwd=ROOT)
    return folder


# --------------------------------------------------------------------------- child: emulator

async def _emulate(dive: Path) -> None:
    """The dive's devices; the dive's clock starts at a line on stdin, stops at EOF/SIGTERM."""
    from dataclasses import asdict

    from evls.sim.emulate import DiveEmulator

    emu = DiveEmulator(dive, sonar_port=0, loop=True)
    stop, start = asyncio.Event(), asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)

    def stdin_ready() -> None:
        line = sys.stdin.readline()
        (start if line else stop).set()

    loop.add_reader(sys.stdin.fileno(), stdin_ready)
    task = asyncio.create_task(emu.run(lambda ep: print(json.dumps(asdict(ep)), flush=True),
                                       stop, start))
    await task


# --------------------------------------------------------------------------- child: client

async def _client(url: str) -> None:
    """A headless viewer tab: connect, send the camera message, read every frame until EOF."""
    import websockets
    from viser_tab import open_tab

    frames = nbytes = 0
    async with await open_tab(url) as ws:
        try:
            async for frame in ws:
                frames += 1
                nbytes += len(frame)
        except websockets.ConnectionClosed:
            pass
    print(json.dumps({"frames": frames, "mb": nbytes / 1e6}), flush=True)


# --------------------------------------------------------------------------- child: one case

def _old_watermark(self: Any, k: int, now: float) -> float:
    """The reorder rule before source horizons (the baseline): newest stamp, or 1 s of quiet."""
    from evls.app import QUIET_S

    t0 = self._t0 or 0.0
    if now - self._last_wall[k] < QUIET_S:
        return float(self._last_t[k])
    return round(now - QUIET_S - t0, 6)


async def _case(fps: int, points: int, seconds: float, baseline: bool) -> dict[str, Any]:
    import evls.app
    from evls.app import Daemon, RunState
    from evls.config import Config
    from evls.demo import demo_config
    from evls.sim.emulate import Endpoints

    if baseline:
        evls.app.Daemon._watermark = _old_watermark  # type: ignore[method-assign]
    dive = dive_for(fps)
    emu = subprocess.Popen([sys.executable, __file__, "--emulate", str(dive)], cwd=ROOT,
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert emu.stdout is not None and emu.stdin is not None
    ep = Endpoints(**json.loads(emu.stdout.readline()))
    rec = Path(tempfile.mkdtemp(prefix="evls-live-bench-"))
    data = demo_config(dive, ep).model_dump()
    data["record"]["dir"] = str(rec)
    data["viewer"]["port"] = 0
    cfg = Config.model_validate(data)
    daemon = Daemon(cfg)
    loop = asyncio.get_running_loop()
    client: list[subprocess.Popen[str]] = []
    ticks: list[float] = []
    poses: list[float] = []
    lags: list[float] = []
    marks: dict[str, float] = {}

    def timed(fn: Any, into: list[float]) -> Any:
        def wrapper(*a: Any) -> Any:
            t = time.perf_counter()
            try:
                return fn(*a)
            finally:
                if "cpu0" in marks:
                    into.append(1e3 * (time.perf_counter() - t))
        return wrapper

    def ready(state: RunState) -> None:
        v = daemon.viewer
        rng = np.random.default_rng(0)
        while v.points_shown < points:  # the cloud the tick is timed with
            n = min(250_000, points - v.points_shown)
            r = 2.5 * np.sqrt(rng.uniform(0, 1, n))
            a = rng.uniform(0, 2 * np.pi, n)
            xyz = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(-5, 0, n)])
            v.add_points(xyz.astype(np.float32), rng.uniform(0, 1, n).astype(np.float32))
            v.tick()
        v.tick = timed(v.tick, ticks)
        v.update_pose = timed(v.update_pose, poses)
        assert state.viewer_url is not None
        client.append(subprocess.Popen([sys.executable, __file__, "--client", state.viewer_url],
                                       cwd=ROOT, stdout=subprocess.PIPE, text=True))
        emu.stdin.write("start\n")  # type: ignore[union-attr]
        emu.stdin.flush()  # type: ignore[union-attr]

    async def probe() -> None:
        """Event-loop lag and the CPU window, from calibration on."""
        while daemon._calibrated_at is None:
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)
        marks["cpu0"], marks["wall0"] = time.process_time(), time.monotonic()
        while True:
            t = time.monotonic()
            await asyncio.sleep(0.01)
            lags.append(1e3 * (time.monotonic() - t - 0.01))

    probe_task = loop.create_task(probe())
    summary = await daemon.run(duration_s=seconds, ready=ready)
    cpu = time.process_time() - marks.get("cpu0", 0.0)
    wall = time.monotonic() - marks.get("wall0", time.monotonic())
    probe_task.cancel()
    emu.stdin.close()
    emu.wait(timeout=10)
    got = json.loads(client[0].communicate(timeout=30)[0].strip().splitlines()[-1]) \
        if client else {}
    lat = np.asarray(daemon.state.latency_ms)

    def pct(a: Any, q: float) -> float:
        return float(np.percentile(a, q)) if len(a) else float("nan")

    return {
        "fps": fps, "points": points, "baseline": baseline, "frames": summary["frames"],
        "shed": summary["frames_shed"], "fixes": summary["fixes"], "latency_n": len(lat),
        "lat_p50": pct(lat, 50), "lat_p99": pct(lat, 99),
        "lat_max": float(lat.max()) if len(lat) else float("nan"),
        "cpu_pct": 100 * cpu / wall if wall > 0 else float("nan"),
        "lag_p50": pct(lags, 50), "lag_p99": pct(lags, 99),
        "lag_max": max(lags) if lags else float("nan"),
        "tick_mean": float(np.mean(ticks)) if ticks else float("nan"),
        "tick_p99": pct(ticks, 99), "pose_mean": float(np.mean(poses)) if poses else
        float("nan"), "pose_p99": pct(poses, 99),
        "shown": daemon.viewer.points_shown if daemon.viewer else 0,
        "client_mb": got.get("mb", float("nan")),
        "latency_ms": [round(float(v), 2) for v in lat],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=40.0, help="run length per case, s")
    p.add_argument("--cases", nargs="+", default=["15:0", "30:0", "30:1000000", "30:5000000"],
                   help="FPS:POINTS (points put in the viewer's cloud first)")
    p.add_argument("--baseline", action="store_true",
                   help="also run 30:0 with the reorder rule before source horizons")
    p.add_argument("--emulate", help=argparse.SUPPRESS)
    p.add_argument("--client", help=argparse.SUPPRESS)
    p.add_argument("--case", nargs=3, metavar=("FPS", "POINTS", "BASELINE"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.emulate:
        asyncio.run(_emulate(Path(args.emulate)))
        return
    if args.client:
        asyncio.run(_client(args.client))
        return
    if args.case:
        res = asyncio.run(_case(int(args.case[0]), int(args.case[1]), args.seconds,
                                args.case[2] == "1"))
        print("RESULT " + json.dumps(res), flush=True)
        return

    cases = [(int(c.split(":")[0]), int(c.split(":")[1]), False) for c in args.cases]
    if args.baseline:
        cases.append((30, 0, True))
    for fps in sorted({c[0] for c in cases}):
        dive_for(fps)
    print(f"evls daemon against the emulators: Naraha dive, 1920x1080, {args.seconds:.0f} s per "
          f"case, one websocket viewer client; load average "
          f"{Path('/proc/loadavg').read_text().split()[0]} on {len(os.sched_getaffinity(0))} CPUs")
    print(f"{'fps':>3} {'cloud':>9} {'reorder':>8} {'frames':>6} {'shed':>4} | "
          f"{'frame→pose ms p50':>17} {'p99':>6} {'max':>6} | {'CPU %':>5} | "
          f"{'loop lag ms p50':>15} {'p99':>5} {'max':>5} | {'tick ms mean':>12} {'p99':>5} | "
          f"{'pose ms mean':>12} {'p99':>5}")
    for fps, points, baseline in cases:
        r = subprocess.run([sys.executable, __file__, "--seconds", str(args.seconds), "--case",
                            str(fps), str(points), "1" if baseline else "0"],
                           capture_output=True, text=True, cwd=ROOT)
        line = next((ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")), None)
        if line is None:
            print(f"case {fps}:{points} failed:\n{r.stderr[-2000:]}", flush=True)
            continue
        x = json.loads(line[len("RESULT "):])
        print(f"{fps:>3} {x['shown']:>9,} {'before' if baseline else 'horizon':>8} "
              f"{x['frames']:>6} {x['shed']:>4} | {x['lat_p50']:>17.1f} {x['lat_p99']:>6.1f} "
              f"{x['lat_max']:>6.0f} | {x['cpu_pct']:>5.0f} | {x['lag_p50']:>15.2f} "
              f"{x['lag_p99']:>5.1f} {x['lag_max']:>5.0f} | {x['tick_mean']:>12.2f} "
              f"{x['tick_p99']:>5.2f} | {x['pose_mean']:>12.3f} {x['pose_p99']:>5.2f}",
              flush=True)


if __name__ == "__main__":
    main()
