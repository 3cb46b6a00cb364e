"""Camera intrinsics: raw image pixels ⇄ unit rays in ``camera_optical`` (x right, y down, z fwd).

Two models, as in INTERFACES.md §3:

* ``fisheye`` — OpenCV's Kannala-Brandt model (``cv2.fisheye``):
  ``θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`` with θ the angle off the optical axis.
* ``pinhole`` — OpenCV's standard model with ``k1, k2, p1, p2, k3``.

The hot path undistorts *points*, never images. Rays are unit vectors: near the rim of a 170° lens
``tan θ`` reaches 11, so normalising to z = 1 would throw precision away. The fisheye maths is done
here in numpy (θ = atan2(r, z), so it is exact up to and beyond 90°) rather than through
``cv2.fisheye.undistortPoints``, which is known to misbehave near the rim (opencv#26174).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

LensModel = Literal["fisheye", "pinhole"]


class LensError(ValueError):
    """A lens file or lens parameters that cannot be used."""


@dataclass(frozen=True)
class Lens:
    """Intrinsics of one camera.

    Attributes:
        model: ``"fisheye"`` (Kannala-Brandt, 4 coefficients) or ``"pinhole"`` (5 coefficients).
        image_size: ``(width, height)`` of the raw image, px.
        K: 3×3 camera matrix, px.
        D: distortion coefficients (4 for fisheye, 5 for pinhole).
        rms_px: reprojection RMS of the calibration that produced this lens, px (0 if given).
    """

    model: LensModel
    image_size: tuple[int, int]
    K: FloatArray
    D: FloatArray
    rms_px: float = 0.0
    _kinv: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        D = np.asarray(self.D, dtype=np.float64).ravel()
        want = 4 if self.model == "fisheye" else 5
        if self.model not in ("fisheye", "pinhole"):
            raise LensError(f"lens model must be 'fisheye' or 'pinhole', not {self.model!r}")
        if D.size != want:
            raise LensError(f"{self.model} lens needs {want} distortion coefficients, got {D.size}")
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise LensError("lens K must have positive fx and fy")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))
        object.__setattr__(self, "_kinv", np.linalg.inv(K))

    # ------------------------------------------------------------------ projection
    def project(self, pts_cam: npt.ArrayLike) -> FloatArray:
        """Points (or directions) in ``camera_optical`` (N, 3) → raw image pixels (N, 2)."""
        p = np.atleast_2d(np.asarray(pts_cam, dtype=np.float64))
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        if self.model == "fisheye":
            r = np.hypot(x, y)
            theta = np.arctan2(r, z)
            k1, k2, k3, k4 = self.D
            t2 = theta * theta
            theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(r > 1e-15, theta_d / np.where(r > 1e-15, r, 1.0), 1.0 / z)
            xd, yd = x * scale, y * scale
        else:
            a, b = x / z, y / z
            k1, k2, p1, p2, k3 = self.D
            r2 = a * a + b * b
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = a * radial + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a)
            yd = b * radial + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b
        K = self.K
        u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
        return np.stack([u, v], axis=1)

    def unproject(self, px: npt.ArrayLike) -> FloatArray:
        """Raw image pixels (N, 2) → unit rays in ``camera_optical`` (N, 3)."""
        q = np.atleast_2d(np.asarray(px, dtype=np.float64))
        Ki = self._kinv
        xd = Ki[0, 0] * q[:, 0] + Ki[0, 1] * q[:, 1] + Ki[0, 2]
        yd = Ki[1, 1] * q[:, 1] + Ki[1, 2]
        if self.model == "fisheye":
            theta_d = np.hypot(xd, yd)
            theta = _solve_kb_theta(theta_d, self.D)
            with np.errstate(invalid="ignore", divide="ignore"):
                safe = np.where(theta_d > 1e-15, theta_d, 1.0)
                s = np.where(theta_d > 1e-15, np.sin(theta) / safe, 1.0)
            rays = np.stack([xd * s, yd * s, np.cos(theta)], axis=1)
        else:
            a, b = _undistort_pinhole(xd, yd, self.D)
            rays = np.stack([a, b, np.ones_like(a)], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    # ------------------------------------------------------------------ files
    def to_toml(self) -> str:
        """The lens as the ``lens.toml`` text of INTERFACES.md §3."""
        K = self.K
        rows = ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in K)
        return (
            f'model = "{self.model}"\n'
            f"image_size = [{self.image_size[0]}, {self.image_size[1]}]\n"
            f"K = [{rows}]\n"
            f"D = [{', '.join(repr(float(v)) for v in self.D)}]\n"
            f"rms_px = {float(self.rms_px)!r}\n"
        )

    def save(self, path: Path) -> None:
        """Write ``lens.toml``."""
        Path(path).write_text(self.to_toml())

    @classmethod
    def from_dict(cls, d: dict[str, object], source: str = "lens") -> Lens:
        """Build from the parsed TOML table, with one clear error per bad or missing key."""
        known = {"model", "image_size", "K", "D", "rms_px"}
        extra = sorted(set(d) - known)
        if extra:
            raise LensError(f"{source}: unknown key {extra[0]!r}")
        for key in ("model", "image_size", "K", "D"):
            if key not in d:
                raise LensError(f"{source}: missing key {key!r}")
        try:
            K = np.asarray(d["K"], dtype=np.float64)
            D = np.asarray(d["D"], dtype=np.float64)
            size = tuple(int(v) for v in d["image_size"])  # type: ignore[attr-defined]
        except (TypeError, ValueError) as exc:
            raise LensError(f"{source}: K, D and image_size must be numbers ({exc})") from None
        if K.shape != (3, 3):
            raise LensError(f"{source}: K must be 3×3, got shape {K.shape}")
        if len(size) != 2:
            raise LensError(f"{source}: image_size must be [width, height]")
        return cls(
            model=str(d["model"]),  # type: ignore[arg-type]
            image_size=(size[0], size[1]),
            K=K,
            D=D,
            rms_px=float(d.get("rms_px", 0.0)),  # type: ignore[arg-type]
        )

    @classmethod
    def load(cls, path: Path) -> Lens:
        """Read ``lens.toml``; raises :class:`LensError` naming the file and the problem."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise LensError(f"{path}: lens file not found") from None
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise LensError(f"{path}: cannot read lens file ({exc})") from None
        return cls.from_dict(data, source=str(path))


def _solve_kb_theta(theta_d: FloatArray, D: FloatArray) -> FloatArray:
    """Invert θd = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸) for θ by Newton's method (vectorised)."""
    k1, k2, k3, k4 = D
    theta = theta_d.copy()
    for _ in range(30):
        t2 = theta * theta
        f = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
        df = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
        step = f / df
        theta = theta - step
        if np.all(np.abs(step) < 1e-15):
            break
    return theta


def _undistort_pinhole(
    xd: FloatArray, yd: FloatArray, D: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Invert the pinhole distortion for normalised coordinates (Newton on the 2×2 Jacobian)."""
    k1, k2, p1, p2, k3 = D
    a, b = xd.copy(), yd.copy()
    for _ in range(50):
        r2 = a * a + b * b
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        fx = a * radial + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a) - xd
        fy = b * radial + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b - yd
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d(radial)/d(r2)
        j11 = radial + 2.0 * a * a * dradial + 2.0 * p1 * b + 6.0 * p2 * a
        j12 = 2.0 * a * b * dradial + 2.0 * p1 * a + 2.0 * p2 * b
        j21 = 2.0 * a * b * dradial + 2.0 * p1 * a + 2.0 * p2 * b
        j22 = radial + 2.0 * b * b * dradial + 6.0 * p1 * b + 2.0 * p2 * a
        det = j11 * j22 - j12 * j21
        da = (j22 * fx - j12 * fy) / det
        db = (-j21 * fx + j11 * fy) / det
        a, b = a - da, b - db
        if np.all(np.abs(da) + np.abs(db) < 1e-15):
            break
    return a, b
