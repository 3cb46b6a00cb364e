"""``evls replay``: the pipeline over a dive folder, as fast as the machine allows (or paced).

Writes ``poses.csv`` (one row per frame) and ``summary.json`` (INTERFACES.md §7) into the output
folder. The dive's inputs are taken from the folder whatever the config's sources say; the rest of
the config (vehicle, water, pose method) applies. A recorded live run's ``controls.log`` (the
operator's map controls, and calibrations saved on the page mid-run: ``markers <k>``, the
markers in the dive's ``calib/markers-<k>.toml``) is applied where the live run applied it, so
the poses and the cloud come out the same too.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from evls import __version__
from evls.calibration import load_calibration
from evls.config import Config
from evls.divefiles import read_controls_log
from evls.fusion import Pose
from evls.optics.markers import load_markers
from evls.outputs import PosesWriter, write_json_atomic
from evls.pipeline import Pipeline
from evls.samples import Frame
from evls.sources.dive import DiveReader


@dataclass(frozen=True)
class ReplayResult:
    """What a replay produced."""

    out: Path
    frames: int
    wall_s: float
    summary: dict[str, Any]


def replay(dive: Path, calib_dir: Path, cfg: Config, out: Path, realtime: bool = False,
           progress: Any = None, on_pipeline: Callable[[Pipeline], None] | None = None,
           on_pose: Callable[[Pose], None] | None = None) -> ReplayResult:
    """Run the pipeline over ``dive`` into ``out`` (created).

    Args:
        dive: The dive folder.
        calib_dir: Its calibration folder.
        cfg: The settings (sources ignored: the dive's files are read).
        out: The output folder.
        realtime: Pace the samples as recorded (else as fast as the machine allows).
        progress: Called with 1 for every frame.
        on_pipeline: Called once with the pipeline before the first sample (to attach hooks,
            as :mod:`evls.replay_view` does); on this thread.
        on_pose: Called with every pose row as it is written; on this thread.
    """
    controls = read_controls_log(dive / "controls.log")
    # A run that started uncalibrated and was calibrated on the page replays as it ran.
    calibrated_later = any(name == "markers" for _, _, name, _ in controls.rows)
    calib = load_calibration(calib_dir, require_pixels=not calibrated_later)
    reader = DiveReader(dive)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pipeline = Pipeline(cfg, calib)
    if on_pipeline is not None:
        on_pipeline(pipeline)
    writer = PosesWriter(out / "poses.csv")

    def control(name: str, value: float) -> None:
        """One recorded control, applied; one that cannot be is noted, and the replay goes on."""
        try:
            if name == "markers":
                path = dive / "calib" / f"markers-{int(value)}.toml"
                pipeline.set_markers(load_markers(path))
            else:
                pipeline.control(name, value)
        except (OSError, ValueError) as exc:  # a bad markers file or fit, an unknown control
            reader.problems.add("controls.log", 1, f"{name} {value:g} not applied: {exc}")

    if controls.problem:
        reader.problems.add("controls.log", controls.bad, controls.problem)
    pending = sorted(controls.rows, key=lambda c: c[0])  # stable: file order among equals
    t_wall0 = time.perf_counter()
    t_data0: float | None = None
    try:
        for n, sample in enumerate(reader.samples()):
            while pending and pending[0][0] <= n:  # applied after the first n samples
                _, _, name, value = pending.pop(0)
                control(name, value)
            if realtime:
                if t_data0 is None:
                    t_data0 = sample.t
                wait = (sample.t - t_data0) - (time.perf_counter() - t_wall0)
                if wait > 0:
                    time.sleep(wait)
            for pose in pipeline.feed(sample):
                writer.write(pose)
                if on_pose is not None:
                    on_pose(pose)
            if progress is not None and isinstance(sample, Frame):
                progress(1)
        for _, _, name, value in pending:
            control(name, value)
        for pose in pipeline.finish():
            writer.write(pose)
            if on_pose is not None:
                on_pose(pose)
    finally:
        writer.close()
    products = pipeline.write_outputs(out)
    pipeline.mapper.map.save(out / "map.npz")  # the map itself, as a live run checkpoints it
    wall = time.perf_counter() - t_wall0
    summary = pipeline.summary()
    summary["outputs"] = products
    summary["dive"] = str(dive)
    summary["problems"] = reader.problems.notes
    summary["timings"] = {"wall_s": round(wall, 3),
                          "frames_per_s": round(summary["frames"] / wall, 2) if wall > 0 else None}
    summary["versions"] = {"evls": __version__, "python": platform.python_version(),
                           "opencv": cv2.__version__, "numpy": np.__version__}
    summary["settings"] = cfg.model_dump(mode="json")
    write_json_atomic(out / "summary.json", summary)
    return ReplayResult(out, summary["frames"], wall, summary)
