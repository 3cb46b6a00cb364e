"""The source paper's "perspective cube" (Nancekievill et al. 2019, §3.2), as the baseline.

How I read the paper:

1. The raw fish-eye image is first passed "through a calibration matrix to remove the lens
   induced distortions" (§3, Fig. 5): everything after works on an **undistorted pinhole
   image**. Here the markers' and LEDs' raw pixels are undistorted with the lens to normalised
   pinhole coordinates (x/z, y/z). The choice of the new camera matrix does not matter: it is
   an affine map of the undistorted image, linear interpolation commutes with affine maps and
   the homography absorbs it, so normalised coordinates give the same world positions.
2. The operator clicks the four surface markers Pp_1..4 and the four markers Pp'_1..4 at depth
   D directly below them. The pairs span the vertical edges of the "perspective cube".
3. For a robot at depth d (from its pressure sensor) the corners Dp_n of its horizontal plane
   are estimated **linearly** along each edge: ``Dp_n = Pp_n + (d / D)(Pp'_n − Pp_n)``
   ("currently achieved using a linear function"); below D this extrapolates.
4. A perspective transform (homography) from Dp_1..4 to the square's known world corners
   (side lengths a, b) is applied to the robot's pixel to give its world (X, Y).
5. Refraction is not modelled: "the multimedia effects of light passing between air and water
   have not been taken into account" — the markers are meant to absorb them.

The paper maps the mid-point of the two LED centroids and takes yaw from their image
direction. Here each LED is mapped at its own depth and the pose is composed exactly as in
:mod:`evls.optics.led_pose` (offsets, roll and pitch, yaw from the two strips), so that a
comparison of the two localisers measures the pixel → map model alone.

Frames and units: ``map`` (z up, z = 0 at the surface), metres, radians; depth positive down.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from evls.optics.led_pose import (
    DEPTH_SENSOR,
    LED_GREEN,
    LED_RED,
    Pose,
    Vec3,
    compose_pose_one,
    led_height_one,
)
from evls.optics.lens import Lens
from evls.optics.markers import MarkerSpec

FloatArray = npt.NDArray[np.float64]

TOP_NAMES = ("P1", "P2", "P3", "P4")
"""The surface markers, in the order of the square's corners."""


class CubeError(ValueError):
    """The markers do not make a perspective cube (missing names or pixels, degenerate)."""


class CubeLocalizer:
    """The paper's pixel → world mapping, from the eight clicked markers.

    Args:
        lens: intrinsics used to undistort raw pixels to a pinhole image.
        markers: P1..P4 and P1'..P4' with raw pixels (px); their ``world`` x, y give the
            square's corners (the surface markers' x, y are used).
        D_m: depth of the lower square below the surface, m (> 0).

    Raises:
        CubeError: a marker is missing or has no pixel, or ``D_m`` is not positive.
    """

    def __init__(self, lens: Lens, markers: Sequence[MarkerSpec], D_m: float) -> None:
        if not D_m > 0:
            raise CubeError(f"D must be positive, got {D_m}")
        by_name = {m.name: m for m in markers}
        top_px, bot_px, xy = [], [], []
        for name in TOP_NAMES:
            for nm in (name, name + "'"):
                if nm not in by_name or by_name[nm].pixel is None:
                    raise CubeError(f"marker {nm} is missing or has no pixel")
            top_px.append(by_name[name].pixel)
            bot_px.append(by_name[name + "'"].pixel)
            xy.append(by_name[name].world[:2])
        self.lens = lens
        self.D_m = float(D_m)
        self.top = self.undistort(np.array(top_px, dtype=np.float64))
        """(4, 2) surface markers in normalised pinhole coordinates."""
        self.bottom = self.undistort(np.array(bot_px, dtype=np.float64))
        """(4, 2) depth-D markers in normalised pinhole coordinates."""
        self.world_xy = np.array(xy, dtype=np.float64)
        """(4, 2) the square's corners in ``map``, m."""

    def undistort(self, px: npt.ArrayLike) -> FloatArray:
        """Raw pixels (N, 2) → undistorted normalised pinhole coordinates (N, 2)."""
        rays = self.lens.unproject(px)
        return rays[:, :2] / rays[:, 2:3]

    def corners_at(self, depth_m: npt.ArrayLike) -> FloatArray:
        """The interpolated plane corners Dp_1..4 at depth(s) d (m, positive down).

        Returns:
            (N, 4, 2) normalised pinhole coordinates.
        """
        t = np.atleast_1d(np.asarray(depth_m, dtype=np.float64)) / self.D_m
        return self.top[None] + t[:, None, None] * (self.bottom - self.top)[None]

    def locate(self, px: npt.ArrayLike, depth_m: npt.ArrayLike) -> FloatArray:
        """Raw pixels of points at known depths → their world (x, y) by the cube method.

        Args:
            px: (N, 2) raw pixels, px.
            depth_m: (N,) or scalar depths of the points, positive down, m.

        Returns:
            (N, 2) map x, y, m.
        """
        q = self.undistort(px)
        d = np.broadcast_to(np.asarray(depth_m, dtype=np.float64), (q.shape[0],))
        H = _homographies(self.corners_at(d), self.world_xy)
        h = np.einsum("nij,nj->ni", H, np.c_[q, np.ones(len(q))])
        return h[:, :2] / h[:, 2:3]

    def solve_pose(
        self,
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
        """The vehicle's pose from the two strips, each located at its own depth by the cube.

        Arguments as :func:`evls.optics.led_pose.solve_pose` (minus the camera).

        Returns:
            A :class:`~evls.optics.led_pose.Pose` (m, rad).
        """
        d_r = -led_height_one(depth_m, roll, pitch, led_red, depth_sensor)
        d_g = -led_height_one(depth_m, roll, pitch, led_green, depth_sensor)
        xy = self.locate(np.array([red_px, green_px], dtype=np.float64).reshape(2, 2),
                         np.array([d_r, d_g]))
        return compose_pose_one(xy[0], xy[1], depth_m, roll, pitch, led_red, led_green,
                                depth_sensor, yaw_hint)


def _homographies(src: FloatArray, dst: FloatArray) -> FloatArray:
    """Exact 4-point homographies (h33 = 1), batched, in float64.

    ``cv2.getPerspectiveTransform`` would do, but it works in float32 on the inputs; the
    normalised coordinates here are O(1), so that would cost ~1e-7 of the square (0.2 µm),
    harmless, yet a float64 8×8 solve is as short and keeps the baseline's error all model.

    Args:
        src: (N, 4, 2) source points.
        dst: (4, 2) destination points (shared).

    Returns:
        (N, 3, 3) matrices H with ``dst ~ H @ [src, 1]``.
    """
    N = src.shape[0]
    A = np.zeros((N, 8, 8))
    b = np.zeros((N, 8))
    x, y = src[..., 0], src[..., 1]
    X, Y = dst[:, 0][None], dst[:, 1][None]
    A[:, 0::2, 0] = x
    A[:, 0::2, 1] = y
    A[:, 0::2, 2] = 1.0
    A[:, 0::2, 6] = -x * X
    A[:, 0::2, 7] = -y * X
    A[:, 1::2, 3] = x
    A[:, 1::2, 4] = y
    A[:, 1::2, 5] = 1.0
    A[:, 1::2, 6] = -x * Y
    A[:, 1::2, 7] = -y * Y
    b[:, 0::2] = X
    b[:, 1::2] = Y
    try:
        h = np.linalg.solve(A, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        raise CubeError("the interpolated corners are degenerate (three in a line)") from None
    return np.concatenate([h, np.ones((N, 1))], axis=1).reshape(N, 3, 3)
