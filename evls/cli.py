"""The ``evls`` command line: argparse subcommands and logging set-up, nothing else.

Every subcommand has ``--help``. A bad argument, config key, value or file prints one line
naming it and exits with code 2 before anything starts.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from evls import __version__

if TYPE_CHECKING:
    from evls.app import RunState
    from evls.sim.simulate import SimulateResult

logger = logging.getLogger("evls")

EXIT_USAGE = 2


class UsageError(Exception):
    """A problem with what the user asked for: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (no usage dump) and exit code 2."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, e.g. 1920x1080, not {text!r}"
                                         ) from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"size {text!r} is out of range (16..8192 px)")
    return w, h


def _positive(kind: type[float] | type[int]) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if v <= 0:
            raise argparse.ArgumentTypeError(f"must be > 0, not {text}")
        return v

    return parse


# ----------------------------------------------------------------------------- commands


def cmd_simulate(args: argparse.Namespace) -> int:
    """Write a synthetic dive folder with truth."""
    from evls.sim.scene import SCENARIOS

    if args.scenario not in SCENARIOS:
        raise UsageError(f"unknown scenario {args.scenario!r} (choose from {', '.join(SCENARIOS)})")
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.force:
        raise UsageError(f"{out} is not empty (use --force to overwrite)")
    result = _run_simulation(out, args.scenario, args.seed, args.duration, args.fps, args.size,
                             args.path)
    print(_describe_simulation(result, args.scenario))
    return 0


def _run_simulation(out: Path, scenario: str, seed: int, duration: float | None, fps: float,
                    size: tuple[int, int], path: str = "tour") -> SimulateResult:
    from tqdm import tqdm

    from evls.sim.simulate import simulate

    with tqdm(unit="frame", desc=f"simulate {scenario}", disable=None, leave=False) as bar:
        def progress(k: int, n: int) -> None:
            bar.total = n
            bar.update(1)

        return simulate(out, scenario, seed, duration, fps, size, progress=progress, path=path)


def _describe_simulation(result: SimulateResult, scenario: str) -> str:
    ms = 1e3 * result.render_s / max(result.frames, 1)
    return (
        f"{result.out}: simulated '{scenario}' dive — {result.frames} frames, "
        f"{result.serial_lines} serial lines, {result.sonar_pings} sonar pings in "
        f"{result.sonar_records} socket reads; took {result.total_s:.1f} s "
        f"(rendering {ms:.1f} ms/frame)"
    )


def cmd_emulate(args: argparse.Namespace) -> int:
    """Stand a dive's devices up as real endpoints."""
    from evls.sim.emulate import run_emulator

    dive = Path(args.dive)
    if not dive.is_dir():
        raise UsageError(f"{dive}: dive folder not found")
    return run_emulator(dive, sonar_host=args.host, sonar_port=args.sonar_port,
                        loop=args.loop)


def cmd_replay(args: argparse.Namespace) -> int:
    """Headless processing of a dive folder."""
    from tqdm import tqdm

    from evls.calibration import CalibrationError
    from evls.config import load_config
    from evls.divefiles import read_camera_csv
    from evls.replay import replay
    from evls.sources.dive import DiveError

    dive = Path(args.dive)
    if not dive.is_dir():
        raise UsageError(f"{dive}: dive folder not found")
    # Without --config, the dive's own config.toml (its vehicle, sonar mount and water, as a
    # simulated or converted dive carries them, or the settings a recorded run had in force).
    config = args.config
    if config is None and (dive / "config.toml").is_file():
        config = str(dive / "config.toml")
        print(f"config: {config} (the dive's own; --config FILE to use another)", flush=True)
    cfg = load_config(config)
    csv = dive / "camera.csv"
    total = len(read_camera_csv(csv).rows) if csv.exists() else None
    try:
        with tqdm(total=total, unit="frame", desc="replay", disable=None, leave=False) as bar:
            if args.view:
                result = _replay_with_viewer(args, dive, cfg, bar.update)
            else:
                result = replay(dive, Path(args.calib), cfg, Path(args.out), args.realtime,
                                progress=bar.update)
    except (CalibrationError, DiveError) as exc:
        raise UsageError(str(exc)) from None
    s = result.summary
    print(f"{result.out}: {s['frames']} frames in {result.wall_s:.1f} s "
          f"({s['timings']['frames_per_s']} frames/s); fixes {s['fixes']}, predicted "
          f"{s['predicted']}, lost {s['lost']}; serial ok {s['serial_lines_ok']}, bad "
          f"{s['serial_lines_bad']}")
    for note in s["problems"]:
        print(f"note: {note}")
    fusion = s.get("fusion") or {}
    if fusion.get("surface_from") == "vehicle depth_m":
        print(f"note: no [water] surface_mbar, and the first depth reading was below the "
              f"surface: the surface taken as {fusion['surface_mbar']:.2f} mbar from the "
              f"vehicle's own depth_m (set surface_mbar to do better)")
    return 0


def _replay_with_viewer(args: argparse.Namespace, dive: Path, cfg: Any,
                        progress: Any) -> Any:
    """``replay --view``: the same replay while the viewer serves it; it keeps serving after
    the end until Ctrl-C."""
    import asyncio

    from evls.replay_view import replay_view
    from evls.viewer import ViewerError
    from evls.webapp import WebError

    def ready(url: str) -> None:
        print(f"viewer: {url}   (serving until Ctrl-C, also after the replay ends)", flush=True)

    def page_ready(url: str) -> None:
        print(f"calibration page: {url}   (a saved calibration is for the next replay or run)",
              flush=True)

    try:
        return asyncio.run(replay_view(dive, Path(args.calib), cfg, Path(args.out),
                                       args.realtime, ready=ready, progress=progress,
                                       page_ready=page_ready))
    except (ViewerError, WebError) as exc:
        raise UsageError(str(exc)) from None


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Score a run against a simulated dive's truth."""
    from evls.evaluate import EvaluateError, evaluate, format_report

    try:
        result = evaluate(Path(args.out), Path(args.dive))
    except EvaluateError as exc:
        raise UsageError(str(exc)) from None
    print(format_report(result))
    print(f"wrote {Path(args.out) / 'eval.json'} and {Path(args.out) / 'eval.png'}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The whole system on a simulated tank: simulate (cached), emulate, run the daemon."""
    import asyncio

    from evls.demo import DEMO_DURATION_S, DEMO_SCENARIO, DEMO_SEED, demo_dive, run_demo

    def simulate(folder: Path) -> None:
        print(f"simulating the demo dive into {folder} (once; about a minute) ...", flush=True)
        result = _run_simulation(folder, DEMO_SCENARIO, DEMO_SEED, DEMO_DURATION_S, 15.0,
                                 (1920, 1080))
        print(_describe_simulation(result, DEMO_SCENARIO))

    dive, cached = demo_dive(simulate)
    if cached:
        print(f"{dive}: demo dive (cached)")

    def ready(state, endpoints) -> None:  # type: ignore[no-untyped-def]
        print(f"serial: {endpoints.serial}   sonar: {endpoints.sonar}   camera: "
              f"{endpoints.camera}", flush=True)
        print(f"recording into {state.folder}", flush=True)
        if state.viewer_url:
            print(f"viewer: {state.viewer_url}", flush=True)
        if state.page_url:
            print(f"calibration page: {state.page_url}", flush=True)

    from evls.webapp import WebError

    try:
        summary = asyncio.run(run_demo(dive, args.duration, ready))
    except WebError as exc:
        raise UsageError(str(exc)) from None
    print(_describe_run(summary))
    rec = Path(summary["recording"])
    print(f"replay it with: evls replay {rec} --calib {rec / 'calib'} --out OUT")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """The live daemon (the config and calibration are checked first: a bad file fails before
    anything starts)."""
    import asyncio

    from evls.app import Daemon
    from evls.calibration import CalibrationError
    from evls.config import load_config
    from evls.sources.base import SourceError
    from evls.webapp import WebError

    cfg = load_config(args.config)
    try:
        daemon = Daemon(cfg)
        summary = asyncio.run(daemon.run(duration_s=args.duration, ready=_print_ready))
    except (CalibrationError, SourceError, WebError) as exc:
        raise UsageError(str(exc)) from None
    print(_describe_run(summary))
    return 0


def _print_ready(state: RunState) -> None:
    print(f"recording into {state.folder}", flush=True)
    if state.viewer_url:
        print(f"viewer: {state.viewer_url}", flush=True)
    if state.page_url:
        print(f"calibration page: {state.page_url}", flush=True)


def _describe_run(summary: dict) -> str:  # type: ignore[type-arg]
    return (f"{summary['recording']}: {summary['frames']} frames, fixes {summary['fixes']}, "
            f"predicted {summary['predicted']}, lost {summary['lost']}; serial ok "
            f"{summary['serial_lines_ok']}, bad {summary['serial_lines_bad']}; sonar reads "
            f"{summary['sonar_chunks']}")


def cmd_calibrate_lens(args: argparse.Namespace) -> int:
    """Chessboard images → lens.toml: one line per image, then RMS, K and D."""
    from evls.optics.calibrate import (
        CalibrationError,
        calibrate_lens,
        describe,
        expand_images,
        parse_board,
    )

    out = Path(args.out)
    try:
        board = parse_board(args.board)
        images = expand_images(args.images)
        if not images:
            raise UsageError(f"no images found in {' '.join(args.images)}")
        if out.is_dir():
            raise UsageError(f"{out}: is a folder, not a lens.toml to write")
        if not out.parent.is_dir():
            raise UsageError(f"{out.parent}: folder not found (cannot write {out})")
        if not os.access(out.parent, os.W_OK):
            raise UsageError(f"{out.parent}: folder not writable (cannot write {out})")
        result = calibrate_lens(images, board, args.square, args.model,
                                fix_aspect=args.fix_aspect)
    except CalibrationError as exc:
        raise UsageError(str(exc)) from None
    print("\n".join(describe(result)))
    try:
        result.lens.save(out)
    except OSError as exc:
        raise UsageError(f"{out}: cannot write ({exc.strerror or exc})") from None
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The whole command line."""
    p = _Parser(prog="evls", description="External Vision Localization System: overhead-camera "
                "localization and sonar mapping for a small underwater robot.")
    p.add_argument("--version", action="version", version=f"evls {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    s = sub.add_parser("run", help="the live daemon: sources, fusion, recording, viewer, "
                       "calibration page")
    s.add_argument("--config", required=True, help="configuration file (TOML)")
    s.add_argument("--duration", type=_positive(float), help="stop after this many seconds")
    s.set_defaults(func=cmd_run)

    s = sub.add_parser("replay", help="process a dive folder headless")
    s.add_argument("dive", help="dive folder")
    s.add_argument("--calib", required=True, help="calibration folder (lens.toml, markers.toml)")
    s.add_argument("--config", help="configuration file (TOML); default: the dive's own "
                   "config.toml if it has one, else the defaults")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--realtime", action="store_true", help="pace the replay as recorded")
    s.add_argument("--view", action="store_true",
                   help="serve the 3D viewer ([viewer] host/port) while replaying, and after "
                   "it until Ctrl-C; without it nothing listens on a port")
    s.set_defaults(func=cmd_replay)

    s = sub.add_parser("simulate", help="make a synthetic dive folder with truth")
    s.add_argument("--out", required=True, help="dive folder to write")
    s.add_argument("--scenario", default="naraha",
                   help="clean, naraha, tilted or occluded (default naraha)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--duration", type=_positive(float), default=None,
                   help="dive length, s (default 60 for a tour, the survey's own for a survey)")
    s.add_argument("--path", choices=("tour", "survey"), default="tour",
                   help="tour: the whole tank at every depth, sonar scanning 360° (default); "
                   "survey: a slow pass 1 m above each debris object, sonar sweeping 90° down")
    s.add_argument("--fps", type=_positive(float), default=15.0,
                   help="camera frame rate, Hz (default 15)")
    s.add_argument("--size", type=_size, default=(1920, 1080),
                   help="image size WxH, px (default 1920x1080)")
    s.add_argument("--force", action="store_true", help="write into a non-empty folder")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("evaluate", help="score a run against a dive's truth")
    s.add_argument("out", help="output folder of a replay")
    s.add_argument("--dive", required=True, help="the simulated dive folder")
    s.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("calibrate-lens", help="chessboard images → lens.toml")
    s.add_argument("images", nargs="+", help="chessboard images")
    s.add_argument("--board", required=True, help="inner corners COLSxROWS, e.g. 9x6")
    s.add_argument("--square", required=True, type=_positive(float), help="square size, m")
    s.add_argument("--model", choices=["fisheye", "pinhole"], default="fisheye")
    s.add_argument("--out", required=True, help="lens.toml to write")
    s.add_argument("--fix-aspect", action="store_true",
                   help="pinhole only: keep fx = fy (OpenCV CALIB_FIX_ASPECT_RATIO)")
    s.set_defaults(func=cmd_calibrate_lens)

    s = sub.add_parser("demo", help="the whole system on a simulated tank, no hardware")
    s.add_argument("--duration", type=_positive(float), help="stop after this many seconds")
    s.set_defaults(func=cmd_demo)

    s = sub.add_parser("emulate", help="stand a dive's devices up as real endpoints (pty, TCP)")
    s.add_argument("dive", help="dive folder")
    s.add_argument("--host", default="127.0.0.1", help="sonar listen address (default 127.0.0.1)")
    s.add_argument("--sonar-port", type=int, default=4040, help="sonar TCP port (default 4040)")
    s.add_argument("--loop", action="store_true", help="start again at the end of the dive")
    s.set_defaults(func=cmd_emulate)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``evls`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2) if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    from evls.config import ConfigError

    try:
        return int(args.func(args) or 0)
    except (UsageError, ConfigError) as exc:
        sys.stderr.write(f"evls {args.command}: error: {exc}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
