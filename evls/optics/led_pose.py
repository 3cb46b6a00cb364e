"""LED pixels + depth + attitude → the pose of ``base_link`` in ``map``, through the refraction.

The camera sees the red (bow) and green (stern) LED strips, not the vehicle's origin. Each
strip's pixel is cast as a ray, refracted at the surface (z = 0) and intersected with **that
strip's own height**, which follows from the pressure-sensor depth, the strip's and the depth
port's offsets in ``base_link`` and the roll and pitch from the IMU::

    z_led = −depth + [Ry(pitch) Rx(roll) (b_led − b_sensor)]_z

Yaw does not enter: with ZYX Euler angles ``R = Rz(yaw) Ry(pitch) Rx(roll)``, and ``Rz`` leaves
the z component alone. So the heights are exact at once and no fixed-point iteration on yaw is
needed. The horizontal vector from the green to the red strip is ``Rz(yaw)`` applied to the
(known) horizontal part of ``Ry Rx (b_red − b_green)``, which gives yaw in closed form; the
position is then each strip's map point minus its rotated offset (averaged over the two).

Frames and units: ``map`` (z up, z = 0 at the surface), ``base_link`` (x forward, y left,
z up), metres and radians (REP-103 FLU attitude); depth positive down, m; raw image pixels.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import numpy as np
import numpy.typing as npt

from evls.optics.camera import RefractiveCamera
from evls.optics.camera_fit import cast_to_plane

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]

LED_RED: Vec3 = (0.10, 0.0, 0.08)
"""Default centre of the red (bow) LED strip in ``base_link``, m (INTERFACES.md §2)."""
LED_GREEN: Vec3 = (-0.10, 0.0, 0.08)
"""Default centre of the green (stern) LED strip in ``base_link``, m."""
DEPTH_SENSOR: Vec3 = (0.0, 0.0, 0.0)
"""Default pressure port in ``base_link``, m."""

_MIN_BASELINE_M = 1e-3
"""Below this horizontal red–green separation (m) yaw is undefined (vehicle pitched ~90°)."""


class Pose(NamedTuple):
    """Position (m, ``map``) and yaw (rad, about map +z, CCW from +x) of ``base_link``."""

    x: float
    y: float
    z: float
    yaw: float


class Position(NamedTuple):
    """Position of ``base_link`` in ``map``, m."""

    x: float
    y: float
    z: float


# --------------------------------------------------------------------------- geometry helpers


def tilt_apply(roll: npt.ArrayLike, pitch: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """``Ry(pitch) Rx(roll) b``: a ``base_link`` vector rotated by the attitude without yaw.

    Args:
        roll: rad, scalar or (N,).
        pitch: rad, scalar or (N,).
        b: (3,) or (N, 3) vectors in ``base_link``, m.

    Returns:
        (N, 3) vectors, m (N = 1 for scalar inputs).
    """
    r = np.atleast_1d(np.asarray(roll, dtype=np.float64))
    p = np.atleast_1d(np.asarray(pitch, dtype=np.float64))
    v = np.atleast_2d(np.asarray(b, dtype=np.float64))
    cr, sr, cp, sp = np.cos(r), np.sin(r), np.cos(p), np.sin(p)
    bx, by, bz = v[:, 0], v[:, 1], v[:, 2]
    return np.stack([cp * bx + sp * sr * by + sp * cr * bz,
                     cr * by - sr * bz,
                     -sp * bx + cp * sr * by + cp * cr * bz], axis=-1)


def led_height(depth_m: npt.ArrayLike, roll: npt.ArrayLike, pitch: npt.ArrayLike,
               led: npt.ArrayLike, depth_sensor: npt.ArrayLike = DEPTH_SENSOR) -> FloatArray:
    """Height in ``map`` (m, z up) of a point fixed on the vehicle (e.g. an LED strip).

    Args:
        depth_m: pressure-sensor depth, positive down, m; scalar or (N,).
        roll: rad; scalar or (N,).
        pitch: rad; scalar or (N,).
        led: the point in ``base_link``, m.
        depth_sensor: the pressure port in ``base_link``, m.

    Returns:
        (N,) heights z, m (independent of yaw, see the module docstring).
    """
    d = np.atleast_1d(np.asarray(depth_m, dtype=np.float64))
    rel = np.asarray(led, dtype=np.float64) - np.asarray(depth_sensor, dtype=np.float64)
    return -d + tilt_apply(roll, pitch, rel)[:, 2]


def compose_pose(
    p_red: npt.ArrayLike,
    p_green: npt.ArrayLike,
    depth_m: npt.ArrayLike,
    roll: npt.ArrayLike,
    pitch: npt.ArrayLike,
    led_red: Vec3 = LED_RED,
    led_green: Vec3 = LED_GREEN,
    depth_sensor: Vec3 = DEPTH_SENSOR,
    yaw_hint: npt.ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The two strips' horizontal map positions → ``base_link`` x, y, z, yaw (vectorised).

    Shared by the refractive solver and the cube baseline, so the two differ only in how a
    pixel becomes a map point.

    Args:
        p_red: (N, 2+) map x, y of the red strip centre, m.
        p_green: (N, 2+) map x, y of the green strip centre, m.
        depth_m: pressure depth, positive down, m; scalar or (N,).
        roll: rad; scalar or (N,).
        pitch: rad; scalar or (N,).
        led_red: red strip centre in ``base_link``, m.
        led_green: green strip centre in ``base_link``, m.
        depth_sensor: pressure port in ``base_link``, m.
        yaw_hint: optional previous yaw (rad): the result is unwrapped to within ±π of it,
            and it is used as the yaw when the strips' horizontal separation vanishes.

    Returns:
        ``(x, y, z, yaw)`` arrays of shape (N,): m, m, m, rad (yaw in [−π, π) without a hint).

    Raises:
        ValueError: the strips' separation is degenerate and no ``yaw_hint`` was given.
    """
    pr = np.atleast_2d(np.asarray(p_red, dtype=np.float64))[:, :2]
    pg = np.atleast_2d(np.asarray(p_green, dtype=np.float64))[:, :2]
    N = pr.shape[0]
    roll_a = np.broadcast_to(np.asarray(roll, dtype=np.float64), (N,))
    pitch_a = np.broadcast_to(np.asarray(pitch, dtype=np.float64), (N,))
    depth_a = np.broadcast_to(np.asarray(depth_m, dtype=np.float64), (N,))
    br = tilt_apply(roll_a, pitch_a, led_red)
    bg = tilt_apply(roll_a, pitch_a, led_green)
    bs = tilt_apply(roll_a, pitch_a, depth_sensor)
    u = br - bg
    d = pr - pg
    yaw = np.arctan2(d[:, 1], d[:, 0]) - np.arctan2(u[:, 1], u[:, 0])
    degenerate = np.hypot(u[:, 0], u[:, 1]) < _MIN_BASELINE_M
    if yaw_hint is not None:
        hint = np.broadcast_to(np.asarray(yaw_hint, dtype=np.float64), (N,))
        yaw = hint + (yaw - hint + math.pi) % (2.0 * math.pi) - math.pi
        yaw = np.where(degenerate, hint, yaw)
    else:
        if np.any(degenerate):
            raise ValueError("the LED strips have no horizontal separation: yaw is undefined")
        yaw = (yaw + math.pi) % (2.0 * math.pi) - math.pi
    c, s = np.cos(yaw), np.sin(yaw)

    def rz(v: FloatArray) -> FloatArray:
        return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=-1)

    # Both strips give the origin; averaging halves the effect of centroid noise.
    t_xy = 0.5 * ((pr - rz(br)) + (pg - rz(bg)))
    z = -depth_a - bs[:, 2]
    return t_xy[:, 0], t_xy[:, 1], z, yaw


def _tilt1(roll: float, pitch: float, b: Vec3) -> Vec3:
    """Scalar :func:`tilt_apply` (pure Python: ~1 µs against ~10 µs for small numpy arrays)."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    bx, by, bz = b
    return (cp * bx + sp * sr * by + sp * cr * bz, cr * by - sr * bz,
            -sp * bx + cp * sr * by + cp * cr * bz)


def led_height_one(depth_m: float, roll: float, pitch: float, led: Vec3, sensor: Vec3) -> float:
    """Scalar :func:`led_height`: the height of one point fixed on the vehicle.

    Args:
        depth_m: pressure-sensor depth, positive down, m.
        roll: rad.
        pitch: rad.
        led: the point in ``base_link``, m.
        sensor: the pressure port in ``base_link``, m.

    Returns:
        The point's z in ``map``, m.
    """
    rel = (led[0] - sensor[0], led[1] - sensor[1], led[2] - sensor[2])
    return -depth_m + _tilt1(roll, pitch, rel)[2]


def compose_pose_one(
    p_red: npt.ArrayLike,
    p_green: npt.ArrayLike,
    depth_m: float,
    roll: float,
    pitch: float,
    led_red: Vec3 = LED_RED,
    led_green: Vec3 = LED_GREEN,
    depth_sensor: Vec3 = DEPTH_SENSOR,
    yaw_hint: float | None = None,
) -> Pose:
    """Scalar :func:`compose_pose` for one frame (same arguments, one pose; ~5 µs).

    Returns:
        A :class:`Pose` (m, rad).
    """
    rx, ry = (float(a) for a in np.asarray(p_red, dtype=np.float64).ravel()[:2])
    gx, gy = (float(a) for a in np.asarray(p_green, dtype=np.float64).ravel()[:2])
    br = _tilt1(roll, pitch, led_red)
    bg = _tilt1(roll, pitch, led_green)
    bs = _tilt1(roll, pitch, depth_sensor)
    ux, uy = br[0] - bg[0], br[1] - bg[1]
    yaw = math.atan2(ry - gy, rx - gx) - math.atan2(uy, ux)
    if math.hypot(ux, uy) < _MIN_BASELINE_M:
        if yaw_hint is None:
            raise ValueError("the LED strips have no horizontal separation: yaw is undefined")
        yaw = yaw_hint
    elif yaw_hint is not None:
        yaw = yaw_hint + (yaw - yaw_hint + math.pi) % (2.0 * math.pi) - math.pi
    else:
        yaw = (yaw + math.pi) % (2.0 * math.pi) - math.pi
    c, s = math.cos(yaw), math.sin(yaw)
    x = 0.5 * ((rx - (c * br[0] - s * br[1])) + (gx - (c * bg[0] - s * bg[1])))
    y = 0.5 * ((ry - (s * br[0] + c * br[1])) + (gy - (s * bg[0] + c * bg[1])))
    return Pose(x, y, -depth_m - bs[2], yaw)


# --------------------------------------------------------------------------- solvers


def solve_pose(
    camera: RefractiveCamera,
    red_px: npt.ArrayLike,
    green_px: npt.ArrayLike,
    depth_m: float,
    roll: float,
    pitch: float,
    led_red: Vec3 = LED_RED,
    led_green: Vec3 = LED_GREEN,
    depth_sensor: Vec3 = DEPTH_SENSOR,
    yaw_hint: float | None = None,
) -> Pose:
    """One frame: the two strips' raw pixels → the pose of ``base_link`` in ``map``.

    Args:
        camera: the fitted camera (``map`` with z = 0 at the water surface).
        red_px: (2,) raw pixel of the red strip's centre, px.
        green_px: (2,) raw pixel of the green strip's centre, px.
        depth_m: pressure-sensor depth, positive down, m.
        roll: rad, REP-103 FLU.
        pitch: rad, REP-103 FLU.
        led_red: red strip centre in ``base_link``, m.
        led_green: green strip centre in ``base_link``, m.
        depth_sensor: pressure port in ``base_link``, m.
        yaw_hint: optional previous yaw (rad), see :func:`compose_pose`.

    Returns:
        A :class:`Pose` (m, rad).
    """
    pr = cast_pixel(camera, red_px, led_height_one(depth_m, roll, pitch, led_red, depth_sensor))
    pg = cast_pixel(camera, green_px, led_height_one(depth_m, roll, pitch, led_green, depth_sensor))
    return compose_pose_one(pr, pg, depth_m, roll, pitch, led_red, led_green, depth_sensor,
                            yaw_hint)


def solve_poses(
    camera: RefractiveCamera,
    red_px: npt.ArrayLike,
    green_px: npt.ArrayLike,
    depth_m: npt.ArrayLike,
    roll: npt.ArrayLike,
    pitch: npt.ArrayLike,
    led_red: Vec3 = LED_RED,
    led_green: Vec3 = LED_GREEN,
    depth_sensor: Vec3 = DEPTH_SENSOR,
    yaw_hint: npt.ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`solve_pose` for N frames at once (numpy throughout: ~2 µs per frame for N ≈ 1000).

    Args:
        camera: the fitted camera.
        red_px: (N, 2) raw pixels of the red strip, px.
        green_px: (N, 2) raw pixels of the green strip, px.
        depth_m: (N,) or scalar pressure depth, positive down, m.
        roll: (N,) or scalar, rad.
        pitch: (N,) or scalar, rad.
        led_red: red strip centre in ``base_link``, m.
        led_green: green strip centre in ``base_link``, m.
        depth_sensor: pressure port in ``base_link``, m.
        yaw_hint: (N,) or scalar previous yaw, rad, or None.

    Returns:
        ``(x, y, z, yaw)``, each (N,): m, m, m, rad.
    """
    pr = np.atleast_2d(np.asarray(red_px, dtype=np.float64))
    pg = np.atleast_2d(np.asarray(green_px, dtype=np.float64))
    N = pr.shape[0]
    depth = np.broadcast_to(np.asarray(depth_m, dtype=np.float64), (N,))
    r = np.broadcast_to(np.asarray(roll, dtype=np.float64), (N,))
    p = np.broadcast_to(np.asarray(pitch, dtype=np.float64), (N,))
    z_r = led_height(depth, r, p, led_red, depth_sensor)
    z_g = led_height(depth, r, p, led_green, depth_sensor)
    # cast_to_plane, not point_at_height: at the surface the strips can be above the water.
    P = cast_to_plane(camera, np.vstack([pr, pg]), np.concatenate([z_r, z_g]))
    return compose_pose(P[:N], P[N:], depth, r, p, led_red, led_green, depth_sensor, yaw_hint)


def solve_position_one_led(
    camera: RefractiveCamera,
    px: npt.ArrayLike,
    which: Literal["red", "green"],
    depth_m: float,
    roll: float,
    pitch: float,
    yaw: float,
    led_red: Vec3 = LED_RED,
    led_green: Vec3 = LED_GREEN,
    depth_sensor: Vec3 = DEPTH_SENSOR,
) -> Position:
    """Position of ``base_link`` from one strip when the other is lost.

    One point cannot give a yaw: the caller passes the last known (or IMU-propagated) yaw and
    keeps it; this function never returns one.

    Args:
        camera: the fitted camera.
        px: (2,) raw pixel of the visible strip's centre, px.
        which: ``"red"`` or ``"green"``: which strip ``px`` is.
        depth_m: pressure depth, positive down, m.
        roll: rad.
        pitch: rad.
        yaw: the yaw to assume, rad.
        led_red: red strip centre in ``base_link``, m.
        led_green: green strip centre in ``base_link``, m.
        depth_sensor: pressure port in ``base_link``, m.

    Returns:
        A :class:`Position` (m).
    """
    if which not in ("red", "green"):
        raise ValueError(f"which must be 'red' or 'green', not {which!r}")
    led = led_red if which == "red" else led_green
    P = cast_pixel(camera, px, led_height_one(depth_m, roll, pitch, led, depth_sensor))
    b = _tilt1(roll, pitch, led)
    bs = _tilt1(roll, pitch, depth_sensor)
    c, s = math.cos(yaw), math.sin(yaw)
    x = P[0] - (c * b[0] - s * b[1])
    y = P[1] - (s * b[0] + c * b[1])
    return Position(float(x), float(y), float(-depth_m - bs[2]))


# --------------------------------------------------------------------------- fast ray cast


def cast_pixel(camera: RefractiveCamera, px: npt.ArrayLike, z: float) -> FloatArray:
    """One raw pixel → the ``map`` point at height ``z`` it sees (refracted if z < 0).

    Same physics as :meth:`RefractiveCamera.point_at_height` (and equal to it to ~1e-12 m,
    which the tests check), but in scalar Python for the fisheye lens: the numpy path costs
    ~100 µs per call in small-array overhead, this one ~10 µs, which keeps a frame's pose well
    under the 100 µs budget. Other lens models go through the camera.

    Args:
        camera: the camera.
        px: (2,) raw pixel, px.
        z: the target plane's height in ``map``, m.

    Returns:
        (3,) point in ``map``, m (NaN if the ray does not reach the plane).
    """
    u, v = (float(a) for a in np.asarray(px, dtype=np.float64).ravel()[:2])
    lens = camera.lens
    if lens.model != "fisheye":
        if z < 0:
            return camera.point_at_height(np.array([[u, v]]), z)[0]
        ray = camera.rays(np.array([[u, v]]))[0]
        return _straight(camera, ray, z)
    (fx, sk, cx), (_, fy, cy), _ = lens.K.tolist()
    yd = (v - cy) / fy
    xd = (u - cx - sk * yd) / fx
    theta_d = math.hypot(xd, yd)
    if theta_d > 1e-15:
        k1, k2, k3, k4 = lens.D.tolist()
        th = theta_d
        for _ in range(20):  # Newton on the Kannala–Brandt polynomial, as Lens.unproject
            t2 = th * th
            f = th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
            df = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
            step = f / df
            th -= step
            if abs(step) < 1e-15:
                break
        sc = math.sin(th) / theta_d
        rc = (xd * sc, yd * sc, math.cos(th))
    else:
        rc = (0.0, 0.0, 1.0)
    R = camera.R_map_cam.tolist()
    ray = np.array([R[i][0] * rc[0] + R[i][1] * rc[1] + R[i][2] * rc[2] for i in range(3)])
    ray /= math.sqrt(ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2])
    if z >= 0:
        return _straight(camera, ray, z)
    cx_, cy_, cz_ = camera.center.tolist()
    vx, vy, vz = ray.tolist()
    if vz >= 0:
        return np.full(3, np.nan)
    s = -cz_ / vz
    sx, sy = cx_ + s * vx, cy_ + s * vy
    # Snell at the flat surface (normal +z), as refraction.refract with eta = 1/n.
    eta = 1.0 / camera.n
    cos_i = -vz
    k = 1.0 - eta * eta * (1.0 - cos_i * cos_i)
    a = eta * cos_i - math.sqrt(k)
    wx, wy, wz = eta * vx, eta * vy, eta * vz + a
    t = z / wz
    return np.array([sx + t * wx, sy + t * wy, z])


def _straight(camera: RefractiveCamera, ray: FloatArray, z: float) -> FloatArray:
    """Straight ray from the camera centre to the plane at height ``z`` (in air)."""
    c = np.asarray(camera.center, dtype=np.float64)
    if abs(ray[2]) < 1e-15 or (z - c[2]) / ray[2] <= 0:
        return np.full(3, np.nan)
    return c + ((z - c[2]) / ray[2]) * ray
