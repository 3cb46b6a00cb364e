"""What the calibration page computes: clicks → disc centres → a checked camera fit.

Pure functions over images and markers (no I/O, no web): :mod:`evls.webapp` runs them on its
worker thread. They use the disc detection, refinement and camera fit the pipeline uses
(:mod:`evls.optics.disc`, :mod:`evls.optics.camera_fit`), in this order:

1. each click is first snapped to the blue disc under it (:func:`approximate_centre`: the
   nearest auto-suggested disc, :func:`~evls.optics.disc.find_disc_candidates`, within 1–3 px
   of its centre). Not yet sub-pixel: a surface disc and the disc below it often touch in the
   image, and only a camera model tells their edges apart;
2. from four markers on, :func:`refine_clicks` fits the camera to those centres and refines
   every disc with it (:func:`~evls.optics.disc.refine_markers`: sub-pixel, centroid bias
   removed, neighbouring discs masked): the crosses the page shows;
3. :func:`check_markers` diagnoses the fit of the snapped centres first (a swapped pair or a
   mis-click would bend the camera that step 2 needs) and, if no such slip is found, refines
   again over several frames (:class:`~evls.optics.disc.MarkerAverager`: medians, glare-
   touched frames dropped), re-fits and diagnoses: these are the pixels saved.

Frames and units: raw image pixels (OpenCV convention, the centre of the top-left pixel is
(0, 0)); ``map`` metres (z up, z = 0 at the water surface).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from evls.optics.camera import RefractiveCamera
from evls.optics.camera_fit import (
    BAD_MARKER_PX,
    CameraFit,
    CameraFitError,
    Diagnosis,
    fit_camera,
)
from evls.optics.disc import DiscCandidate, MarkerAverager, refine_disc, refine_markers
from evls.optics.lens import Lens
from evls.optics.markers import MarkerSpec

DISC_DIAMETER_M = 0.3
"""The markers' disc diameter, m (the Naraha markers)."""

SNAP_PX = 25.0
"""A click snaps to a disc whose edge is at most this far from it, px."""


@dataclass(frozen=True)
class ClickResult:
    """One click and the disc centre found for it.

    Attributes:
        name: the marker.
        click_px: where the operator clicked, raw px.
        center_px: the disc's centre, raw px; None if no disc was found near the click.
        refined: True if ``center_px`` is the sub-pixel, bias-corrected centre; False if it is
            the snapped one (1–3 px).
        reason: why no disc (or no sub-pixel centre) was found; None if all went well.
    """

    name: str
    click_px: tuple[float, float]
    center_px: tuple[float, float] | None
    refined: bool = False
    reason: str | None = None


@dataclass(frozen=True)
class MarkerCheck:
    """The result of :func:`check_markers`.

    Attributes:
        markers: every marker with its checked pixel (raw px): the multi-frame, bias-corrected
            centre when the check got that far (``refined``), else the snapped one; None for a
            marker not clicked or whose disc was not found.
        fit: the camera fit to the markers with pixels; None if fewer than four had one.
        diagnosis: the fit's diagnosis (None without a fit).
        refined: True when ``markers`` are the multi-frame, bias-corrected centres.
        frames_used: frames the multi-frame refinement ran over (0 if it did not run).
        notes: markers the check could not refine, ``{name: why}``.
        not_clicked: markers without a click.
    """

    markers: tuple[MarkerSpec, ...]
    fit: CameraFit | None
    diagnosis: Diagnosis | None
    refined: bool
    frames_used: int
    notes: dict[str, str]
    not_clicked: tuple[str, ...] = ()

    @property
    def missing(self) -> tuple[str, ...]:
        """Markers without a disc centre."""
        return tuple(m.name for m in self.markers if m.pixel is None)

    @property
    def ok(self) -> bool:
        """Every marker found and refined, and the fit sound: fit to save."""
        return (not self.missing and not self.notes and self.refined
                and self.diagnosis is not None and self.diagnosis.ok)

    def messages(self) -> list[str]:
        """What the operator should know, most important first."""
        lost = [n for n in self.missing if n not in self.not_clicked]
        out = [f"{name}: no disc found near the click: re-click it" for name in lost]
        if self.not_clicked:
            out.append(f"not clicked yet: {', '.join(self.not_clicked)}")
        out += [f"{name}: {why}" for name, why in self.notes.items()]
        if self.diagnosis is not None:
            out += list(self.diagnosis.messages)
        elif self.fit is None:
            out.append("fewer than four markers found: the camera cannot be fitted yet")
        return out


def approximate_centre(image_bgr: npt.NDArray[np.generic], click_px: Sequence[float],
                       candidates: Sequence[DiscCandidate], world: Sequence[float], *,
                       diameter_m: float = DISC_DIAMETER_M,
                       ) -> tuple[tuple[float, float] | None, str | None]:
    """Snap a click to the disc under it: the nearest candidate (by its edge) within
    :data:`SNAP_PX`; failing that, the coverage-weighted centroid of a blue disc near the click
    (:func:`~evls.optics.disc.refine_disc` without a camera: for a disc the global threshold of
    the candidates missed).

    Returns:
        ``(centre px, None)``, or ``(None, why)`` if there is no disc near the click.
    """
    u, v = float(click_px[0]), float(click_px[1])
    best: tuple[float, DiscCandidate] | None = None
    for c in candidates:
        gap = math.hypot(u - c.center_px[0], v - c.center_px[1]) - c.radius_px
        if gap <= SNAP_PX and (best is None or gap < best[0]):
            best = (gap, c)
    if best is not None:
        return best[1].center_px, None
    why: list[str] = []
    d = refine_disc(image_bgr, (u, v), None, world, diameter_m, reasons=why)
    if d is None:
        return None, why[0] if why else "no blue disc near the click"
    return d.center_px, None


def refine_clicks(image_bgr: npt.NDArray[np.generic], clicks: Sequence[tuple[str, tuple[float,
                  float]]], markers: Sequence[MarkerSpec], lens: Lens, n: float,
                  candidates: Sequence[DiscCandidate], *,
                  diameter_m: float = DISC_DIAMETER_M) -> list[ClickResult]:
    """Every click → its disc centre: snapped, and sub-pixel once four discs are found.

    Args:
        image_bgr: (H, W, 3) raw camera image, BGR.
        clicks: ``(marker name, click px)`` of the clicked markers.
        markers: every marker with its world position (``map``, m); pixels are ignored.
        lens: the camera's intrinsics.
        n: refractive index of the water.
        candidates: the discs found in the image (:func:`find_disc_candidates`).
        diameter_m: the discs' diameter, m.

    Returns:
        One :class:`ClickResult` per click, in the order given.
    """
    world = {m.name: m.world for m in markers}
    out: list[ClickResult] = []
    for name, click in clicks:
        c, why = approximate_centre(image_bgr, click, candidates, world[name],
                                    diameter_m=diameter_m)
        out.append(ClickResult(name, (float(click[0]), float(click[1])), c, False, why))
    found = [MarkerSpec(r.name, world[r.name], r.center_px) for r in out
             if r.center_px is not None]
    if len(found) < 4:
        return out
    try:
        rough = fit_camera(lens, found, n)
    except CameraFitError:
        return out
    if rough.rms_px > BAD_MARKER_PX:
        # The bias model would come from a camera bent by a slip (a swapped pair, a wrong
        # marker): sub-pixel centres would be meaningless. Check says which slip it is.
        why = (f"snapped only: the clicks do not fit one camera (RMS {rough.rms_px:.0f} px); "
               "press Check")
        return [r if r.center_px is None else replace(r, reason=why) for r in out]
    reasons: dict[str, str] = {}
    try:
        refined, _ = refine_markers(image_bgr, found, lens, n, diameter_m=diameter_m,
                                    reasons=reasons)
    except CameraFitError:
        return out
    sub = {m.name: m.pixel for m in refined}
    return [r if r.center_px is None
            else replace(r, reason=f"snapped only: {reasons[r.name]}") if r.name in reasons
            else replace(r, center_px=sub[r.name], refined=True) for r in out]


def check_markers(images: Sequence[npt.NDArray[np.generic]], clicks: Sequence[ClickResult],
                  markers: Sequence[MarkerSpec], lens: Lens, n: float, *,
                  diameter_m: float = DISC_DIAMETER_M) -> MarkerCheck:
    """Fit, diagnose and (if no slip is found) refine the clicked markers over several frames.

    Args:
        images: the frames to refine on, the one clicked on first (then older ones).
        clicks: the clicks with their snapped centres (:func:`refine_clicks`; sub-pixel or
            not, either will do) on ``images[0]``.
        markers: every marker with its world position (``map``, m); pixels are ignored.
        lens: the camera's intrinsics.
        n: refractive index of the water.
        diameter_m: the discs' diameter, m.

    Returns:
        A :class:`MarkerCheck`.
    """
    by_name = {c.name: c for c in clicks}
    snapped = [MarkerSpec(m.name, m.world, by_name[m.name].center_px if m.name in by_name
                          else None) for m in markers]
    found = [m for m in snapped if m.pixel is not None]
    todo = tuple(m.name for m in markers if m.name not in by_name)
    if len(found) < 4:
        return MarkerCheck(tuple(snapped), None, None, False, 0, {}, todo)
    try:
        fit = fit_camera(lens, found, n)
    except CameraFitError:
        return MarkerCheck(tuple(snapped), None, None, False, 0, {}, todo)
    diag = fit.diagnose()
    # A swapped pair or a mis-click shows in the snapped centres already, and it would bend the
    # camera that the sub-pixel refinement needs: name it before refining anything.
    if diag.swapped is not None or diag.outlier is not None or not images:
        return MarkerCheck(tuple(snapped), fit, diag, False, 0, {}, todo)
    notes: dict[str, str] = {}
    first, fit1 = refine_markers(images[0], found, lens, n, diameter_m=diameter_m,
                                 reasons=notes)
    avg = MarkerAverager(first, lens, n, diameter_m=diameter_m, fit=fit1)
    for img in images:
        avg.add(img)
    final, fit = avg.result(min_samples=max(1, (len(images) + 1) // 2))
    # A marker the averaging had to leave out (glare on it in most frames) keeps its centre
    # from the clicked frame, so the check still accounts for every marker.
    final = [f if f.pixel is not None else s for f, s in zip(final, first, strict=True)]
    fit = fit_camera(lens, final, n, initial=fit.camera)
    by_final = {m.name: m for m in final}
    out = tuple(by_final.get(m.name, m) for m in snapped)
    notes = {k: f"no sub-pixel centre ({v}); the snapped one is used" for k, v in notes.items()}
    return MarkerCheck(out, fit, fit.diagnose(), True, len(images), notes, todo)


def project_polyline(camera: RefractiveCamera, points_map: npt.ArrayLike,
                     ) -> list[list[tuple[float, float]]]:
    """A 3D polyline (``map``, m) as the image draws it: raw px, split where it leaves the
    model (points behind the camera or with no refracted image)."""
    p = np.atleast_2d(np.asarray(points_map, dtype=np.float64))
    in_front = (p - camera.center) @ np.asarray(camera.R_map_cam)[:, 2] > 0
    with np.errstate(all="ignore"):
        px = camera.project(p)
    ok = in_front & np.all(np.isfinite(px), axis=1)
    runs: list[list[tuple[float, float]]] = []
    run: list[tuple[float, float]] = []
    for good, (u, v) in zip(ok, px, strict=True):
        if good:
            run.append((round(float(u), 2), round(float(v), 2)))
        elif run:
            runs.append(run)
            run = []
    if run:
        runs.append(run)
    return [r for r in runs if len(r) > 1]


def overlay_lines(camera: RefractiveCamera, markers: Sequence[MarkerSpec], tank_radius_m: float,
                  tank_depth_m: float, tank_center_xy: tuple[float, float],
                  ) -> dict[str, list[list[tuple[float, float]]]]:
    """What the check draws over the frame, raw px: the tank's rim and floor circles, and the
    edges of the marker cube (surface square, lower square, verticals) as the fitted camera sees
    them.

    Returns:
        ``{"tank": polylines, "cube": polylines}``.
    """
    a = np.linspace(0.0, 2.0 * np.pi, 181)
    cx, cy = tank_center_xy
    tank: list[list[tuple[float, float]]] = []
    for z in (0.0, -tank_depth_m):
        ring = np.c_[cx + tank_radius_m * np.cos(a), cy + tank_radius_m * np.sin(a),
                     np.full(a.size, z)]
        tank += project_polyline(camera, ring)
    cube: list[list[tuple[float, float]]] = []
    w = {m.name: np.asarray(m.world, dtype=np.float64) for m in markers}
    t = np.linspace(0.0, 1.0, 24)[:, None]
    edges = [(f"P{i}{s}", f"P{i % 4 + 1}{s}") for s in ("", "'") for i in range(1, 5)]
    edges += [(f"P{i}", f"P{i}'") for i in range(1, 5)]
    for a_name, b_name in edges:
        if a_name in w and b_name in w:
            cube += project_polyline(camera, w[a_name] + t * (w[b_name] - w[a_name]))
    return {"tank": tank, "cube": cube}
