"""Soak: ``evls run`` for a long emulated dive; memory, open files and threads sampled.

Usage::

    .venv/bin/python benchmarks/soak.py [--minutes 30] [--every 10] [--dive DIR]

The devices (the dive emulator's pty and 831L head, and the camera as an HTTP MJPEG stream at
15 fps) loop the dive in one process; the daemon is a real ``evls run`` process reading them
live, with its viewer and recorder on. Every ``--every`` seconds this script samples the
daemon's resident memory (VmRSS), open file descriptors and threads from ``/proc``. At the end
it stops the daemon with SIGINT (a clean shutdown) and prints the samples, the growth from the
end of the warm-up (the first minute, or the first fifth of a shorter run) to the end, as a total
and per hour (a least-squares slope), and the daemon's summary counts.

Without ``--dive`` it simulates a 30 s clean 640×360 dive once into ``$EVLS_CACHE`` (the
recording of a 30-minute run at 1080p would be ~4 GB; at 640×360 it is ~0.5 GB, and the
per-frame work that could leak is the same).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))

from load import ensure_dive, live_config, start_devices  # noqa: E402


def sample(pid: int) -> tuple[float, int, int]:
    """(RSS MB, open fds, threads) of a process, from /proc."""
    status = dict(line.split(":", 1) for line in
                  Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
    rss = int(status["VmRSS"].split()[0]) / 1024
    threads = int(status["Threads"])
    fds = len(os.listdir(f"/proc/{pid}/fd"))
    return rss, fds, threads


def slope_per_hour(ts: list[float], ys: list[float]) -> float:
    """Least-squares slope of ys over ts (s), per hour."""
    n = len(ts)
    if n < 2:
        return float("nan")
    mt, my = sum(ts) / n, sum(ys) / n
    den = sum((t - mt) ** 2 for t in ts)
    return 3600 * sum((t - mt) * (y - my) for t, y in zip(ts, ys, strict=True)) / den if den \
        else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="how long to run (default 30)")
    ap.add_argument("--every", type=float, default=10.0, help="sampling period, s")
    ap.add_argument("--dive", help="dive folder to emulate (default: a simulated one)")
    args = ap.parse_args()

    from evls.config import config_to_toml

    dive = ensure_dive(args.dive, 30.0, "640x360")
    devices, ep = start_devices(dive)
    work = Path(tempfile.mkdtemp(prefix="evls-soak-"))
    cfg = live_config(dive, ep, work / "rec")
    (work / "evls.toml").write_text(config_to_toml(cfg))
    daemon = subprocess.Popen([sys.executable, "-m", "evls", "run", "--config",
                               str(work / "evls.toml")], stdout=subprocess.PIPE,
                              stderr=open(work / "daemon.log", "w"), text=True, cwd=ROOT)  # noqa: SIM115
    assert daemon.stdout is not None and devices.stdin is not None
    first = daemon.stdout.readline()
    if not first.startswith("recording into"):
        raise SystemExit(f"the daemon did not start: {first!r}; see {work / 'daemon.log'}")
    devices.stdin.write("go\n")
    devices.stdin.flush()
    print(f"soak: {args.minutes:g} min of {dive.name} looped, daemon pid {daemon.pid}, "
          f"{first.strip()}", flush=True)
    print(f"{'t (s)':>7} {'RSS MB':>8} {'fds':>5} {'threads':>7}", flush=True)
    samples: list[tuple[float, float, int, int]] = []
    t0 = time.monotonic()
    end = t0 + 60 * args.minutes
    try:
        while time.monotonic() < end and daemon.poll() is None:
            t = time.monotonic() - t0
            rss, fds, threads = sample(daemon.pid)
            samples.append((t, rss, fds, threads))
            if len(samples) % max(1, round(60 / args.every)) == 1:
                print(f"{t:7.0f} {rss:8.1f} {fds:5d} {threads:7d}", flush=True)
            time.sleep(max(0.0, t0 + len(samples) * args.every - time.monotonic()))
    finally:
        daemon.send_signal(signal.SIGINT)
        try:
            out, _ = daemon.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            daemon.kill()
            out, _ = daemon.communicate()
        devices.stdin.close()
        devices.wait(30)
    warm = 60.0 if args.minutes >= 5 else 0.2 * 60 * args.minutes
    steady = [s for s in samples if s[0] >= warm] or samples
    ts = [s[0] for s in steady]
    print(f"growth from t = {steady[0][0]:.0f} s to t = {steady[-1][0]:.0f} s "
          f"({len(steady)} samples, every {args.every:g} s):")
    for i, (name, unit) in enumerate((("RSS", "MB"), ("open files", ""), ("threads", "")), 1):
        ys = [float(s[i]) for s in steady]
        print(f"  {name:10s} {ys[0]:8.1f} -> {ys[-1]:8.1f} {unit:2s}  (max {max(ys):.1f}; "
              f"slope {slope_per_hour(ts, ys):+.1f} {unit}/h)")
    rec = out.strip().splitlines()[-1].split(":")[0] if out.strip() else ""
    summary_path = Path(rec) / "summary.json"
    if summary_path.exists():
        s = json.loads(summary_path.read_text())
        print(f"  daemon: {s['frames']} frames, fixes {s['fixes']}, predicted {s['predicted']}, "
              f"lost {s['lost']}; serial ok {s['serial_lines_ok']} bad {s['serial_lines_bad']}; "
              f"sonar ok {s['sonar_packets_ok']}; map {s['points']} voxels; "
              f"frame->pose p50 {s['timings']['frame_to_pose_ms_p50']} ms")
        print(f"  sources: {json.dumps(s['sources'])}")
        print(f"  exit code {daemon.returncode}; recording {rec} "
              f"({sum(f.stat().st_size for f in Path(rec).iterdir()) / 1e6:.0f} MB)")
    else:
        print(f"  daemon exit code {daemon.returncode}; no summary (see {work / 'daemon.log'})")


if __name__ == "__main__":
    main()
