"""The debris report: a floor heightmap and the objects standing on the floor.

From the exported cloud alone (``map`` frame, m):

1. **Floor level**: the densest 1 cm height band among the points away from the wall, in the
   lowest metre of the cloud, refined to the median of the points within ±2 cm of it.
2. **Heightmap**: a grid of ``cell_m`` cells over the tank; each cell holds the highest point
   above the floor that falls in it (the sonar sees the tops of things).
3. **Objects**: points at least ``min_height_m`` above the floor (and not near the wall), with at
   least ``min_support`` others within ``support_m``, are object points. They are rasterised,
   joined when closer than ``join_m`` (the scan draws surfaces as lines a few cm apart), and
   each connected group with at least ``min_points`` points is an object. Low points (at least
   ``edge_height_m`` above the floor) within ``edge_join_m`` of it extend its footprint.
4. Per object: the **footprint** (length ≥ width, orientation of the long side
   counter-clockwise from map +x, 0–180°) and the **height** above the floor, of its shape
   (below); the **volume**, the heightmap integrated over the footprint (cells without a point
   take the fitted shape's height) — a heightmap cannot see under an overhang, so a pipe's
   undercut counts as solid (+14 %); the **centroid**, the volume-weighted plan position.

   The points are sparse (a 60 s dive crosses an object with a few scan lines, points ~5 cm
   apart along them), so the object is described by the shape that fits its upper points best:
   ``"flat"`` (a flat top at the densest height band: box, block; footprint = the minimum-area
   rectangle), ``"cylinder"`` (lying on the floor: the circle tangent to the floor that fits
   the cross-section best over all axis directions; width = height = its diameter, length = the
   points' extent along the axis) or ``"mound"`` (a least-squares sphere cut by the floor:
   footprint = the base circle's diameter, height = its apex — right even when no scan line
   crossed the top). A curved shape must fit clearly better than a flat top to be chosen, and
   may not put the top far above every point seen.

:func:`write_debris_report` writes ``debris.json`` and ``debris.png`` (the heightmap in mm above
the floor with a colour bar, a scale bar in metres, the tank outline and each object's
footprint, drawn with OpenCV).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from scipy import ndimage
from scipy.spatial import cKDTree

from evls import plots
from evls.mapping.voxels import TankBounds
from evls.outputs import write_json_atomic

__all__ = [
    "DebrisObject",
    "DebrisReport",
    "DebrisSettings",
    "Heightmap",
    "estimate_floor",
    "find_debris",
    "heightmap",
    "write_debris_report",
]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class DebrisSettings:
    """The ``[debris]`` settings.

    Attributes:
        cell_m: Heightmap cell edge, m.
        min_height_m: A point this far above the floor belongs to an object, m.
        edge_height_m: Lower points next to an object still extend its footprint, m.
        max_height_m: Points higher above the floor than this are not debris, m.
        wall_margin_m: Points within this of the tank wall are ignored, m.
        join_m: Object points closer than this belong to the same object, m.
        support_m: An object point needs ``min_support`` other object points this close, m.
        min_support: See ``support_m``.
        edge_join_m: Low points (``edge_height_m`` … ``min_height_m``) this close to an
            object's points in plan belong to it, m.
        min_points: Fewer object points than this is not an object (speckle, a fish).
        fill_m: The picture fills empty cells from points up to this far away, m.
        curved_margin: A curved shape (cylinder, mound) replaces the flat-top description
            only if its RMS residual is below this fraction of the flat top's.
        extrapolate_m: A curved shape whose top is this much above the highest point seen is
            rejected (two crossings of a pipe lie on a sphere too), m.
        min_curved_points: Curved shapes are only tried with at least this many upper points.
        edge_band_m: Shapes are compared on the upper points at least this far inside the
            footprint's outline, m.
        edge_intensity_rel: With intensities, points weaker than this fraction of the object's
            median, and at most ``rim_m`` past the strong points, do not set its footprint
            (the beam's rim catching an edge).
        rim_m: See ``edge_intensity_rel``, m.
        pipe_join_gap_m: Pieces of a pipe this far apart along its axis are joined, m.
        pipe_join_lateral_m: … if they lie within its radius plus this of its axis, and rise
            no more than this above it, m.
    """

    cell_m: float = 0.02
    min_height_m: float = 0.04
    edge_height_m: float = 0.015
    max_height_m: float = 1.5
    wall_margin_m: float = 0.15
    join_m: float = 0.3
    support_m: float = 0.15
    min_support: int = 2
    edge_join_m: float = 0.05
    min_points: int = 5
    fill_m: float = 0.2
    curved_margin: float = 0.6
    extrapolate_m: float = 0.06
    min_curved_points: int = 12
    edge_band_m: float = 0.03
    edge_intensity_rel: float = 0.5
    rim_m: float = 0.04
    pipe_join_gap_m: float = 0.8
    pipe_join_lateral_m: float = 0.03

    @classmethod
    def from_mapping(cls, data: dict[str, Any]) -> DebrisSettings:
        """Build from a dict (e.g. a ``[debris]`` config section); unknown keys are an error.

        Raises:
            ValueError: Naming the first unknown key.
        """
        known = {f.name for f in fields(cls)}
        extra = sorted(set(data) - known)
        if extra:
            raise ValueError(f"[debris]: unknown key {extra[0]!r}")
        return cls(**data)


@dataclass(frozen=True)
class DebrisObject:
    """One object found on the floor.

    Attributes:
        id: 1, 2, … in order of decreasing volume.
        centroid_xy: Volume-weighted plan centroid, ``map``, m.
        footprint_center_xy: Centre of the footprint rectangle, m.
        length_m: Footprint, long side, m.
        width_m: Footprint, short side, m.
        orientation_deg: Direction of the long side, degrees counter-clockwise from map +x,
            in [0, 180).
        height_m: Highest point above the floor, m.
        volume_m3: Heightmap volume over the footprint, m³.
        area_m2: Footprint rectangle area, m².
        n_points: Cloud points belonging to the object.
        shape: The shape that describes it best: ``"flat"`` (a flat top: box, block),
            ``"cylinder"`` (lying on the floor: pipe) or ``"mound"`` (spherical cap: a pile).
        fit_rms_m: Trimmed RMS distance (best 80 %) of its upper points from that shape, m.
        corners_xy: The footprint rectangle's four corners, m.
    """

    id: int
    centroid_xy: tuple[float, float]
    footprint_center_xy: tuple[float, float]
    length_m: float
    width_m: float
    orientation_deg: float
    height_m: float
    volume_m3: float
    area_m2: float
    n_points: int
    shape: str = "flat"
    fit_rms_m: float = 0.0
    corners_xy: list[tuple[float, float]] = field(default_factory=list)


@dataclass(frozen=True)
class Heightmap:
    """Highest point above the floor per cell.

    Attributes:
        origin_xy: Map position of cell (0, 0)'s lower-left corner, m.
        cell_m: Cell edge, m.
        height: (rows, cols) metres above the floor (NaN: no point); row i spans
            ``y ∈ [oy + i·cell, oy + (i+1)·cell)``, column j spans x likewise.
        count: (rows, cols) points per cell.
    """

    origin_xy: tuple[float, float]
    cell_m: float
    height: FloatArray
    count: npt.NDArray[np.int64]

    def cell_of(self, xy: FloatArray) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """(row, col) of plan positions (N, 2), m (may be outside the grid)."""
        j = np.floor((xy[:, 0] - self.origin_xy[0]) / self.cell_m).astype(np.int64)
        i = np.floor((xy[:, 1] - self.origin_xy[1]) / self.cell_m).astype(np.int64)
        return i, j

    def centres(self) -> tuple[FloatArray, FloatArray]:
        """Map x (cols,) and y (rows,) of the cell centres, m."""
        rows, cols = self.height.shape
        x = self.origin_xy[0] + (np.arange(cols, dtype=np.float64) + 0.5) * self.cell_m
        y = self.origin_xy[1] + (np.arange(rows, dtype=np.float64) + 0.5) * self.cell_m
        return x.astype(np.float64), y.astype(np.float64)


@dataclass(frozen=True)
class DebrisReport:
    """What the debris search found.

    Attributes:
        floor_z: Floor level estimated from the cloud, ``map`` z, m.
        objects: The objects, largest volume first.
        heightmap: The floor heightmap.
        bounds: The tank.
        n_points: Cloud points used (away from the wall, up to ``max_height_m``).
    """

    floor_z: float
    objects: list[DebrisObject]
    heightmap: Heightmap
    bounds: TankBounds
    n_points: int

    def to_json(self) -> dict[str, Any]:
        """``debris.json``: floor level, tank and one entry per object (m, m², m³, degrees)."""
        return {
            "frame": "map",
            "units": {"length": "m", "volume": "m3", "angle": "deg"},
            "floor_z_m": round(self.floor_z, 4),
            "tank": {"radius_m": self.bounds.radius_m, "depth_m": self.bounds.depth_m,
                     "center_xy": list(self.bounds.center_xy)},
            "cell_m": self.heightmap.cell_m,
            "points_used": self.n_points,
            "objects": [_rounded(asdict(o)) for o in self.objects],
        }


def _rounded(v: Any) -> Any:
    if isinstance(v, float):
        return round(v, 5)
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_rounded(x) for x in v]
    return v


def _away_from_wall(xyz: FloatArray, bounds: TankBounds, margin_m: float) -> npt.NDArray[np.bool_]:
    r = np.hypot(xyz[:, 0] - bounds.center_xy[0], xyz[:, 1] - bounds.center_xy[1])
    return r <= bounds.radius_m - margin_m


def estimate_floor(xyz: FloatArray, bounds: TankBounds | None = None,
                   wall_margin_m: float = 0.15) -> float:
    """The floor's height from the cloud itself.

    Args:
        xyz: (N, 3) cloud points, ``map``, m.
        bounds: The tank (points near its wall are left out); default the 5 m tank.
        wall_margin_m: Width of the band along the wall that is left out, m.

    Returns:
        Floor z, m (``−bounds.depth_m`` if the cloud has no points low enough to tell).
    """
    b = bounds or TankBounds()
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    z = p[_away_from_wall(p, b, wall_margin_m), 2]
    z = z[np.isfinite(z)]
    if z.size < 3:
        return -b.depth_m
    lo = float(np.percentile(z, 0.5))
    band = z[z <= lo + 1.0]
    edges = np.arange(lo - 0.005, lo + 1.0 + 0.01, 0.01)
    hist, edges = np.histogram(band, bins=edges)
    # A 3-bin running sum so a floor split across two bins still wins.
    smooth = np.convolve(hist, np.ones(3), mode="same")
    k = int(np.argmax(smooth))
    mode = 0.5 * (edges[k] + edges[k + 1])
    near = band[np.abs(band - mode) <= 0.02]
    return float(np.median(near)) if near.size else mode


def heightmap(xyz: FloatArray, floor_z: float, bounds: TankBounds | None = None,
              cell_m: float = 0.02, max_height_m: float = 1.5) -> Heightmap:
    """The highest point above the floor in each cell.

    Args:
        xyz: (N, 3) points, ``map``, m.
        floor_z: Floor level, m.
        bounds: The tank (the grid covers its plan); default the 5 m tank.
        cell_m: Cell edge, m.
        max_height_m: Points higher above the floor are left out, m.

    Returns:
        The heightmap.
    """
    b = bounds or TankBounds()
    half = b.radius_m + b.margin_m
    origin = (b.center_xy[0] - half, b.center_xy[1] - half)
    n = math.ceil(2 * half / cell_m)
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    h = p[:, 2] - floor_z
    hm = Heightmap(origin, cell_m, np.full((n, n), np.nan), np.zeros((n, n), np.int64))
    i, j = hm.cell_of(p[:, :2])
    ok = (i >= 0) & (i < n) & (j >= 0) & (j < n) & (h <= max_height_m) & np.isfinite(h)
    flat = i[ok] * n + j[ok]
    top = np.full(n * n, -np.inf)
    np.maximum.at(top, flat, h[ok])
    cnt = np.bincount(flat, minlength=n * n)
    hm.height[:] = np.where(cnt > 0, top, np.nan).reshape(n, n)
    hm.count[:] = cnt.reshape(n, n)
    return hm


def _disk(radius_cells: float) -> npt.NDArray[np.bool_]:
    r = max(0, math.floor(radius_cells))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    return (xx * xx + yy * yy) <= radius_cells * radius_cells + 1e-9


def _footprint(xy: FloatArray) -> tuple[tuple[float, float], float, float, float, FloatArray]:
    """Minimum-area rectangle: centre, length ≥ width, long-side angle (deg, [0, 180)), corners."""
    (cx, cy), (w, h), _ = cv2.minAreaRect(xy.astype(np.float32))
    corners = cv2.boxPoints(((cx, cy), (w, h), _)).astype(np.float64)
    # Direction of the long side from the corners themselves (OpenCV's angle convention has
    # changed between versions; the corners have not).
    e1 = corners[1] - corners[0]
    e2 = corners[2] - corners[1]
    long_edge = e1 if np.hypot(*e1) >= np.hypot(*e2) else e2
    angle = math.degrees(math.atan2(long_edge[1], long_edge[0])) % 180.0
    return (float(cx), float(cy)), float(max(w, h)), float(min(w, h)), angle, corners


FLAT_TRIM = 0.01
"""Share of a flat top's points left out at each side of its footprint: a beam whose axis
passes a top edge by a few beam widths still returns from the edge (its cone's tail), and puts
the point outside it — 20–40 mm at 0.7 m range."""


def _trimmed_footprint(xy: FloatArray, trim: float
                       ) -> tuple[tuple[float, float], float, float, float, FloatArray]:
    """As :func:`_footprint`, each side set ``int(trim × N)`` points in from the extreme point
    along the minimum-area rectangle's axes (the rectangle itself for fewer than 1/trim)."""
    rect = _footprint(xy)
    k = int(trim * len(xy))  # points dropped at each side: none on a sparse object
    if k == 0:
        return rect
    angle = rect[3]
    a = math.radians(angle)
    ax, ay = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    (s0, s1), (t0, t1) = (np.sort(xy @ e)[[k, -1 - k]] for e in (ax, ay))
    centre = 0.5 * (s0 + s1) * ax + 0.5 * (t0 + t1) * ay
    corners = np.array([s0 * ax + t0 * ay, s1 * ax + t0 * ay, s1 * ax + t1 * ay,
                        s0 * ax + t1 * ay])
    length, width = float(s1 - s0), float(t1 - t0)
    if width > length:
        length, width, angle = width, length, (angle + 90.0) % 180.0
    return (float(centre[0]), float(centre[1])), length, width, angle, corners


def find_debris(xyz: npt.ArrayLike, bounds: TankBounds | None = None,
                settings: DebrisSettings | None = None, floor_z: float | None = None,
                intensity: npt.ArrayLike | None = None) -> DebrisReport:
    """Find the objects standing on the floor in a cloud.

    Args:
        xyz: (N, 3) cloud points, ``map``, m (speckle already removed).
        bounds: The tank; default the 5 m tank.
        settings: Thresholds and grid (default :class:`DebrisSettings`).
        floor_z: Floor level, m (estimated from the cloud if None).
        intensity: (N,) echo strength of the points, 0–1. With it, the weak points at an
            object's edge — the rim of the beam catching the edge while its axis points past
            it — do not widen the footprint.

    Returns:
        The report (objects largest volume first).
    """
    b = bounds or TankBounds()
    s = settings or DebrisSettings()
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    inten = np.ones(len(p)) if intensity is None else np.broadcast_to(
        np.asarray(intensity, dtype=np.float64), (len(p),))
    ok = np.all(np.isfinite(p), axis=1)
    p, inten = p[ok], inten[ok]
    fz = estimate_floor(p, b, s.wall_margin_m) if floor_z is None else float(floor_z)
    ok = _away_from_wall(p, b, s.wall_margin_m) & (p[:, 2] - fz <= s.max_height_m)
    p, inten = p[ok], inten[ok]
    h = p[:, 2] - fz
    hm = heightmap(p, fz, b, s.cell_m, s.max_height_m)
    n = hm.height.shape[0]

    # Object points: high enough, and supported by other high points nearby. A lone point a few
    # cm up is the floor seen at grazing incidence (a wide footprint spreads the echo in range).
    high = h >= s.min_height_m
    if high.sum() > s.min_support:
        hi_idx = np.flatnonzero(high)
        tree = cKDTree(p[hi_idx])
        dist, _ = tree.query(p[hi_idx], k=s.min_support + 1, distance_upper_bound=s.support_m)
        high[hi_idx[~np.isfinite(np.asarray(dist).reshape(len(hi_idx), -1)[:, -1])]] = False
    else:
        high[:] = False
    # Rasterised and joined: cells within join_m/2 of an object point grow into each other when
    # two points are closer than join_m.
    i, j = hm.cell_of(p[:, :2])
    occ = np.zeros((n, n), bool)
    occ[i[high], j[high]] = True
    grown = ndimage.binary_dilation(occ, structure=_disk(0.5 * s.join_m / s.cell_m))
    labels, n_lab = ndimage.label(grown, structure=np.ones((3, 3), bool))
    groups: list[npt.NDArray[np.bool_]] = []
    if n_lab:
        lab_pt = np.zeros(len(p), np.int64)
        inside = (i >= 0) & (i < n) & (j >= 0) & (j < n)
        lab_pt[inside] = labels[i[inside], j[inside]]
        low = ~high & (h >= s.edge_height_m)
        for lab in range(1, n_lab + 1):
            core = high & (lab_pt == lab)
            if core.sum() < s.min_points:
                continue
            # Low points right next to the object (the flanks of a mound, the sides of a box)
            # extend its footprint; floor points, and low points further out, do not.
            member = core.copy()
            cand = np.flatnonzero(low & (lab_pt == lab))
            if cand.size:
                gap, _ = cKDTree(p[core, :2]).query(p[cand, :2])
                member[cand[gap <= s.edge_join_m]] = True
            groups.append(member)
    objects = _merge_pipes(groups, p, h, inten, hm, s)
    objects.sort(key=lambda o: -o.volume_m3)
    objects = [DebrisObject(**{**asdict(o), "id": k + 1}) for k, o in enumerate(objects)]
    return DebrisReport(fz, objects, hm, b, len(p))


def _merge_pipes(groups: list[npt.NDArray[np.bool_]], p: FloatArray, h: FloatArray,
                 inten: FloatArray, hm: Heightmap, s: DebrisSettings) -> list[DebrisObject]:
    """Describe each group of points; join the pieces of a pipe crossed far apart.

    A long pipe is often crossed by scan lines further apart than ``join_m``, so its crossings
    come out as separate groups. A group whose upper points lie on the axis of a cylinder found
    in another (within its radius plus ``pipe_join_lateral_m``, at a similar height, within
    ``pipe_join_gap_m`` along the axis, its top no higher than the pipe's) is the same pipe: the
    two are described together.
    """
    objs = [_describe(p[g], h[g], inten[g], hm, s) for g in groups]
    merged = True
    while merged:
        merged = False
        for a in range(len(groups)):
            if objs[a].shape != "cylinder":
                continue
            o = objs[a]
            ang = math.radians(o.orientation_deg)
            u = np.array([math.cos(ang), math.sin(ang)])
            c = np.array(o.footprint_center_xy)
            for b in range(len(groups)):
                if b == a:
                    continue
                g = groups[b]
                q, hq = p[g, :2] - c, h[g]
                up = hq >= 0.5 * hq.max()
                lat = np.abs(q[up] @ np.array([-u[1], u[0]]))
                gap = np.abs(q[up] @ u).min() - o.length_m / 2
                # A piece crossed off its crest is lower than the pipe, never higher.
                top = float(hq.max())
                if (np.mean(lat <= o.width_m / 2 + s.pipe_join_lateral_m) >= 0.8
                        and 0.5 * o.height_m <= top <= o.height_m + s.pipe_join_lateral_m
                        and gap <= s.pipe_join_gap_m):
                    groups[a] = groups[a] | g
                    del groups[b], objs[b]
                    a2 = a if b > a else a - 1
                    g2 = groups[a2]
                    objs[a2] = _describe(p[g2], h[g2], inten[g2], hm, s)
                    merged = True
                    break
            if merged:
                break
    return objs


def _in_convex(poly: FloatArray, gx: FloatArray, gy: FloatArray) -> npt.NDArray[np.bool_]:
    """Which grid points lie inside (or on) a convex polygon (corners in either turn order)."""
    inside_pos = np.ones(gx.shape, bool)
    inside_neg = np.ones(gx.shape, bool)
    for k in range(len(poly)):
        ax_, ay_ = poly[k]
        bx_, by_ = poly[(k + 1) % len(poly)]
        cross = (bx_ - ax_) * (gy - ay_) - (by_ - ay_) * (gx - ax_)
        inside_pos &= cross >= -1e-12
        inside_neg &= cross <= 1e-12
    return inside_pos | inside_neg


@dataclass(frozen=True)
class _Fit:
    """A shape fitted to an object's points: its kind, plan dimensions, its surface (height
    above the floor over the plan) and the distance of a point (plan xy, height h) to it."""

    shape: str
    centre: tuple[float, float]
    length: float
    width: float
    angle_deg: float
    height: float
    corners: FloatArray
    surface: Callable[[FloatArray, FloatArray], FloatArray]
    distance: Callable[[FloatArray, FloatArray], FloatArray]


def _rect_corners(cx: float, cy: float, length: float, width: float, angle_deg: float
                  ) -> FloatArray:
    a = math.radians(angle_deg)
    u = np.array([math.cos(a), math.sin(a)])
    v = np.array([-u[1], u[0]])
    c = np.array([cx, cy])
    return np.array([c + sx * length / 2 * u + sy * width / 2 * v
                     for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))])


def _to_outline(poly: FloatArray, xy: FloatArray) -> FloatArray:
    """Plan distance of points (N, 2) to a closed polygon's outline, m."""
    best = np.full(len(xy), np.inf)
    for k in range(len(poly)):
        a, b = poly[k], poly[(k + 1) % len(poly)]
        ab = b - a
        t = np.clip(((xy - a) @ ab) / max(float(ab @ ab), 1e-18), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(xy - (a + t[:, None] * ab), axis=1))
    return best


def _fit_flat(xy: FloatArray, h: FloatArray, upper: npt.NDArray[np.bool_],
              solid: npt.NDArray[np.bool_]) -> _Fit:
    """A flat-topped object (a box, a block): top level = densest 1 cm band of the upper points;
    footprint = minimum-area rectangle of its solid points."""
    hu = h[upper]
    edges = np.arange(hu.min() - 0.005, hu.max() + 0.015, 0.01)
    hist, edges = np.histogram(hu, bins=edges)
    k = int(np.argmax(np.convolve(hist, np.ones(3), mode="same")))
    mode = 0.5 * (edges[k] + edges[k + 1])
    level = float(np.median(hu[np.abs(hu - mode) <= 0.015]))
    centre, length, width, angle, corners = _trimmed_footprint(xy[solid], FLAT_TRIM)

    def surface(gx: FloatArray, gy: FloatArray) -> FloatArray:
        return np.where(_in_convex(corners, gx, gy), level, 0.0)

    def distance(q: FloatArray, hq: FloatArray) -> FloatArray:
        return np.abs(hq - level)

    return _Fit("flat", centre, length, width, angle, level, corners, surface, distance)


def _fit_mound(xy: FloatArray, h: FloatArray, upper: npt.NDArray[np.bool_]) -> _Fit | None:
    """A mound (a spherical cap on the floor): least-squares sphere through the upper points,
    cut by the floor. None if the sphere does not make a plausible cap."""
    q = np.column_stack([xy, h])[upper]
    A = np.column_stack([2 * q, np.ones(len(q))])
    sol, *_ = np.linalg.lstsq(A, (q * q).sum(axis=1), rcond=None)
    c = sol[:3]
    r2 = float(sol[3] + c @ c)
    if not r2 > 0:
        return None
    rs = math.sqrt(r2)
    base2 = r2 - float(c[2]) ** 2
    height = float(c[2]) + rs
    if not (base2 > 0 and 0 < height < 2 * rs and rs < 5.0):
        return None
    a = math.sqrt(base2)
    cx, cy = float(c[0]), float(c[1])

    def surface(gx: FloatArray, gy: FloatArray) -> FloatArray:
        d2 = r2 - (gx - cx) ** 2 - (gy - cy) ** 2
        return np.where(d2 > 0, np.clip(c[2] + np.sqrt(np.maximum(d2, 0.0)), 0.0, None), 0.0)

    def distance(qxy: FloatArray, hq: FloatArray) -> FloatArray:
        return np.abs(np.linalg.norm(np.column_stack([qxy, hq]) - c, axis=1) - rs)

    return _Fit("mound", (cx, cy), 2 * a, 2 * a, 0.0, height,
                _rect_corners(cx, cy, 2 * a, 2 * a, 0.0), surface, distance)


def _cylinder_at(s: FloatArray, h: FloatArray) -> tuple[float, float, float]:
    """Circle tangent to the floor through (lateral s, height h): centre (s0, r), radius r, and
    the RMS distance of the points to it."""
    A = np.column_stack([2 * s, 2 * h, np.ones(len(s))])
    sol, *_ = np.linalg.lstsq(A, s * s + h * h, rcond=None)
    s0, r = float(sol[0]), float(sol[1])
    rms = float(np.sqrt(np.mean((np.hypot(s - s0, h - r) - abs(r)) ** 2)))
    return s0, r, rms


def _fit_cylinder(xy: FloatArray, h: FloatArray, upper: npt.NDArray[np.bool_],
                  solid: npt.NDArray[np.bool_]) -> _Fit | None:
    """A lying cylinder (a pipe) on the floor: for each axis direction, the best circle tangent
    to the floor in the cross-section; the direction with the smallest residual wins. Its length
    is the extent of the points along the axis."""
    q, hq = xy[upper], h[upper]
    mean = q.mean(axis=0)
    d = q - mean

    def at(deg: float) -> tuple[float, float, float]:
        a = math.radians(deg)
        return _cylinder_at(-math.sin(a) * d[:, 0] + math.cos(a) * d[:, 1], hq)

    coarse = min((at(deg)[2], deg) for deg in np.arange(0.0, 180.0, 2.0))[1]
    deg = min((at(g)[2], g) for g in np.arange(coarse - 2.0, coarse + 2.01, 0.25))[1]
    s0, r, _ = at(deg)
    if not 0.01 < r < 1.0:
        return None
    a = math.radians(deg)
    u = np.array([math.cos(a), math.sin(a)])
    v = np.array([-u[1], u[0]])
    along = (xy[solid] - mean) @ u
    t0, t1 = float(along.min()), float(along.max())
    c = mean + v * s0 + u * (t0 + t1) / 2
    length = t1 - t0
    corners = _rect_corners(float(c[0]), float(c[1]), length, 2 * r, deg % 180.0)

    def lateral(gx: FloatArray, gy: FloatArray) -> tuple[FloatArray, FloatArray]:
        return -u[1] * (gx - c[0]) + u[0] * (gy - c[1]), u[0] * (gx - c[0]) + u[1] * (gy - c[1])

    def surface(gx: FloatArray, gy: FloatArray) -> FloatArray:
        lat, lon = lateral(gx, gy)
        d2 = r * r - lat * lat
        return np.where((d2 > 0) & (np.abs(lon) <= length / 2),
                        r + np.sqrt(np.maximum(d2, 0.0)), 0.0)

    def distance(qxy: FloatArray, hq: FloatArray) -> FloatArray:
        lat, _ = lateral(qxy[:, 0], qxy[:, 1])
        return np.abs(np.hypot(lat, hq - r) - r)

    return _Fit("cylinder", (float(c[0]), float(c[1])), length, 2 * r, deg % 180.0, 2 * r,
                corners, surface, distance)


def _without_rim(xy: FloatArray, inten: FloatArray, upper: npt.NDArray[np.bool_],
                 s: DebrisSettings) -> npt.NDArray[np.bool_]:
    """The points that set an object's extent: all but the weak echoes just past its edge and
    low points far outside its top.

    Where the rim of the beam catches an edge while its axis points past it, the echo is
    placed along the axis up to r·tan(0.7°) (≈ 4 cm at 3 m) beyond the edge, at about a third of
    the intensity. A weak point (below ``edge_intensity_rel`` of the object's median) within
    ``rim_m`` outside the strong points' rectangle is such an echo; a weak point further out is
    real structure seen badly and stays.
    """
    keep = np.ones(len(xy), bool)
    strong = inten >= s.edge_intensity_rel * float(np.median(inten[upper]))
    if strong.sum() >= 3 and not strong.all():
        _, _, _, _, corners = _footprint(xy[strong])
        weak = np.flatnonzero(~strong)
        outside = ~_in_convex(corners, xy[weak, 0], xy[weak, 1])
        keep[weak[outside & (_to_outline(corners, xy[weak]) <= s.rim_m)]] = False
    # Low points (a box's sides, a mound's flanks) may widen the footprint of the upper points
    # by a rim's width at most: one further out is a beam grazing a corner from afar.
    top = upper & keep
    if top.sum() >= 3:
        _, _, _, _, corners = _footprint(xy[top])
        low = np.flatnonzero(~upper & keep)
        far = ~_in_convex(corners, xy[low, 0], xy[low, 1]) & (
            _to_outline(corners, xy[low]) > s.rim_m)
        keep[low[far]] = False
    return keep


def _trimmed_rms(d: FloatArray, keep: float = 0.8) -> float:
    """RMS of the smallest ``keep`` share of the values."""
    d = np.sort(np.abs(d))
    n = max(1, math.ceil(keep * len(d)))
    return float(np.sqrt(np.mean(d[:n] ** 2)))


def _describe(p: FloatArray, h: FloatArray, inten: FloatArray, hm: Heightmap,
              s: DebrisSettings) -> DebrisObject:
    """Fit the shapes to an object's points and describe it with the one that fits best."""
    xy = p[:, :2]
    upper = h >= 0.5 * float(h.max())
    extent = _without_rim(xy, inten, upper, s)
    everything = np.ones(len(h), bool)
    flat = _fit_flat(xy, h, upper, everything)
    fits = [flat]
    if upper.sum() >= s.min_curved_points:
        fits += [f for f in (_fit_mound(xy, h, upper), _fit_cylinder(xy, h, upper, extent))
                 if f is not None and f.height <= float(h.max()) + s.extrapolate_m]
    # Judge every shape on the upper points away from the footprint's outline: there a box's
    # top is level while a pipe's or a pile's slopes away; at the outline the sides of a box
    # and the beam-edge spread past them fit nothing well.
    inner = upper & (_to_outline(flat.corners, xy) > s.edge_band_m)
    if inner.sum() < 3:
        inner = upper
    # Trimmed RMS (the worst fifth left out): edge spread and end caps are not outliers of
    # the wrong shape, and should not decide between shapes.
    rms = [_trimmed_rms(f.distance(xy[inner], h[inner])) for f in fits]
    k = int(np.argmin(rms))
    # A curved shape replaces the flat top only if it fits clearly better.
    if rms[k] > s.curved_margin * rms[0]:
        k = 0
    best = fits[k]
    if best is flat and not extent.all():
        best = _fit_flat(xy, h, upper, extent)
    vol, cxy = _volume(hm, best)
    return DebrisObject(
        id=0, shape=best.shape, centroid_xy=cxy or best.centre,
        footprint_center_xy=best.centre, length_m=best.length, width_m=best.width,
        orientation_deg=best.angle_deg, height_m=best.height, volume_m3=vol,
        area_m2=best.length * best.width, n_points=len(p), fit_rms_m=rms[k],
        corners_xy=[(float(a), float(c)) for a, c in best.corners])


def _volume(hm: Heightmap, fit: _Fit) -> tuple[float, tuple[float, float] | None]:
    """Volume under the object's surface within its footprint, and its centroid: the heightmap
    where a cell has a point, the fitted shape where it has none."""
    x_c, y_c = hm.centres()
    x0, y0 = fit.corners.min(axis=0)
    x1, y1 = fit.corners.max(axis=0)
    jj = np.flatnonzero((x_c >= x0) & (x_c <= x1))
    ii = np.flatnonzero((y_c >= y0) & (y_c <= y1))
    if jj.size == 0 or ii.size == 0:
        return 0.0, None
    gx, gy = np.meshgrid(x_c[jj], y_c[ii])
    model = fit.surface(gx, gy)
    cells = hm.height[np.ix_(ii, jj)]
    inside = model > 0
    filled = np.where(inside, np.where(np.isfinite(cells), cells, model), 0.0)
    filled = np.clip(filled, 0.0, None)
    vol = float(filled.sum() * hm.cell_m**2)
    if vol <= 0:
        return 0.0, None
    w = filled / filled.sum()
    return vol, (float((w * gx).sum()), float((w * gy).sum()))


# -------------------------------------------------------------------------------- the picture


def _fill_for_display(hm: Heightmap, fill_m: float) -> FloatArray:
    """Empty cells take the value of the nearest cell with a point, up to ``fill_m`` away."""
    have = np.isfinite(hm.height)
    if not have.any():
        return hm.height.copy()
    dist, (ri, ci) = ndimage.distance_transform_edt(~have, return_indices=True)
    out = hm.height[ri, ci]
    out[dist * hm.cell_m > fill_m] = np.nan
    return out


def render_heightmap(report: DebrisReport, fill_m: float = 0.2,
                     size: tuple[int, int] = (1000, 860)) -> plots.Image:
    """The debris picture: heightmap (mm above floor), colour bar, scale bar, tank, objects.

    Args:
        report: The debris report.
        fill_m: Empty cells are filled from points up to this far away (display only), m.
        size: Image width, height, px.

    Returns:
        BGR image.
    """
    hm = report.heightmap
    b = report.bounds
    width, height = size
    img = plots.canvas(width, height)
    half = b.radius_m + b.margin_m
    cx, cy = b.center_xy
    ax = plots.Axes(img, (70, 60, width - 170, height - 90), (cx - half, cx + half),
                    (cy - half, cy + half),
                    title=f"floor heightmap: mm above the floor (z = {report.floor_z:.3f} m)",
                    xlabel="x (m)", ylabel="y (m)", equal=True)
    x0, y0, x1, y1 = ax.box
    shown = _fill_for_display(hm, fill_m) * 1000.0
    top_mm = max(50.0, max((o.height_m for o in report.objects), default=0.0) * 1000.0)
    top_mm = float(math.ceil(top_mm / 50.0) * 50.0)
    colours = plots.colormap(shown.ravel(), 0.0, top_mm).reshape(*shown.shape, 3)
    colours[~np.isfinite(shown)] = (235, 235, 235)
    # Row 0 is the lowest y: flip so north is up, then scale to the axes' box.
    raster = cv2.resize(np.ascontiguousarray(colours[::-1]), (x1 - x0, y1 - y0),
                        interpolation=cv2.INTER_NEAREST)
    u = np.arange(x0, x1) + 0.5
    v = np.arange(y0, y1) + 0.5
    uu, vv = np.meshgrid(u, v)
    mx = cx - half + (uu - x0) / (x1 - x0) * 2 * half
    my = cy + half - (vv - y0) / (y1 - y0) * 2 * half
    in_tank = np.hypot(mx - cx, my - cy) <= b.radius_m
    region = img[y0:y1, x0:x1]
    region[in_tank] = raster[in_tank]
    ax.circle(cx, cy, b.radius_m, plots.INK)
    red = (0, 0, 230)
    for o in report.objects:
        if o.shape == "mound":  # a round footprint: its base circle
            c = o.footprint_center_xy
            u, v = ax.px(c[0], c[1])
            ru = abs(ax.px(c[0] + o.length_m / 2, c[1])[0] - u)
            cv2.circle(img, (int(u), int(v)), round(float(ru)), red, 2, cv2.LINE_AA)
        else:
            pts = np.array([*o.corners_xy, o.corners_xy[0]])
            ax.line(pts[:, 0], pts[:, 1], red, 2)
        pu, pv = ax.px(o.centroid_xy[0], o.centroid_xy[1])
        cv2.drawMarker(img, (int(pu), int(pv)), red, cv2.MARKER_CROSS, 10, 1)
        label = (f"#{o.id} {o.shape} {o.length_m:.2f} x {o.width_m:.2f} m, "
                 f"h {o.height_m * 1000:.0f} mm")
        (tw, th), _ = cv2.getTextSize(label, plots.FONT, 0.45, 1)
        x_text = min(int(pu) + 8, x1 - tw - 4)
        y_text = int(pv) - 8
        # A white box behind the label keeps it readable over the heightmap's colours.
        cv2.rectangle(img, (x_text - 2, y_text - th - 3), (x_text + tw + 2, y_text + 4),
                      (255, 255, 255), -1)
        cv2.putText(img, label, (x_text, y_text), plots.FONT, 0.45, (0, 0, 160), 1,
                    cv2.LINE_AA)
    # Scale bar: 1 m, bottom left inside the axes.
    u0, v0 = ax.px(cx - half + 0.2, cy - half + 0.2)
    u1, _ = ax.px(cx - half + 1.2, cy - half + 0.2)
    cv2.line(img, (int(u0), int(v0)), (int(u1), int(v0)), plots.INK, 3)
    for uu_ in (u0, u1):
        cv2.line(img, (int(uu_), int(v0) - 6), (int(uu_), int(v0) + 6), plots.INK, 2)
    cv2.putText(img, "1 m", (int((u0 + u1) / 2) - 12, int(v0) - 10), plots.FONT, 0.5, plots.INK,
                1, cv2.LINE_AA)
    plots.colorbar(img, (width - 120, 80, width - 95, height - 120), 0.0, top_mm,
                   "mm above floor")
    return img


def write_debris_report(report: DebrisReport, out_dir: Path | str,
                        settings: DebrisSettings | None = None) -> tuple[Path, Path]:
    """Write ``debris.json`` and ``debris.png``.

    Args:
        report: The debris report.
        out_dir: The run's output folder.
        settings: For the picture's fill distance (default :class:`DebrisSettings`).

    Returns:
        The paths of the JSON file and the PNG.
    """
    out = Path(out_dir)
    s = settings or DebrisSettings()
    js = out / "debris.json"
    png = out / "debris.png"
    write_json_atomic(js, report.to_json())
    plots.save_png(str(png), render_heightmap(report, s.fill_m))
    return js, png
