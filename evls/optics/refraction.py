"""Snell refraction at the flat water surface ``z = 0`` of the ``map`` frame, both ways.

The camera is in air above the surface (z > 0), the vehicle in water below it (z < 0). A ray
from the camera meets the surface at S and bends towards the normal; an underwater point P is
therefore seen along the camera→S line, where S solves Snell's law
``sin θ_air = n · sin θ_water``. S lies in the vertical plane through the camera centre and P, so
the forward solve is a 1-D root find on the horizontal distance of S from the camera (monotone,
bracketed; Newton with a bisection safeguard converges in a handful of steps).

Units: metres; ``n`` is the refractive index of water relative to air (1.333 fresh water).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

N_WATER = 1.333
"""Refractive index of fresh water at visible wavelengths (sea water: 1.343)."""

_UP = np.array([0.0, 0.0, 1.0])


def refract(d: FloatArray, normal: FloatArray, eta: float) -> FloatArray:
    """Refract unit directions through a surface (vectorised Snell's law).

    Args:
        d: (N, 3) unit directions of the incoming rays.
        normal: (3,) or (N, 3) unit surface normals, on the side the rays come from
            (``dot(d, normal) < 0``).
        eta: ratio n_from / n_to (air→water: ``1 / n``).

    Returns:
        (N, 3) unit directions of the transmitted rays; NaN where total internal reflection.
    """
    d = np.atleast_2d(d)
    nrm = np.broadcast_to(normal, d.shape)
    cos_i = -np.einsum("ij,ij->i", d, nrm)
    k = 1.0 - eta * eta * (1.0 - cos_i * cos_i)
    with np.errstate(invalid="ignore"):
        t = eta * d + (eta * cos_i - np.sqrt(k))[:, None] * nrm
    t[k < 0] = np.nan
    return t


def refract_into_water(d: FloatArray, n: float = N_WATER) -> FloatArray:
    """Air→water directions (N, 3) through the flat surface (normal +z) → water directions."""
    return refract(d, _UP, 1.0 / n)


def surface_point(camera: npt.ArrayLike, points: npt.ArrayLike, n: float = N_WATER) -> FloatArray:
    """Where the light from underwater ``points`` crosses the surface on its way to ``camera``.

    Args:
        camera: (3,) camera centre in ``map``, z > 0 (in air).
        points: (N, 3) points in ``map`` with z < 0 (in water).
        n: refractive index of the water.

    Returns:
        (N, 3) surface points S (z = 0) such that camera→S→P obeys Snell's law to ~1e-12 m.
    """
    C = np.asarray(camera, dtype=np.float64)
    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    h = C[2]
    d = -P[:, 2]
    dxy = P[:, :2] - C[:2]
    D = np.hypot(dxy[:, 0], dxy[:, 1])
    r = _solve_surface_radius(h, d, D, n)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(D[:, None] > 0, dxy / np.where(D > 0, D, 1.0)[:, None], 0.0)
    S = np.empty_like(P)
    S[:, :2] = C[:2] + u * r[:, None]
    S[:, 2] = 0.0
    return S


def _solve_surface_radius(h: float, d: FloatArray, D: FloatArray, n: float) -> FloatArray:
    """Solve ``r/√(r²+h²) = n (D−r)/√((D−r)²+d²)`` for r ∈ [0, D] (vectorised).

    ``f(r) = sin θa − n sin θw`` rises monotonically from −n·D/√(D²+d²) at r = 0 to
    D/√(D²+h²) at r = D, so the root is unique and bracketed.
    """
    lo = np.zeros_like(D)
    hi = D.copy()
    r = D * h / (h + d)  # where the straight line would cross: always inside the bracket
    for _ in range(60):
        a = np.hypot(r, h)
        w = np.hypot(D - r, d)
        f = r / a - n * (D - r) / w
        df = h * h / a**3 + n * d * d / w**3
        lo = np.where(f < 0, r, lo)
        hi = np.where(f >= 0, r, hi)
        step = f / df
        r_new = r - step
        # Newton when it stays in the bracket, bisection otherwise. A converged step may land
        # on a bracket end exactly: that is not a reason to bisect.
        done = np.abs(step) < 1e-13
        bad = ((r_new < lo) | (r_new > hi)) & ~done
        r_new = np.where(bad, 0.5 * (lo + hi), r_new)
        r = r_new
        if np.all(done):
            break
    return r


def underwater_point_at_depth(
    camera: npt.ArrayLike, rays: npt.ArrayLike, z: npt.ArrayLike, n: float = N_WATER
) -> FloatArray:
    """Cast rays from the camera through the surface to the plane ``z`` (< 0) in the water.

    Args:
        camera: (3,) camera centre in ``map`` (z > 0).
        rays: (N, 3) unit ray directions in ``map`` (pointing down, z < 0).
        z: target height(s) in ``map``, scalar or (N,), ≤ 0.
        n: refractive index of the water.

    Returns:
        (N, 3) points in ``map``; NaN for rays that do not reach the surface.
    """
    C = np.asarray(camera, dtype=np.float64)
    v = np.atleast_2d(np.asarray(rays, dtype=np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(v[:, 2] < 0, -C[2] / v[:, 2], np.nan)
    S = C + s[:, None] * v
    w = refract_into_water(v, n)
    zt = np.broadcast_to(np.asarray(z, dtype=np.float64), s.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = zt / w[:, 2]
    return S + k[:, None] * w
