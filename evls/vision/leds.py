"""Find and track the vehicle's red (bow) and green (stern) LED strips in the raw camera image.

This is §3.1 of the source paper ("find the red centroid, then the green one within a radius of
it"), made fast, sub-pixel and robust to what a real tank throws at it.

**Two modes.** *Track*: each LED is measured in a small window (at most ``window_px``, sized to
the strip) around the position predicted from its last fixes (constant velocity in image
space), or around the fusion's prediction when an ``expect`` callback gives one. Nothing
touches the full frame: a 1080p frame costs ~0.22 ms for both LEDs on one core. *Acquire*:
only when both tracks are lost, the whole frame is searched once at reduced resolution
(``cv2.resize`` INTER_AREA by ``coarse_factor``, colour excess of a morphological top-hat,
threshold, local maxima), and the candidates are refined in full-resolution windows and
paired (~9 ms).

**Colour excess.** For the red LED ``E = ΔR − max(ΔG, ΔB)``, for the green one
``E = ΔG − max(ΔR, ΔB)``, Δ being the pixel minus the background (the window's border,
then a ring around the blob; the top-hat in acquisition). An LED *adds* light to the
blue-green water, so its excess is strongly coloured even at 4.5 m, where the red is so dim
that its absolute colour is almost grey; white things (glare, the white bands of a tape, the
rim) have ``E ≈ 0``.

**Sub-pixel centroid.** Intensity-weighted centroid of ``E − thr`` over the connected region
``E > thr`` that holds the peak, ``thr`` = local background + ``rel_centroid`` × peak, on the
3×3 mean of the image. The lens blur, the bloom and the box filter are point-symmetric, and so
is saturation (a clipped core stays symmetric), so the iso-contour at ``thr`` is symmetric
about the strip centre and the centroid is unbiased; subtracting ``thr`` (rather than cutting
at it) takes the weights continuously to zero at the edge, so the pixel grid does not make the
result jump. Measured: 0.03 px mean, ≤ 0.13 px max against the renderer's truth on still
water, 1080p, 0.3–4.5 m deep.

**What is not an LED.** Foreign pixels score 0 and may neither seed nor join a blob: *white*
(both other channels ≥ ``saturation_dn``: glare), *pigment* (this colour, but darker than the
water in both other channels: a red tape replaces the water with a surface absorbing green and
blue, which light added to it cannot do) and *alien light* (white light over the strip, e.g. a
glare halo or a tape's white band: more of the other colours than the LED's own light
carries). A blob with more than ``max_contact`` of its weight next to foreign pixels is partly
covered and rejected, as its centroid would be biased. Blobs are further gated on colour
purity, width and length, on strength and length against the LED's own history (the
threshold follows the red as it dims with depth), and pairs on the red–green separation (the
fusion's expected one, or the last one), on the hardware's strip-to-baseline length ratio, and
on the strips lying parallel and across the baseline — which a band of a tape almost never
does.

**One LED lost.** The other is still reported, and the lost one is searched every frame in
the ring where the geometry puts it, so it is found again on the first frame it is visible.
Nothing is invented: a lone LED is reported only next to its own recent fix (and looking like
it did), or next to the fusion's prediction — never from a full-frame search alone.

Pixels are raw image pixels (as captured, before undistortion) with the OpenCV convention: the
centre of the top-left pixel is (0, 0). Intensities are 8-bit digital numbers (DN); times are
seconds on the host clock. The default settings are for 1920×1080 (see
:meth:`TrackerSettings.scaled`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

U8Image = npt.NDArray[np.uint8]
F32Array = npt.NDArray[np.float32]
Arr = npt.NDArray[Any]  # what cv2 hands back

Colour = Literal["red", "green"]
Mode = Literal["track", "acquire"]

# BGR channel indices: the LED's own channel and the two others, per colour.
_CHANNELS: dict[str, tuple[int, int, int]] = {"red": (2, 1, 0), "green": (1, 2, 0)}
LEARN_LEVELS_EVERY = 8
"""A track learns its strip's lengths at the raised centroid levels on every this many frames."""
_SQRT12 = math.sqrt(12.0)


# ----------------------------------------------------------------------------- public types


@dataclass(frozen=True)
class LedDetection:
    """One LED strip found in one frame.

    Attributes:
        px: sub-pixel centroid ``(u, v)`` in raw image pixels.
        strength: peak colour excess ``E`` (background-subtracted, 3×3-smoothed), DN.
        area_px: number of pixels in the centroid's support (``E > thr``).
        flux: sum of the centroid weights ``E − thr`` over the support, DN·px.
        length_px: extent of the support along its major axis, ``√12 · σ_major``, px.
        width_px: extent across it, ``√12 · σ_minor``, px.
        axis_rad: direction of the major axis in the image, rad, in ``(−π/2, π/2]``,
            measured from image +u towards image +v.
        purity: ``ΣE / ΣΔC`` over the support: 1 for a perfectly pure colour, 0 for white.
    """

    px: tuple[float, float]
    strength: float
    area_px: int
    flux: float = 0.0
    length_px: float = 0.0
    width_px: float = 0.0
    axis_rad: float = 0.0
    purity: float = 1.0


@dataclass(frozen=True)
class Detections:
    """What :meth:`LedTracker.detect` found in one frame.

    Attributes:
        t: the frame's time, s.
        red: the red (bow) strip, or None if not seen (hidden, rejected or lost).
        green: the green (stern) strip, or None.
        mode: ``"track"`` if the frame was measured in small windows around the prediction,
            ``"acquire"`` if the full frame had to be searched.
        reason: why something was rejected or lost (empty when both LEDs were found
            without complaint); meant for the operator's panel and the logs.
    """

    t: float
    red: LedDetection | None
    green: LedDetection | None
    mode: Mode
    reason: str = ""

    @property
    def both(self) -> bool:
        """True when both LEDs were found."""
        return self.red is not None and self.green is not None

    @property
    def centre_px(self) -> tuple[float, float] | None:
        """The paper's pixel centroid ``Pc = (Rpc + Gpc) / 2``, or None without both LEDs."""
        if self.red is None or self.green is None:
            return None
        return ((self.red.px[0] + self.green.px[0]) / 2, (self.red.px[1] + self.green.px[1]) / 2)


@dataclass(frozen=True)
class ExpectedLeds:
    """What the geometry (fusion state + depth + vehicle model) predicts for time t.

    All fields are optional; the tracker uses what is given.

    Attributes:
        red_px: predicted raw pixel of the red strip centre, or None.
        green_px: predicted raw pixel of the green strip centre, or None.
        position_tol_px: if not None, a detection farther than this (px) from its predicted
            pixel is rejected; if None the predictions only place the search windows.
        separation_px: expected red–green centroid distance, px (from the 0.2 m baseline
            projected at the known depth), or None.
        separation_tol_px: allowed deviation from ``separation_px``, px.
        strip_length_px: expected length of one strip's image (its end points projected), px,
            or None. Used to size the windows and to reject blobs of the wrong size.
    """

    red_px: tuple[float, float] | None = None
    green_px: tuple[float, float] | None = None
    position_tol_px: float | None = None
    separation_px: float | None = None
    separation_tol_px: float = 3.0
    strip_length_px: float | None = None


@dataclass(frozen=True)
class TrackerSettings:
    """Tuning of :class:`LedTracker`. Pixels are full-resolution raw pixels, intensities DN.

    Attributes:
        window_px: largest side of the tracking window around a predicted LED, px; the window
            is sized to the strip (its length + 24 px), up to this.
        gate_px: a tracked LED must be found within this distance of its prediction, px.
        coarse_factor: downscale factor of the full-frame search (INTER_AREA).
        coarse_kernel_px: side of the top-hat kernel at the coarse scale, px; larger than the
            width of a strip with its bloom, smaller than glare blobs and the vehicle body.
        coarse_min_score: detection threshold of the coarse colour excess, DN.
        coarse_pigment_dn: pigment test at the coarse scale (black top-hat of both other
            channels), DN; lower than ``pigment_dn`` as averaging has cut the noise, and only
            candidate peaks are tested (an LED's peak has none).
        min_score: absolute floor on an LED's peak excess ``E``, DN (a few σ of sensor noise).
        rel_detect: in track mode a blob must reach this fraction of the LED's reference
            strength (the running peak of its accepted fixes): the threshold follows the red
            as it dims with depth.
        strength_decay: per frame without a fix, the reference strength is multiplied by this
            (so a LED that comes back dimmer after a long occlusion is still accepted).
        rel_centroid: centroid threshold as a fraction of the blob's peak.
        min_purity: minimum colour purity ``ΣE / ΣΔC`` of a blob.
        max_purity: maximum purity of a *lone* LED: above 1 the other channels are darker than
            around the blob, which added light cannot do (a red tape over the water can).
        saturation_dn: a pixel whose two non-LED channels are both ≥ this is white (glare, at
            or near clipping): it scores 0, and an LED touching it counts as covered.
        pigment_dn: a pixel darker than the window's background by more than this in both
            non-LED channels, and brighter in the LED's, is a coloured surface (a tape), not
            light: it scores 0, like white saturation.
        alien_margin: a pixel near a blob whose other/own channel ratio (against the local
            background) exceeds the LED's own ratio by this much is light of another colour
            (a white band, a glare halo) …
        alien_ratio_min: … with the limit clipped to [alien_ratio_min, alien_ratio_max] …
        alien_ratio_max: … (see alien_ratio_min).
        alien_ratio_default: the LED's own ratio when its core is all saturated.
        alien_dn: least own-channel light for the alien test, DN.
        alien_margin_dn: additive margin of the alien test, DN (the background under and
            around a strip is not flat: the body's shading).
        alien_max_dn: pixels this bright in the LED's own channel are exempt from the alien
            test (clipping of the own channel inflates the ratio).
        alien_min_px: fewer alien pixels than this near a blob are noise, not a cover.
        glare_margin_px: distance, px, within which a foreign pixel (white saturation or
            pigment) counts as touching a blob.
        max_contact: largest share of a blob's weight next to foreign pixels (more: the LED is
            partly covered and its centroid would be biased) …
        raised_levels: … at the centroid level ``rel_centroid``, or at the first of these
            higher levels (fractions of the peak) where the share is small enough again: an
            LED beside glare or a tape loses only the tail of its bloom. The level is raised
            too while the support holds a pixel more than ``merge_margin_dn`` (DN) plus
            ``merge_margin_rel`` × the peak above the crest the blob's seed climbs to: it has
            run into another light over a saddle (a strip's own ridge is not that bumpy).
        max_shape_contact: the strip's length, width and axis are measured at the lowest
            level where the support is not merged and at most this share of its weight
            touches foreign pixels (else at the centroid's level).
        max_width_px: largest ``width_px`` of a strip (its image is a thin bar; measured up to
            5.6 px at 0.3 m deep, bloom included), px.
        max_length_px: largest ``length_px`` of a strip, px.
        max_length_ratio: largest ratio of the two strips' lengths (same hardware, same
            depth), and of a strip's length to ``ExpectedLeds.strip_length_px``.
        min_sep_px: smallest red–green separation, px.
        max_sep_px: largest red–green separation, px: the radius around the red strip in which
            the green is searched (the paper's user-set "maximum expected pixel size").
        sep_tol_px: allowed change of the separation from the last accepted one, px …
        sep_tol_rel: … plus this fraction of it (used when no ``ExpectedLeds`` is given).
        strip_to_baseline: a strip's image length (``length_px``) over the red–green
            separation; the hardware's ratio (80 mm strips, 200 mm apart: 0.4), or None to
            skip the test. Measured 0.37–0.45 over the tank on still water.
        strip_ratio_tol: allowed relative shortfall from ``strip_to_baseline`` (ripple
            distorts deep strips by up to ~27 %): it catches strips cut by a third or more;
            twice as much is allowed on the long side.
        strip_axis_rad: angle between a strip's long axis and the red→green baseline, rad
            (π/2: strips mounted across the vehicle), or None to skip the test.
        axis_tol_rad: tolerance of the axis tests (baseline angle, strips parallel), rad.
        min_elongation: the axis tests apply only to blobs with length/width above this.
        hist_length_tol_px: a blob's length may differ from the running average of the
            LED's accepted lengths by this, px …
        hist_length_tol_rel: … plus this fraction of it (ripple distorts deep strips by
            ~8 % RMS from frame to frame) …
        hist_length_rate: … plus this fraction per second since the last fix (1/s).
        hist_length_stretch: extra allowance for a *longer* strip, as a fraction of the
            average (the ripple stretches deep strips by up to a third).
        length_gain: gain of the running average of a strip's length (per accepted fix).
        hist_strength_ratio: a blob's peak may be this factor above or below the last fix's,
            times (1 + Δt/s).
        lone_radius_px: a lone LED found by the full-frame search is accepted only within
            this distance (px) of its own last fix, and within ``gate_px`` plus
            ``lone_speed_px_s`` times the time since it …
        lone_speed_px_s: … the fastest an LED moves in the image, px/s …
        lone_timeout_s: … made at most this long ago (s), or next to the fusion's prediction.
        velocity_gain: smoothing of the image-space velocity estimate (1 = last difference).
        max_candidates: in acquisition, most green candidates refined in full resolution, and
            most red candidates refined around each of them.
    """

    window_px: int = 48
    gate_px: float = 10.0
    coarse_factor: int = 2
    coarse_kernel_px: int = 7
    coarse_min_score: float = 24.0
    coarse_pigment_dn: float = 7.0
    min_score: float = 12.0
    rel_detect: float = 0.3
    strength_decay: float = 0.97
    rel_centroid: float = 0.2
    min_purity: float = 0.3
    max_purity: float = 1.15
    saturation_dn: int = 200
    pigment_dn: float = 12.0
    alien_margin: float = 0.15
    alien_ratio_min: float = 0.3
    alien_ratio_max: float = 0.75
    alien_ratio_default: float = 0.4
    alien_dn: float = 20.0
    alien_margin_dn: float = 12.0
    alien_max_dn: float = 200.0
    alien_min_px: int = 4
    glare_margin_px: int = 1
    max_contact: float = 0.02
    raised_levels: tuple[float, ...] = (0.35, 0.5, 0.65, 0.8)
    merge_margin_dn: float = 2.0
    merge_margin_rel: float = 0.1
    max_shape_contact: float = 0.05
    max_width_px: float = 7.0
    max_length_px: float = 48.0
    max_length_ratio: float = 1.7
    min_sep_px: float = 6.0
    max_sep_px: float = 60.0
    sep_tol_px: float = 3.0
    sep_tol_rel: float = 0.15
    strip_to_baseline: float | None = 0.4
    strip_ratio_tol: float = 0.35
    strip_axis_rad: float | None = math.pi / 2
    axis_tol_rad: float = math.radians(30.0)
    min_elongation: float = 1.8
    hist_length_tol_px: float = 1.5
    hist_length_tol_rel: float = 0.12
    hist_length_rate: float = 0.05
    hist_length_stretch: float = 0.4
    length_gain: float = 0.2
    hist_strength_ratio: float = 1.6
    lone_radius_px: float = 150.0
    lone_speed_px_s: float = 60.0
    lone_timeout_s: float = 5.0
    velocity_gain: float = 0.6
    max_candidates: int = 12

    def scaled(self, k: float) -> TrackerSettings:
        """These settings for an image ``k`` times the linear size of a 1920×1080 frame (the
        defaults are for 1080p; ``k = 0.5`` for 960×540): every pixel distance is scaled,
        and the coarse search keeps the LEDs at least as large as at 1080p / 2. Strip widths
        and lengths are not scaled: the measured ones are dominated by the blur."""
        px = ("gate_px", "min_sep_px", "max_sep_px", "sep_tol_px", "lone_radius_px",
              "lone_speed_px_s")
        changes: dict[str, float | int] = {name: getattr(self, name) * k for name in px}
        changes["window_px"] = max(16, round(self.window_px * k))
        changes["coarse_factor"] = max(1, round(self.coarse_factor * k))
        return replace(self, **changes)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- internals


@dataclass
class _Blob:
    """A measured candidate (full-resolution px)."""

    u: float
    v: float
    peak: float
    flux: float
    area: int
    length: float
    width: float
    axis: float
    purity: float
    contact: float
    touches_edge: bool
    level: int = 0  # the centroid's level: 0 = rel_centroid, k = raised_levels[k - 1]
    level_lengths: tuple[float, ...] = ()  # moment length at each level measured, px (nan:
    # merged with other light)

    def detection(self) -> LedDetection:
        return LedDetection((self.u, self.v), self.peak, self.area, self.flux, self.length,
                            self.width, self.axis, self.purity)


@dataclass
class _Track:
    """The state of one LED's track."""

    u: float = math.nan
    v: float = math.nan
    t: float = math.nan
    vu: float = 0.0
    vv: float = 0.0
    has_velocity: bool = False
    strength_ref: float = 0.0  # detection reference: the last peak, decaying while missed
    strength_peak: float = 0.0  # the last accepted peak, DN
    length_ref: float = 0.0
    level_ratio: list[float] = field(default_factory=list)  # length at raised level k over
    # the length at the centroid level, running average over clean fixes
    active: bool = False  # found on the last frame

    @property
    def known(self) -> bool:
        return math.isfinite(self.u)

    def predict(self, t: float) -> tuple[float, float]:
        dt = t - self.t
        if not self.has_velocity or not math.isfinite(dt) or dt <= 0 or dt > 1.0:
            return self.u, self.v
        return self.u + self.vu * dt, self.v + self.vv * dt

    def update(self, t: float, b: _Blob, gain: float, length_gain: float) -> None:
        if self.active and math.isfinite(self.t) and t > self.t:
            dt = t - self.t
            nu, nv = (b.u - self.u) / dt, (b.v - self.v) / dt
            if self.has_velocity:
                nu = gain * nu + (1 - gain) * self.vu
                nv = gain * nv + (1 - gain) * self.vv
            self.vu, self.vv, self.has_velocity = nu, nv, True
        else:
            self.vu = self.vv = 0.0
            self.has_velocity = False
        self.u, self.v, self.t = b.u, b.v, t
        # Follow the LED's brightness: it changes slowly with depth, so the last peak is the
        # best reference for the next frame's threshold.
        self.strength_ref = self.strength_peak = b.peak
        # The strip's length changes only with depth (slowly) but jitters with the ripple:
        # a slow average is the reference that a partly covered strip fails against.
        self.length_ref = (b.length if self.length_ref <= 0
                           else self.length_ref + length_gain * (b.length - self.length_ref))
        if b.level == 0 and len(b.level_lengths) > 1 and b.level_lengths[0] > 0 and (
                len(b.level_lengths) >= len(self.level_ratio)):
            # How much shorter the strip looks at each raised level, from clean fixes only.
            if len(self.level_ratio) != len(b.level_lengths):
                self.level_ratio = [math.nan] * len(b.level_lengths)
            for k, lk in enumerate(b.level_lengths):
                r = lk / b.level_lengths[0]
                old = self.level_ratio[k]
                if math.isfinite(r):
                    self.level_ratio[k] = r if not math.isfinite(old) else (
                        old + length_gain * (r - old))
        self.active = True

    def miss(self, decay: float) -> None:
        self.active = False
        self.has_velocity = False
        self.strength_ref *= decay


def _border_background(view: U8Image) -> F32Array:
    """The window's background (3,), DN: per channel, the median of its border pixels (the
    LED is inside the window, so its border is background)."""
    border = np.concatenate((view[0], view[-1], view[1:-1, 0], view[1:-1, -1]))
    k = border.shape[0] // 2
    return np.partition(border, k, axis=0)[k].astype(np.float32)


def _rect_ring(img: Arr, x: int, y: int, w: int, h: int, r_in: int,
               r_out: int) -> Arr:
    """Pixels (N, C) of ``img`` between the box (x, y, w, h) grown by ``r_in`` and by ``r_out``.

    A rectangular ring costs four slices, where a ring of dilations would cost two filters.
    """
    H, W = img.shape[:2]
    ax0, ay0 = max(x - r_out, 0), max(y - r_out, 0)
    ax1, ay1 = min(x + w + r_out, W), min(y + h + r_out, H)
    ix0, iy0 = max(x - r_in, 0), max(y - r_in, 0)
    ix1, iy1 = min(x + w + r_in, W), min(y + h + r_in, H)
    c = img.shape[2]
    parts = (img[ay0:iy0, ax0:ax1], img[iy1:ay1, ax0:ax1], img[iy0:iy1, ax0:ix0],
             img[iy0:iy1, ix1:ax1])
    return np.concatenate([p.reshape(-1, c) for p in parts])


def _subs(src: Arr, value: float, dtype: int, mask: Arr | None = None) -> Arr:
    """``src − value`` (a scalar) as ``dtype``, where ``mask`` (cv2.subtract, typed)."""
    return cv2.subtract(src, value, mask=mask, dtype=dtype)  # type: ignore[call-overload, no-any-return]


def _cmps(src: Arr, value: float, op: int) -> Arr:
    """``src op value`` (a scalar) as a 0/255 mask (cv2.compare, typed)."""
    return cv2.compare(src, value, op)  # type: ignore[call-overload, no-any-return]


_FLOOD_FLAGS = 8 | cv2.FLOODFILL_FIXED_RANGE | cv2.FLOODFILL_MASK_ONLY | (1 << 8)


def _strip_axes(mo: dict[str, float]) -> tuple[float, float, float]:
    """``(length, width, axis)`` of a weight distribution from its second moments: the long-
    and short-axis extents √(12 λ) (px; a uniform bar's length and width) and the long axis's
    angle (rad, image x towards y)."""
    m00 = mo["m00"]
    c20, c02, c11 = mo["mu20"] / m00, mo["mu02"] / m00, mo["mu11"] / m00
    dd = math.sqrt(max((c20 - c02) ** 2 + 4 * c11 * c11, 0.0))
    lam1, lam2 = max((c20 + c02 + dd) / 2, 0.0), max((c20 + c02 - dd) / 2, 0.0)
    return _SQRT12 * math.sqrt(lam1), _SQRT12 * math.sqrt(lam2), 0.5 * math.atan2(2 * c11,
                                                                                 c20 - c02)


def _crest(img: Arr, seed: tuple[int, int]) -> float:
    """The value of the local maximum of ``img`` reached from ``seed`` (row, col) by steepest
    ascent over 8-neighbours (the seed of a blob need not be its peak)."""
    y, x = seed
    while True:
        y0, x0 = max(y - 1, 0), max(x - 1, 0)
        nb = img[y0:y + 2, x0:x + 2]
        dy, dx = np.unravel_index(int(np.argmax(nb)), nb.shape)
        if nb[dy, dx] <= img[y, x]:
            return float(img[y, x])
        y, x = y0 + int(dy), x0 + int(dx)


def _flood(img: Arr, seed: tuple[int, int], thr: float) -> U8Image:
    """The 8-connected region of ``img > thr``-ish (≥) holding ``seed`` (row, col), 0/1 uint8."""
    h, w = img.shape
    mask = np.zeros((h + 2, w + 2), np.uint8)
    lo = max(float(img[seed]) - thr, 0.0)
    cv2.floodFill(img, mask, (int(seed[1]), int(seed[0])), 0, lo, 1e9, _FLOOD_FLAGS)
    return mask[1:-1, 1:-1]


def _bgr(ch: tuple[int, int, int], own: float, o1: float, o2: float) -> tuple[float, ...]:
    """A per-channel value (a cv2 scalar, BGR order) from the values of the LED's channel
    and the two others (``ch``: their BGR indices)."""
    out = [0.0, 0.0, 0.0, 0.0]
    out[ch[0]], out[ch[1]], out[ch[2]] = own, o1, o2
    return tuple(out)


_I16 = (-32768, 32767)
_U8_MAX = (255.0, 255.0, 255.0, 0.0)
_I16_MAX = (32767.0, 32767.0, 32767.0, 0.0)


@dataclass(frozen=True)
class _Bounds:
    """The ``cv2.inRange`` bounds (BGR scalars) of one colour's per-pixel tests, from the
    settings. Window values are whole DN, so "> x" is "≥ ⌊x⌋ + 1"."""

    white_lo: tuple[float, ...]  # on the 3×3 mean: both other channels ≥ saturation_dn
    pigment_lo: tuple[float, ...]  # on it against the background: own > pigment_dn, …
    pigment_hi: tuple[float, ...]  # … both others < −pigment_dn
    clipped_lo: tuple[float, ...]  # on the 3×3 mean: own ≥ alien_max_dn
    lit_dn: int  # lit: all channels > alien_dn above the local background, i.e. ≥ this

    @staticmethod
    def of(ch: tuple[int, int, int], s: TrackerSettings) -> _Bounds:
        pig = math.floor(s.pigment_dn) + 1
        return _Bounds(white_lo=_bgr(ch, 0, s.saturation_dn, s.saturation_dn),
                       pigment_lo=_bgr(ch, pig, _I16[0], _I16[0]),
                       pigment_hi=_bgr(ch, _I16[1], -pig, -pig),
                       clipped_lo=_bgr(ch, math.ceil(s.alien_max_dn), 0, 0),
                       lit_dn=math.floor(s.alien_dn) + 1)


@dataclass
class _Planes:
    """A window (or a box of it) prepared for measurement, all from its 3×3 mean.

    ``vb``: the 3×3 mean itself (uint8 BGR); ``rel``: it against the window background
    (int16 BGR, DN); ``ch``: the LED's channel and the two others (indices into BGR);
    ``bounds``: that colour's per-pixel test bounds; ``score``: the colour excess of ``rel``,
    own − max(other two), 0 on foreign pixels; ``bad``: the foreign pixels (0/255), or None
    if there are none.
    """

    vb: Arr
    rel: Arr
    ch: tuple[int, int, int]
    bounds: _Bounds
    score: Arr
    bad: Arr | None

    def crop(self, y0: int, y1: int, x0: int, x1: int) -> _Planes:
        if y0 == 0 and x0 == 0 and y1 == self.score.shape[0] and x1 == self.score.shape[1]:
            return self
        sl = (slice(y0, y1), slice(x0, x1))
        bad = None if self.bad is None else self.bad[sl]
        if bad is not None and not cv2.countNonZero(bad):
            bad = None
        return _Planes(self.vb[sl], self.rel[sl], self.ch, self.bounds, self.score[sl], bad)


def _innovation(b: _Blob, tk: _Track, t: float) -> float:
    """Distance (px) of a blob from its track's prediction (0 without a track)."""
    if not tk.known:
        return 0.0
    pu, pv = tk.predict(t)
    return math.hypot(b.u - pu, b.v - pv)


def _summary(reasons: list[str], n: int = 4) -> str:
    """The first ``n`` distinct kinds of reason (the first of each, with a count)."""
    first: dict[str, str] = {}
    counts: dict[str, int] = {}
    for r in reasons:
        key = re.sub(r"[-+]?\d+(\.\d+)?", "#", r)
        first.setdefault(key, r)
        counts[key] = counts.get(key, 0) + 1
    keys = list(first)
    items = [first[k] if counts[k] == 1 else f"{first[k]} (×{counts[k]})" for k in keys[:n]]
    more = len(keys) - n
    return "; ".join(items) + (f"; … {more} more" if more > 0 else "")


def _angle_diff(a: float, b: float) -> float:
    """Smallest difference between two undirected axis angles, rad, in [0, π/2]."""
    d = abs(a - b) % math.pi
    return min(d, math.pi - d)


@dataclass
class _WindowResult:
    blobs: list[_Blob] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)


class LedTracker:
    """Detects and tracks the red and green LED strips frame by frame.

    Args:
        settings: thresholds, window sizes and gates.
        expect: optional callback ``t → ExpectedLeds | None`` with what the fusion predicts for
            the frame at time ``t`` (s). Without it the tracker predicts in image space only.

    The tracker keeps state between calls: feed it the frames of one camera in time order.
    """

    def __init__(self, settings: TrackerSettings = TrackerSettings(),
                 expect: Callable[[float], ExpectedLeds | None] | None = None) -> None:
        self.settings = settings
        self.expect = expect
        self._tracks: dict[str, _Track] = {"red": _Track(), "green": _Track()}
        self._sep_ref: float | None = None
        self._sep_t = math.nan
        self._t = math.nan
        half = settings.coarse_kernel_px
        self._kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (half, half))
        self._glare_kernel = np.ones((2 * settings.glare_margin_px + 1,) * 2, np.uint8)
        self._nms_kernel = np.ones((3, 3), np.uint8)
        self._gauss: dict[tuple[float, int], F32Array] = {}
        self._bounds = {c: _Bounds.of(ch, settings) for c, ch in _CHANNELS.items()}
        self._background: U8Image | None = None
        self._bg_invalid: U8Image | None = None
        self._frames = 0
        self._learn_levels = True

    def set_background(self, background: U8Image | None,
                       valid: U8Image | None = None) -> None:
        """Measure LEDs against a per-pixel background of the static scene from now on.

        Args:
            background: (H, W, 3) uint8 BGR, the 3×3 mean of the static scene
                (:class:`evls.vision.background.StaticBackground`), or None to go back to a
                window's single level.
            valid: (H, W) uint8, 255 where ``background`` holds; a window with any pixel
                outside it uses its single level.
        """
        self._background = background
        self._bg_invalid = None if valid is None else cv2.bitwise_not(valid)

    def reset(self) -> None:
        """Forget the track (the next frame is searched from scratch)."""
        self._tracks = {"red": _Track(), "green": _Track()}
        self._sep_ref = None
        self._sep_t = math.nan

    # ------------------------------------------------------------------ public
    def detect(self, t: float, image: U8Image) -> Detections:
        """Find both LEDs in one frame.

        Args:
            t: the frame's time, s (monotonic, as stamped on receipt).
            image: (H, W, 3) uint8 BGR raw camera frame.

        Returns:
            The detections; ``mode`` tells whether the frame was tracked or searched.
        """
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError("image must be an (H, W, 3) uint8 BGR array")
        exp = self.expect(t) if self.expect is not None else None
        self._t = t
        self._frames += 1
        # The strip's lengths at the raised levels change only with depth: learnt on every
        # few frames (each costs four more floods per LED), and while they are still unknown.
        self._learn_levels = self._frames % LEARN_LEVELS_EVERY == 0 or not all(
            k.level_ratio for k in self._tracks.values())
        tr, tg = self._tracks["red"], self._tracks["green"]
        # Track while either LED was found on the last frame, or the fusion says where to
        # look; search the whole frame only when that fails.
        if tr.active or tg.active or (exp is not None and (exp.red_px is not None
                                                           or exp.green_px is not None)):
            det = self._track(t, image, exp)
            if det.red is not None or det.green is not None:
                return det
            reason = det.reason
        else:
            reason = ""
        det = self._acquire(t, image, exp)
        if reason:
            det = Detections(det.t, det.red, det.green, det.mode,
                             f"track lost ({reason}); {det.reason}".rstrip("; "))
        return det

    # ------------------------------------------------------------------ window measurement
    def _measure(self, image: U8Image, colour: Colour, cu: float, cv: float, half: int,
                 thr_det: float, target: tuple[float, float] | None, gate: float,
                 ring: tuple[float, float, float, float] | None = None,
                 seed_sigma: float | None = None) -> _WindowResult:
        """Measure the blobs of ``colour`` in the window of half-size ``half`` around (cu, cv).

        Two stages keep it cheap: a detection score over the window (a handful of cv2 calls
        on uint8/int16), then the sub-pixel work only in a small box around each candidate.

        Args:
            image: the full frame (only the window is read).
            colour: which LED.
            cu, cv: window centre, px.
            half: half side of the window, px.
            thr_det: detection threshold on the smoothed excess, DN.
            target: if given, only the blob nearest to it is refined, and rejected if its
                refined centre lies farther than ``gate`` px from it.
            gate: see ``target``.
            ring: ``(u0, v0, r_min, r_max)``: only blobs whose seed lies in this ring are
                refined (the search for one LED around the other).
            seed_sigma: with ``target``, σ (px) of the Gaussian preference for seeds near it
                (default ``gate / 2``).

        Returns:
            The refined blobs and why candidates failed.
        """
        H, W = image.shape[:2]
        iu, iv = math.floor(cu + 0.5), math.floor(cv + 0.5)
        x0, x1 = max(iu - half, 0), min(iu + half + 1, W)
        y0, y1 = max(iv - half, 0), min(iv + half + 1, H)
        out = _WindowResult()
        if x1 - x0 < 9 or y1 - y0 < 9:
            out.rejected.append("window outside the image")
            return out
        view = image[y0:y1, x0:x1]
        ci, o1, o2 = _CHANNELS[colour]
        # Everything works on the 3×3 mean of the window (against sensor noise). A box
        # filter is point-symmetric, so it does not move a centroid.
        vb = cv2.blur(view, (3, 3), borderType=cv2.BORDER_REPLICATE)
        s = self.settings
        bg = _border_background(view)
        # Foreign pixels, which no LED light can make and which therefore can neither seed
        # nor join an LED: white (glare: both other channels near clipping), and "pigment" —
        # this colour, but darker than the water in both other channels. An LED adds light to
        # what is behind it; a red tape in air replaces the blue-green water with a surface
        # that absorbs green and blue. Each test is one inRange over the three channels.
        bounds = self._bounds[colour]
        white = cv2.inRange(vb, bounds.white_lo, _U8_MAX)
        if self._background is not None and (
                self._bg_invalid is None
                or not cv2.countNonZero(self._bg_invalid[y0:y1, x0:x1])):
            # Against the static scene pixel by pixel (a tape beside the strip cancels), less
            # the window border's median of that difference (exposure, the water's drift).
            d = cv2.subtract(vb, self._background[y0:y1, x0:x1], dtype=cv2.CV_16S)
            rel = cv2.subtract(d, (*_border_background(d).tolist(), 0.0), dtype=cv2.CV_16S)
            # Darker than the window's level too, for "pigment" below: the vehicle's body is
            # darker than the static scene it covers (a caustic pool on the floor), not a tape.
            dark = cv2.inRange(vb, (0, 0, 0, 0), _bgr(
                (ci, o1, o2), 255, math.ceil(float(bg[o1]) - s.pigment_dn) - 1,
                math.ceil(float(bg[o2]) - s.pigment_dn) - 1))
        else:
            rel = cv2.subtract(vb, (*bg.tolist(), 0.0), dtype=cv2.CV_16S)
            dark = None
        pigment = cv2.inRange(rel, bounds.pigment_lo, bounds.pigment_hi)
        if dark is not None:
            pigment = cv2.bitwise_and(pigment, dark)
        bad = cv2.bitwise_or(white, pigment)
        # On the channels as strided views (a cv2.split costs more than the arithmetic).
        score = np.maximum(rel[..., o1], rel[..., o2])
        np.subtract(rel[..., ci], score, out=score)  # |values| ≤ 510: no overflow
        n_bad = cv2.countNonZero(bad)
        if n_bad:
            score = cv2.bitwise_and(score, score, mask=cv2.bitwise_not(bad))
        win = _Planes(vb, rel, (ci, o1, o2), bounds, score, bad if n_bad else None)
        wh, ww = y1 - y0, x1 - x0
        if target is not None and ring is None:
            # Track mode: the seed is the peak of the score weighted by a Gaussian around
            # the prediction (σ = seed_sigma), so brighter clutter a few px away (a tape
            # band, a glare's edge) does not take the seed from the LED; no labelling.
            tu, tv = math.floor(target[0] + 0.5) - x0, math.floor(target[1] + 0.5) - y0
            sig = max(seed_sigma if seed_sigma is not None else gate / 2, 1.0)
            r = math.ceil(min(gate, 3 * sig))
            gx0, gy0 = max(tu - r, 0), max(tv - r, 0)
            gx1, gy1 = min(tu + r + 1, ww), min(tv + r + 1, wh)
            if gx1 <= gx0 or gy1 <= gy0:
                out.rejected.append(f"{colour} predicted outside the window")
                return out
            gauss = self._gaussian(sig, r)[gy0 - tv + r:gy1 - tv + r, gx0 - tu + r:gx1 - tu + r]
            near = score[gy0:gy1, gx0:gx1]
            _, _, _, (lx, ly) = cv2.minMaxLoc(cv2.multiply(near, gauss, dtype=cv2.CV_32F))
            if near[ly, lx] <= thr_det:
                out.rejected.append(f"no {colour} above {thr_det:.0f} DN")
                return out
            seeds: list[tuple[int, int, tuple[int, int, int, int] | None]] = [
                (ly + gy0, lx + gx0, None)]
        else:
            mask = _cmps(score, thr_det, cv2.CMP_GT)
            n, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
            if n <= 1:
                out.rejected.append(f"no {colour} above {thr_det:.0f} DN")
                return out
            order = list(range(1, n))
            if ring is not None:
                ru, rv, rmin, rmax = ring[0] - x0, ring[1] - y0, ring[2], ring[3]
                rr = np.hypot(cents[1:, 0] - ru, cents[1:, 1] - rv)
                order = [i for i in order if rmin <= rr[i - 1] <= rmax]
            max_area = 4 * s.max_length_px * s.max_width_px
            seeds = []
            for lab in order:
                if stats[lab, cv2.CC_STAT_AREA] > max_area:
                    out.rejected.append(f"{colour} blob too large")
                    continue
                bx, by = int(stats[lab, cv2.CC_STAT_LEFT]), int(stats[lab, cv2.CC_STAT_TOP])
                bw, bh = int(stats[lab, cv2.CC_STAT_WIDTH]), int(stats[lab, cv2.CC_STAT_HEIGHT])
                comp = (labels[by:by + bh, bx:bx + bw] == lab).view(np.uint8)
                _, _, _, (lx, ly) = cv2.minMaxLoc(score[by:by + bh, bx:bx + bw], comp)
                seeds.append((ly + by, lx + bx, (bx, by, bw, bh)))
        m = 9  # margin of the refinement box around a component: ring + bloom
        for sy_, sx_, box in seeds:
            if box is None or (ww <= 41 and wh <= 41):
                bx0, by0, bx1, by1 = 0, 0, ww, wh  # a small window is its own box
            else:
                bx, by, bw, bh = box
                bx0, by0 = max(bx - m, 0), max(by - m, 0)
                bx1, by1 = min(bx + bw + m, ww), min(by + bh + m, wh)
            blob = self._refine_box(win.crop(by0, by1, bx0, bx1), (sy_ - by0, sx_ - bx0))
            if isinstance(blob, str):
                out.rejected.append(f"{colour} {blob}")
                continue
            blob.u += bx0 + x0
            blob.v += by0 + y0
            # The support reaching the window's edge (not just the box's) means cut off.
            blob.touches_edge = blob.touches_edge and (
                bx0 == 0 or by0 == 0 or bx1 == ww or by1 == wh)
            out.blobs.append(blob)
        if target is not None and out.blobs:
            if ring is None or len(out.blobs) > 1:
                out.blobs.sort(key=lambda b: math.hypot(b.u - target[0], b.v - target[1]))
                out.blobs = out.blobs[:1]
            b = out.blobs[0]
            d = math.hypot(b.u - target[0], b.v - target[1])
            if d > gate:
                out.rejected.append(f"{colour} {d:.0f} px from its prediction")
                out.blobs = []
        return out

    def _refine_box(self, p: _Planes, seed: tuple[int, int]) -> _Blob | str:
        """Sub-pixel measurement of the blob holding ``seed`` (row, col) in a small box.

        Args:
            p: the box's planes (3×3 mean, against the window background; foreign pixels
                already scored 0).
            seed: a pixel of the blob (its peak), box coordinates.

        Returns:
            The blob (box coordinates), or why it failed.
        """
        s = self.settings
        sc = p.score.astype(np.float32)
        top = float(sc[seed])
        # Local background: the median of a rectangular ring 3–6 px around the blob's half-
        # maximum core. The window's border is not enough: at shallow depth the strip sits on
        # the body, whose colour excess against the water is a good part of the LED's own.
        core = _flood(sc, seed, 0.5 * top)
        cx, cy, cw, ch = cv2.boundingRect(core)
        h, w = core.shape
        ring = _rect_ring(p.rel, cx, cy, cw, ch, 3, 6)
        bad = p.bad
        if ring.shape[0] >= 8:
            kk = ring.shape[0] // 2
            rbg = np.partition(ring, kk, axis=0)[kk][list(p.ch)].astype(np.float64)  # own, o1, o2
            e_loc = float(rbg[0] - max(rbg[1], rbg[2]))
            d_loc = float(rbg[0])
            alien = self._alien(p, core, rbg)
            if alien is not None:
                sc[alien > 0] = 0.0
                bad = alien if bad is None else cv2.bitwise_or(bad, alien)
        else:
            e_loc = d_loc = 0.0
        peak = top - e_loc
        if peak <= 0:
            return "blob below its background"
        # The support and weights at the centroid level. If foreign pixels (glare, a tape's
        # white band) touch them, or the support runs into brighter light, raise the level:
        # a strip merely *beside* them loses only the tail of its bloom there, and the
        # iso-contour higher up is symmetric again (the blur and the bloom are). A strip
        # whose core they touch is partly covered and fails the contact test at every level.
        near = cv2.dilate(bad, self._glare_kernel) if bad is not None else None
        crest: float | None = None
        merge_margin = s.merge_margin_dn + s.merge_margin_rel * peak
        shape: tuple[float, float, float] | None = None  # length, width, axis
        chosen: tuple[int, float, dict[str, float], Arr, float] | None = None
        lengths: list[float] = []
        # Levels are fractions of the peak over the higher of the two backgrounds: the ring's
        # and the window's (the water). A strip on the body, whose colour excess is below the
        # water's, would otherwise have its support run out over the water around the body.
        floor = max(e_loc, 0.0)
        merged = True  # until the first support is tested
        for k, level in enumerate((s.rel_centroid, *s.raised_levels)):
            thr_k = floor + level * (top - floor)
            sup_k = _flood(sc, seed, thr_k)
            # Weights E − thr on the support: zero at its edge, so the pixel grid does not
            # matter.
            wgt = _subs(sc, thr_k, cv2.CV_32F, sup_k)
            np.maximum(wgt, 0.0, out=wgt)
            mo_k = cv2.moments(wgt)
            if mo_k["m00"] <= 0:
                return "blob empty"
            # A support holding something brighter than the seed's crest has run over a
            # saddle into another light (a tape's red band, a neighbouring glint): above the
            # saddle the two are apart.
            # (A higher level's support lies inside a lower one's: once apart, always apart.)
            if merged:
                top_k = cv2.minMaxLoc(sc, sup_k)[1]
                if top_k > top + merge_margin and crest is None:
                    crest = _crest(sc, seed)  # only when the support rises above the seed
                merged = top_k > (top if crest is None else crest) + merge_margin
            axes_k = None if merged else _strip_axes(mo_k)
            lengths.append(math.nan if axes_k is None else axes_k[0])
            if chosen is not None:
                continue  # only the length at the higher levels (the track learns them)
            # The share of the weight next to foreign pixels.
            contact_k = 0.0 if near is None else float(
                cv2.sumElems(cv2.bitwise_and(wgt, wgt, mask=near))[0]) / mo_k["m00"]
            # A support that runs out along an edge of the body (a dim strip at the body's
            # end) is too wide for a strip: higher up it is the strip alone.
            ok = axes_k is not None and contact_k <= s.max_shape_contact
            wide = ok and axes_k[1] > s.max_width_px
            if shape is None and ok and not wide:
                shape = axes_k
            if (contact_k <= s.max_contact and not merged and not wide) or \
                    k == len(s.raised_levels):
                chosen = (k, thr_k, mo_k, sup_k, contact_k)
            if chosen is not None and (k > 0 or not self._learn_levels):
                break  # a raised level, or nothing to learn: no use for the lengths above
        assert chosen is not None
        level_k, thr, mo, sup, contact = chosen
        m00 = mo["m00"]
        # The centroid from that level; the strip's length, width and axis from the lowest
        # level that is mostly the strip alone (a higher one sees a shorter strip, and the
        # gates on length compare with lengths measured at ``rel_centroid``).
        length, width, axis = shape if shape is not None else _strip_axes(mo)
        area = cv2.countNonZero(sup)
        # Purity ΣE / ΣΔC over the support, both against the local background.
        e_sum = (m00 + (thr - e_loc) * area) / max(area, 1)
        d_sum = float(cv2.mean(p.rel, sup)[p.ch[0]]) - d_loc
        sx, sy, sw, sh = cv2.boundingRect(sup)
        return _Blob(
            u=mo["m10"] / m00, v=mo["m01"] / m00, peak=peak, flux=m00, area=area,
            length=length, width=width, axis=axis,
            purity=e_sum / d_sum if d_sum > 0 else 0.0, contact=contact,
            touches_edge=sx == 0 or sy == 0 or sx + sw == w or sy + sh == h,
            level=level_k, level_lengths=tuple(lengths))

    def _alien(self, p: _Planes, core: Arr, rbg: npt.NDArray[np.float64]) -> Arr | None:
        """Alien light near a blob: the 0/255 mask, or None if there is none.

        White light over the LED, i.e. against the local background ``rbg`` (own, o1, o2),
        light in all three channels, and more of the other colours than this LED's own light
        carries (its other/own ratio, measured on the core's unclipped pixels, plus a
        margin). That is a white band of a tape or the halo of glare over the LED, which
        covers part of it. Coloured surfaces are not alien (the body is redder than the
        water, but darker in blue), and pixels whose 3×3 mean touches a clipped own channel
        are exempt (clipping inflates the ratio).
        """
        s = self.settings
        # Against the local background; the test "lit in all three channels" first, as one
        # inRange: where it finds too few pixels there can be no alien light (it is a part
        # of the test), and nothing else need be computed.
        # (``rbg`` is a median of whole DN: whole DN too.)
        bg = _bgr(p.ch, *rbg.tolist())
        up = cv2.inRange(p.rel, tuple(b + p.bounds.lit_dn for b in bg), _I16_MAX)
        if cv2.countNonZero(up) < s.alien_min_px:
            return None
        planes = cv2.split(cv2.subtract(p.rel, bg, dtype=cv2.CV_32F))
        own, q1, q2 = planes[p.ch[0]], planes[p.ch[1]], planes[p.ch[2]]
        oth = cv2.max(q1, q2)
        lit = _cmps(own, s.alien_dn, cv2.CMP_GT)
        clipped = cv2.inRange(p.vb, p.bounds.clipped_lo, _U8_MAX)
        if cv2.countNonZero(clipped):
            lit = cv2.bitwise_and(lit, cv2.bitwise_not(cv2.dilate(clipped, self._nms_kernel)))
        unsat = cv2.bitwise_and(lit, lit, mask=core)
        if cv2.countNonZero(unsat) >= 3:
            um = unsat > 0
            rat = oth[um] / own[um]
            rho = float(np.partition(rat, rat.size // 2)[rat.size // 2])
        else:
            rho = s.alien_ratio_default
        lim = min(max(rho + s.alien_margin, s.alien_ratio_min), s.alien_ratio_max)
        excess = cv2.addWeighted(oth, 1.0, own, -lim, 0.0)
        alien = cv2.bitwise_and(cv2.bitwise_and(lit, up),
                                _cmps(excess, s.alien_margin_dn, cv2.CMP_GT))
        # A glint's halo or a tape's band covers many pixels; a pixel or two inside the
        # strip's own core are its colour's noise, not a cover.
        return alien if cv2.countNonZero(alien) >= s.alien_min_px else None

    def _gaussian(self, sigma: float, r: int) -> F32Array:
        """A (2r+1)² Gaussian weight of σ = ``sigma`` px, peak 1 (cached)."""
        key = (round(sigma, 3), r)
        g = self._gauss.get(key)
        if g is None:
            x = np.arange(-r, r + 1, dtype=np.float32)
            w = np.exp(-0.5 * (x / sigma) ** 2)
            g = self._gauss[key] = np.outer(w, w).astype(np.float32)
        return g

    def _blob_problem(self, b: _Blob, colour: Colour, exp: ExpectedLeds | None) -> str:
        """Why a blob cannot be this LED ('' if it can)."""
        s = self.settings
        if b.contact > s.max_contact:
            return f"{colour}: partly covered (glare or clutter, {100 * b.contact:.0f}%)"
        if b.level > 0:
            why = self._raised_problem(colour, b)
            if why:
                return why
        if b.peak < s.min_score:
            return f"{colour}: too dim ({b.peak:.0f} DN)"
        if b.purity < s.min_purity:
            return f"{colour}: not coloured (purity {b.purity:.2f})"
        if b.width > s.max_width_px:
            return f"{colour}: too wide ({b.width:.1f} px)"
        if b.length > s.max_length_px:
            return f"{colour}: too long ({b.length:.1f} px)"
        if exp is not None and exp.strip_length_px:
            ratio = (b.length + 2.0) / (exp.strip_length_px + 2.0)
            if not 1 / s.max_length_ratio <= ratio <= s.max_length_ratio:
                return f"{colour}: length {b.length:.1f} px, expected {exp.strip_length_px:.1f}"
        return ""

    def _sep_window(self) -> tuple[float, float] | None:
        """The last pair's separation and its tolerance now (px), or None if too old.

        The separation follows depth, slowly; its tolerance grows with the time since the
        last pair, and after ``lone_timeout_s`` it is forgotten.
        """
        s = self.settings
        if self._sep_ref is None:
            return None
        dt = self._t - self._sep_t if math.isfinite(self._t - self._sep_t) else 0.0
        if dt > s.lone_timeout_s:
            return None
        return self._sep_ref, s.sep_tol_px + s.sep_tol_rel * self._sep_ref * (1.0 + max(dt, 0))

    def _pair_problem(self, r: _Blob, g: _Blob, exp: ExpectedLeds | None) -> tuple[str, float]:
        """Why two blobs cannot be the red and green strips ('' if they can), and a cost."""
        s = self.settings
        du, dv = g.u - r.u, g.v - r.v
        sep = math.hypot(du, dv)
        cost = 0.0
        if not s.min_sep_px <= sep <= s.max_sep_px:
            return f"separation {sep:.1f} px outside [{s.min_sep_px:.0f}, {s.max_sep_px:.0f}]", 0
        if exp is not None and exp.separation_px is not None:
            err = abs(sep - exp.separation_px)
            if err > exp.separation_tol_px:
                return (f"separation {sep:.1f} px, expected {exp.separation_px:.1f}"
                        f"±{exp.separation_tol_px:.1f}"), 0
            cost += (err / max(exp.separation_tol_px, 1e-3)) ** 2
        elif (last := self._sep_window()) is not None:
            err = abs(sep - last[0])
            if err > last[1]:
                return f"separation {sep:.1f} px, last {last[0]:.1f}", 0
            cost += (err / last[1]) ** 2
        if s.strip_to_baseline is not None:
            # Both strips and the baseline are in the vehicle's deck, so their image lengths
            # keep the hardware's ratio (to ±10 % through the lens and the water): a strip
            # cut short by something lying over it fails — even both at once.
            # (Twice as loose on the long side: the ripple stretches deep strips.)
            for name, b in (("red", r), ("green", g)):
                k = b.length / (s.strip_to_baseline * sep)
                if not 1.0 - s.strip_ratio_tol <= k <= 1.0 + 2 * s.strip_ratio_tol:
                    return (f"{name} strip {b.length:.1f} px for a {sep:.1f} px baseline "
                            f"(partly covered?)"), 0
        base = math.atan2(dv, du)
        ratio = (r.length + 2.0) / (g.length + 2.0)
        if not 1 / s.max_length_ratio <= ratio <= s.max_length_ratio:
            return f"strip lengths differ (red {r.length:.1f}, green {g.length:.1f} px)", 0
        cost += math.log(ratio) ** 2 / math.log(s.max_length_ratio) ** 2
        elong = [b for b in (r, g) if b.length > s.min_elongation * max(b.width, 0.5)]
        if s.strip_axis_rad is not None:
            for b in elong:
                err = abs(_angle_diff(b.axis, base) - s.strip_axis_rad)
                if err > s.axis_tol_rad:
                    name = "red" if b is r else "green"
                    return f"{name} strip not across the baseline ({math.degrees(err):.0f}°)", 0
                cost += (err / s.axis_tol_rad) ** 2
        if len(elong) == 2:
            err = _angle_diff(r.axis, g.axis)
            if err > s.axis_tol_rad:
                return f"strips not parallel ({math.degrees(err):.0f}°)", 0
            cost += (err / s.axis_tol_rad) ** 2
        return "", cost

    # ------------------------------------------------------------------ track mode
    def _thr(self, colour: Colour) -> float:
        s = self.settings
        return max(s.min_score, s.rel_detect * self._tracks[colour].strength_ref)

    def _half(self, colour: Colour, exp: ExpectedLeds | None) -> int:
        """Half side of the tracking window: the strip, its bloom, the ring and the gate."""
        length = self._tracks[colour].length_ref
        if length <= 0 and exp is not None and exp.strip_length_px:
            length = exp.strip_length_px
        if length <= 0:
            return self.settings.window_px // 2
        return max(10, min(self.settings.window_px // 2, math.ceil(0.5 * length) + 12))

    def _lone_problem(self, colour: Colour, b: _Blob) -> str:
        """Extra test for an LED reported without its partner (no pair geometry backs it).

        Purity above 1 means the other channels are darker than around the blob: what a red
        tape over blue-green water looks like, and what added light cannot do — except that
        at low resolution a deep strip on the vehicle's dark deck can look the same, so this
        is only asked of a lone LED.
        """
        if b.purity > self.settings.max_purity:
            return f"{colour}: a coloured surface, not light (purity {b.purity:.2f})"
        return ""

    def _history_problem(self, colour: Colour, b: _Blob, t: float) -> str:
        """Why a blob cannot be this LED given its own last fix ('' if it can).

        Strength and length change slowly (depth, ripple); a jump is another object, or the
        LED partly covered. The tolerances grow with the time since the last fix.
        """
        s = self.settings
        tk = self._tracks[colour]
        if not tk.known or tk.length_ref <= 0 or tk.strength_ref <= 0:
            return ""
        dt = max(t - tk.t, 0.0)
        if dt > s.lone_timeout_s:
            return ""
        grow = 1.0 + dt
        # The length follows depth, slowly: its tolerance grows little with time. A strip
        # partly covered looks shorter, so that side is tight; the ripple can stretch a
        # deep strip by a third, and a merge with clutter is caught elsewhere, so the long
        # side is loose.
        tol = s.hist_length_tol_px + tk.length_ref * (s.hist_length_tol_rel
                                                      + s.hist_length_rate * dt)
        if not -tol <= b.length - tk.length_ref <= tol + s.hist_length_stretch * tk.length_ref:
            return f"{colour}: length {b.length:.1f} px, was {tk.length_ref:.1f}"
        ratio = b.peak / tk.strength_peak
        if not 1 / (s.hist_strength_ratio * grow) <= ratio <= s.hist_strength_ratio * grow:
            return f"{colour}: strength {b.peak:.0f} DN, was {tk.strength_peak:.0f}"
        return ""

    def _raised_problem(self, colour: Colour, b: _Blob) -> str:
        """Extra test for a blob measured above the centroid level (beside glare or clutter).

        Its centroid is sound only if the whole strip is there: the part of a strip that a
        tape band or glare covers is gone at every level, and the rest is a smaller blob
        whose core may not touch the cover. So its length at that level must be what this
        LED's recent clean fixes had there (their ratio to the length at the centroid level
        is learnt by the track); without such fixes it is not vouched for.
        """
        s = self.settings
        tk = self._tracks[colour]
        k = b.level
        ratio = tk.level_ratio[k] if k < len(tk.level_ratio) else math.nan
        dt = self._t - tk.t
        if (not tk.known or tk.length_ref <= 0 or not math.isfinite(ratio)
                or not math.isfinite(dt) or dt > s.lone_timeout_s):
            return f"{colour}: beside glare or clutter, and no recent clean fix to compare"
        seen = b.level_lengths[k] if k < len(b.level_lengths) else math.nan
        want = ratio * tk.length_ref
        tol = s.hist_length_tol_px + want * (s.hist_length_tol_rel + s.hist_length_rate * dt)
        if not seen >= want - tol:
            return (f"{colour}: partly covered (length {seen:.1f} px beside glare or clutter, "
                    f"expected {want:.1f})")
        return ""

    def _position_ok(self, colour: Colour, b: _Blob, exp: ExpectedLeds | None) -> str:
        if exp is None or exp.position_tol_px is None:
            return ""
        p = exp.red_px if colour == "red" else exp.green_px
        if p is None:
            return ""
        d = math.hypot(b.u - p[0], b.v - p[1])
        return "" if d <= exp.position_tol_px else f"{colour}: {d:.0f} px from the fusion"

    def _track_one(self, image: U8Image, colour: Colour, t: float,
                   exp: ExpectedLeds | None, reasons: list[str]) -> _Blob | None:
        s = self.settings
        tk = self._tracks[colour]
        pred: tuple[float, float] | None = tk.predict(t) if tk.active else None
        if pred is None and exp is not None:
            pred = exp.red_px if colour == "red" else exp.green_px
        if pred is None:
            return None
        half = self._half(colour, exp)
        res = self._measure(image, colour, pred[0], pred[1], half, self._thr(colour), pred,
                            s.gate_px)
        if res.blobs and res.blobs[0].touches_edge:
            b0 = res.blobs[0]  # re-centre a larger window on the blob: the support was cut
            res = self._measure(image, colour, b0.u, b0.v, s.window_px // 2, self._thr(colour),
                                pred, s.gate_px)
        if not res.blobs:
            reasons.extend(res.rejected[:1])
            return None
        b = res.blobs[0]
        why = (self._blob_problem(b, colour, exp) or self._position_ok(colour, b, exp)
               or self._history_problem(colour, b, t))
        if why:
            reasons.append(why)
            return None
        return b

    def _search_ring(self, image: U8Image, colour: Colour, other: _Blob,
                     exp: ExpectedLeds | None, reasons: list[str],
                     thr: float | None = None) -> _Blob | None:
        """Find ``colour`` in the ring around the other LED where the geometry puts it."""
        s = self.settings
        if exp is not None and exp.separation_px is not None:
            rmin = exp.separation_px - exp.separation_tol_px
            rmax = exp.separation_px + exp.separation_tol_px
        elif (last := self._sep_window()) is not None:
            rmin, rmax = last[0] - last[1], last[0] + last[1]
        else:
            rmin, rmax = s.min_sep_px, s.max_sep_px
        rmin, rmax = max(rmin, s.min_sep_px), min(rmax, s.max_sep_px)
        if rmax < rmin:
            return None
        # The seed (component centroid) may sit off the strip centre by up to half a strip.
        slack = 0.5 * max(other.length, 4.0)
        half = math.ceil(rmax + slack + 8)
        res = self._measure(image, colour, other.u, other.v, half,
                            self._thr(colour) if thr is None else thr, None, 0.0,
                            ring=(other.u, other.v, max(rmin - slack, 0), rmax + slack))
        best: tuple[float, _Blob] | None = None
        for b in res.blobs:
            why = (self._blob_problem(b, colour, exp) or self._position_ok(colour, b, exp)
                   or self._history_problem(colour, b, self._t))
            if not why:
                r, g = (b, other) if colour == "red" else (other, b)
                why, cost = self._pair_problem(r, g, exp)
                if not why and (best is None or cost < best[0]):
                    best = (cost, b)
            if why:
                reasons.append(why)
        return None if best is None else best[1]

    def _track(self, t: float, image: U8Image, exp: ExpectedLeds | None) -> Detections:
        reasons: list[str] = []
        tr, tg = self._tracks["red"], self._tracks["green"]
        rb = self._track_one(image, "red", t, exp, reasons)
        gb = self._track_one(image, "green", t, exp, reasons)
        if rb is not None and gb is not None:
            why, _ = self._pair_problem(rb, gb, exp)
            if why:
                reasons.append(why)
                # Keep the LED that moved least against its own prediction; look for the
                # other where the geometry puts it.
                er = _innovation(rb, tr, t)
                eg = _innovation(gb, tg, t)
                if er <= eg:
                    gb = self._search_ring(image, "green", rb, exp, reasons)
                else:
                    rb = self._search_ring(image, "red", gb, exp, reasons)
        elif rb is not None:
            gb = self._search_ring(image, "green", rb, exp, reasons)
        elif gb is not None:
            rb = self._search_ring(image, "red", gb, exp, reasons)
        if (rb is None) != (gb is None):
            colour: Colour = "red" if rb is not None else "green"
            lone = rb if rb is not None else gb
            assert lone is not None
            why = self._lone_problem(colour, lone)
            if why:
                reasons.append(why)
                rb = gb = None
        if rb is None and gb is None:
            return Detections(t, None, None, "track", _summary(reasons))
        self._accept(t, rb, gb)
        if rb is None:
            reasons.insert(0, "red lost")
        if gb is None:
            reasons.insert(0, "green lost")
        return Detections(t, None if rb is None else rb.detection(),
                          None if gb is None else gb.detection(), "track",
                          _summary(reasons) if (rb is None or gb is None)
                          else "")

    def _accept(self, t: float, rb: _Blob | None, gb: _Blob | None) -> None:
        s = self.settings
        for name, b in (("red", rb), ("green", gb)):
            tk = self._tracks[name]
            if b is None:
                tk.miss(s.strength_decay)
            else:
                tk.update(t, b, s.velocity_gain, s.length_gain)
        if rb is not None and gb is not None:
            self._sep_ref = math.hypot(gb.u - rb.u, gb.v - rb.v)
            self._sep_t = t

    # ------------------------------------------------------------------ acquisition
    def _coarse(self, image: U8Image) -> dict[str, list[tuple[float, float, float]]]:
        """Candidates ``(u, v, score)`` (full-resolution px) of each colour, strongest first.

        The frame is reduced by ``coarse_factor`` (INTER_AREA: a box average, so a thin strip
        keeps its flux). A white top-hat (the image minus its opening) is the light that
        small bright things add to their surroundings, so the colour excess of the top-hat
        is an LED's own colour whatever the water behind it; a black top-hat (closing minus
        image) finds what is darker than its surroundings: the pigment test. Local maxima
        (3×3 dilation) of the excess that pass the tests are the candidates.
        """
        s = self.settings
        f = s.coarse_factor
        H, W = image.shape[:2]
        small = cv2.resize(image, (W // f, H // f), interpolation=cv2.INTER_AREA)
        th = cv2.split(cv2.morphologyEx(small, cv2.MORPH_TOPHAT, self._kernel))
        bh = cv2.split(cv2.morphologyEx(small, cv2.MORPH_BLACKHAT, self._kernel))
        sm = cv2.split(small)
        out: dict[str, list[tuple[float, float, float]]] = {}
        for colour in ("red", "green"):
            ci, o1, o2 = _CHANNELS[colour]
            main = th[ci]
            ex = cv2.subtract(main, cv2.max(th[o1], th[o2]))
            mask = _cmps(ex, s.coarse_min_score, cv2.CMP_GT)
            # Purity: the excess must be a good part of the added light (white is not).
            pure = cv2.addWeighted(ex, 1.0, main, -s.min_purity, 0.0, dtype=cv2.CV_16S)
            mask = cv2.bitwise_and(mask, _cmps(pure, 0, cv2.CMP_GE))
            # Not white saturation (glare), not a pigment (darker than around in both others).
            bad = _cmps(cv2.min(sm[o1], sm[o2]), s.saturation_dn, cv2.CMP_GE)
            pig = _cmps(cv2.min(bh[o1], bh[o2]), s.coarse_pigment_dn, cv2.CMP_GT)
            mask = cv2.bitwise_and(mask, cv2.bitwise_not(cv2.bitwise_or(bad, pig)))
            exm = cv2.bitwise_and(ex, ex, mask=mask)
            peak = cv2.bitwise_and(cv2.compare(exm, cv2.dilate(exm, self._nms_kernel),
                                               cv2.CMP_EQ), mask)
            pts = cv2.findNonZero(peak)
            cands: list[tuple[float, float, float]] = []
            if pts is not None:
                xy = pts.reshape(-1, 2)
                sc = exm[xy[:, 1], xy[:, 0]].astype(np.float64)
                order = np.argsort(-sc, kind="stable")
                kept: list[tuple[int, int]] = []
                sep2 = (s.coarse_kernel_px // 2 + 1) ** 2
                for i in order:
                    x, y = int(xy[i, 0]), int(xy[i, 1])
                    # Plateaus give several equal maxima: keep one per neighbourhood.
                    if any((x - kx) ** 2 + (y - ky) ** 2 <= sep2 for kx, ky in kept):
                        continue
                    kept.append((x, y))
                    cands.append(((x + 0.5) * f - 0.5, (y + 0.5) * f - 0.5, float(sc[i])))
                    if len(cands) >= 8 * s.max_candidates:
                        break
            out[colour] = cands
        return out

    def _refine(self, image: U8Image, colour: Colour, u: float, v: float,
                exp: ExpectedLeds | None, reasons: list[str]) -> _Blob | None:
        s = self.settings
        # The coarse peak is within a coarse pixel or two of the blob: seed near it.
        sig = 1.5 * s.coarse_factor
        res = self._measure(image, colour, u, v, s.window_px // 2, s.min_score, (u, v),
                            s.window_px / 2, seed_sigma=sig)
        if res.blobs and res.blobs[0].touches_edge:
            b0 = res.blobs[0]
            res = self._measure(image, colour, b0.u, b0.v, s.window_px // 2, s.min_score,
                                (b0.u, b0.v), s.window_px / 2, seed_sigma=sig)
        if not res.blobs:
            reasons.extend(res.rejected[:1])
            return None
        b = res.blobs[0]
        why = self._blob_problem(b, colour, exp) or self._position_ok(colour, b, exp)
        if why:
            reasons.append(why)
            return None
        return b

    def _expected_cost(self, r: _Blob, g: _Blob, exp: ExpectedLeds | None) -> float:
        """Pair cost term for the distance from the fusion's predicted pixels (0 without)."""
        if exp is None:
            return 0.0
        tol = exp.position_tol_px if exp.position_tol_px is not None else 3 * self.settings.gate_px
        cost = 0.0
        for b, p in ((r, exp.red_px), (g, exp.green_px)):
            if p is not None:
                cost += (math.hypot(b.u - p[0], b.v - p[1]) / tol) ** 2
        return cost

    def _lone_near(self, colour: Colour, u: float, v: float, t: float,
                   exp: ExpectedLeds | None) -> bool:
        """Cheap pre-test of :meth:`_lone_ok` on a coarse candidate position."""
        slack = self.settings.max_length_px / 2 + 2 * self.settings.coarse_factor
        if exp is not None:
            p = exp.red_px if colour == "red" else exp.green_px
            if p is not None:
                tol = (exp.position_tol_px if exp.position_tol_px is not None
                       else self.settings.gate_px)
                return math.hypot(u - p[0], v - p[1]) <= tol + slack
        tk = self._tracks[colour]
        s = self.settings
        if not tk.known or not t - tk.t <= s.lone_timeout_s:
            return False
        radius = min(s.lone_radius_px, s.gate_px + s.lone_speed_px_s * (t - tk.t))
        return math.hypot(u - tk.u, v - tk.v) <= radius + slack

    def _lone_ok(self, colour: Colour, b: _Blob, t: float, exp: ExpectedLeds | None) -> bool:
        """May a lone LED from the full-frame search be reported? Only next to what we know:
        the fusion's prediction, or its own recent fix (within the distance it can have
        moved since), and only if it looks like that LED did and like light, not paint."""
        s = self.settings
        if self._lone_problem(colour, b) or self._history_problem(colour, b, t):
            return False
        if exp is not None:
            p = exp.red_px if colour == "red" else exp.green_px
            if p is not None:
                tol = exp.position_tol_px if exp.position_tol_px is not None else s.gate_px
                return math.hypot(b.u - p[0], b.v - p[1]) <= tol
        tk = self._tracks[colour]
        if not tk.known or not t - tk.t <= s.lone_timeout_s:
            return False
        radius = min(s.lone_radius_px, s.gate_px + s.lone_speed_px_s * (t - tk.t))
        return math.hypot(b.u - tk.u, b.v - tk.v) <= radius

    def _acquire(self, t: float, image: U8Image, exp: ExpectedLeds | None) -> Detections:
        s = self.settings
        cands = self._coarse(image)
        reasons: list[str] = []
        reds, greens = cands["red"], cands["green"]
        refined: dict[tuple[str, int], _Blob | None] = {}

        def get(colour: Colour, i: int) -> _Blob | None:
            key = (colour, i)
            if key not in refined:
                c = (reds if colour == "red" else greens)[i]
                refined[key] = self._refine(image, colour, c[0], c[1], exp, reasons)
            return refined[key]

        best: tuple[float, _Blob, _Blob] | None = None
        reach = s.max_sep_px + s.max_length_px / 2 + 2 * s.coarse_factor
        # The green strip is the anchor (nothing else in a tank is that green); the red is
        # looked for within the radius the vehicle's size allows, strongest first — the
        # paper's "one LED, then the other within a radius", but red clutter (a tape) cannot
        # crowd the red LED out of a global candidate list.
        for j, gc in enumerate(greens[: s.max_candidates]):
            near = [i for i, rc in enumerate(reds)
                    if math.hypot(rc[0] - gc[0], rc[1] - gc[1]) <= reach][: s.max_candidates]
            if not near:
                continue
            gb = get("green", j)
            if gb is None:
                continue
            for i in near:
                rb = get("red", i)
                if rb is None:
                    continue
                why, cost = self._pair_problem(rb, gb, exp)
                if why:
                    reasons.append(why)
                    continue
                cost += self._expected_cost(rb, gb, exp)
                if best is None or cost < best[0]:
                    best = (cost, rb, gb)
        n_c = f"{len(reds)} red, {len(greens)} green candidates"
        if best is not None:
            _, rb, gb = best
            self._tracks["red"].active = self._tracks["green"].active = False
            self._accept(t, rb, gb)
            return Detections(t, rb.detection(), gb.detection(), "acquire", "")
        # No pair: a lone LED only next to its own recent fix or the fusion's prediction.
        lone: dict[str, _Blob | None] = {"red": None, "green": None}
        pools: tuple[tuple[Colour, list[tuple[float, float, float]]], ...] = (
            ("red", reds), ("green", greens))
        for colour, lst in pools:
            for i, c in enumerate(lst):
                if not self._lone_near(colour, c[0], c[1], t, exp):
                    continue
                b = get(colour, i)
                if b is not None and self._lone_ok(colour, b, t, exp):
                    lone[colour] = b
                    break
        rb, gb = lone["red"], lone["green"]
        if rb is not None and gb is not None:
            # Each sits next to its own track, but they do not pair: trust neither.
            rb = gb = None
            reasons.append("lone red and green do not pair")
        self._tracks["red"].active = self._tracks["green"].active = False
        self._accept(t, rb, gb)
        uniq = _summary(reasons)
        if rb is None and gb is None:
            return Detections(t, None, None, "acquire", f"no pair ({n_c})"
                              + (f": {uniq}" if uniq else ""))
        lost = "red" if rb is None else "green"
        return Detections(t, None if rb is None else rb.detection(),
                          None if gb is None else gb.detection(), "acquire",
                          f"{lost} not found ({n_c})" + (f": {uniq}" if uniq else ""))
