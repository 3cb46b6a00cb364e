"""Lens calibration from chessboard images → :class:`~evls.optics.lens.Lens` (``lens.toml``).

The pipeline is OpenCV's own sample (``samples/cpp/calibration.cpp``), so that its published result
for its own chessboard set (``left01..left14.jpg``, ``left_intrinsics.yml``) is reproduced:

1. Each image is read as grey. It is rejected if it cannot be read, if its size differs from the
   first readable image, or if the board is not found.
2. Corners: ``cv2.findChessboardCorners`` (adaptive threshold, normalised image, fast check), then
   ``cv2.cornerSubPix`` with an 11 px half-window, as the sample does. If that finds no board,
   ``cv2.findChessboardCornersSB`` (sub-pixel by itself) is tried before the image is rejected.
3. ``pinhole``: ``cv2.calibrateCamera`` (k1, k2, p1, p2, k3), optionally with
   ``CALIB_FIX_ASPECT_RATIO`` (the sample's ``flags = 2``). ``fisheye``: ``cv2.fisheye.calibrate``
   with ``CALIB_RECOMPUTE_EXTRINSIC | CALIB_FIX_SKEW | CALIB_CHECK_COND``. When OpenCV names a view
   it cannot use (ill-conditioned or degenerate), that view is dropped and the solve repeated; the
   view is then reported as rejected, with the reason.
4. Every used view's residual is the RMS of its reprojection errors, px. The lens's ``rms_px`` is
   the RMS over all used corners, the same definition as OpenCV's returned RMS.

Units: board squares in metres, everything in the image in pixels.
"""

from __future__ import annotations

import glob
import logging
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from evls.optics.lens import Lens, LensModel

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: Reasons an image is not used (the strings are part of the report).
REASON_UNREADABLE = "unreadable image"
REASON_SIZE = "size differs from the first image"
REASON_NOT_FOUND = "chessboard not found"
REASON_ILL_CONDITIONED = "ill-conditioned view, dropped by the fisheye solve (CALIB_CHECK_COND)"
REASON_DEGENERATE = "degenerate view, dropped by the fisheye solve (no initial pose)"

#: Half-size of the ``cornerSubPix`` search window used by OpenCV's calibration sample, px.
DEFAULT_SUBPIX_WINDOW = 11

#: At least this many usable views are needed.
MIN_VIEWS = 3

#: Image files picked up when a folder is given.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")

DEFAULT_FISHEYE_FLAGS = (
    cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    | cv2.fisheye.CALIB_CHECK_COND
)

_CLASSIC_FLAGS = (
    cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
)
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-4)
_SOLVE_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-10)
_VIEW_INDEX = re.compile(r"input array (\d+)")


class CalibrationError(ValueError):
    """Calibration cannot be done with what was given (too few views, bad board, ...)."""


@dataclass(frozen=True)
class ImageReport:
    """What happened to one input image.

    Attributes:
        path: the image file.
        used: whether its corners went into the final solve.
        reason: why it was rejected (one of the ``REASON_*`` strings), ``None`` if used.
        residual_px: RMS reprojection error of its corners under the final lens, px (used only).
        detector: ``"classic"`` (findChessboardCorners + cornerSubPix) or ``"sb"``
            (findChessboardCornersSB) if a board was found, else ``None``.
    """

    path: Path
    used: bool
    reason: str | None = None
    residual_px: float | None = None
    detector: str | None = None


@dataclass(frozen=True)
class CalibrationResult:
    """A calibrated lens and the per-image account of how it was obtained.

    Attributes:
        lens: the calibrated lens, ``rms_px`` set to the RMS over all used corners, px.
        images: one report per input image, in input order.
        flags: the OpenCV calibration flags actually used.
    """

    lens: Lens
    images: tuple[ImageReport, ...]
    flags: int

    @property
    def used(self) -> list[Path]:
        """Images whose corners went into the solve."""
        return [r.path for r in self.images if r.used]

    @property
    def rejected(self) -> list[tuple[Path, str]]:
        """Images not used, each with the reason."""
        return [(r.path, r.reason or "") for r in self.images if not r.used]

    @property
    def residuals_px(self) -> dict[Path, float]:
        """RMS reprojection error of each used image, px."""
        return {r.path: float(r.residual_px or 0.0) for r in self.images if r.used}


@dataclass(frozen=True)
class PointsCalibration:
    """Result of :func:`calibrate_from_points`.

    Attributes:
        lens: the calibrated lens (``rms_px`` set), px.
        residuals_px: RMS reprojection error of each kept view, px, keyed by input view index.
        dropped: views the fisheye solve refused, ``{input index: reason}``.
        flags: the OpenCV flags used.
    """

    lens: Lens
    residuals_px: dict[int, float]
    dropped: dict[int, str]
    flags: int


# ----------------------------------------------------------------------------- helpers


def parse_board(text: str) -> tuple[int, int]:
    """Parse a board spec ``COLSxROWS`` (inner corners), e.g. ``"9x6"`` → ``(9, 6)``.

    Raises:
        CalibrationError: not two integers ≥ 2 separated by ``x``.
    """
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not m:
        raise CalibrationError(
            f"board must be COLSxROWS inner corners, e.g. 9x6, not {text!r}")
    cols, rows = int(m.group(1)), int(m.group(2))
    if cols < 2 or rows < 2:
        raise CalibrationError(f"board {text!r} needs at least 2x2 inner corners")
    return cols, rows


def expand_images(specs: Sequence[str]) -> list[Path]:
    """Turn command-line image arguments into files: a file, a folder (its images) or a glob.

    Raises:
        CalibrationError: a plain path that does not exist.
    """
    out: list[Path] = []
    for spec in specs:
        p = Path(spec)
        if p.is_dir():
            out.extend(sorted(q for q in p.iterdir()
                              if q.is_file() and q.suffix.lower() in IMAGE_SUFFIXES))
        elif p.exists():
            out.append(p)
        elif glob.has_magic(spec):
            out.extend(Path(q) for q in sorted(glob.glob(spec)) if Path(q).is_file())
        else:
            raise CalibrationError(f"{spec}: image not found")
    return out


def board_points(board: tuple[int, int], square_m: float) -> npt.NDArray[np.float32]:
    """Inner-corner positions on the board plane, (cols·rows, 3), m, row by row (z = 0)."""
    cols, rows = board
    obj = np.zeros((cols * rows, 3), np.float32)
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * np.float32(square_m)
    return obj


def _read_grey(path: Path) -> npt.NDArray[np.uint8] | None:
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    try:
        img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    except cv2.error:
        return None
    return img


def _min_spacing(corners: npt.NDArray[np.float32], board: tuple[int, int]) -> float:
    grid = corners.reshape(board[1], board[0], 2)
    dx = np.linalg.norm(np.diff(grid, axis=1), axis=2).min()
    dy = np.linalg.norm(np.diff(grid, axis=0), axis=2).min()
    return float(min(dx, dy))


def find_board(
    grey: npt.NDArray[np.uint8],
    board: tuple[int, int],
    subpix_window: int | Literal["auto"] = DEFAULT_SUBPIX_WINDOW,
) -> tuple[npt.NDArray[np.float32] | None, str | None]:
    """Find the chessboard's inner corners in one grey image.

    Args:
        grey: the image, 8-bit single channel.
        board: inner corners ``(cols, rows)``.
        subpix_window: ``cornerSubPix`` half-window, px (11 in OpenCV's sample), or ``"auto"``
            for a third of the smallest corner spacing (at most 11), which keeps the window off the
            neighbouring corners on small or foreshortened boards.

    Returns:
        ``(corners (N, 1, 2) float32 px, detector)``, or ``(None, None)`` if not found.
    """
    ok, corners = cv2.findChessboardCorners(grey, board, flags=_CLASSIC_FLAGS)
    if ok:
        corners = np.ascontiguousarray(corners, np.float32).reshape(-1, 1, 2)
        if subpix_window == "auto":
            half = int(min(DEFAULT_SUBPIX_WINDOW, max(2, round(_min_spacing(corners, board) / 3))))
        else:
            half = int(subpix_window)
        corners = cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), _SUBPIX_CRITERIA)
        return np.asarray(corners, np.float32).reshape(-1, 1, 2), "classic"
    ok, corners = cv2.findChessboardCornersSB(grey, board, flags=cv2.CALIB_CB_ACCURACY)
    if ok:
        return np.asarray(corners, np.float32).reshape(-1, 1, 2), "sb"
    return None, None


# ----------------------------------------------------------------------------- solving


def calibrate_from_points(
    object_points: Sequence[npt.ArrayLike],
    image_points: Sequence[npt.ArrayLike],
    image_size: tuple[int, int],
    model: LensModel,
    *,
    fix_aspect: bool = False,
    extra_flags: int = 0,
    fisheye_flags: int = DEFAULT_FISHEYE_FLAGS,
) -> PointsCalibration:
    """Calibrate from corner correspondences (one entry per view).

    Args:
        object_points: per view, (N, 3) board points, m.
        image_points: per view, (N, 2) image points, px.
        image_size: ``(width, height)``, px.
        model: ``"fisheye"`` or ``"pinhole"``.
        fix_aspect: pinhole only: keep fx/fy = 1 (``CALIB_FIX_ASPECT_RATIO``).
        extra_flags: further OpenCV flags OR-ed in (``cv2.CALIB_*`` or ``cv2.fisheye.CALIB_*``).
        fisheye_flags: the fisheye base flags (default RECOMPUTE_EXTRINSIC | FIX_SKEW | CHECK_COND).

    Returns:
        The lens, per-view residuals (px) and the views the fisheye solve dropped.

    Raises:
        CalibrationError: fewer than :data:`MIN_VIEWS` usable views, or OpenCV fails.
    """
    if model not in ("fisheye", "pinhole"):
        raise CalibrationError(f"lens model must be 'fisheye' or 'pinhole', not {model!r}")
    if fix_aspect and model != "pinhole":
        raise CalibrationError("fix-aspect applies to the pinhole model only")
    if len(object_points) != len(image_points):
        raise CalibrationError("object_points and image_points differ in length")
    obj = [np.asarray(o, np.float64).reshape(-1, 1, 3) for o in object_points]
    img = [np.asarray(i, np.float64).reshape(-1, 1, 2) for i in image_points]
    size = (int(image_size[0]), int(image_size[1]))
    keep = list(range(len(obj)))
    dropped: dict[int, str] = {}
    _need_views(len(keep))

    if model == "pinhole":
        flags = (cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect else 0) | extra_flags
        try:
            _, K, D, rvecs, tvecs = cv2.calibrateCamera(
                [o.astype(np.float32) for o in obj], [i.astype(np.float32) for i in img],
                size, np.eye(3), np.zeros(5), flags=flags, criteria=_SOLVE_CRITERIA)
        except cv2.error as exc:
            raise CalibrationError(f"pinhole calibration failed: {_cv_message(exc)}") from None
        D = np.asarray(D, np.float64).ravel()[:5]
    else:
        flags = fisheye_flags | extra_flags
        while True:
            try:
                _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
                    [obj[k] for k in keep], [img[k] for k in keep], size, np.eye(3),
                    np.zeros(4), flags=flags, criteria=_SOLVE_CRITERIA)
                break
            except cv2.error as exc:
                msg = _cv_message(exc)
                m = _VIEW_INDEX.search(msg)
                if not m or int(m.group(1)) >= len(keep):
                    raise CalibrationError(f"fisheye calibration failed: {msg}") from None
                bad = keep.pop(int(m.group(1)))
                reason = REASON_ILL_CONDITIONED if "ill-conditioned" in msg.lower() \
                    else REASON_DEGENERATE
                dropped[bad] = reason
                logger.info("fisheye calibration: dropping view %d (%s); retrying", bad, msg)
                _need_views(len(keep), f" after dropping {len(dropped)} bad view(s)")
        D = np.asarray(D, np.float64).ravel()

    K = np.asarray(K, np.float64)
    residuals: dict[int, float] = {}
    sq_sum, n_pts = 0.0, 0
    for j, k in enumerate(keep):
        if model == "pinhole":
            proj, _ = cv2.projectPoints(obj[k], rvecs[j], tvecs[j], K, D)
        else:
            proj, _ = cv2.fisheye.projectPoints(obj[k], rvecs[j], tvecs[j], K, D)
        err2 = np.sum((proj.reshape(-1, 2) - img[k].reshape(-1, 2)) ** 2, axis=1)
        residuals[k] = math.sqrt(float(err2.mean()))
        sq_sum += float(err2.sum())
        n_pts += err2.size
    rms = math.sqrt(sq_sum / n_pts)
    lens = Lens(model=model, image_size=size, K=K, D=D, rms_px=rms)
    return PointsCalibration(lens=lens, residuals_px=residuals, dropped=dropped, flags=flags)


def calibrate_lens(
    images: Sequence[Path],
    board: tuple[int, int],
    square_m: float,
    model: LensModel = "fisheye",
    *,
    fix_aspect: bool = False,
    subpix_window: int | Literal["auto"] = DEFAULT_SUBPIX_WINDOW,
    extra_flags: int = 0,
    fisheye_flags: int = DEFAULT_FISHEYE_FLAGS,
) -> CalibrationResult:
    """Calibrate a lens from chessboard images.

    Args:
        images: image files, all the same size.
        board: inner corners ``(cols, rows)``, e.g. ``(9, 6)``.
        square_m: side of one board square, m (sets the extrinsics' scale only; K and D do not
            depend on it).
        model: ``"fisheye"`` (Kannala-Brandt, 4 coefficients) or ``"pinhole"`` (k1, k2, p1, p2, k3).
        fix_aspect: pinhole only: keep fx = fy (``CALIB_FIX_ASPECT_RATIO``, OpenCV's sample
            ``flags = 2``).
        subpix_window: ``cornerSubPix`` half-window, px, or ``"auto"`` (see :func:`find_board`).
        extra_flags: further OpenCV calibration flags OR-ed in.
        fisheye_flags: the fisheye base flags (default RECOMPUTE_EXTRINSIC | FIX_SKEW | CHECK_COND).

    Returns:
        The lens (``rms_px`` set, px) and one report per image: used with its residual RMS (px), or
        rejected with the reason.

    Raises:
        CalibrationError: bad board or square, no images, or fewer than 3 usable images.
    """
    if len(board) != 2 or min(board) < 2:
        raise CalibrationError(f"board needs at least 2x2 inner corners, got {board}")
    if not (square_m > 0 and math.isfinite(square_m)):
        raise CalibrationError(f"square size must be > 0 m, not {square_m}")
    if fix_aspect and model != "pinhole":
        raise CalibrationError("fix-aspect applies to the pinhole model only")
    paths = [Path(p) for p in images]
    if not paths:
        raise CalibrationError("no images given")
    board = (int(board[0]), int(board[1]))
    obj = board_points(board, square_m)

    reports: list[ImageReport] = []
    found: list[tuple[int, npt.NDArray[np.float32], str]] = []  # (report index, corners, detector)
    size: tuple[int, int] | None = None
    for path in paths:
        grey = _read_grey(path)
        if grey is None:
            reports.append(ImageReport(path, False, REASON_UNREADABLE))
            continue
        this = (int(grey.shape[1]), int(grey.shape[0]))
        if size is None:
            size = this
        elif this != size:
            reports.append(ImageReport(path, False, REASON_SIZE))
            continue
        corners, detector = find_board(grey, board, subpix_window)
        if corners is None or detector is None:
            reports.append(ImageReport(path, False, REASON_NOT_FOUND))
            continue
        found.append((len(reports), corners, detector))
        reports.append(ImageReport(path, True, detector=detector))  # residual filled in below

    if len(found) < MIN_VIEWS:
        raise CalibrationError(
            f"only {len(found)} of {len(paths)} images have a usable {board[0]}x{board[1]} "
            f"chessboard; at least {MIN_VIEWS} are needed")
    assert size is not None
    sol = calibrate_from_points([obj] * len(found), [c for _, c, _ in found], size, model,
                                fix_aspect=fix_aspect, extra_flags=extra_flags,
                                fisheye_flags=fisheye_flags)
    for j, (ri, _, detector) in enumerate(found):
        path = reports[ri].path
        if j in sol.dropped:
            reports[ri] = ImageReport(path, False, sol.dropped[j], detector=detector)
        else:
            reports[ri] = ImageReport(path, True, residual_px=sol.residuals_px[j],
                                      detector=detector)
    return CalibrationResult(lens=sol.lens, images=tuple(reports), flags=sol.flags)


def describe(result: CalibrationResult) -> list[str]:
    """Human-readable summary: one line per image, then RMS, K and D (px; D unitless)."""
    width = max(len(str(r.path)) for r in result.images)
    lines = []
    for r in result.images:
        if r.used:
            lines.append(f"  used      {r.path!s:<{width}}  residual {r.residual_px:.3f} px")
        else:
            lines.append(f"  rejected  {r.path!s:<{width}}  {r.reason}")
    lens = result.lens
    K = lens.K
    names = ("k1", "k2", "k3", "k4") if lens.model == "fisheye" else ("k1", "k2", "p1", "p2", "k3")
    lines.append(f"{lens.model} lens from {len(result.used)} of {len(result.images)} images, "
                 f"{lens.image_size[0]}x{lens.image_size[1]} px: RMS {lens.rms_px:.4f} px")
    lines.append(f"K: fx {K[0, 0]:.3f}  fy {K[1, 1]:.3f}  cx {K[0, 2]:.3f}  cy {K[1, 2]:.3f} px")
    lines.append("D: " + "  ".join(f"{n} {v:.6g}" for n, v in zip(names, lens.D, strict=True)))
    return lines


def _need_views(n: int, why: str = "") -> None:
    if n < MIN_VIEWS:
        raise CalibrationError(f"only {n} usable views{why}; at least {MIN_VIEWS} are needed")


def _cv_message(exc: cv2.error) -> str:
    text = str(exc).strip()
    m = re.search(r"error: \(-?\d+:[^)]*\)\s*(.*)", text, re.S)
    return " ".join((m.group(1) if m else text).split())
