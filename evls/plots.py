"""Small figures drawn with OpenCV (no plotting library needed at run time).

Used by ``evls evaluate`` (error over time, error over the tank plan) and the debris report
(heightmap with a scale bar). Images are BGR uint8, white background.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

Image = npt.NDArray[np.uint8]
FONT = cv2.FONT_HERSHEY_SIMPLEX
INK = (40, 40, 40)
GRID = (225, 225, 225)


def _nice_ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    start = math.ceil(lo / step) * step
    return [start + k * step for k in range(int((hi - start) / step) + 1)]


def _fmt(v: float) -> str:
    return f"{v:.0f}" if abs(v) >= 10 or v == int(v) else f"{v:.2g}"


class Axes:
    """A rectangle of an image with data coordinates, ticks and labels."""

    def __init__(self, img: Image, box: tuple[int, int, int, int], xlim: tuple[float, float],
                 ylim: tuple[float, float], title: str = "", xlabel: str = "", ylabel: str = "",
                 equal: bool = False) -> None:
        self.img = img
        x0, y0, x1, y1 = box
        if equal:  # same metres per pixel on both axes (plans of the tank)
            sx = (x1 - x0) / (xlim[1] - xlim[0])
            sy = (y1 - y0) / (ylim[1] - ylim[0])
            s = min(sx, sy)
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            w, h = s * (xlim[1] - xlim[0]), s * (ylim[1] - ylim[0])
            x0, x1, y0, y1 = int(cx - w / 2), int(cx + w / 2), int(cy - h / 2), int(cy + h / 2)
        self.box = (x0, y0, x1, y1)
        self.xlim, self.ylim = xlim, ylim
        for v in _nice_ticks(*xlim):
            px = int(self.px(v, ylim[0])[0])
            cv2.line(img, (px, y0), (px, y1), GRID, 1)
            cv2.putText(img, _fmt(v), (px - 10, y1 + 18), FONT, 0.4, INK, 1, cv2.LINE_AA)
        for v in _nice_ticks(*ylim):
            py = int(self.px(xlim[0], v)[1])
            cv2.line(img, (x0, py), (x1, py), GRID, 1)
            cv2.putText(img, _fmt(v), (x0 - 42, py + 4), FONT, 0.4, INK, 1, cv2.LINE_AA)
        cv2.rectangle(img, (x0, y0), (x1, y1), INK, 1)
        cv2.putText(img, title, (x0, y0 - 10), FONT, 0.55, INK, 1, cv2.LINE_AA)
        cv2.putText(img, xlabel, ((x0 + x1) // 2 - 4 * len(xlabel), y1 + 38), FONT, 0.45, INK, 1,
                    cv2.LINE_AA)
        if ylabel:  # above the axis, right of the title's start would collide: put it left
            cv2.putText(img, ylabel, (max(x0 - 45, 0), y0 - 28), FONT, 0.45, INK, 1, cv2.LINE_AA)

    def px(self, x: float | npt.NDArray[np.float64], y: float | npt.NDArray[np.float64]
           ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Data → pixel coordinates."""
        x0, y0, x1, y1 = self.box
        u = x0 + (np.asarray(x, dtype=float) - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * (
            x1 - x0)
        v = y1 - (np.asarray(y, dtype=float) - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) * (
            y1 - y0)
        return u, v

    def line(self, x: Sequence[float] | npt.NDArray[np.float64],
             y: Sequence[float] | npt.NDArray[np.float64], color: tuple[int, int, int],
             thickness: int = 1) -> None:
        """A polyline; NaNs break it."""
        u, v = self.px(np.asarray(x, float), np.clip(np.asarray(y, float), *self.ylim))
        ok = np.isfinite(u) & np.isfinite(v)
        pts: list[tuple[int, int]] = []
        for a, b, good in zip(u, v, ok, strict=True):
            if good:
                pts.append((int(a), int(b)))
            elif len(pts) > 1:
                cv2.polylines(self.img, [np.array(pts, np.int32)], False, color, thickness,
                              cv2.LINE_AA)
                pts = []
            else:
                pts = []
        if len(pts) > 1:
            cv2.polylines(self.img, [np.array(pts, np.int32)], False, color, thickness,
                          cv2.LINE_AA)

    def scatter(self, x: npt.NDArray[np.float64], y: npt.NDArray[np.float64],
                colors: npt.NDArray[np.uint8], radius: int = 2) -> None:
        """Points coloured individually ((N, 3) BGR)."""
        u, v = self.px(x, y)
        for a, b, c in zip(u, v, colors, strict=True):
            if math.isfinite(a) and math.isfinite(b):
                cv2.circle(self.img, (int(a), int(b)), radius, tuple(int(k) for k in c), -1,
                           cv2.LINE_AA)

    def circle(self, cx: float, cy: float, r: float, color: tuple[int, int, int]) -> None:
        """A circle of data radius r (equal axes)."""
        u, v = self.px(cx, cy)
        ru = abs(self.px(cx + r, cy)[0] - u)
        cv2.circle(self.img, (int(u), int(v)), int(ru), color, 1, cv2.LINE_AA)

    def legend(self, items: Sequence[tuple[str, tuple[int, int, int]]]) -> None:
        """Labels with colour swatches, top right inside the axes."""
        _, y0, x1, _ = self.box
        for k, (label, color) in enumerate(items):
            y = y0 + 18 + 18 * k
            cv2.line(self.img, (x1 - 150, y - 4), (x1 - 130, y - 4), color, 2)
            cv2.putText(self.img, label, (x1 - 125, y), FONT, 0.4, INK, 1, cv2.LINE_AA)


def canvas(width: int, height: int) -> Image:
    """A white image."""
    return np.full((height, width, 3), 255, np.uint8)


def colormap(values: npt.NDArray[np.float64], lo: float, hi: float,
             cmap: int = cv2.COLORMAP_VIRIDIS) -> npt.NDArray[np.uint8]:
    """Values → (N, 3) BGR colours."""
    u = np.clip((np.asarray(values, float) - lo) / max(hi - lo, 1e-12), 0, 1)
    idx = np.nan_to_num(u * 255).astype(np.uint8).reshape(-1, 1)
    return cv2.applyColorMap(idx, cmap).reshape(-1, 3)


def colorbar(img: Image, box: tuple[int, int, int, int], lo: float, hi: float, label: str,
             cmap: int = cv2.COLORMAP_VIRIDIS) -> None:
    """A vertical colour bar with end labels."""
    x0, y0, x1, y1 = box
    ramp = np.linspace(255, 0, y1 - y0).astype(np.uint8).reshape(-1, 1)
    bar = cv2.applyColorMap(ramp, cmap)
    img[y0:y1, x0:x1] = np.repeat(bar, x1 - x0, axis=1)
    cv2.rectangle(img, (x0, y0), (x1, y1), INK, 1)
    for v, y in ((hi, y0 + 5), ((lo + hi) / 2, (y0 + y1) // 2 + 4), (lo, y1)):
        cv2.putText(img, _fmt(v), (x1 + 5, y), FONT, 0.4, INK, 1, cv2.LINE_AA)
    cv2.putText(img, label, (x0 - 10, y0 - 8), FONT, 0.4, INK, 1, cv2.LINE_AA)


def save_png(path: str, img: Image) -> None:
    """Write a PNG (raises OSError if it cannot)."""
    if not cv2.imwrite(path, img):
        raise OSError(f"cannot write {path}")
