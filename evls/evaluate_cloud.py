"""Score a run's sonar map (``cloud.ply``, ``debris.json``) against a simulated dive's truth.

* **Accuracy**: the exact distance of every cloud point to the nearest true surface of
  ``truth/scene.json`` (tank wall, floor, water surface, each box, pipe and dome; see
  :mod:`evls.mapping.scene_distance`): median, p90, p99 and the share within 50 mm, in mm, over
  all points and per nearest surface.
* **Coverage**: of the debris surface this dive's beams actually reached — the truth hits of the
  beam axes on debris (``truth/sonar_pings.csv``) — the share that has a cloud point within
  ``coverage_m`` (50 mm). What no beam reached is no fault of the map and is not counted.
* **Debris** (``debris.json``, next to the cloud unless given): each true object is matched to
  the nearest reported one by plan centroid (one to one, nearest first, within ``match_m``); per
  match the centroid distance and the errors of footprint length, width, height (mm), the
  orientation (degrees, boxes and pipes) and the volume (relative). ``reached`` counts the
  objects some beam axis hit at all (``beam_hits`` > 0): the others cannot be in any map.

Truth dimensions: a box's are its size (length along its yaw), a pipe's its axis length ×
diameter (height = diameter), a dome's its base diameter × base diameter and height.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from evls.mapping.ply import read_ply
from evls.mapping.scene_distance import load_scene, scene_distance
from evls.sim.scene import Box, Debris, Pipe

__all__ = ["CloudEvaluationError", "debris_truth", "evaluate_cloud", "format_cloud_report"]

FloatArray = npt.NDArray[np.float64]


class CloudEvaluationError(ValueError):
    """Inputs that cannot be scored (one line naming the file)."""


def _mm_stats(d_m: FloatArray) -> dict[str, float | int | None]:
    d = d_m[np.isfinite(d_m)] * 1000.0
    if d.size == 0:
        return {"n": 0, "median": None, "p90": None, "p99": None, "within_50mm": None}
    return {"n": int(d.size), "median": round(float(np.median(d)), 3),
            "p90": round(float(np.percentile(d, 90)), 3),
            "p99": round(float(np.percentile(d, 99)), 3),
            "within_50mm": round(float(np.mean(d <= 50.0)), 5)}


def debris_truth(d: Debris) -> dict[str, Any]:
    """Centroid (plan, m), footprint length × width (m), orientation (deg, [0, 180) or None),
    height (m) and volume (m³) of a true debris object."""
    if isinstance(d, Box):
        length, width, height = d.size_lwh
        c = d.center_xy
        yaw_deg = math.degrees(d.yaw_rad) % 180.0
        if width > length:  # the report's length is the long side
            length, width = width, length
            yaw_deg = (yaw_deg + 90.0) % 180.0
        angle: float | None = yaw_deg
        vol = length * width * height
    elif isinstance(d, Pipe):
        length = math.dist(d.start_xy, d.end_xy)
        width = height = 2.0 * d.radius_m
        c = ((d.start_xy[0] + d.end_xy[0]) / 2, (d.start_xy[1] + d.end_xy[1]) / 2)
        angle = math.degrees(math.atan2(d.end_xy[1] - d.start_xy[1],
                                        d.end_xy[0] - d.start_xy[0])) % 180.0
        vol = math.pi * d.radius_m**2 * length
        if width > length:
            length, width = width, length
            angle = None
    else:
        length = width = 2.0 * d.base_radius_m
        height = d.height_m
        c = d.center_xy
        angle = None
        vol = math.pi * d.height_m * (3 * d.base_radius_m**2 + d.height_m**2) / 6.0
    return {"name": d.name, "kind": d.kind, "centroid_xy": [float(c[0]), float(c[1])],
            "length_m": float(length), "width_m": float(width), "orientation_deg": angle,
            "height_m": float(height), "volume_m3": float(vol)}


def _debris_hits(path: Path, names: set[str]) -> tuple[FloatArray, list[str]]:
    pts: list[tuple[float, float, float]] = []
    which: list[str] = []
    with open(path) as f:
        for row in csv.DictReader(f):
            if row.get("object") in names and row.get("hit_x"):
                pts.append((float(row["hit_x"]), float(row["hit_y"]), float(row["hit_z"])))
                which.append(row["object"])
    return np.array(pts, dtype=np.float64).reshape(-1, 3), which


def _angle_error(a: float | None, b: float | None) -> float | None:
    if a is None or b is None:
        return None
    return round(abs((a - b + 90.0) % 180.0 - 90.0), 3)


def _score_debris(report: dict[str, Any], truth: list[dict[str, Any]], match_m: float,
                  hits: dict[str, int] | None) -> dict[str, Any]:
    objs = report.get("objects", [])
    pairs = []
    for ti, t in enumerate(truth):
        for oi, o in enumerate(objs):
            d = math.dist(t["centroid_xy"], o["centroid_xy"])
            if d <= match_m:
                pairs.append((d, ti, oi))
    pairs.sort()
    used_t: set[int] = set()
    used_o: set[int] = set()
    matches: dict[int, int] = {}
    for _, ti, oi in pairs:
        if ti not in used_t and oi not in used_o:
            matches[ti] = oi
            used_t.add(ti)
            used_o.add(oi)
    rows = []
    for ti, t in enumerate(truth):
        row: dict[str, Any] = {"name": t["name"], "kind": t["kind"], "truth": t,
                               "found": ti in matches,
                               "beam_hits": None if hits is None else hits.get(t["name"], 0)}
        if ti in matches:
            o = objs[matches[ti]]
            row.update({
                "report_id": o.get("id"),
                "shape": o.get("shape"),
                "centroid_error_mm": round(1000 * math.dist(t["centroid_xy"],
                                                            o["centroid_xy"]), 1),
                "length_error_mm": round(1000 * (o["length_m"] - t["length_m"]), 1),
                "width_error_mm": round(1000 * (o["width_m"] - t["width_m"]), 1),
                "height_error_mm": round(1000 * (o["height_m"] - t["height_m"]), 1),
                "orientation_error_deg": _angle_error(o.get("orientation_deg"),
                                                      t["orientation_deg"]),
                "volume_error_rel": round(o["volume_m3"] / t["volume_m3"] - 1.0, 4)
                if t["volume_m3"] > 0 else None,
            })
            errs = [abs(row[k]) for k in ("length_error_mm", "width_error_mm",
                                          "height_error_mm")]
            row["within_50mm"] = max(errs) <= 50.0
        rows.append(row)
    reached = [r for r in rows if r["beam_hits"] is None or r["beam_hits"] > 0]
    return {
        "objects": rows,
        "found": len(matches),
        "truth": len(truth),
        "all_found": len(matches) == len(truth),
        # What no beam axis ever hit cannot be in the map; this is the fair count.
        "reached": len(reached),
        "all_reached_found": all(r["found"] for r in reached),
        "all_within_50mm": all(r.get("within_50mm", False) for r in rows),
        "false_positives": len(objs) - len(used_o),
        "floor_z_m": report.get("floor_z_m"),
    }


def evaluate_cloud(cloud_ply_path: Path | str, dive_dir: Path | str,
                   debris_json: Path | str | None = None, coverage_m: float = 0.05,
                   match_m: float = 0.5) -> dict[str, Any]:
    """Score a cloud (and its debris report) against a simulated dive's truth.

    Args:
        cloud_ply_path: The run's ``cloud.ply``.
        dive_dir: The dive folder (needs ``truth/scene.json``; ``truth/sonar_pings.csv`` for
            the coverage).
        debris_json: The debris report (default: ``debris.json`` next to the cloud, scored if
            it exists).
        coverage_m: A reached debris point is covered if a cloud point is this close, m.
        match_m: A reported object matches a true one only this close (plan centroids), m.

    Returns:
        ``{"points", "distance_mm", "by_surface", "coverage", "debris"}`` (see the module
        docstring); distances in mm, shares 0–1.

    Raises:
        CloudEvaluationError: If the cloud or the scene cannot be read.
    """
    cloud_ply_path, dive = Path(cloud_ply_path), Path(dive_dir)
    if not cloud_ply_path.exists():
        raise CloudEvaluationError(f"{cloud_ply_path}: not found")
    scene_path = dive / "truth" / "scene.json"
    if not scene_path.exists():
        raise CloudEvaluationError(f"{scene_path}: not found (only simulated dives can be scored)")
    try:
        cloud = read_ply(cloud_ply_path)
    except ValueError as exc:
        raise CloudEvaluationError(str(exc)) from None
    tank, debris = load_scene(scene_path)
    dist, nearest = scene_distance(cloud.xyz, tank, debris)
    by_surface = {name: _mm_stats(dist[nearest == name]) for name in
                  ["wall", "floor", "surface", *(d.name for d in debris)]}
    result: dict[str, Any] = {
        "cloud": str(cloud_ply_path),
        "dive": str(dive),
        "points": len(cloud.xyz),
        "distance_mm": _mm_stats(dist),
        "by_surface": by_surface,
    }

    pings = dive / "truth" / "sonar_pings.csv"
    if pings.exists():
        names = {d.name for d in debris}
        hits, which = _debris_hits(pings, names)
        if len(hits) and len(cloud.xyz):
            gap, _ = cKDTree(cloud.xyz).query(hits)
        else:
            gap = np.full(len(hits), np.inf)
        covered = gap <= coverage_m
        w = np.array(which)
        result["coverage"] = {
            "radius_mm": coverage_m * 1000.0,
            "debris_hits": len(hits),
            "covered": int(covered.sum()),
            "share": round(float(covered.mean()), 5) if len(hits) else None,
            "by_object": {n: {"hits": int((w == n).sum()),
                              "share": round(float(covered[w == n].mean()), 5)
                              if (w == n).any() else None} for n in sorted(names)},
        }

    djson = Path(debris_json) if debris_json is not None else cloud_ply_path.with_name(
        "debris.json")
    if djson.exists():
        report = json.loads(djson.read_text())
        hits_by = ({n: v["hits"] for n, v in result["coverage"]["by_object"].items()}
                   if "coverage" in result else None)
        result["debris"] = _score_debris(report, [debris_truth(d) for d in debris], match_m,
                                         hits_by)
    return result


def format_cloud_report(result: dict[str, Any]) -> str:
    """A human-readable summary of :func:`evaluate_cloud`'s result."""
    d = result["distance_mm"]
    lines = [f"{result['cloud']}: {result['points']} points"]
    if d["n"]:
        lines.append(f"  distance to the true surfaces: median {d['median']:.1f} mm, p90 "
                     f"{d['p90']:.1f} mm, p99 {d['p99']:.1f} mm, "
                     f"{100 * d['within_50mm']:.1f} % within 50 mm")
    for name, s in result["by_surface"].items():
        if s["n"]:
            lines.append(f"    {name:<8} n={s['n']:<6} median {s['median']:7.1f}  p90 "
                         f"{s['p90']:7.1f} mm")
    cov = result.get("coverage")
    if cov and cov["share"] is not None:
        lines.append(f"  coverage of the debris the beams reached: {100 * cov['share']:.1f} % "
                     f"of {cov['debris_hits']} hits within {cov['radius_mm']:.0f} mm")
    deb = result.get("debris")
    if deb:
        lines.append(f"  debris: {deb['found']}/{deb['truth']} found ({deb['reached']} reached "
                     f"by the beams), {deb['false_positives']} false positives")
        for r in deb["objects"]:
            if not r["found"]:
                lines.append(f"    {r['name']:<6} not found ({r['beam_hits']} beam hits)")
                continue
            ang = r["orientation_error_deg"]
            lines.append(
                f"    {r['name']:<6} as {r['shape'] or '?':<8} "
                f"centroid {r['centroid_error_mm']:6.1f}"
                f"  length {r['length_error_mm']:+7.1f}  width {r['width_error_mm']:+7.1f}  "
                f"height {r['height_error_mm']:+7.1f} mm"
                + (f"  orientation {ang:.1f}°" if ang is not None else ""))
    return "\n".join(lines)
