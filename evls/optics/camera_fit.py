"""The camera's pose in ``map`` from the eight calibration markers, in one refractive fit.

The four surface markers (P1..P4, z = 0) are seen straight through the air; the four below them
(P1'..P4', z = −D) are seen through the flat water surface. All eight enter one least-squares
fit of the camera's 6-DoF pose on the **pixel reprojection of the Snell forward model**
(:meth:`RefractiveCamera.project`). Four coplanar points alone leave a strong tilt/translation
ambiguity when the camera looks nearly straight down (0.2 px of noise → ~0.1 m of camera
position, localization.md §3(c)); the bottom four break it, because refraction and their
different depth make their image positions sensitive to exactly the combinations that the
surface four cannot see.

Frames and units: ``map`` (z up, z = 0 at the water surface), metres, radians; pixels are raw
image pixels (as captured, before any undistortion), OpenCV convention (the centre of the
top-left pixel is (0, 0)).

Typical use::

    fit = fit_camera(lens, markers)          # markers: MarkerSpec with world + pixel
    print(fit.rms_px, fit.diagnose())        # "fit OK ..." or "P2 and P3 look swapped ..."
    camera = fit.camera                      # a RefractiveCamera for the localiser
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from evls.optics.camera import RefractiveCamera
from evls.optics.lens import Lens
from evls.optics.markers import MarkerSpec
from evls.optics.refraction import N_WATER

FloatArray = npt.NDArray[np.float64]

GOOD_RMS_PX = 1.0
"""A fit with an RMS reprojection error above this (px) is flagged: refined disc centroids
reach ~0.2 px, careful clicks ~1–1.5 px."""

BAD_MARKER_PX = 3.0
"""A single marker with a residual above this (px) is flagged as a likely mis-click."""

_PENALTY_PX = 1.0e4
"""Residual (px) returned for poses that are not physical (camera at or below the surface,
a marker behind the camera), so the optimiser backs away from them."""


class CameraFitError(ValueError):
    """The markers cannot determine a camera pose (too few clicked, or degenerate)."""


@dataclass(frozen=True)
class Diagnosis:
    """What :meth:`CameraFit.diagnose` concluded.

    Attributes:
        ok: True when the fit looks trustworthy (RMS ≤ :data:`GOOD_RMS_PX` and no marker's
            residual above :data:`BAD_MARKER_PX`).
        messages: human-readable findings, most likely cause first.
        swapped: the pair of marker names whose pixels look exchanged, if that explains the fit.
        outlier: the one marker whose pixel looks mis-clicked, if that explains the fit.
        outlier_px: how far (px) that marker's pixel is from where the other seven put it.
    """

    ok: bool
    messages: tuple[str, ...]
    swapped: tuple[str, str] | None = None
    outlier: str | None = None
    outlier_px: float = 0.0

    def __str__(self) -> str:
        return "; ".join(self.messages)


@dataclass(frozen=True)
class CameraFit:
    """Result of :func:`fit_camera`.

    Attributes:
        camera: the fitted camera. With ``fit_water_level`` its frame is ``map`` shifted
            vertically so that z = 0 is the *fitted* water surface (INTERFACES.md §1's
            definition of ``map``: pressure depths are measured from that surface).
        markers: the markers that entered the fit (those with a pixel), in input order.
        predicted_px: (N, 2) where the fitted model puts each marker, raw px.
        residual_px: (N, 2) measured − predicted pixel, px.
        error_px: (N,) norm of ``residual_px``, px.
        error_mm: (N,) for each marker, the distance (mm) in the marker's own horizontal plane
            (z = its world z) between its world position and where the ray of its measured
            pixel, refracted at the surface if the marker is under water, meets that plane.
        rms_px: root-mean-square of ``error_px``, px.
        n: refractive index used (fitted if ``fit_n``).
        water_level_m: height of the refracting surface in the markers' coordinates, m
            (0 unless ``fit_water_level``).
        converged: the optimiser reported success.
        message: the optimiser's status text.
        fit_n: whether n was a free parameter.
        fit_water_level: whether the water level was a free parameter.
    """

    camera: RefractiveCamera
    markers: tuple[MarkerSpec, ...]
    predicted_px: FloatArray
    residual_px: FloatArray
    error_px: FloatArray
    error_mm: FloatArray
    rms_px: float
    n: float
    water_level_m: float
    converged: bool
    message: str
    fit_n: bool = False
    fit_water_level: bool = False
    _cost: float = field(default=0.0, repr=False)

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the fitted markers, in the order of the residual arrays."""
        return tuple(m.name for m in self.markers)

    def diagnose(self) -> Diagnosis:
        """Flag a poor fit and name its most likely cause.

        Checks, in order: the fit is fine; two markers' pixels are exchanged (re-fitting with
        them swapped back is good); one marker is mis-clicked (the other markers fit well
        without it, and it is more than :data:`BAD_MARKER_PX` off where they put it); otherwise
        the clicks are generally noisy or the setup (lens, world coordinates, depth D, n) is
        wrong. Re-fits a few dozen times, so it costs up to about a second.

        Returns:
            A :class:`Diagnosis`.
        """
        worst = int(np.argmax(self.error_px))
        summary = (f"RMS {self.rms_px:.2f} px, worst {self.names[worst]} "
                   f"{self.error_px[worst]:.2f} px ({self.error_mm[worst]:.1f} mm)")
        lead = "" if self.converged else f"the fit did not converge ({self.message}); "
        if (self.converged and self.rms_px <= GOOD_RMS_PX
                and self.error_px[worst] <= BAD_MARKER_PX):
            return Diagnosis(True, (f"fit OK: {summary}",))
        markers = list(self.markers)

        # 1. Two exchanged pixels (the classic clicking-order slip). Each candidate gets a fresh
        #    fit from the default initialisation: the current pose was bent by the wrong pair.
        best_swap: tuple[float, tuple[int, int], CameraFit] | None = None
        pairs = [(i, j) for i, j in itertools.combinations(range(len(markers)), 2)
                 if min(self.error_px[i], self.error_px[j]) > BAD_MARKER_PX]
        pairs.sort(key=lambda ij: -(self.error_px[ij[0]] + self.error_px[ij[1]]))
        for i, j in pairs:
            trial = list(markers)
            trial[i] = _with_pixel(markers[i], markers[j].pixel)
            trial[j] = _with_pixel(markers[j], markers[i].pixel)
            try:
                f = self._refit(trial)
            except CameraFitError:
                continue
            if best_swap is None or f.rms_px < best_swap[0]:
                best_swap = (f.rms_px, (i, j), f)
            if f.rms_px <= GOOD_RMS_PX and f.error_px.max() <= BAD_MARKER_PX:
                break  # the pairs are tried worst-first: the first good one is the answer
        if best_swap is not None:
            rms, (i, j), f = best_swap
            # Exchanging them must at least halve the RMS and leave plausible clicking
            # (≤ BAD_MARKER_PX RMS), so a swap is still found among unrefined clicks.
            if rms < 0.5 * self.rms_px and rms <= max(GOOD_RMS_PX, BAD_MARKER_PX):
                a, b = self.names[i], self.names[j]
                return Diagnosis(False, (
                    f"{lead}{a} and {b} look swapped: exchanging their pixels gives RMS "
                    f"{rms:.2f} px instead of {self.rms_px:.2f} px",), swapped=(a, b))

        # 2. One mis-clicked marker: leave each out in turn (least squares spreads a single
        #    outlier over all residuals, so the raw residuals do not point at it reliably).
        if len(markers) >= 5:
            best_out: tuple[float, int, float] | None = None
            for k in range(len(markers)):
                rest = markers[:k] + markers[k + 1:]
                try:
                    f = self._refit(rest, initial=self.camera)
                except CameraFitError:
                    continue
                pred = _project_model(f.camera, f.water_level_m, np.array([markers[k].world]))[0]
                off = float(np.hypot(*(np.asarray(markers[k].pixel) - pred)))
                if best_out is None or f.rms_px < best_out[0]:
                    best_out = (f.rms_px, k, off)
            if best_out is not None:
                rms, k, off = best_out
                if rms <= GOOD_RMS_PX and off > BAD_MARKER_PX and off > 4.0 * rms:
                    name = self.names[k]
                    return Diagnosis(False, (
                        f"{lead}{name} is off by {off:.1f} px: re-click it (the other markers "
                        f"fit to RMS {rms:.2f} px without it)",), outlier=name, outlier_px=off)

        # 3. No single cause: say what the pattern suggests.
        msgs = [f"{lead}poor fit: {summary}"]
        wet = np.array([m.world[2] < self.water_level_m for m in markers])
        if wet.any() and (~wet).any():
            e_wet = float(np.sqrt(np.mean(self.error_px[wet] ** 2)))
            e_dry = float(np.sqrt(np.mean(self.error_px[~wet] ** 2)))
            if e_wet > 2.0 * e_dry and e_wet > GOOD_RMS_PX:
                msgs.append(f"the under-water markers fit worse ({e_wet:.2f} px vs {e_dry:.2f} "
                            "px): check their depth D and the refractive index")
        msgs.append("the clicks look noisy or the lens/world coordinates are wrong: refine the "
                    "clicks on the discs (evls.optics.disc.refine_markers)")
        return Diagnosis(False, tuple(msgs))

    def _refit(self, markers: Sequence[MarkerSpec],
               initial: RefractiveCamera | None = None) -> CameraFit:
        """The same fit (lens, n, free parameters) on other markers."""
        return fit_camera(self.camera.lens, markers, self.n,
                          initial, fit_n=self.fit_n, fit_water_level=self.fit_water_level)


# --------------------------------------------------------------------------- the fit


def fit_camera(
    lens: Lens,
    markers: Sequence[MarkerSpec],
    n: float = N_WATER,
    initial: RefractiveCamera | None = None,
    *,
    fit_n: bool = False,
    fit_water_level: bool = False,
) -> CameraFit:
    """Fit the camera pose to the markers' pixels through the refracting surface.

    Least squares (Levenberg–Marquardt) on the pixel residuals of
    :meth:`RefractiveCamera.project` over 6 DoF: a rotation-vector increment applied to the
    initial ``R_map_cam`` (incremental, because a downward-looking camera's ``R_map_cam`` is a
    rotation by ~π, where an absolute rotation vector wraps) and the camera centre. Markers at
    or above the surface are imaged straight; markers below are imaged through refraction.

    Without ``initial`` the pose is initialised from a plain perspective problem (no water):
    the clicked pixels are undistorted to unit rays with the lens, and ``cv2.solvePnP`` runs on
    normalised coordinates — IPPE on the four coplanar surface markers (both of its solutions)
    and SQPnP on all markers with the under-water ones at their paraxial apparent depth z/n.
    Every candidate is refined with all markers and the lowest cost wins.

    Args:
        lens: the camera's intrinsics.
        markers: markers with ``world`` (``map``, m) and ``pixel`` (raw px); those without a
            pixel are ignored. At least 4 must have one.
        n: refractive index of the water (the starting value if ``fit_n``).
        initial: a camera to start from (skips the perspective initialisation).
        fit_n: also fit the refractive index.
        fit_water_level: also fit a vertical offset of the refracting surface (m) relative to
            the markers' z = 0; the returned camera is then expressed relative to the fitted
            surface (see :class:`CameraFit`).

    Returns:
        A :class:`CameraFit`.

    Raises:
        CameraFitError: fewer than 4 markers with pixels, or no usable initial pose.
    """
    used = tuple(m for m in markers if m.pixel is not None)
    if len(used) < 4:
        raise CameraFitError(f"need at least 4 markers with pixels, got {len(used)}")
    world = np.array([m.world for m in used], dtype=np.float64)
    pix = np.array([m.pixel for m in used], dtype=np.float64)
    if initial is not None:
        starts = [(np.asarray(initial.R_map_cam, float), np.asarray(initial.center, float))]
    else:
        starts = _initial_poses(lens, world, pix, n)
        if not starts:
            raise CameraFitError("no usable initial pose: are the markers in front of the camera?")
    # Refine the most promising start first; the others only if it does not reach the level of
    # plain clicking error (each refinement costs tens of ms, almost all in the Snell solve).
    starts.sort(key=lambda rc: _start_cost(lens, world, pix, rc[0], rc[1], n))
    best: CameraFit | None = None
    for R0, c0 in starts:
        f = _refine(lens, used, world, pix, R0, c0, n, fit_n, fit_water_level)
        if best is None or f._cost < best._cost:
            best = f
        if best.converged and best.rms_px <= BAD_MARKER_PX:
            break
    assert best is not None
    return best


def _start_cost(lens: Lens, world: FloatArray, pix: FloatArray, R: FloatArray, c: FloatArray,
                n: float) -> float:
    """Sum of squared pixel residuals of a start pose (inf if it cannot image the markers)."""
    if np.any((world - c) @ R[:, 2] <= 0.0):
        return math.inf
    r = RefractiveCamera(lens, R, c, n).project(world) - pix
    cost = float(np.sum(r * r))
    return cost if math.isfinite(cost) else math.inf


def _refine(lens: Lens, used: tuple[MarkerSpec, ...], world: FloatArray, pix: FloatArray,
            R0: FloatArray, c0: FloatArray, n0: float, fit_n: bool,
            fit_level: bool) -> CameraFit:
    """One Levenberg–Marquardt run from ``(R0, c0)``; packs the result as a CameraFit."""

    def unpack(x: FloatArray) -> tuple[FloatArray, FloatArray, float, float]:
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ R0
        k = 6
        nn = n0
        if fit_n:
            nn = float(x[k])
            k += 1
        level = float(x[k]) if fit_level else 0.0
        return R, x[3:6], nn, level

    def residuals(x: FloatArray) -> FloatArray:
        R, c, nn, level = unpack(x)
        if c[2] - level <= 1e-3 or not 1.0 < nn < 2.0:
            return np.full(pix.size, _PENALTY_PX)
        cam = RefractiveCamera(lens, R, c - [0.0, 0.0, level], nn)
        # Points behind the camera have no image; the lens formula would still return one.
        if np.any((world - cam.center) @ R[:, 2] <= 0.0):
            return np.full(pix.size, _PENALTY_PX)
        r = (_project_model(cam, level, world) - pix).ravel()
        return np.where(np.isfinite(r), r, _PENALTY_PX)

    x0 = np.concatenate([np.zeros(3), c0, [n0] if fit_n else [], [0.0] if fit_level else []])
    # Tight tolerances: from exact pixels the pose must come back to ~1e-9 m, not 1e-5 (1e-15
    # would only add iterations on noisy clicks, whose optimum is not at zero).
    sol = least_squares(residuals, x0, method="lm", xtol=1e-12, ftol=1e-10, gtol=1e-12,
                        max_nfev=400 * x0.size)
    R, c, nn, level = unpack(sol.x)
    cam = RefractiveCamera(lens, R, c - [0.0, 0.0, level], nn)
    pred = _project_model(cam, level, world)
    res = pix - pred
    err = np.hypot(res[:, 0], res[:, 1])
    hit = cast_to_plane(cam, pix, world[:, 2] - level)
    err_mm = 1e3 * np.hypot(*(hit[:, :2] - world[:, :2]).T)
    rms = float(np.sqrt(np.mean(err**2)))
    ok = bool(sol.success) and bool(np.all(np.isfinite(res))) and rms < 0.1 * _PENALTY_PX
    return CameraFit(camera=cam, markers=used, predicted_px=pred, residual_px=res,
                     error_px=err, error_mm=err_mm, rms_px=rms, n=nn, water_level_m=level,
                     converged=ok, message=str(sol.message), fit_n=fit_n,
                     fit_water_level=fit_level, _cost=float(sol.cost))


def _project_model(cam: RefractiveCamera, level: float, world: FloatArray) -> FloatArray:
    """Project marker positions given in the markers' coordinates, surface at z = ``level``."""
    return cam.project(np.asarray(world, float) - [0.0, 0.0, level])


def cast_to_plane(camera: RefractiveCamera, px: npt.ArrayLike, z: npt.ArrayLike) -> FloatArray:
    """Where each pixel's ray meets the horizontal plane at height ``z`` (straight in air,
    refracted at z = 0 into the water).

    Args:
        camera: the camera (its ``map`` has z = 0 at the water surface).
        px: (N, 2) raw pixels.
        z: (N,) or scalar plane heights in ``map``, m.

    Returns:
        (N, 3) points in ``map``, m; NaN where the ray does not reach the plane.
    """
    p = np.atleast_2d(np.asarray(px, dtype=np.float64))
    zz = np.broadcast_to(np.asarray(z, dtype=np.float64), (p.shape[0],))
    out = np.empty((p.shape[0], 3))
    wet = zz < 0
    if np.any(wet):
        out[wet] = camera.point_at_height(p[wet], zz[wet])
    if np.any(~wet):
        v = camera.rays(p[~wet])
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (zz[~wet] - camera.center[2]) / v[:, 2]
        t = np.where(t > 0, t, np.nan)
        out[~wet] = camera.center + t[:, None] * v
    return out


# --------------------------------------------------------------------------- initialisation


def _initial_poses(lens: Lens, world: FloatArray, pix: FloatArray,
                   n: float) -> list[tuple[FloatArray, FloatArray]]:
    """Candidate ``(R_map_cam, centre)`` from perspective PnP on undistorted, normalised rays."""
    rays = lens.unproject(pix)
    front = rays[:, 2] > 1e-6
    norm = np.zeros((len(pix), 2))
    norm[front] = rays[front, :2] / rays[front, 2:3]
    eye = np.eye(3)
    out: list[tuple[FloatArray, FloatArray]] = []

    def add(rvec: FloatArray, tvec: FloatArray) -> None:
        R_cam_map = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))[0]
        t = np.asarray(tvec, float).reshape(3)
        c = -R_cam_map.T @ t
        if np.all(np.isfinite(c)) and c[2] > 0:
            out.append((R_cam_map.T.copy(), c))

    # IPPE on the coplanar surface markers: exact for 4 points in a plane, and it returns both
    # solutions of the planar two-fold ambiguity (the refinement with all eight picks one).
    dry = front & (world[:, 2] >= 0)
    if dry.sum() >= 4 and np.ptp(world[dry, 2]) < 1e-9:
        z0 = float(world[dry, 2][0])
        obj = world[dry] - [0.0, 0.0, z0]
        try:
            _, rvecs, tvecs, _ = cv2.solvePnPGeneric(
                obj.reshape(-1, 1, 3), norm[dry].reshape(-1, 1, 2), eye, None,
                flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            rvecs, tvecs = (), ()
        for rv, tv in zip(rvecs, tvecs, strict=True):
            R = cv2.Rodrigues(rv)[0]
            add(rv, np.asarray(tv).reshape(3) - R @ [0.0, 0.0, z0])

    # SQPnP on all markers, under-water ones at their paraxial apparent depth (z/n): a rough but
    # fully-determined start that also works when fewer than four surface markers were clicked.
    if front.sum() >= 4:
        app = world[front].copy()
        app[:, 2] = np.where(app[:, 2] < 0, app[:, 2] / n, app[:, 2])
        try:
            ok, rv, tv = cv2.solvePnP(app.reshape(-1, 1, 3), norm[front].reshape(-1, 1, 2), eye,
                                      None, flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error:
            ok = False
        if ok:
            add(rv, tv)
    return out


def _with_pixel(m: MarkerSpec, px: tuple[float, float] | None) -> MarkerSpec:
    return MarkerSpec(m.name, m.world, px)


def camera_pose_error(a: RefractiveCamera, b: RefractiveCamera) -> tuple[float, float]:
    """Distance between two cameras' centres (m) and angle between their orientations (rad)."""
    dc = float(np.linalg.norm(np.asarray(a.center) - np.asarray(b.center)))
    # The rotation vector's norm, not acos((tr − 1)/2): acos loses half the digits near 0.
    dR = np.asarray(a.R_map_cam).T @ np.asarray(b.R_map_cam)
    return dc, float(Rotation.from_matrix(dR).magnitude())
