"""The live daemon under load: 15 fps, 8 viewer clients and 4 calibration-page clients.

Usage::

    .venv/bin/python benchmarks/load.py [--seconds 60] [--viewers 8] [--pages 4] [--dive DIR]

Three processes, as in a deployment: (1) the devices — the dive emulator (serial pty, 831L head
on TCP) and the camera as an HTTP MJPEG stream at the dive's 15 fps, both looping; (2) this
process, the daemon (``evls run``'s :class:`~evls.app.Daemon`) with its viewer, reading them
live; (3) the clients — ``--viewers`` viser websocket clients (what a browser tab does: connect,
send its camera, take every frame) and ``--pages`` calibration-page clients polling
``http://{web.host}:{web.port}/`` and ``/api/frame.jpg`` twice a second. It prints the event-loop
lag (how late a 10 ms sleep on the daemon's loop wakes up: p50 / p99 / max, ms) and frame → pose
latency (p50 / p99, ms, from the daemon's own measure), measured after the start-up (marker
refinement), plus what the clients received. If nothing serves the calibration page it says so.

Without ``--dive`` it simulates a 30 s clean 1920×1080 dive once into ``$EVLS_CACHE`` (about
25 s).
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
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def ensure_dive(dive: str | None, duration: float = 30.0, size: str = "1920x1080") -> Path:
    """The dive to emulate: ``dive``, or a simulated clean one cached under ``$EVLS_CACHE``."""
    if dive:
        return Path(dive)
    from evls.demo import cache_dir

    out = cache_dir() / f"bench-clean-{int(duration)}s-{size}"
    if not (out / "sonar.bin").exists():
        print(f"simulating {out} (once) ...", flush=True)
        subprocess.run([sys.executable, "-m", "evls", "simulate", "--out", str(out),
                        "--scenario", "clean", "--seed", "3", "--duration", str(duration),
                        "--size", size, "--force"], check=True, cwd=ROOT)
    return out


# --------------------------------------------------------------------------- (1) the devices


async def serve_devices(dive: Path) -> None:
    """Emulate the dive's devices, looping, until stdin closes; print the endpoints as JSON."""
    from evls.sim.emulate import DiveEmulator, Endpoints
    from evls.sim.mjpeg_camera import MjpegCamera

    emulator = DiveEmulator(dive, sonar_port=0, loop=True)
    camera = MjpegCamera.from_dive(dive, loop=True)
    await camera.listen()
    got: asyncio.Future[Endpoints] = asyncio.get_running_loop().create_future()
    stop, start = asyncio.Event(), asyncio.Event()
    task = asyncio.create_task(emulator.run(got.set_result, stop, start))
    ep = await got
    print(json.dumps({"serial": ep.serial, "sonar": ep.sonar, "camera": camera.url}), flush=True)
    reader = asyncio.StreamReader()
    await asyncio.get_running_loop().connect_read_pipe(
        lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    await reader.readline()  # "go": the daemon's ports are open
    await camera.start()
    start.set()
    await reader.read()  # until the parent closes stdin
    stop.set()
    await task
    await camera.stop()
    print(json.dumps({"emulator": vars(emulator.stats), "camera": vars(camera.stats)}),
          flush=True)


def start_devices(dive: Path) -> tuple[subprocess.Popen[str], dict[str, str]]:
    """Start the devices process; returns it and its endpoints."""
    proc = subprocess.Popen([sys.executable, __file__, "--serve-devices", str(dive)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stdout is not None
    return proc, json.loads(proc.stdout.readline())


def live_config(dive: Path, ep: dict[str, str], rec: Path, **viewer: Any) -> Any:
    """The daemon's config for the emulated devices: everything live."""
    from evls.config import Config, load_config

    data = load_config(dive / "config.toml").model_dump()
    data["camera"] = {"source": "live", "device": ep["camera"], "fps": 15.0}
    data["serial"] = {"source": "live", "device": ep["serial"]}
    data["sonar"].update({"source": "live", "device": ep["sonar"]})
    data["calibration"] = {"dir": str(dive / "calib")}
    data["record"] = {"enabled": True, "dir": str(rec)}
    data["viewer"] = {"host": "127.0.0.1", "port": 0, **viewer}
    data["web"] = {"host": "127.0.0.1", "port": 0}
    return Config.model_validate(data)


# --------------------------------------------------------------------------- (3) the clients


async def _viewer_client(url: str, stats: dict[str, Any]) -> None:
    """A browser tab's part: connect, send the camera, take every frame (until cancelled)."""
    from viser_tab import open_tab

    stats.update(frames=0, mb=0.0)
    async with await open_tab(url) as ws:
        async for frame in ws:
            stats["frames"] += 1
            stats["mb"] += len(frame) / 1e6


async def _page_client(base: str, stats: dict[str, Any]) -> None:
    """The calibration page's part: poll the page and its frame, twice a second."""
    import aiohttp

    stats.update(codes={}, errors=0, last_error="", mb=0.0)
    async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=5)) as session:
        while True:
            for path in ("/", "/api/frame.jpg"):
                try:
                    async with session.get(base.rstrip("/") + path) as r:
                        stats["mb"] += len(await r.read()) / 1e6
                        key = f"{path} {r.status}"
                        stats["codes"][key] = stats["codes"].get(key, 0) + 1
                except (aiohttp.ClientError, TimeoutError, OSError) as exc:
                    stats["errors"] += 1
                    stats["last_error"] = type(exc).__name__
            await asyncio.sleep(0.5)


async def run_clients(viewer_url: str, page_url: str, viewers: int, pages: int) -> None:
    """The clients process: run until stdin closes, then print what each received, as JSON."""
    v_stats: list[dict[str, Any]] = [{} for _ in range(viewers)]
    p_stats: list[dict[str, Any]] = [{} for _ in range(pages)]
    tasks = [asyncio.create_task(_viewer_client(viewer_url, st)) for st in v_stats]
    tasks += [asyncio.create_task(_page_client(page_url, st)) for st in p_stats]
    reader = asyncio.StreamReader()
    await asyncio.get_running_loop().connect_read_pipe(
        lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    await reader.read()
    for t in tasks:
        t.cancel()
    results = await asyncio.gather(*tasks, return_exceptions=True)
    for st, r in zip(v_stats + p_stats, results, strict=True):
        if not isinstance(r, asyncio.CancelledError):
            st["failed"] = repr(r)
    print(json.dumps({"viewers": v_stats, "pages": p_stats}, default=str), flush=True)


# --------------------------------------------------------------------------- (2) the daemon


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


async def _lag_probe(lags: list[float], steady: asyncio.Event) -> None:
    """How late a 10 ms sleep wakes on the daemon's loop, ms (recorded once ``steady``)."""
    while True:
        t = time.perf_counter()
        await asyncio.sleep(0.01)
        if steady.is_set():
            lags.append((time.perf_counter() - t - 0.01) * 1e3)


async def bench(args: argparse.Namespace) -> None:
    from evls.app import Daemon

    dive = ensure_dive(args.dive)
    devices, ep = start_devices(dive)
    rec = Path(os.environ.get("TMPDIR", "/tmp")) / f"evls-load-{os.getpid()}"
    cfg = live_config(dive, ep, rec)
    daemon = Daemon(cfg)
    lags: list[float] = []
    steady = asyncio.Event()
    stop = asyncio.Event()
    page_url = f"http://{cfg.web.host}:{cfg.web.port or 8081}"
    clients: asyncio.subprocess.Process | None = None
    out: dict[str, Any] = {}

    async def script() -> None:
        nonlocal clients
        while daemon.state.viewer_url is None:
            await asyncio.sleep(0.05)
        assert devices.stdin is not None
        devices.stdin.write("go\n")
        devices.stdin.flush()
        url = daemon.state.page_url or page_url  # where the daemon serves the page
        out["page_url"] = url
        clients = await asyncio.create_subprocess_exec(
            sys.executable, __file__, "--clients", daemon.state.viewer_url, url,
            str(args.viewers), str(args.pages), stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE, cwd=ROOT)
        while daemon.pipeline.fit is None:  # start-up: the markers are being refined
            await asyncio.sleep(0.1)
        await asyncio.sleep(3.0)
        daemon.state.latency_ms.clear()
        steady.set()
        t0 = time.monotonic()
        await asyncio.sleep(args.seconds)
        out["lat"] = list(daemon.state.latency_ms)
        out["poses"] = daemon.state.poses
        out["steady_s"] = time.monotonic() - t0
        assert clients is not None and clients.stdin is not None
        clients.stdin.close()  # the clients print what they got and leave
        out["clients"] = json.loads((await clients.stdout.read()).decode() or "{}")  # type: ignore[union-attr]
        stop.set()

    probe = asyncio.create_task(_lag_probe(lags, steady))
    task = asyncio.create_task(script())
    try:
        summary = await daemon.run(stop=stop)
        await task
    finally:
        probe.cancel()
        task.cancel()
        if devices.stdin:
            devices.stdin.close()
        devices.wait(30)
        if clients is not None and clients.returncode is None:
            clients.terminate()
    got = out.get("clients", {})
    lat = out.get("lat", [])
    print(f"load: {args.viewers} viewer clients, {args.pages} calibration-page clients, camera "
          f"live at 15 fps (HTTP MJPEG {cfg.camera.device}), {out.get('steady_s', 0):.0f} s "
          f"measured after start-up, {summary['frames']} frames in all")
    print(f"  event-loop lag (10 ms sleep overshoot): p50 {_pct(lags, 0.5):.2f} ms, p99 "
          f"{_pct(lags, 0.99):.2f} ms, max {max(lags, default=float('nan')):.1f} ms "
          f"({len(lags)} samples)")
    print(f"  frame -> pose latency: p50 {_pct(lat, 0.5):.1f} ms, p99 {_pct(lat, 0.99):.1f} ms, "
          f"max {max(lat, default=float('nan')):.1f} ms ({len(lat)} frames)")
    print(f"  fixes ok {summary['fixes']} / predicted {summary['predicted']} / lost "
          f"{summary['lost']}; camera dropped {summary['sources']['camera'].get('dropped', 0)}")
    for v in got.get("viewers", []):
        print(f"  viewer client: {v.get('frames', 0)} websocket frames, {v.get('mb', 0):.1f} MB"
              + (f", failed: {v['failed']}" if "failed" in v else ""))
    for p in got.get("pages", []):
        if "failed" in p:
            print(f"  page client failed: {p['failed']}")
        elif not p["codes"] or all(k.endswith(" 404") for k in p["codes"]):
            print(f"  calibration page: missing at {out.get('page_url', page_url)} "
                  f"({p['errors']} failed requests, "
                  f"{p['last_error'] or 'HTTP 404'}; codes {p['codes']})")
        else:
            print(f"  page client: {p['codes']}, {p['mb']:.1f} MB, {p['errors']} errors")
    print(f"  recording: {summary['recording']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="measured time after start-up")
    ap.add_argument("--viewers", type=int, default=8)
    ap.add_argument("--pages", type=int, default=4)
    ap.add_argument("--dive", help="dive folder to emulate (default: a simulated one)")
    ap.add_argument("--serve-devices", help=argparse.SUPPRESS)
    ap.add_argument("--clients", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve_devices:
        asyncio.run(serve_devices(Path(args.serve_devices)))
    elif args.clients:
        v_url, p_url, n_v, n_p = args.clients
        asyncio.run(run_clients(v_url, p_url, int(n_v), int(n_p)))
    else:
        import logging

        logging.basicConfig(level=logging.WARNING,
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        asyncio.run(bench(args))


if __name__ == "__main__":
    main()
