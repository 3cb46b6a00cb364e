"""A camera in air above the water: intrinsics (:class:`Lens`) plus its pose in ``map``.

``project`` handles points on both sides of the surface (through refraction for z < 0);
``ray`` and ``point_at_height`` go the other way. This is the forward model shared by the
simulator's renderer and the localiser, so the two cannot disagree about the physics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from evls.geometry import rot_z
from evls.optics.lens import Lens
from evls.optics.refraction import N_WATER, surface_point, underwater_point_at_depth

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class RefractiveCamera:
    """Lens + pose. ``R_map_cam`` maps ``camera_optical`` vectors into ``map``.

    Attributes:
        lens: intrinsics.
        R_map_cam: 3×3 rotation, camera_optical → map.
        center: (3,) camera centre in ``map``, m (z > 0: above the surface).
        n: refractive index of the water.
    """

    lens: Lens
    R_map_cam: FloatArray
    center: FloatArray
    n: float = N_WATER

    def project(self, points_map: npt.ArrayLike) -> FloatArray:
        """Points in ``map`` (N, 3) → raw pixels (N, 2); underwater points through refraction."""
        P = np.atleast_2d(np.asarray(points_map, dtype=np.float64))
        target = P.copy()
        wet = P[:, 2] < 0
        if np.any(wet):
            target[wet] = surface_point(self.center, P[wet], self.n)
        d_cam = (target - self.center) @ self.R_map_cam  # rows: R^T (p - c)
        return self.lens.project(d_cam)

    def rays(self, px: npt.ArrayLike) -> FloatArray:
        """Raw pixels (N, 2) → unit ray directions in ``map`` (N, 3)."""
        return self.lens.unproject(px) @ self.R_map_cam.T

    def point_at_height(self, px: npt.ArrayLike, z: npt.ArrayLike) -> FloatArray:
        """Raw pixels (N, 2) → the points at height ``z`` (m, ``map``) that they see: through the
        refracting surface for z < 0, along the straight ray in air for z ≥ 0."""
        rays = self.rays(px)
        zt = np.broadcast_to(np.asarray(z, dtype=np.float64), rays.shape[:1])
        out = underwater_point_at_depth(self.center, rays, np.minimum(zt, 0.0), self.n)
        dry = zt >= 0
        if np.any(dry):
            with np.errstate(invalid="ignore", divide="ignore"):
                k = (zt[dry] - self.center[2]) / rays[dry, 2]
            out[dry] = self.center + k[:, None] * rays[dry]
        return out


def look_down_rotation(tilt_rad: float = 0.0, tilt_azimuth_rad: float = 0.0,
                       yaw_rad: float = 0.0) -> FloatArray:
    """``R_map_cam`` of a camera looking straight down, then tilted.

    Looking down, the image's x (right) is ``map`` +x and its y (down) is ``map`` −y, rotated by
    ``yaw_rad`` about the vertical. The optical axis is then tilted by ``tilt_rad`` away from the
    nadir towards the horizontal direction at azimuth ``tilt_azimuth_rad`` (from ``map`` +x).
    """
    base = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # columns: x, y, z
    R = rot_z(yaw_rad) @ base
    # Tilt: rotate about the horizontal axis perpendicular to the tilt azimuth.
    axis = np.array([np.sin(tilt_azimuth_rad), -np.cos(tilt_azimuth_rad), 0.0])
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    Rt = np.eye(3) + np.sin(tilt_rad) * K + (1 - np.cos(tilt_rad)) * (K @ K)
    return Rt @ R
