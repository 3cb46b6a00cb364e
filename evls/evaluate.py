"""``evls evaluate OUT --dive DIVE``: score a run against a simulated dive's truth.

Position error is the 3D distance between the run's ``base_link`` and the truth at each frame
(mm), split horizontal / vertical and by depth band; yaw error in degrees; the fix rate is the
share of frames where both LEDs were visible that got status ``ok``. Errors are over the frames
with status ``ok``; frames marked ``predicted`` are scored separately. Writes ``OUT/eval.json``
and ``OUT/eval.png`` (error over time; error over the tank plan).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from evls import plots
from evls.outputs import read_poses_csv, write_json_atomic

DEPTH_BANDS = ((0.0, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 5.0))
FloatArray = npt.NDArray[np.float64]


class EvaluateError(ValueError):
    """Inputs that cannot be scored (one line naming the file)."""


def _read_csv(path: Path) -> dict[str, FloatArray]:
    if not path.exists():
        raise EvaluateError(f"{path}: not found")
    with open(path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise EvaluateError(f"{path}: empty")
    return {k: np.array([float(r[k]) if r[k] != "" else math.nan for r in rows]) for k in rows[0]}


def stats_mm(err_m: FloatArray) -> dict[str, float | int | None]:
    """mean / median / p95 / max of errors given in metres, reported in mm."""
    e = err_m[np.isfinite(err_m)] * 1000.0
    if e.size == 0:
        return {"n": 0, "mean": None, "median": None, "p95": None, "max": None}
    return {"n": int(e.size), "mean": round(float(e.mean()), 3),
            "median": round(float(np.median(e)), 3),
            "p95": round(float(np.percentile(e, 95)), 3), "max": round(float(e.max()), 3)}


def evaluate_poses(out: Path, dive: Path) -> dict[str, Any]:
    """Compare ``out/poses.csv`` with ``dive/truth/poses.csv`` frame by frame."""
    run = read_poses_csv(out / "poses.csv")
    truth = _read_csv(dive / "truth" / "poses.csv")
    leds = _read_csv(dive / "truth" / "leds.csv") if (dive / "truth" / "leds.csv").exists() \
        else None
    n = len(truth["t"])
    if len(run) != n:
        raise EvaluateError(f"{out / 'poses.csv'}: {len(run)} rows, the dive has {n} frames")
    t = np.array([p.t for p in run])
    if np.abs(t - truth["t"]).max() > 1e-3:
        raise EvaluateError(f"{out / 'poses.csv'}: frame times differ from the dive's")
    status = np.array([p.status for p in run])
    est = np.array([[p.x, p.y, p.z, p.yaw] for p in run])
    tru = np.stack([truth["x"], truth["y"], truth["z"], truth["yaw"]], axis=1)
    d = est[:, :3] - tru[:, :3]
    err3 = np.linalg.norm(d, axis=1)
    errh = np.linalg.norm(d[:, :2], axis=1)
    errv = np.abs(d[:, 2])
    yaw_err = np.degrees(np.abs((est[:, 3] - tru[:, 3] + np.pi) % (2 * np.pi) - np.pi))
    ok = status == "ok"
    pred = status == "predicted"
    depth = -tru[:, 2]
    both_visible = (leds["red_visible"] > 0) & (leds["green_visible"] > 0) if leds is not None \
        else np.ones(n, bool)
    inside = (depth <= 1.0) & (np.abs(tru[:, 0]) <= 1.0) & (np.abs(tru[:, 1]) <= 1.0)
    # Frames while the depth sensor was silent (a simulated serial fault) cannot get a fix
    # however good the vision is: the second fix rate leaves them out.
    sensors_up = np.ones(n, bool)
    hidden = dive / "truth" / "serial.json"
    if hidden.exists():
        silence = json.loads(hidden.read_text()).get("silence_s")
        if silence:
            sensors_up = ~((t >= silence[0]) & (t <= silence[1] + 0.6))
    bands = {f"{lo:g}-{hi:g} m": stats_mm(np.where(ok & (depth >= lo) & (depth < hi), err3,
                                                   np.nan)) for lo, hi in DEPTH_BANDS}
    have = ok | pred
    result: dict[str, Any] = {
        "frames": n,
        "ok": int(ok.sum()),
        "predicted": int(pred.sum()),
        "lost": int((status == "lost").sum()),
        "fix_rate_both_visible": round(float(ok[both_visible].mean()), 5) if both_visible.any()
        else None,
        "fix_rate_both_visible_depth_up": round(float(ok[both_visible & sensors_up].mean()), 5)
        if (both_visible & sensors_up).any() else None,
        "position_3d_mm": stats_mm(np.where(ok, err3, np.nan)),
        "horizontal_mm": stats_mm(np.where(ok, errh, np.nan)),
        "vertical_mm": stats_mm(np.where(ok, errv, np.nan)),
        "by_depth": bands,
        "inside_cube_mm": stats_mm(np.where(ok & inside, err3, np.nan)),
        "below_cube_mm": stats_mm(np.where(ok & (depth > 1.0), err3, np.nan)),
        "predicted_3d_mm": stats_mm(np.where(pred, err3, np.nan)),
        "frames_over_100mm": int((have & (err3 > 0.1)).sum()),
        "yaw_deg": {"mean": round(float(np.nanmean(np.where(ok, yaw_err, np.nan))), 4)
                    if ok.any() else None,
                    "p95": round(float(np.nanpercentile(np.where(ok, yaw_err, np.nan), 95)), 4)
                    if ok.any() else None},
    }
    _figure(out / "eval.png", t, err3, status, tru, dive)
    return result


def _figure(path: Path, t: FloatArray, err3: FloatArray, status: npt.NDArray[np.str_],
            tru: FloatArray, dive: Path) -> None:
    img = plots.canvas(1400, 560)
    e_mm = err3 * 1000.0
    ok = status == "ok"
    top = float(np.nanpercentile(e_mm[ok], 99.5)) * 1.2 if ok.any() else 10.0
    top = max(top, 1.0)
    ax = plots.Axes(img, (70, 50, 820, 500), (float(t[0]), float(t[-1])), (0.0, top),
                    title=f"3D position error over time — {dive.name}", xlabel="t (s)",
                    ylabel="error (mm)")
    ax.line(t, np.where(ok, e_mm, np.nan), (180, 90, 30), 1)
    ax.line(t, np.where(status == "predicted", e_mm, np.nan), (30, 140, 255), 1)
    ax.legend([("ok", (180, 90, 30)), ("predicted", (30, 140, 255))])
    plan = plots.Axes(img, (900, 50, 1300, 500), (-2.6, 2.6), (-2.6, 2.6),
                      title="error over the tank plan (mm)", xlabel="x (m)", ylabel="y (m)",
                      equal=True)
    plan.circle(0.0, 0.0, 2.5, plots.INK)
    plan.scatter(tru[ok, 0], tru[ok, 1], plots.colormap(e_mm[ok], 0.0, top), 2)
    plots.colorbar(img, (1340, 60, 1360, 480), 0.0, top, "mm")
    plots.save_png(str(path), img)


def evaluate(out: Path, dive: Path) -> dict[str, Any]:
    """Score everything the run produced; writes ``OUT/eval.json`` and returns it."""
    out, dive = Path(out), Path(dive)
    if not (dive / "truth").is_dir():
        raise EvaluateError(f"{dive}: no truth/ folder (only simulated dives can be scored)")
    if not (out / "poses.csv").exists():
        raise EvaluateError(f"{out / 'poses.csv'}: not found (run evls replay first)")
    result: dict[str, Any] = {"dive": str(dive), "poses": evaluate_poses(out, dive)}
    if (out / "cloud.ply").exists():
        from evls.evaluate_cloud import evaluate_cloud

        result["cloud"] = evaluate_cloud(out / "cloud.ply", dive)
    summary = out / "summary.json"
    if summary.exists():
        result["method"] = json.loads(summary.read_text()).get("settings", {}).get(
            "pose", {}).get("method")
    write_json_atomic(out / "eval.json", result)
    return result


def format_report(result: dict[str, Any]) -> str:
    """The human-readable summary ``evls evaluate`` prints."""
    p = result["poses"]

    def row(name: str, s: dict[str, Any]) -> str:
        if not s["n"]:
            return f"  {name:<14} (no frames)"
        return (f"  {name:<14} mean {s['mean']:8.2f}  median {s['median']:8.2f}  p95 "
                f"{s['p95']:8.2f}  max {s['max']:8.2f}  (n={s['n']})")

    lines = [
        f"{result['dive']} — method {result.get('method') or '?'}",
        f"  frames {p['frames']}: ok {p['ok']}, predicted {p['predicted']}, lost {p['lost']}; "
        f"fix rate where both LEDs visible {100 * (p['fix_rate_both_visible'] or 0):.2f} % "
        f"({100 * (p['fix_rate_both_visible_depth_up'] or 0):.2f} % outside serial silences)",
        "  position error, mm:",
        row("3D", p["position_3d_mm"]),
        row("horizontal", p["horizontal_mm"]),
        row("vertical", p["vertical_mm"]),
        row("inside cube", p["inside_cube_mm"]),
        row("below cube", p["below_cube_mm"]),
        *(row(k, v) for k, v in p["by_depth"].items()),
        row("predicted", p["predicted_3d_mm"]),
        f"  frames with error > 100 mm: {p['frames_over_100mm']}",
        f"  yaw error: mean {p['yaw_deg']['mean']}°, p95 {p['yaw_deg']['p95']}°",
    ]
    if "cloud" in result:
        from evls.evaluate_cloud import format_cloud_report

        lines.append(format_cloud_report(result["cloud"]))
    return "\n".join(lines)
