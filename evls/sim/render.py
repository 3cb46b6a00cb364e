"""The simulated overhead camera: physically based frames of the tank, by inverse ray casting.

Every pixel sample is traced backwards: pixel → :meth:`RefractiveCamera.rays` → the first thing
the ray meets in air (the hall floor and walls, the tank rim, the inside of the wall above the
water, the floating markers, the measuring tape) or the water surface ``z = 0``; there it is
refracted (with the *local* normal of the rippled surface when there is ripple) and followed to
the wall, the floor, the debris, the markers below, the vehicle and its LED strips. Nothing is
projected forwards and splatted, so refraction is exactly the model the localiser inverts, and
the intensity-weighted centroid of a strip is the centroid of its true image (measured: within
0.02 px of :meth:`Renderer.led_centres_px` before noise, ≲ 0.1 px through a simple detector).

Cost is kept per frame by doing the static part once (``__init__``): the full frame at one sample
per pixel, the edges between surfaces re-traced at 4×4, markers and tape at 4×4, vignetting and
the optical blur applied once. A frame then costs one copy of the background with a shifted
slice of a pre-generated noise bank, plus the small boxes that change: the vehicle (body at one
sample per pixel and 4×4 along its silhouette, LED strips at 6×6), the bottom markers when the
surface ripples (4×4 at their edges), the glare spots and a few caustic pools.

Photometry, in linear digital numbers (DN: 0–255 at the 8-bit sensor, BGR):

* Hall lighting ``E_AIR`` and the light under the surface ``E_WATER``, both × ``scenario.ambient``.
* Water absorbs per colour (``ABSORPTION_BGR``: red 0.35 /m, green 0.07 /m, blue 0.03 /m): a
  surface at depth d is lit by ``E_WATER · exp(−a d)`` and its light is attenuated by
  ``exp(−a L)`` over the underwater path L to the surface; back-scatter adds a faint blue-green
  veil growing with L.
* The surface transmits ``1 − R`` and reflects ``R`` of the hall ceiling (exact Fresnel for
  unpolarised light), so reflections rise towards grazing angles.
* LED strips are emissive (constant radiance, attenuated by the water only). Each sample stands
  for a small square and takes the strip's fractional cover of it (linearised across the edge),
  and the lens PSF (Gaussian, σ 0.7 px) is applied on the sample grid *before* the samples are
  integrated over each pixel — as in a camera, and without the "pixel locking" that blurring
  after integration would leave on a strip narrower than a pixel. Very bright light also blooms
  (a σ 3 px halo carrying ``BLOOM_FRACTION`` of it). All kernels are symmetric, so they do not
  move a centroid.
* Vignetting ``cos⁴(θ / 2)`` of the angle θ off the optical axis; black outside the 170° circle.
* Sensor noise: Gaussian, σ = ``scenario.noise_dn`` per channel, added before saturation, so a
  saturated core reads exactly 255. It depends only on ``seed`` and ``t``: hiding an LED does not
  change the noise, so a frame with the LEDs off is an exact background for one with them on.

Disturbances: :class:`Ripple` (travelling waves scaled to ``scenario.ripple_slope_deg`` RMS
slope) bends the rays to the LEDs, the body and the bottom markers, and focuses caustics in a few
pools of light on the floor; glare (``scenario.glare_spots``) is the mirror image of ceiling
lights in the rippled surface, each drifting slowly over the tank.

Simplifications: the ripple's heights (< 1 mm) are ignored, only its slopes bend rays; the
static background (floor, wall, debris) is traced through the flat surface once, so it does not
shimmer; the hall floor lies ``HALL_FLOOR_BELOW_RIM_M`` below the rim, inside walls at
``HALL_HALF_SIZE_M``.

Frames: ``map`` (z up, z = 0 at the surface), ``base_link`` (x forward, y left, z up); metres,
radians, seconds. Pixels are raw image pixels with the OpenCV convention (the centre of the
top-left pixel is (0, 0)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.special import ndtri

from evls.geometry import rpy_to_matrix
from evls.optics.camera import RefractiveCamera
from evls.optics.refraction import refract
from evls.sim.scene import Box, Dome, Marker, Pipe, Scenario, Scene

FloatArray = npt.NDArray[np.float64]
F32Array = npt.NDArray[np.float32]
U8Array = npt.NDArray[np.uint8]
BoolArray = npt.NDArray[np.bool_]

Pose = tuple[float, float, float, float, float, float]
"""``(x, y, z, yaw, roll, pitch)`` of ``base_link`` in ``map``: m and rad."""

# ----------------------------------------------------------------------------- constants

ABSORPTION_BGR = np.array([0.03, 0.07, 0.35])
"""Absorption coefficient of clear fresh water per colour channel (B, G, R), 1/m."""
BACKSCATTER_PER_M = 0.12
"""Growth rate of the back-scatter veil with the underwater path length, 1/m."""
VEIL_BGR = np.array([15.0, 12.0, 1.5])
"""Back-scatter radiance of an infinitely long underwater path at ambient 1, DN."""
E_AIR = 180.0
"""Irradiance of the hall lights on a horizontal surface, as the DN of a white (albedo 1) one."""
E_WATER = 160.0
"""Downwelling light just below the surface, DN of a white horizontal surface."""
SKY_BGR = np.array([150.0, 150.0, 140.0])
"""Radiance of the hall ceiling that the water surface reflects, DN."""
HALL_FLOOR_BELOW_RIM_M = 0.9
"""The hall floor lies this far below the tank rim (the tank is sunk into the floor)."""
HALL_HALF_SIZE_M = (8.0, 6.5)
"""Half extents of the hall (its walls at x = ±8 m, y = ±6.5 m around the tank axis)."""
RIM_WIDTH_M = 0.15
"""Width of the rim ring on top of the tank wall, m."""
THETA_MAX_RAD = math.radians(85.0)
"""Half field of view of the 170° lens: outside this the image is black."""
PSF_SIGMA_PX = 0.7
"""σ of the optical point-spread function (Gaussian), px."""
BLOOM_SIGMA_PX = 3.0
"""σ of the halo around very bright light (LEDs, glare), px."""
COVER_GLARE_DN = 40.0
"""White glare this bright (DN, in its dimmest channel) over part of an LED strip hides it
(:meth:`Renderer.led_cover`): it outshines the deep red strip and biases any centroid."""
BLOOM_FRACTION = 0.18
"""Fraction of the light of an LED or a glint that goes into the halo."""
LED_RED_BGR = np.array([55.0, 70.0, 1400.0])
"""Radiance of the red LED strip, DN (pre-saturation): high R, a little G and B."""
LED_GREEN_BGR = np.array([230.0, 720.0, 45.0])
"""Radiance of the green LED strip, DN (pre-saturation): high G, some B, little R."""
MARKER_ALBEDO_BGR = np.array([0.72, 0.33, 0.07])
"""Albedo of the blue disc markers."""
BODY_ALBEDO_BGR = np.array([0.22, 0.48, 0.55])
"""Albedo of the (grey-yellow) vehicle body."""
GLARE_STRIDE = 2
"""Glare is traced on every GLARE_STRIDE-th pixel and interpolated (it is a disturbance)."""
NOISE_BANK_SIZE = 8
"""Pre-generated full-frame noise images; each frame uses one, at a random offset."""
NOISE_PAD_PX = 48
"""Extra rows and columns of each noise image, i.e. the range of the random offset."""

# Static surface identifiers (used to find the edges that need supersampling).
_OUT, _HALL_FLOOR, _HALL_WALL, _RIM, _WALL_AIR = 0, 1, 2, 3, 4
_FLOOR, _WALL_WET, _BOX_TOP, _BOX_SIDE_X, _BOX_SIDE_Y, _PIPE, _DOME = 5, 6, 7, 8, 9, 10, 11

_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class VehicleLook:
    """What the vehicle looks like from above. Sizes in m, positions in ``base_link``.

    Attributes:
        led_red: centre of the red LED strip (bow), m.
        led_green: centre of the green LED strip (stern), m.
        strip_length_m: strip length along body y, m.
        strip_width_m: strip width along body x, m. A strip lies in the body plane
            ``z = led z`` and faces up (its normal is the body z axis).
        body_length_m: length of the body cylinder (along body x, centred at the origin), m.
        body_radius_m: radius of the body cylinder, m.
    """

    led_red: tuple[float, float, float] = (0.10, 0.0, 0.08)
    led_green: tuple[float, float, float] = (-0.10, 0.0, 0.08)
    strip_length_m: float = 0.08
    strip_width_m: float = 0.012
    body_length_m: float = 0.30
    body_radius_m: float = 0.076


# ----------------------------------------------------------------------------- small helpers


def _offsets(n: int) -> FloatArray:
    """(n², 2) sub-pixel offsets (du, dv) of an n×n stratified grid centred on the pixel."""
    g = (np.arange(n) + 0.5) / n - 0.5
    du, dv = np.meshgrid(g, g)
    return np.stack([du.ravel(), dv.ravel()], axis=1)


def _fresnel(cos_i: FloatArray, n: float) -> FloatArray:
    """Fresnel reflectance (unpolarised) of light from air onto water at incidence cos θi."""
    cos_i = np.clip(cos_i, 1e-6, 1.0)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_i * cos_i)) / n
    cos_t = np.sqrt(np.maximum(0.0, 1.0 - sin_t * sin_t))
    rs = ((cos_i - n * cos_t) / (cos_i + n * cos_t)) ** 2
    rp = ((cos_t - n * cos_i) / (cos_t + n * cos_i)) ** 2
    return 0.5 * (rs + rp)


def _tileable_noise(rng: np.random.Generator, n: int = 512, beta: float = 1.6) -> F32Array:
    """A periodic n×n noise texture with a 1/f^beta spectrum, zero mean, unit std."""
    white = rng.standard_normal((n, n))
    k = np.hypot(*np.meshgrid(np.fft.fftfreq(n), np.fft.fftfreq(n)))
    k[0, 0] = 1.0
    spec = np.fft.fft2(white) / (k * n) ** (beta / 2.0)
    spec[0, 0] = 0.0
    tex = np.real(np.fft.ifft2(spec))
    return _f32((tex - tex.mean()) / tex.std())


def _sample(tex: F32Array, x: FloatArray, y: FloatArray, texel_m: float) -> FloatArray:
    """Bilinear, wrapping lookup of a texture at world coordinates (m), ``texel_m`` per texel."""
    n = tex.shape[0]
    u = (np.asarray(x) / texel_m).astype(np.float32)
    v = (np.asarray(y) / texel_m).astype(np.float32)
    u0 = np.floor(u)
    v0 = np.floor(v)
    fu = u - u0
    fv = v - v0
    i0 = np.mod(v0.astype(np.int64), n)
    j0 = np.mod(u0.astype(np.int64), n)
    i1 = (i0 + 1) % n
    j1 = (j0 + 1) % n
    out = (
        (tex[i0, j0] * (1 - fu) + tex[i0, j1] * fu) * (1 - fv)
        + (tex[i1, j0] * (1 - fu) + tex[i1, j1] * fu) * fv
    )
    return np.asarray(out, dtype=np.float64)


def _veil(path_m: FloatArray, ambient: float) -> FloatArray:
    """(N, 3) back-scatter radiance of underwater paths of length ``path_m`` (m), DN."""
    return ambient * VEIL_BGR * (1.0 - np.exp(-BACKSCATTER_PER_M * path_m))[:, None]


def _lit_underwater(
    albedo: FloatArray, depth_m: FloatArray, shade: FloatArray, path_m: FloatArray, ambient: float
) -> FloatArray:
    """(N, 3) radiance reaching the surface from a matte underwater point, DN.

    Args:
        albedo: (N, 3) or (3,) albedo, BGR.
        depth_m: (N,) depth of the point below the surface, m (≥ 0).
        shade: (N,) geometric factor of the downwelling light on the surface (1 = facing up).
        path_m: (N,) underwater path from the point to the surface, m.
        ambient: tank-lighting scale.
    """
    att = np.exp(-ABSORPTION_BGR[None, :] * (np.maximum(depth_m, 0.0) + path_m)[:, None])
    return ambient * E_WATER * albedo * shade[:, None] * att + _veil(path_m, ambient)


def _ray_cylinder_z(o: FloatArray, d: FloatArray, radius: float) -> FloatArray:
    """Forward distance from points ``o`` inside a vertical cylinder (axis = map z) to its wall."""
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2.0 * (o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1])
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - radius * radius
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b + np.sqrt(np.maximum(b * b - 4 * a * c, 0.0))) / (2 * a)
    return np.where(a > 1e-15, t, np.inf)


def _f32(a: object) -> F32Array:
    """An OpenCV result as a typed float32 array (no copy when it already is one)."""
    return np.asarray(a, dtype=np.float32)


def _u8(a: object) -> U8Array:
    """An OpenCV result as a typed uint8 array (no copy when it already is one)."""
    return np.asarray(a, dtype=np.uint8)


def _smooth_psf(img: F32Array, bloom: bool) -> F32Array:
    """The lens PSF (σ 0.7 px) and, for bright light, the bloom halo (σ 3 px); both symmetric."""
    core = _f32(cv2.GaussianBlur(img, (0, 0), PSF_SIGMA_PX, borderType=cv2.BORDER_REPLICATE))
    if not bloom:
        return core
    halo = _f32(cv2.GaussianBlur(img, (0, 0), BLOOM_SIGMA_PX, borderType=cv2.BORDER_REPLICATE))
    return _f32((1.0 - BLOOM_FRACTION) * core + BLOOM_FRACTION * halo)


@dataclass
class _Rect:
    """A pixel box ``[y0, y1) × [x0, x1)`` of the image."""

    y0: int
    y1: int
    x0: int
    x1: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.y1 - self.y0, self.x1 - self.x0

    def overlaps(self, o: _Rect) -> bool:
        return self.y0 < o.y1 and o.y0 < self.y1 and self.x0 < o.x1 and o.x0 < self.x1

    def union(self, o: _Rect) -> _Rect:
        return _Rect(min(self.y0, o.y0), max(self.y1, o.y1), min(self.x0, o.x0),
                     max(self.x1, o.x1))

    def slices(self) -> tuple[slice, slice]:
        return slice(self.y0, self.y1), slice(self.x0, self.x1)

    def sub(self, inner: _Rect) -> tuple[slice, slice]:
        """Slices of ``self ∩ inner`` in this box's own coordinates."""
        return (slice(max(inner.y0, self.y0) - self.y0, min(inner.y1, self.y1) - self.y0),
                slice(max(inner.x0, self.x0) - self.x0, min(inner.x1, self.x1) - self.x0))


def _rect_from_px(px: FloatArray, margin: float, width: int, height: int) -> _Rect | None:
    """The clipped box around projected points (N, 2) plus ``margin`` px, or None if empty."""
    ok = np.all(np.isfinite(px), axis=1)
    if not np.any(ok):
        return None
    p = px[ok]
    x0 = max(math.floor(float(p[:, 0].min()) - margin), 0)
    x1 = min(math.ceil(float(p[:, 0].max()) + margin) + 1, width)
    y0 = max(math.floor(float(p[:, 1].min()) - margin), 0)
    y1 = min(math.ceil(float(p[:, 1].max()) + margin) + 1, height)
    if x1 <= x0 or y1 <= y0:
        return None
    return _Rect(y0, y1, x0, x1)


def _merge(rects: list[_Rect]) -> list[tuple[_Rect, list[int]]]:
    """Group overlapping boxes: the union box of each group and the indices it holds."""
    groups: list[tuple[_Rect, list[int]]] = [(r, [i]) for i, r in enumerate(rects)]
    merged = True
    while merged:
        merged = False
        for a in range(len(groups)):
            for b in range(a + 1, len(groups)):
                if groups[a][0].overlaps(groups[b][0]):
                    ra, ia = groups[a]
                    rb, ib = groups[b]
                    groups[a] = (ra.union(rb), ia + ib)
                    del groups[b]
                    merged = True
                    break
            if merged:
                break
    return groups


# ----------------------------------------------------------------------------- ripple


class Ripple:
    """The rippled water surface: a sum of travelling waves, scaled to an RMS slope.

    ``h(x, y, t) = Σ a_i sin(k_i · (x, y) − ω_i t + φ_i)`` with wavelengths 0.1–0.6 m and
    frequencies 0.5–2 Hz. The heights are sub-millimetre, so rays still meet the surface at
    ``z = 0``; only the normal ``(−∂h/∂x, −∂h/∂y, 1)`` changes, which is what bends the rays.

    Args:
        rms_slope_rad: RMS of the surface slope angle, rad.
        rng: the generator the waves are drawn from.
        n_waves: number of travelling waves.
    """

    def __init__(self, rms_slope_rad: float, rng: np.random.Generator, n_waves: int = 6) -> None:
        lam = np.exp(rng.uniform(math.log(0.1), math.log(0.6), n_waves))
        # Longer waves are slower: 2 Hz at 0.1 m down to 0.5 Hz at 0.6 m, with some scatter.
        frac = (np.log(lam) - math.log(0.1)) / (math.log(0.6) - math.log(0.1))
        freq = np.clip(2.0 - 1.5 * frac + rng.uniform(-0.2, 0.2, n_waves), 0.5, 2.0)
        heading = rng.uniform(-math.pi, math.pi) + rng.normal(0.0, 0.8, n_waves)
        k = 2.0 * math.pi / lam
        self.kx = k * np.cos(heading)
        self.ky = k * np.sin(heading)
        self.k = k
        self.omega = 2.0 * math.pi * freq
        self.phase = rng.uniform(0.0, 2.0 * math.pi, n_waves)
        s = rng.uniform(0.5, 1.0, n_waves)  # slope amplitude a_i k_i of each wave
        s *= math.tan(rms_slope_rad) / math.sqrt(np.sum(s * s) / 2.0)
        self.slope_amp = s
        self.rms_slope_rad = rms_slope_rad
        self._kx32 = self.kx.astype(np.float32)
        self._ky32 = self.ky.astype(np.float32)
        self._gx32 = (s * self.kx / k).astype(np.float32)
        self._gy32 = (s * self.ky / k).astype(np.float32)

    def _arg(self, x: FloatArray, y: FloatArray, t: float) -> F32Array:
        """Phases (n_waves, N) in float32 (the time part is reduced mod 2π in float64 first,
        so precision does not decay with t; float32 trig is ~9× faster and good to 1e-5)."""
        tp = np.mod(self.phase - self.omega * t, 2.0 * math.pi).astype(np.float32)
        xf = np.asarray(x, dtype=np.float32).ravel()
        yf = np.asarray(y, dtype=np.float32).ravel()
        arg = self._kx32[:, None] * xf[None, :]
        arg += self._ky32[:, None] * yf[None, :]
        arg += tp[:, None]
        return arg

    def gradient(self, x: FloatArray, y: FloatArray, t: float) -> tuple[FloatArray, FloatArray]:
        """Surface gradient (∂h/∂x, ∂h/∂y) at points (x, y) (m) and time t (s); shapes of x."""
        c = np.cos(self._arg(x, y, t))
        gx = (self._gx32 @ c).astype(np.float64)
        gy = (self._gy32 @ c).astype(np.float64)
        return gx.reshape(np.shape(x)), gy.reshape(np.shape(x))

    def normals(self, x: FloatArray, y: FloatArray, t: float) -> FloatArray:
        """(N, 3) unit surface normals (pointing up, into the air) at points (x, y), time t."""
        gx, gy = self.gradient(x, y, t)
        nrm = np.empty((gx.size, 3))
        inv = 1.0 / np.sqrt(1.0 + gx.ravel() ** 2 + gy.ravel() ** 2)
        nrm[:, 0] = -gx.ravel() * inv
        nrm[:, 1] = -gy.ravel() * inv
        nrm[:, 2] = inv
        return nrm

    def laplacian(self, x: FloatArray, y: FloatArray, t: float) -> FloatArray:
        """Surface curvature ∇²h (1/m) at points (x, y), time t: focusing where negative."""
        s = np.sin(self._arg(x, y, t))
        return (-(self.slope_amp * self.k).astype(np.float32) @ s).astype(np.float64).reshape(
            np.shape(x))


# ----------------------------------------------------------------------------- static layers


@dataclass
class _Trace:
    """Per-sample result of tracing rays through the static scene."""

    ids: npt.NDArray[np.int8]
    water: BoolArray
    air: FloatArray  # (N, 3) radiance of air hits (0 for water samples), DN
    under: FloatArray  # (N, 3) underwater radiance reaching the surface (0 for air), DN
    trans: FloatArray  # (N,) Fresnel transmittance 1 − R of water samples
    refl: FloatArray  # (N,) Fresnel reflectance R of water samples
    cos_cam: FloatArray  # (N,) cosine of the ray's angle off the optical axis


@dataclass
class _MarkerLayer:
    """One disc marker rendered into its box: coverage (h, w) and radiance (h, w, 3)."""

    marker: Marker
    rect: _Rect
    cov: F32Array
    rad: F32Array
    z: float


@dataclass
class _RippleMarker:
    """What a bottom marker needs to be re-traced every frame under a rippled surface."""

    marker: Marker
    rect: _Rect
    v: FloatArray  # (N, 3) pixel-centre rays
    s: FloatArray  # (N, 3) their surface points
    p0: FloatArray  # (N, 2) flat-surface hits on the marker plane
    sub: FloatArray  # (N, k, 2) flat-surface hits of the 4×4 subsamples
    footprint_m: float  # size of a pixel on the marker plane, m
    rad: F32Array  # (h, w, 3) marker radiance


@dataclass
class _Glint:
    """A ceiling light whose mirror image in the surface drifts over the tank."""

    height_m: float  # ceiling height above the water
    half_a: float  # half size along the lamp's long axis, m
    half_b: float  # half size across, m
    power: float  # superellipse exponent (2 = ellipse, 4+ = rounded rectangle)
    angle0: float  # orientation of the long axis at t = 0, rad
    spin: float  # its slow turn, rad/s
    centre: FloatArray  # (2,) centre of the specular point's path on the surface, m
    amp: FloatArray  # (2,) amplitudes of the path in x and y, m
    omega: FloatArray  # (2,) angular frequencies of the path, rad/s
    phase: FloatArray  # (2,) rad
    brightness: float  # DN of the glint at normal incidence, pre-saturation


@dataclass
class _Caustic:
    """A pool of ceiling light on the floor, in which the ripple focuses caustics."""

    rect: _Rect
    xy: FloatArray  # (N, 2) map xy of the underwater point each pixel centre sees
    weight: F32Array  # (h, w) pool falloff × (pixel sees under water)
    gain: float


@dataclass
class _VehicleLayer:
    """The vehicle in its box this frame: body coverage (h, w) and radiance (h, w, 3), DN, and
    the light of its LED strips (h, w, 3), DN, already through the lens PSF."""

    rect: _Rect
    z: float  # depth key for occlusion: the vehicle's z in map, m
    cov: F32Array
    rad: F32Array
    light: F32Array


# ----------------------------------------------------------------------------- renderer


class Renderer:
    """Renders frames of a :class:`Scene` as seen by a :class:`RefractiveCamera`.

    Args:
        scene: the tank, its debris, markers and tape (``map`` frame).
        scenario: the disturbances (ripple, glare, noise, ambient light).
        camera: lens + pose of the camera; its ``lens.image_size`` is the frame size.
        look: the vehicle's appearance.
        seed: seeds everything the renderer draws (textures, waves, glare, noise).
    """

    def __init__(self, scene: Scene, scenario: Scenario, camera: RefractiveCamera,
                 look: VehicleLook = VehicleLook(), seed: int = 0) -> None:
        self.scene = scene
        self.scenario = scenario
        self.camera = camera
        self.look = look
        self.seed = int(seed)
        self.width, self.height = camera.lens.image_size
        self._C = np.asarray(camera.center, dtype=np.float64)
        self._n = float(camera.n)
        self._ambient = float(scenario.ambient)
        self._f_px = float(camera.lens.K[0, 0])
        rng = np.random.default_rng([self.seed, 0x8E7DE5])
        self._tex_concrete = _tileable_noise(rng, 512, 1.7)
        self._tex_paint = _tileable_noise(rng, 256, 2.2)
        self._tex_fine = _tileable_noise(rng, 256, 0.8)
        slope = math.radians(scenario.ripple_slope_deg)
        self._ripple = Ripple(slope, rng) if slope > 0 else None
        self._glints = [self._draw_glint(rng) for _ in range(max(0, scenario.glare_spots))]
        self._build_background()
        self._caustics = self._build_caustics(rng) if self._ripple is not None else []
        self._build_noise_bank()
        self._last_glare: list[tuple[_Rect, F32Array]] = []

    # ------------------------------------------------------------------ public API
    def render(self, t: float, pose: Pose, red_on: bool = True,
               green_on: bool = True) -> U8Array:
        """One camera frame at time ``t``.

        Args:
            t: time, s (drives ripple, glare and the choice of noise).
            pose: ``(x, y, z, yaw, roll, pitch)`` of ``base_link`` in ``map`` (m, rad).
            red_on: whether the red (bow) LED strip is visible; False hides it (occlusion).
            green_on: whether the green (stern) LED strip is visible.

        Returns:
            (H, W, 3) uint8 BGR image, H × W = ``camera.lens.image_size`` reversed.
        """
        t = float(t)
        t_key = round(t * 1e6) % (1 << 62)
        rng = np.random.default_rng([self.seed, 0xF4A3E, t_key])
        k = int(rng.integers(len(self._noise_pos))) if self._noise_pos else 0
        oy = int(rng.integers(NOISE_PAD_PX + 1))
        ox = int(rng.integers(NOISE_PAD_PX + 1))
        H, W = self.height, self.width
        if self._noise_pos:
            pos = self._noise_pos[k][oy:oy + H, ox:ox + W]
            neg = self._noise_neg[k][oy:oy + H, ox:ox + W]
            frame = _u8(cv2.subtract(cv2.add(self._bg, pos), neg))
        else:
            frame = self._bg.copy()
        deltas = self._underwater_deltas(t, pose, red_on, green_on)
        glare = self._glare_deltas(t)
        self._last_glare = glare
        deltas += glare
        if not deltas:
            return frame
        # The boxes that changed: background + changes + the same noise, saturated once (so a
        # saturated core reads exactly 255, as on a sensor).
        for rect, idx in _merge([r for r, _ in deltas]):
            sy, sx = rect.slices()
            if len(idx) == 1:
                acc = deltas[idx[0]][1]
            else:
                acc = np.zeros((*rect.shape, 3), np.float32)
                for i in idx:
                    r, d = deltas[i]
                    acc[rect.sub(r)] += d
            if self._noise_pos:
                nz = cv2.subtract(pos[sy, sx], neg[sy, sx], dtype=cv2.CV_16S)
                acc = _f32(cv2.add(acc, nz, dtype=cv2.CV_32F))
            frame[sy, sx] = cv2.add(self._bg[sy, sx], acc, dtype=cv2.CV_8U)
        return frame

    def led_centres_px(self, pose: Pose) -> tuple[FloatArray, FloatArray]:
        """Raw pixels (2,) of the red and green strip centres, through the flat surface.

        Args:
            pose: ``(x, y, z, yaw, roll, pitch)`` of ``base_link`` in ``map`` (m, rad).
        """
        R, p = self._pose_matrix(pose)
        pts = p + np.array([self.look.led_red, self.look.led_green]) @ R.T
        px = self.camera.project(pts)
        return px[0], px[1]

    def led_cover(self, pose: Pose) -> tuple[float, float]:
        """The share (0–1) of the red and of the green strip hidden from the camera in the
        frame :meth:`render` drew last: under something floating on the water (a surface
        marker, the tape), behind a hanging marker, or washed out by glare (at least
        ``COVER_GLARE_DN`` of white light over it). Sampled on a 5 × 17 grid over each strip's
        emitting rectangle, through the flat surface. An LED with any share hidden is not
        *visible* in ``truth/leds.csv``: no tracker can measure its centre without bias there.

        Args:
            pose: ``(x, y, z, yaw, roll, pitch)`` of ``base_link`` in ``map`` (m, rad).
        """
        R, p = self._pose_matrix(pose)
        lk = self.look
        gx, gy = np.meshgrid(np.linspace(-0.5, 0.5, 5) * lk.strip_width_m,
                             np.linspace(-0.5, 0.5, 17) * lk.strip_length_m)
        grid = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
        out = []
        for led in (lk.led_red, lk.led_green):
            px = self._project_fast(p + (np.asarray(led, float) + grid) @ R.T)
            hidden = np.ones(len(px), bool)  # off the image counts as hidden
            uv = np.rint(np.nan_to_num(px, nan=-1.0)).astype(np.intp)
            seen = np.flatnonzero((uv[:, 0] >= 0) & (uv[:, 0] < self.width)
                                  & (uv[:, 1] >= 0) & (uv[:, 1] < self.height))
            u, v = uv[seen, 0], uv[seen, 1]
            cov = self._cov_over[v, u] > 0.5
            for rect, img in self._last_glare:
                sy, sx = rect.slices()
                r = np.flatnonzero((v >= sy.start) & (v < sy.stop) & (u >= sx.start)
                                   & (u < sx.stop))
                lit = img[v[r] - sy.start, u[r] - sx.start].min(axis=1) >= COVER_GLARE_DN
                cov[r[lit]] = True
            hidden[seen] = cov
            # Behind a hanging marker: the underwater leg of the line of sight (straight,
            # from the LED up to its surface point) crosses the marker's disc.
            P = p + (np.asarray(led, float) + grid) @ R.T
            S = self._towards_camera(P)
            for m in self.scene.markers:
                mz = m.world[2]
                if not mz < 0.0 or not np.any(P[:, 2] < mz):
                    continue
                below = P[:, 2] < mz
                f = mz / P[below, 2]
                Q = S[below, :2] + f[:, None] * (P[below, :2] - S[below, :2])
                d = np.hypot(Q[:, 0] - m.world[0], Q[:, 1] - m.world[1])
                hidden[np.flatnonzero(below)[d < m.diameter_m / 2]] = True
            out.append(float(hidden.mean()))
        return out[0], out[1]

    def marker_centres_px(self) -> dict[str, FloatArray]:
        """Raw pixels (2,) of each marker's centre (P1..P4 in air, P1'..P4' through the flat
        surface), by name."""
        names = [m.name for m in self.scene.markers]
        px = self.camera.project(np.array([m.world for m in self.scene.markers]))
        return {name: px[i] for i, name in enumerate(names)}

    @property
    def background(self) -> U8Array:
        """The static, noise-free part of every frame, (H, W, 3) uint8 BGR."""
        return self._bg

    # ------------------------------------------------------------------ static tracing
    def _trace(self, v: FloatArray) -> _Trace:
        """Trace map-frame unit rays (N, 3) from the camera through the static scene."""
        C = self._C
        tank = self.scene.tank
        R, rim = tank.radius_m, tank.rim_m
        amb = self._ambient
        N = v.shape[0]
        ids = np.full(N, _OUT, np.int8)
        air = np.zeros((N, 3))
        under = np.zeros((N, 3))
        trans = np.zeros(N)
        refl = np.zeros(N)
        cam = v @ self.camera.R_map_cam  # camera_optical directions
        inside = (cam[:, 2] > math.cos(THETA_MAX_RAD)) & (v[:, 2] < -1e-9)
        vz = np.where(inside, v[:, 2], -1.0)
        t_wall = _ray_cylinder_z(np.broadcast_to(C, v.shape), v, R)
        z_wall = C[2] + t_wall * vz
        # Over the rim (outwards): rim ring or the hall.
        over = inside & (z_wall > rim)
        vo = v[over]
        A = C + ((rim - C[2]) / vo[:, 2])[:, None] * vo
        on_ring = np.hypot(A[:, 0], A[:, 1]) <= R + RIM_WIDTH_M
        ring = np.zeros(N, bool)
        ring[over] = on_ring
        hall = over & ~ring
        if np.any(ring):
            Ar = A[on_ring]
            tex = _sample(self._tex_paint, Ar[:, 0], Ar[:, 1], 0.01)
            alb = np.array([0.56, 0.60, 0.62]) * (1.0 + 0.05 * tex)[:, None]
            air[ring] = amb * E_AIR * alb
            ids[ring] = _RIM
        if np.any(hall):
            vh = v[hall]
            z_f = rim - HALL_FLOOR_BELOW_RIM_M
            t_f = (z_f - C[2]) / vh[:, 2]
            F = C + t_f[:, None] * vh
            hx, hy = HALL_HALF_SIZE_M
            on_floor = (np.abs(F[:, 0]) <= hx) & (np.abs(F[:, 1]) <= hy)
            rad = np.zeros((vh.shape[0], 3))
            hid = np.full(vh.shape[0], _HALL_FLOOR, np.int8)
            Ff = F[on_floor]
            if Ff.shape[0]:
                big = _sample(self._tex_concrete, Ff[:, 0], Ff[:, 1], 0.012)
                fine = _sample(self._tex_fine, Ff[:, 0], Ff[:, 1], 0.006)
                stain = _sample(self._tex_concrete, Ff[:, 1] * 0.31, Ff[:, 0] * 0.29, 0.02)
                r_f = np.hypot(Ff[:, 0], Ff[:, 1])
                light = 1.0 - 0.35 * np.clip((r_f - 3.0) / 6.0, 0.0, 1.0)  # lights over the tank
                # Saw-cut joints of the slab on a 3 m grid, 8 mm wide.
                jx = np.abs(np.mod(Ff[:, 0] + 1.5, 3.0) - 1.5)
                jy = np.abs(np.mod(Ff[:, 1] + 0.7, 3.0) - 1.5)
                joint = np.where(np.minimum(jx, jy) < 0.004, 0.45, 1.0)
                g = 0.42 * (1.0 + 0.08 * big + 0.05 * fine + 0.10 * stain) * light * joint
                rad[on_floor] = amb * E_AIR * g[:, None] * np.array([0.97, 1.0, 1.02])
            if np.any(~on_floor):
                vw = vh[~on_floor]
                with np.errstate(divide="ignore", invalid="ignore"):
                    tx = np.where(np.abs(vw[:, 0]) > 1e-12,
                                  (np.sign(vw[:, 0]) * hx - C[0]) / vw[:, 0], np.inf)
                    ty = np.where(np.abs(vw[:, 1]) > 1e-12,
                                  (np.sign(vw[:, 1]) * hy - C[1]) / vw[:, 1], np.inf)
                tw = np.minimum(tx, ty)
                Pw = C + tw[:, None] * vw
                along = np.where(tx < ty, Pw[:, 1], Pw[:, 0])
                z_w = Pw[:, 2] - z_f
                tex = _sample(self._tex_paint, along, z_w, 0.02)
                dado = np.where(z_w[:, None] < 1.2, np.array([[0.36, 0.37, 0.39]]),
                                np.array([[0.60, 0.66, 0.70]]))
                rad[~on_floor] = amb * E_AIR * 0.65 * dado * (1.0 + 0.04 * tex)[:, None]
                hid[~on_floor] = _HALL_WALL
            air[hall] = rad
            ids[hall] = hid
        # Inside of the wall above the water.
        wall_air = inside & (z_wall <= rim) & (z_wall >= 0.0)
        if np.any(wall_air):
            Pw = C + t_wall[wall_air, None] * v[wall_air]
            ang = np.arctan2(Pw[:, 1], Pw[:, 0]) * R
            tex = _sample(self._tex_paint, ang, Pw[:, 2], 0.01)
            stain = np.where(Pw[:, 2] < 0.05, 0.55, 1.0)  # the waterline
            shade = 0.35 + 0.25 * (Pw[:, 2] / rim)  # the rim shades the wall below it
            alb = np.array([0.60, 0.60, 0.56]) * ((1.0 + 0.05 * tex) * stain * shade)[:, None]
            air[wall_air] = amb * E_AIR * alb
            ids[wall_air] = _WALL_AIR
        # Through the water.
        water = inside & (z_wall < 0.0)
        if np.any(water):
            u, i_w, tr, rf = self._trace_water(v[water])
            under[water] = u
            ids[water] = i_w
            trans[water] = tr
            refl[water] = rf
        return _Trace(ids, water, air, under, trans, refl, np.clip(cam[:, 2], -1.0, 1.0))

    def _trace_water(self, v: FloatArray) -> tuple[FloatArray, npt.NDArray[np.int8],
                                                   FloatArray, FloatArray]:
        """Underwater radiance (N, 3), surface id, transmittance and reflectance of rays that
        meet the flat surface inside the tank."""
        C = self._C
        tank = self.scene.tank
        amb = self._ambient
        N = v.shape[0]
        S = C - (C[2] / v[:, 2])[:, None] * v
        S[:, 2] = 0.0
        w = refract(v, _UP, 1.0 / self._n)
        cos_i = -v[:, 2]
        rf = _fresnel(cos_i, self._n)
        floor = -tank.depth_m
        t_best = -tank.depth_m / w[:, 2]
        ids = np.full(N, _FLOOR, np.int8)
        t_w = _ray_cylinder_z(S, w, tank.radius_m)
        ids[t_w < t_best] = _WALL_WET
        t_best = np.minimum(t_best, t_w)
        nz = np.ones(N)  # z of the hit's normal
        nz[ids == _WALL_WET] = 0.0
        shade_extra = np.ones(N)
        F = S + t_best[:, None] * w  # where each ray meets the floor or the wall
        for d in self.scene.debris:
            # Only rays that land near the object can meet it (they fall steeply: tan θw < 1.2).
            cx, cy, reach = _debris_reach(d)
            near = np.flatnonzero(np.hypot(F[:, 0] - cx, F[:, 1] - cy) < reach)
            if near.size == 0:
                continue
            t_d, id_d, nz_d = _hit_debris(d, S[near], w[near], floor)
            closer = t_d < t_best[near]
            sel = near[closer]
            t_best[sel] = t_d[closer]
            ids[sel] = id_d[closer]
            nz[sel] = nz_d[closer]
        P = S + t_best[:, None] * w
        depth = -P[:, 2]
        alb = np.zeros((N, 3))
        fl = ids == _FLOOR
        if np.any(fl):
            big = _sample(self._tex_concrete, P[fl, 0] + 17.0, P[fl, 1] + 3.0, 0.01)
            silt = _sample(self._tex_concrete, P[fl, 1] * 0.4 + 5.0, P[fl, 0] * 0.4, 0.01)
            fine = _sample(self._tex_fine, P[fl, 0], P[fl, 1], 0.005)
            alb[fl] = np.array([0.50, 0.50, 0.47]) * (
                (1 + 0.10 * big + 0.06 * fine) * (1.0 + 0.18 * np.tanh(silt)))[:, None]
        wl = ids == _WALL_WET
        if np.any(wl):
            ang = np.arctan2(P[wl, 1], P[wl, 0]) * tank.radius_m
            tex = _sample(self._tex_paint, ang, P[wl, 2], 0.01)
            streak = _sample(self._tex_concrete, ang, P[wl, 2] * 0.05, 0.01)  # vertical runs
            alb[wl] = np.array([0.58, 0.58, 0.54]) * (1 + 0.06 * tex + 0.08 * streak)[:, None]
            shade_extra[wl] = 0.5
        for ident, colour, tex_amp in (
            (_BOX_TOP, (0.30, 0.36, 0.40), 0.10),
            (_BOX_SIDE_X, (0.26, 0.31, 0.35), 0.10),
            (_BOX_SIDE_Y, (0.22, 0.27, 0.31), 0.10),
            (_PIPE, (0.52, 0.54, 0.55), 0.03),
            (_DOME, (0.36, 0.44, 0.48), 0.25),
        ):
            m = ids == ident
            if np.any(m):
                tex = _sample(self._tex_fine, P[m, 0] * 1.7, P[m, 1] * 1.7 + P[m, 2], 0.004)
                alb[m] = np.array(colour) * (1 + tex_amp * tex)[:, None]
        shade = np.where(ids == _WALL_WET, 1.0, 0.35 + 0.65 * np.clip(nz, 0.0, 1.0)) * shade_extra
        u = _lit_underwater(alb, depth, shade, t_best, amb)
        return u, ids, 1.0 - rf, rf

    # ------------------------------------------------------------------ background
    def _pixel_rays(self, px: FloatArray) -> FloatArray:
        return self.camera.rays(px)

    def _build_background(self) -> None:
        """Trace the static frame once: surfaces, edges at 4×4, markers, tape; vignette; blur."""
        H, W = self.height, self.width
        rays = np.empty((H, W, 3), np.float32)
        ids = np.empty((H, W), np.int8)
        air = np.empty((H, W, 3), np.float32)
        under = np.zeros((H, W, 3), np.float32)
        fw = np.empty((H, W), np.float32)
        trans = np.zeros((H, W), np.float32)
        refl = np.zeros((H, W), np.float32)
        vig = np.empty((H, W), np.float32)
        uu = np.arange(W, dtype=np.float64)
        step = max(1, 200_000 // W)
        for y0 in range(0, H, step):
            y1 = min(H, y0 + step)
            gu, gv = np.meshgrid(uu, np.arange(y0, y1, dtype=np.float64))
            v = self._pixel_rays(np.stack([gu.ravel(), gv.ravel()], axis=1))
            tr = self._trace(v)
            shp = (y1 - y0, W)
            rays[y0:y1] = v.reshape(*shp, 3)
            ids[y0:y1] = tr.ids.reshape(shp)
            air[y0:y1] = tr.air.reshape(*shp, 3)
            under[y0:y1] = tr.under.reshape(*shp, 3)
            fw[y0:y1] = tr.water.reshape(shp)
            trans[y0:y1] = tr.trans.reshape(shp)
            refl[y0:y1] = tr.refl.reshape(shp)
            # Vignetting from the angle of each pixel's ray off the optical axis.
            vig[y0:y1] = (np.cos(0.5 * np.arccos(tr.cos_cam)) ** 4).reshape(shp)
        # Anti-alias the boundaries between surfaces: re-trace those pixels at 4×4.
        k3 = np.ones((3, 3), np.uint8)
        idu = ids.astype(np.uint8)
        ey, ex = np.nonzero(cv2.dilate(idu, k3) != cv2.erode(idu, k3))
        off = _offsets(4)
        ns = off.shape[0]
        for c0 in range(0, ey.size, 20_000):
            yy, xx = ey[c0:c0 + 20_000], ex[c0:c0 + 20_000]
            px = (np.stack([xx, yy], axis=1)[:, None, :] + off[None]).reshape(-1, 2)
            tr = self._trace(self._pixel_rays(px))
            nw = tr.water.reshape(-1, ns).sum(axis=1)
            fw[yy, xx] = nw / ns
            air[yy, xx] = tr.air.reshape(-1, ns, 3).mean(axis=1)
            den = np.maximum(nw, 1)
            under[yy, xx] = tr.under.reshape(-1, ns, 3).sum(axis=1) / den[:, None]
            trans[yy, xx] = tr.trans.reshape(-1, ns).sum(axis=1) / den
            refl[yy, xx] = tr.refl.reshape(-1, ns).sum(axis=1) / den
        self._rays = rays
        self._ids = ids
        self._under = under
        # Things floating on the water, in air: the surface markers and the tape, as coverage
        # and colour premultiplied by coverage, composited with "over".
        cov_o = np.zeros((H, W), np.float32)
        col_o = np.zeros((H, W, 3), np.float32)
        for m in self.scene.markers:
            if m.world[2] >= 0.0:
                lay = self._marker_layer_static(m)
                if lay is not None:
                    sy, sx = lay.rect.slices()
                    c = lay.cov[..., None]
                    col_o[sy, sx] = (1 - c) * col_o[sy, sx] + c * lay.rad
                    cov_o[sy, sx] = 1 - (1 - cov_o[sy, sx]) * (1 - lay.cov)
        if self.scene.tape is not None:
            self._draw_tape(cov_o, col_o)
        self._cov_over = cov_o
        # What reaches the sensor from the water: through the surface, past what floats on it.
        self._glare_gain = vig * fw * (1.0 - cov_o)
        self._gain = self._glare_gain * trans
        # Bottom markers: static unless the surface ripples (then they are traced per frame).
        self._static_markers: list[_MarkerLayer] = []
        self._ripple_markers: list[_RippleMarker] = []
        for m in self.scene.markers:
            if m.world[2] < 0.0:
                if self._ripple is None:
                    lay = self._marker_layer_static(m)
                    if lay is not None:
                        self._static_markers.append(lay)
                else:
                    rm = self._prepare_ripple_marker(m)
                    if rm is not None:
                        self._ripple_markers.append(rm)
        sky = (SKY_BGR * self._ambient).astype(np.float32)
        lin = np.empty((H, W, 3), np.float32)
        for y0 in range(0, H, 64):  # row blocks keep the temporaries in cache
            sl = slice(y0, min(H, y0 + 64))
            water = self._gain[sl, :, None] * under[sl] + (
                self._glare_gain[sl] * refl[sl])[..., None] * sky
            lin[sl] = vig[sl, :, None] * (air[sl] + fw[sl, :, None] * col_o[sl]) + water
        for lay in self._static_markers:
            sy, sx = lay.rect.slices()
            lin[sy, sx] += self._gain[sy, sx, None] * lay.cov[..., None] * (lay.rad
                                                                           - under[sy, sx])
        lin = _f32(cv2.GaussianBlur(lin, (0, 0), PSF_SIGMA_PX, borderType=cv2.BORDER_REPLICATE))
        self._bg: U8Array = np.clip(np.rint(lin), 0, 255).astype(np.uint8)

    def _marker_box(self, m: Marker, margin: float) -> _Rect | None:
        ang = np.linspace(0.0, 2 * math.pi, 48, endpoint=False)
        r = m.diameter_m / 2
        pts = np.stack([m.world[0] + r * np.cos(ang), m.world[1] + r * np.sin(ang),
                        np.full_like(ang, m.world[2])], axis=1)
        return _rect_from_px(self.camera.project(pts), margin, self.width, self.height)

    def _marker_layer_static(self, m: Marker, ss: int = 4) -> _MarkerLayer | None:
        """A marker disc (surface: in air; below: through the flat surface) at ss×ss."""
        rect = self._marker_box(m, 3.0)
        if rect is None:
            return None
        h, w = rect.shape
        gu, gv = np.meshgrid(np.arange(rect.x0, rect.x1, dtype=np.float64),
                             np.arange(rect.y0, rect.y1, dtype=np.float64))
        off = _offsets(ss)
        ns = off.shape[0]
        px = (np.stack([gu.ravel(), gv.ravel()], axis=1)[:, None, :] + off[None]).reshape(-1, 2)
        v = self._pixel_rays(px)
        C = self._C
        z = m.world[2]
        rr = m.diameter_m / 2
        if z >= 0.0:
            P = C + ((z - C[2]) / v[:, 2])[:, None] * v
            inside = np.hypot(P[:, 0] - m.world[0], P[:, 1] - m.world[1]) <= rr
            cov = inside.reshape(-1, ns).mean(axis=1)
            tex = 1.0 + 0.02 * _sample(self._tex_fine, P[:, 0], P[:, 1], 0.003)
            rad_s = self._ambient * E_AIR * MARKER_ALBEDO_BGR[None, :] * tex[:, None]
        else:
            S = C - (C[2] / v[:, 2])[:, None] * v
            wdir = refract(v, _UP, 1.0 / self._n)
            path = z / wdir[:, 2]
            P = S + path[:, None] * wdir
            inside = np.hypot(P[:, 0] - m.world[0], P[:, 1] - m.world[1]) <= rr
            cov = inside.reshape(-1, ns).mean(axis=1)
            rad_s = _lit_underwater(MARKER_ALBEDO_BGR, np.full(path.shape, -z),
                                    np.ones(path.shape), path, self._ambient)
        wsum = inside.reshape(-1, ns, 1)
        rad = (rad_s.reshape(-1, ns, 3) * wsum).sum(axis=1) / np.maximum(wsum.sum(axis=1), 1)
        return _MarkerLayer(m, rect, cov.reshape(h, w).astype(np.float32),
                            rad.reshape(h, w, 3).astype(np.float32), z)

    def _prepare_ripple_marker(self, m: Marker) -> _RippleMarker | None:
        """Flat-surface geometry of a bottom marker's box, for per-frame ripple re-tracing."""
        shift_px = self._ripple_shift_px(-m.world[2])
        rect = self._marker_box(m, 3.0 + shift_px)
        if rect is None:
            return None
        sy, sx = rect.slices()
        v = self._rays[sy, sx].reshape(-1, 3).astype(np.float64)
        C = self._C
        S = C - (C[2] / v[:, 2])[:, None] * v
        z = m.world[2]
        w0 = refract(v, _UP, 1.0 / self._n)
        path = z / w0[:, 2]
        p0 = (S + path[:, None] * w0)[:, :2]
        gu, gv = np.meshgrid(np.arange(rect.x0, rect.x1, dtype=np.float64),
                             np.arange(rect.y0, rect.y1, dtype=np.float64))
        off = _offsets(4)
        px = (np.stack([gu.ravel(), gv.ravel()], axis=1)[:, None, :] + off[None]).reshape(-1, 2)
        vs = self._pixel_rays(px)
        Ss = C - (C[2] / vs[:, 2])[:, None] * vs
        ws = refract(vs, _UP, 1.0 / self._n)
        sub = (Ss + (z / ws[:, 2])[:, None] * ws)[:, :2].reshape(-1, off.shape[0], 2)
        rad = _lit_underwater(MARKER_ALBEDO_BGR, np.full(path.shape, -z), np.ones(path.shape),
                              path, self._ambient)
        h, w = rect.shape
        diag = np.linalg.norm(sub[:, 0] - sub[:, -1], axis=1)  # 0.75 √2 px apart
        fp = float(np.median(diag)) / (0.75 * math.sqrt(2))
        return _RippleMarker(m, rect, v, S, p0, sub, fp, rad.reshape(h, w, 3).astype(np.float32))

    def _draw_tape(self, cov_o: F32Array, col_o: F32Array) -> None:
        """The red-and-white measuring tape (25 mm wide, 100 mm bands) at z = +2 mm, at 4×4."""
        assert self.scene.tape is not None
        (x0, y0), (x1, y1) = self.scene.tape
        e0 = np.array([x0, y0])
        along = np.array([x1 - x0, y1 - y0])
        length = float(np.linalg.norm(along))
        along /= length
        perp = np.array([-along[1], along[0]])
        half_w = self.scene.tape_width_m / 2
        z = 0.002
        s = np.linspace(0.0, length, max(2, int(length / 0.01)))
        line = np.stack([x0 + s * along[0], y0 + s * along[1], np.full_like(s, z)], axis=1)
        px = self.camera.project(line)
        mask = np.zeros((self.height, self.width), np.uint8)
        width_px = half_w * 2 * self._f_px / (self._C[2] - z)
        cv2.polylines(mask, [np.round(px * 16).astype(np.int32)], False, 255,
                      thickness=math.ceil(width_px + 6), lineType=cv2.LINE_8, shift=4)
        yy, xx = np.nonzero(mask)
        if yy.size == 0:
            return
        off = _offsets(4)
        ns = off.shape[0]
        pxs = (np.stack([xx, yy], axis=1)[:, None, :] + off[None]).reshape(-1, 2)
        v = self._pixel_rays(pxs)
        P = self._C + ((z - self._C[2]) / v[:, 2])[:, None] * v
        d = P[:, :2] - e0
        sa = d @ along
        sp = d @ perp
        inside = (np.abs(sp) <= half_w) & (sa >= 0.0) & (sa <= length)
        red = (np.floor(sa / 0.1).astype(np.int64) % 2) == 0
        alb = np.where(red[:, None], np.array([[0.09, 0.11, 0.78]]), np.array([[0.84, 0.85,
                                                                                 0.86]]))
        tex = 1.0 + 0.03 * _sample(self._tex_fine, P[:, 0], P[:, 1], 0.002)
        rad_s = self._ambient * E_AIR * alb * tex[:, None]
        ins = inside.reshape(-1, ns, 1)
        cov = ins.mean(axis=1)[:, 0]
        rad = (rad_s.reshape(-1, ns, 3) * ins).sum(axis=1) / np.maximum(ins.sum(axis=1), 1)
        c = cov[:, None].astype(np.float32)
        col_o[yy, xx] = (1 - c) * col_o[yy, xx] + c * rad
        cov_o[yy, xx] = 1 - (1 - cov_o[yy, xx]) * (1 - cov)

    def _build_noise_bank(self) -> None:
        """``NOISE_BANK_SIZE`` full-frame Gaussian noise images, as saturating (+, −) parts."""
        self._noise_pos: list[U8Array] = []
        self._noise_neg: list[U8Array] = []
        sigma = float(self.scenario.noise_dn)
        if sigma <= 0:
            return
        q = (np.arange(65536) + 0.5) / 65536.0
        g = np.clip(np.rint(ndtri(q) * sigma), -255, 255).astype(np.int16)
        lut_pos = np.maximum(g, 0).astype(np.uint8)
        lut_neg = np.maximum(-g, 0).astype(np.uint8)
        rng = np.random.default_rng([self.seed, 0x401CE])
        shape = (self.height + NOISE_PAD_PX, self.width + NOISE_PAD_PX, 3)
        nbytes = int(np.prod(shape)) * 2
        # Half the bank is drawn; the other half is the same noise turned by 180° with the
        # channels swapped, which halves the bank's start-up time.
        for _ in range((NOISE_BANK_SIZE + 1) // 2):
            idx = np.frombuffer(rng.bytes(nbytes), dtype=np.uint16).reshape(shape)
            self._noise_pos.append(np.take(lut_pos, idx))
            self._noise_neg.append(np.take(lut_neg, idx))
        for k in range(NOISE_BANK_SIZE - len(self._noise_pos)):
            self._noise_pos.append(np.ascontiguousarray(self._noise_pos[k][::-1, ::-1, ::-1]))
            self._noise_neg.append(np.ascontiguousarray(self._noise_neg[k][::-1, ::-1, ::-1]))

    # ------------------------------------------------------------------ per frame: underwater
    @staticmethod
    def _pose_matrix(pose: Pose) -> tuple[FloatArray, FloatArray]:
        x, y, z, yaw, roll, pitch = (float(p) for p in pose)
        return rpy_to_matrix(roll, pitch, yaw), np.array([x, y, z])

    def _project_fast(self, pts: FloatArray) -> FloatArray:
        """Pixels (N, 2) of map points (N, 3), as :meth:`RefractiveCamera.project` but with a
        fixed 5 Newton steps for the surface point (good to ~1e-9 m, for boxes and masks)."""
        target = self._towards_camera(np.atleast_2d(pts))
        return self.camera.lens.project((target - self._C) @ self.camera.R_map_cam)

    def _towards_camera(self, P: FloatArray) -> FloatArray:
        """Per map point (N, 3): itself if in air, else the surface point (z = 0) where the
        ray from it to the camera refracts (5 Newton steps)."""
        C = self._C
        target = P.copy()
        wet = P[:, 2] < 0
        if np.any(wet):
            h, d = C[2], -P[wet, 2]
            dxy = P[wet, :2] - C[:2]
            D = np.hypot(dxy[:, 0], dxy[:, 1])
            r = D * h / (h + d)
            n = self._n
            for _ in range(5):
                a = np.hypot(r, h)
                w = np.hypot(D - r, d)
                r = np.clip(r - (r / a - n * (D - r) / w) / (h * h / a**3 + n * d * d / w**3),
                            0.0, D)
            u = dxy / np.maximum(D, 1e-12)[:, None]
            target[wet, :2] = C[:2] + u * r[:, None]
            target[wet, 2] = 0.0
        return target

    def _ripple_shift_px(self, depth_m: float) -> float:
        """A generous bound (px) on how far the ripple moves things ``depth_m`` below."""
        if self._ripple is None:
            return 0.0
        slope = 4.0 * math.tan(self._ripple.rms_slope_rad)
        shift_m = slope * 0.3 * max(depth_m, 0.0)
        return float(shift_m * self._f_px / (self._C[2] + max(depth_m, 0.0) / self._n) + 1.0)

    def _refracted(self, v: FloatArray, t: float) -> tuple[FloatArray, FloatArray]:
        """Surface points (N, 3) and refracted directions (N, 3) of rays, with the ripple."""
        C = self._C
        S = C - (C[2] / v[:, 2])[:, None] * v
        S[:, 2] = 0.0
        nrm = _UP if self._ripple is None else self._ripple.normals(S[:, 0], S[:, 1], t)
        return S, refract(v, nrm, 1.0 / self._n)

    def _body_radiance(self, v: FloatArray, t: float, R: FloatArray,
                       p: FloatArray) -> tuple[BoolArray, FloatArray]:
        """Which rays (N, 3) hit the body cylinder, and the radiance (N, 3) they bring, DN."""
        S, w = self._refracted(v, t)
        o = (S - p) @ R
        d = w @ R
        hx = self.look.body_length_m / 2
        r = self.look.body_radius_m
        a = d[:, 1] ** 2 + d[:, 2] ** 2
        b = 2 * (o[:, 1] * d[:, 1] + o[:, 2] * d[:, 2])
        c = o[:, 1] ** 2 + o[:, 2] ** 2 - r * r
        disc = b * b - 4 * a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            ts = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
            xs = o[:, 0] + ts * d[:, 0]
            side = (disc >= 0) & (ts > 0) & (np.abs(xs) <= hx)
            t_hit = np.where(side, ts, np.inf)
            n_b = np.zeros_like(o)
            n_b[:, 1] = (o[:, 1] + ts * d[:, 1]) / r
            n_b[:, 2] = (o[:, 2] + ts * d[:, 2]) / r
            cap_id = np.zeros(o.shape[0], bool)
            for sgn in (-1.0, 1.0):
                tc = (sgn * hx - o[:, 0]) / d[:, 0]
                yc = o[:, 1] + tc * d[:, 1]
                zc = o[:, 2] + tc * d[:, 2]
                cap = (tc > 0) & (yc * yc + zc * zc <= r * r) & (tc < t_hit)
                t_hit = np.where(cap, tc, t_hit)
                n_b[cap] = (sgn, 0.0, 0.0)
                cap_id |= cap
        hit = np.isfinite(t_hit)
        rad = np.zeros((v.shape[0], 3))
        if np.any(hit):
            th = t_hit[hit]
            nz = n_b[hit] @ R[2]  # z of the normal in map
            depth = -(S[hit, 2] + th * w[hit, 2])
            alb = np.where(cap_id[hit, None], BODY_ALBEDO_BGR * 0.45, BODY_ALBEDO_BGR)
            shade = 0.3 + 0.7 * np.clip(nz, 0.0, 1.0)
            rad[hit] = _lit_underwater(alb, depth, shade, th, self._ambient)
        return hit, rad

    def _vehicle_layer(self, t: float, pose: Pose, red_on: bool,
                       green_on: bool) -> _VehicleLayer | None:
        """The vehicle this frame: body coverage and radiance, and the LEDs' light (DN)."""
        R, p = self._pose_matrix(pose)
        lk = self.look
        hx, r = lk.body_length_m / 2, lk.body_radius_m
        ztop = max(r, lk.led_red[2], lk.led_green[2]) + 0.002
        cb = np.array([[x, y, z] for x in (-hx, hx) for y in (-r, r) for z in (-r, ztop)])
        shift = self._ripple_shift_px(-p[2])
        # One projection for everything: the body's bounding corners, then per strip its 4
        # corners, its centre and 2 points 1 cm off it (for the Jacobian).
        hw, hl, eps = lk.strip_width_m / 2, lk.strip_length_m / 2, 0.01
        strip = np.array([[hw, hl, 0], [hw, -hl, 0], [-hw, -hl, 0], [-hw, hl, 0],
                          [0, 0, 0], [eps, 0, 0], [0, eps, 0]])
        leds = (np.asarray(lk.led_red, float), np.asarray(lk.led_green, float))
        pts_b = np.concatenate([cb, leds[0] + strip, leds[1] + strip])
        px_all = self._project_fast(p + pts_b @ R.T)
        px_c = px_all  # the box holds the body and both strips (wherever the look puts them)
        rect = _rect_from_px(px_c, 4.0 * BLOOM_SIGMA_PX + 2.0 + shift, self.width, self.height)
        body = _rect_from_px(px_c, 2.0 + shift, self.width, self.height)
        if rect is None or body is None:
            return None
        h, w = rect.shape
        layer = _VehicleLayer(rect, float(p[2]), np.zeros((h, w), np.float32),
                              np.zeros((h, w, 3), np.float32), np.zeros((h, w, 3), np.float32))
        bh, bw = body.shape
        sy, sx = body.slices()
        v = self._rays[sy, sx].reshape(-1, 3).astype(np.float64)
        hit, rad = self._body_radiance(v, t, R, p)
        cov = hit.astype(np.float32).reshape(bh, bw)
        rad_img = rad.reshape(bh, bw, 3).astype(np.float32)
        k3 = np.ones((3, 3), np.uint8)
        m8 = hit.reshape(bh, bw).astype(np.uint8)
        ey, ex = np.nonzero(cv2.dilate(m8, k3) != cv2.erode(m8, k3))
        if ey.size:
            off = _offsets(4)
            ns = off.shape[0]
            px = (np.stack([ex + body.x0, ey + body.y0], axis=1)[:, None, :]
                  + off[None]).reshape(-1, 2)
            hs, rs = self._body_radiance(self._pixel_rays(px), t, R, p)
            nh = hs.reshape(-1, ns).sum(axis=1)
            cov[ey, ex] = nh / ns
            rad_img[ey, ex] = rs.reshape(-1, ns, 3).sum(axis=1) / np.maximum(nh, 1)[:, None]
        ys, xs = rect.sub(body)
        layer.cov[ys, xs] = cov
        layer.rad[ys, xs] = rad_img
        for k, (on, colour) in enumerate(((red_on, LED_RED_BGR), (green_on, LED_GREEN_BGR))):
            if on:
                self._add_led(layer, t, R, p, leds[k], colour, px_all[8 + 7 * k:15 + 7 * k])
        return layer

    def _strip_emission(self, xx: npt.NDArray[np.intp], yy: npt.NDArray[np.intp], t: float,
                        R: FloatArray, p: FloatArray, centre: FloatArray, colour: FloatArray,
                        ss: int, ramp: FloatArray) -> FloatArray:
        """Emitted radiance (N, ss, ss, 3) at the ss×ss samples of pixels (xx, yy), DN.

        Each sample stands for a (1/ss)² px square: instead of a 0/1 inside test it takes the
        fraction of that square the strip covers, linearised across each edge (``ramp``: the
        width, m, over which body x and body y change across one sample square). This removes
        the 1/ss px quantisation of the edges, so the centroid is good to ~0.01 px at 6×6.
        """
        lk = self.look
        hw, hl = lk.strip_width_m / 2, lk.strip_length_m / 2
        off = _offsets(ss)
        pxs = (np.stack([xx, yy], axis=1)[:, None, :] + off[None]).reshape(-1, 2)
        S, wdir = self._refracted(self._pixel_rays(pxs), t)
        o = (S - p) @ R
        d = wdir @ R
        with np.errstate(invalid="ignore", divide="ignore"):
            tl = (centre[2] - o[:, 2]) / d[:, 2]
        xb = o[:, 0] + tl * d[:, 0] - centre[0]
        yb = o[:, 1] + tl * d[:, 1] - centre[1]
        cov = (np.clip((hw - np.abs(xb)) / ramp[0] + 0.5, 0.0, 1.0)
               * np.clip((hl - np.abs(yb)) / ramp[1] + 0.5, 0.0, 1.0))
        inside = (tl > 0) & (cov > 0)
        em = np.zeros((pxs.shape[0], 3))
        if np.any(inside):
            em[inside] = (colour[None, :] * cov[inside, None]
                          * np.exp(-ABSORPTION_BGR[None, :] * tl[inside, None]))
        return em.reshape(-1, ss, ss, 3)

    def _ripple_offset_px(self, t: float, R: FloatArray, p: FloatArray, centre: FloatArray,
                          q: FloatArray) -> FloatArray:
        """Where the ripple moves the image of a strip centre this frame, relative to its
        flat-surface projection ``q[0]`` (px; two Newton steps on the strip plane, with the
        Jacobian from ``q[1]``, ``q[2]``: the projections of points 1 cm along body x, y)."""
        if self._ripple is None:
            return np.zeros(2)
        eps = 0.01
        J = np.stack([(q[1] - q[0]) / eps, (q[2] - q[0]) / eps], axis=1)
        px = q[0].copy()
        for _ in range(2):
            S, wdir = self._refracted(self.camera.rays(px[None, :]), t)
            o = (S[0] - p) @ R
            d = wdir[0] @ R
            tl = (centre[2] - o[2]) / d[2]
            err = np.array([o[0] + tl * d[0] - centre[0], o[1] + tl * d[1] - centre[1]])
            px = px - J @ err
        return np.asarray(px - q[0], dtype=np.float64)

    def _add_led(self, layer: _VehicleLayer, t: float, R: FloatArray, p: FloatArray,
                 centre: FloatArray, colour: FloatArray, proj: FloatArray, ss: int = 6) -> None:
        """Trace one emissive strip at ss×ss samples per pixel into ``layer.light`` (DN).

        Only pixels near the strip's image are traced: its projected outline ``proj[:4]``
        (moved by the ripple's offset at its centre, from ``proj[4:]``), grown by 2 px, and
        grown again while any light reaches the border of the traced region, so nothing of the
        strip is cut off. The lens PSF is applied to the samples *before* they are integrated
        over the pixels, as in a real camera: blurring after pixel integration would keep the
        pixel-locking of a strip narrower than a pixel (centroid errors up to ~0.15 px).
        """
        if not np.all(np.isfinite(proj)):
            return
        px = proj[:4] + self._ripple_offset_px(t, R, p, centre, proj[4:])
        J = np.stack([proj[5] - proj[4], proj[6] - proj[4]], axis=1) / 0.01  # px per m
        G = np.linalg.inv(J)  # rows: gradients of body x, body y over the image, m per px
        ramp = np.abs(G).sum(axis=1) / ss
        rect = layer.rect
        h, w = rect.shape
        poly = np.round((px - [rect.x0, rect.y0]) * 16).astype(np.int32)
        mask = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(mask, poly, 255, lineType=cv2.LINE_8, shift=4)
        mask = _u8(cv2.dilate(mask, np.ones((5, 5), np.uint8)))
        done = np.zeros((h, w), np.uint8)
        k3 = np.ones((3, 3), np.uint8)
        parts: list[tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], FloatArray]] = []
        for _ in range(6):
            todo = (mask > 0) & (done == 0)
            yy, xx = np.nonzero(todo)
            if yy.size == 0:
                break
            em = self._strip_emission(xx + rect.x0, yy + rect.y0, t, R, p, centre, colour, ss,
                                      ramp)
            parts.append((yy, xx, em))
            done |= todo.astype(np.uint8)
            on = em.reshape(em.shape[0], -1).max(axis=1) > 0
            inner = cv2.erode(done, k3, borderType=cv2.BORDER_CONSTANT, borderValue=0)
            if not np.any(inner[yy[on], xx[on]] == 0):
                break
            mask = _u8(cv2.dilate(done, np.ones((5, 5), np.uint8)))
        if not parts:
            return
        # The samples on a fine grid over the traced pixels (+ the PSF's reach), blurred, then
        # integrated over each pixel.
        pad = math.ceil(3 * PSF_SIGMA_PX)
        ys = np.concatenate([q[0] for q in parts])
        xs = np.concatenate([q[1] for q in parts])
        y0, y1 = max(int(ys.min()) - pad, 0), min(int(ys.max()) + pad + 1, h)
        x0, x1 = max(int(xs.min()) - pad, 0), min(int(xs.max()) + pad + 1, w)
        blocks = np.zeros((y1 - y0, ss, x1 - x0, ss, 3), np.float32)
        for yy, xx, em in parts:
            blocks[yy - y0, :, xx - x0, :] = em
        fine = _f32(cv2.GaussianBlur(blocks.reshape((y1 - y0) * ss, (x1 - x0) * ss, 3), (0, 0),
                                     PSF_SIGMA_PX * ss, borderType=cv2.BORDER_CONSTANT))
        layer.light[y0:y1, x0:x1] += _f32(cv2.resize(fine, (x1 - x0, y1 - y0),
                                                     interpolation=cv2.INTER_AREA))  # means

    def _ripple_marker_layer(self, rm: _RippleMarker, t: float) -> _MarkerLayer:
        """A bottom marker re-traced through the rippled surface at time t (edges at 4×4)."""
        assert self._ripple is not None
        nrm = self._ripple.normals(rm.s[:, 0], rm.s[:, 1], t)
        wdir = refract(rm.v, nrm, 1.0 / self._n)
        z = rm.marker.world[2]
        pc = (rm.s + (z / wdir[:, 2])[:, None] * wdir)[:, :2]
        delta = pc - rm.p0
        mc = np.array(rm.marker.world[:2])
        rr = rm.marker.diameter_m / 2
        dist = np.linalg.norm(pc - mc, axis=1)
        cov = (dist < rr).astype(np.float64)
        edge = np.abs(dist - rr) < 1.5 * rm.footprint_m
        if np.any(edge):
            q = rm.sub[edge] + delta[edge, None, :] - mc
            cov[edge] = (np.einsum("nkc,nkc->nk", q, q) < rr * rr).mean(axis=1)
        h, w = rm.rect.shape
        return _MarkerLayer(rm.marker, rm.rect, cov.reshape(h, w).astype(np.float32), rm.rad, z)

    def _caustic_boost(self, cs: _Caustic, t: float) -> F32Array:
        """Relative brightening (h, w) of the floor by the ripple's caustics in one light pool."""
        assert self._ripple is not None
        lap = self._ripple.laplacian(cs.xy[:, 0], cs.xy[:, 1], t)
        # Light from above, refracted by the wavy surface, is focused where the surface is
        # concave: to first order the floor's irradiance is 1 / |1 − f| with
        # f = −d (1 − 1/n) ∇²h (bright caustic lines where f → 1, darker where f < 0).
        depth = self.scene.tank.depth_m
        f = -lap * depth * (1.0 - 1.0 / self._n)
        boost = 1.0 / np.maximum(np.abs(1.0 - f), 0.3) - 1.0
        h, w = cs.rect.shape
        return (cs.gain * boost.reshape(h, w) * cs.weight).astype(np.float32)

    def _underwater_deltas(self, t: float, pose: Pose, red_on: bool,
                           green_on: bool) -> list[tuple[_Rect, F32Array]]:
        """Changes (DN, after blur) of the boxes where something underwater moves this frame."""
        layers: list[_MarkerLayer | _VehicleLayer | _Caustic] = []
        layers += [self._ripple_marker_layer(rm, t) for rm in self._ripple_markers]
        layers += self._caustics
        veh = self._vehicle_layer(t, pose, red_on, green_on)
        if veh is not None:
            layers.append(veh)
        out: list[tuple[_Rect, F32Array]] = []
        for rect, idx in _merge([lay.rect for lay in layers]):
            group = [layers[i] for i in idx]
            statics = [s for s in self._static_markers if s.rect.overlaps(rect)]
            sy, sx = rect.slices()
            base = self._under[sy, sx].copy()
            for s in statics:
                ys, xs = rect.sub(s.rect)
                ys_s, xs_s = s.rect.sub(rect)
                c = s.cov[ys_s, xs_s][..., None]
                base[ys, xs] = (1 - c) * base[ys, xs] + c * s.rad[ys_s, xs_s]
            U = self._under[sy, sx].copy()
            for cs in (g for g in group if isinstance(g, _Caustic)):
                ys, xs = rect.sub(cs.rect)
                U[ys, xs] *= 1.0 + self._caustic_boost(cs, t)[..., None]
            solids = [g for g in group if not isinstance(g, _Caustic)] + statics
            solids.sort(key=lambda g: g.z)
            light = None
            for g in solids:
                ys, xs = rect.sub(g.rect)
                ys_g, xs_g = g.rect.sub(rect)
                c = g.cov[ys_g, xs_g][..., None]
                U[ys, xs] = (1 - c) * U[ys, xs] + c * g.rad[ys_g, xs_g]
                if isinstance(g, _VehicleLayer):
                    light = np.zeros_like(U)
                    light[ys, xs] = g.light[ys_g, xs_g]
                elif light is not None:  # a marker above the vehicle hides its LEDs
                    light[ys, xs] *= 1 - c
            gain = self._gain[sy, sx][..., None]
            delta = _smooth_psf(gain * (U - base), bloom=False)
            if light is not None and np.any(light):
                lit = gain * light  # already through the PSF: add the bloom only
                halo = cv2.GaussianBlur(lit, (0, 0), BLOOM_SIGMA_PX,
                                        borderType=cv2.BORDER_REPLICATE)
                delta += (1.0 - BLOOM_FRACTION) * lit + BLOOM_FRACTION * halo
            out.append((rect, delta))
        return out

    # ------------------------------------------------------------------ per frame: glare
    def _draw_glint(self, rng: np.random.Generator) -> _Glint:
        """A ceiling light: its size in the image 5–50 px, some elongated, drifting path."""
        height = float(rng.uniform(4.0, 7.0))
        dist = self._C[2] + height
        size_px = float(np.exp(rng.uniform(math.log(5.0), math.log(50.0))))
        tube = rng.random() < 0.35
        half = 0.5 * size_px * dist / self._f_px
        if tube:
            aspect = float(rng.uniform(3.0, 7.0))
            half_a, half_b, power = half, half / aspect, 6.0
        else:
            half_a = half * float(rng.uniform(1.0, 1.4))
            half_b, power = half, 2.0
        r_max = self.scene.tank.radius_m - 0.25
        centre_r = float(rng.uniform(0.0, 0.55 * r_max))
        centre_a = float(rng.uniform(-math.pi, math.pi))
        centre = np.array([centre_r * math.cos(centre_a), centre_r * math.sin(centre_a)])
        amp = rng.uniform(0.3, 1.0, 2) * (r_max - centre_r) / math.sqrt(2)
        return _Glint(
            height_m=height, half_a=half_a, half_b=half_b, power=power,
            angle0=float(rng.uniform(-math.pi, math.pi)),
            spin=float(rng.normal(0.0, 0.01)),
            centre=centre, amp=amp,
            omega=2 * math.pi / rng.uniform(30.0, 90.0, 2),
            phase=rng.uniform(0.0, 2 * math.pi, 2),
            brightness=float(rng.uniform(1500.0, 6000.0)),
        )

    def _glare_deltas(self, t: float) -> list[tuple[_Rect, F32Array]]:
        """The specular reflections of the ceiling lights on the (rippled) surface.

        Each pixel's ray is mirrored about the local surface normal and followed to the
        ceiling; where it lands on a lamp the pixel sees the lamp, × the Fresnel reflectance.
        """
        out: list[tuple[_Rect, F32Array]] = []
        if not self._glints:
            return out
        C = self._C.astype(np.float32)
        cz = float(C[2])
        rf0 = float(_fresnel(np.array([1.0]), self._n)[0])
        spread = 0.0 if self._ripple is None else 2.0 * 2 * math.tan(self._ripple.rms_slope_rad)
        white = np.array([0.93, 0.97, 1.0], np.float32)
        for g in self._glints:
            spec = g.centre + g.amp * np.sin(g.omega * t + g.phase)  # specular point, flat
            scale = (cz + g.height_m) / cz
            lamp = (self._C[:2] + (spec - self._C[:2]) * scale).astype(np.float32)
            ext = max(g.half_a, g.half_b) / scale + spread * cz * g.height_m / (cz + g.height_m)
            pts = np.array([[spec[0] + dx, spec[1] + dy, 0.0]
                            for dx, dy in ((-ext, -ext), (ext, -ext), (ext, ext), (-ext, ext))])
            px = self.camera.project(pts)
            rect = _rect_from_px(px, 4 * BLOOM_SIGMA_PX + 2, self.width, self.height)
            core = _rect_from_px(px, 1.0, self.width, self.height)
            if rect is None or core is None:
                continue
            sy, sx = core.slices()
            gain = self._glare_gain[sy, sx]
            if not np.any(gain > 0):
                continue
            # Traced on every other pixel (glare is a disturbance, not a measurement), then
            # interpolated; the full-resolution gain keeps the tape's and markers' edges crisp.
            st = GLARE_STRIDE
            sel = gain[::st, ::st].ravel() > 0
            hh, ww = gain[::st, ::st].shape
            v = self._rays[sy, sx][::st, ::st].reshape(-1, 3)[sel]
            S = C[:2] - (cz / v[:, 2])[:, None] * v[:, :2]
            if self._ripple is None:
                gx = np.zeros(v.shape[0], np.float32)
                gy = gx
            else:
                c = np.cos(self._ripple._arg(S[:, 0], S[:, 1], t))
                gx = self._ripple._gx32 @ c
                gy = self._ripple._gy32 @ c
            nz = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)
            nx = -gx * nz
            ny = -gy * nz
            vn = v[:, 0] * nx + v[:, 1] * ny + v[:, 2] * nz  # < 0
            rz = v[:, 2] - 2.0 * vn * nz
            k = g.height_m / np.maximum(rz, 1e-6)
            qx = S[:, 0] + k * (v[:, 0] - 2.0 * vn * nx) - lamp[0]
            qy = S[:, 1] + k * (v[:, 1] - 2.0 * vn * ny) - lamp[1]
            ang = g.angle0 + g.spin * t
            ca, sa = math.cos(ang), math.sin(ang)
            qa = ((ca * qx + sa * qy) / g.half_a) ** 2
            qb = ((-sa * qx + ca * qy) / g.half_b) ** 2
            rho = np.sqrt(qa + qb) if g.power == 2.0 else (qa ** 3 + qb ** 3) ** (1.0 / 6.0)
            edge = st * (cz + g.height_m) / self._f_px / min(g.half_a, g.half_b)
            cov = np.clip((1.0 - rho) / edge + 0.5, 0.0, 1.0)
            cov[rz <= 0] = 0.0
            lit = cov > 0
            if not np.any(lit):
                continue
            val = np.zeros(hh * ww, np.float32)
            bright = g.brightness / rf0 * _fresnel(-vn[lit].astype(np.float64), self._n)
            val[np.flatnonzero(sel)[lit]] = cov[lit] * bright
            h, w = core.shape
            full = _f32(cv2.resize(val.reshape(hh, ww), (ww * st, hh * st),
                                   interpolation=cv2.INTER_LINEAR))[:h, :w]
            img = np.zeros((*rect.shape, 3), np.float32)
            img[rect.sub(core)] = (full * gain)[..., None] * white
            out.append((rect, _smooth_psf(img, True)))
        return out

    # ------------------------------------------------------------------ caustics
    def _build_caustics(self, rng: np.random.Generator, n_pools: int = 3) -> list[_Caustic]:
        """Pools of ceiling light on the tank floor where the ripple draws caustics."""
        pools: list[_Caustic] = []
        tank = self.scene.tank
        C = self._C
        for _ in range(n_pools):
            r = float(rng.uniform(0.3, 1.8))
            a = float(rng.uniform(-math.pi, math.pi))
            centre = np.array([r * math.cos(a), r * math.sin(a), -tank.depth_m])
            radius = float(rng.uniform(0.4, 0.7))
            ang = np.linspace(0, 2 * math.pi, 24, endpoint=False)
            ring = centre + radius * np.stack([np.cos(ang), np.sin(ang), 0 * ang], axis=1)
            rect = _rect_from_px(self.camera.project(ring), 2.0, self.width, self.height)
            if rect is None:
                continue
            sy, sx = rect.slices()
            v = self._rays[sy, sx].reshape(-1, 3).astype(np.float64)
            wet = self._ids[sy, sx].ravel() >= _FLOOR
            S = C - (C[2] / v[:, 2])[:, None] * v
            wdir = refract(v, _UP, 1.0 / self._n)
            P = S + (-tank.depth_m / wdir[:, 2])[:, None] * wdir
            dd = np.hypot(P[:, 0] - centre[0], P[:, 1] - centre[1]) / radius
            weight = np.where(wet, np.clip(1.0 - dd * dd, 0.0, 1.0) ** 2, 0.0)
            h, w = rect.shape
            pools.append(_Caustic(rect, P[:, :2], weight.reshape(h, w).astype(np.float32),
                                  float(rng.uniform(0.6, 0.9))))
        return pools


def _debris_reach(d: Box | Pipe | Dome) -> tuple[float, float, float]:
    """Centre (x, y) and a radius (m) on the floor outside which no ray landing there can have
    met the object on its way down (bounding radius + 1.2 × its height)."""
    if isinstance(d, Box):
        bound = math.hypot(d.size_lwh[0], d.size_lwh[1]) / 2
        return d.center_xy[0], d.center_xy[1], bound + 1.2 * d.size_lwh[2] + 0.01
    if isinstance(d, Pipe):
        cx = (d.start_xy[0] + d.end_xy[0]) / 2
        cy = (d.start_xy[1] + d.end_xy[1]) / 2
        half = math.hypot(d.end_xy[0] - d.start_xy[0], d.end_xy[1] - d.start_xy[1]) / 2
        return cx, cy, half + d.radius_m + 1.2 * 2 * d.radius_m + 0.01
    return d.center_xy[0], d.center_xy[1], d.base_radius_m + 1.2 * d.height_m + 0.01


def _hit_debris(d: Box | Pipe | Dome, S: FloatArray, w: FloatArray,
                floor: float) -> tuple[FloatArray, npt.NDArray[np.int8], FloatArray]:
    """Distance along ``w`` from ``S`` to a debris object (inf if missed), its surface id and
    the z of its normal at the hit."""
    N = S.shape[0]
    ids = np.zeros(N, np.int8)
    nz = np.zeros(N)
    with np.errstate(invalid="ignore", divide="ignore"):
        if isinstance(d, Box):
            c, s = math.cos(d.yaw_rad), math.sin(d.yaw_rad)
            ox = S[:, 0] - d.center_xy[0]
            oy = S[:, 1] - d.center_xy[1]
            o = np.stack([c * ox + s * oy, -s * ox + c * oy, S[:, 2] - floor], axis=1)
            dl = np.stack([c * w[:, 0] + s * w[:, 1], -s * w[:, 0] + c * w[:, 1], w[:, 2]], axis=1)
            lo = np.array([-d.size_lwh[0] / 2, -d.size_lwh[1] / 2, 0.0])
            hi = np.array([d.size_lwh[0] / 2, d.size_lwh[1] / 2, d.size_lwh[2]])
            t1 = (lo - o) / dl
            t2 = (hi - o) / dl
            tmin = np.minimum(t1, t2)
            tmax = np.maximum(t1, t2)
            t_near = tmin.max(axis=1)
            t_far = tmax.min(axis=1)
            axis = tmin.argmax(axis=1)
            hit = (t_near <= t_far) & (t_near > 0)
            ids[:] = np.choose(axis, [_BOX_SIDE_X, _BOX_SIDE_Y, _BOX_TOP]).astype(np.int8)
            nz = (axis == 2).astype(np.float64)
            return np.where(hit, t_near, np.inf), ids, nz
        if isinstance(d, Pipe):
            p0 = np.array([d.start_xy[0], d.start_xy[1], floor + d.radius_m])
            p1 = np.array([d.end_xy[0], d.end_xy[1], floor + d.radius_m])
            ax = p1 - p0
            length = float(np.linalg.norm(ax))
            ax /= length
            o = S - p0
            o_p = o - (o @ ax)[:, None] * ax
            w_p = w - (w @ ax)[:, None] * ax
            a = np.einsum("ij,ij->i", w_p, w_p)
            b = 2 * np.einsum("ij,ij->i", o_p, w_p)
            cc = np.einsum("ij,ij->i", o_p, o_p) - d.radius_m ** 2
            disc = b * b - 4 * a * cc
            th = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
            along = o @ ax + th * (w @ ax)
            hit = (disc >= 0) & (th > 0) & (along >= 0) & (along <= length)
            nrm = (o_p + th[:, None] * w_p) / d.radius_m
            ids[:] = _PIPE
            return np.where(hit, th, np.inf), ids, nrm[:, 2]
        # Dome: a spherical cap standing on the floor.
        rs = d.sphere_radius_m
        ctr = np.array([d.center_xy[0], d.center_xy[1], floor + d.height_m - rs])
        o = S - ctr
        b = 2 * np.einsum("ij,ij->i", o, w)
        cc = np.einsum("ij,ij->i", o, o) - rs * rs
        disc = b * b - 4 * cc
        th = (-b - np.sqrt(np.maximum(disc, 0))) / 2
        P = S + th[:, None] * w
        hit = (disc >= 0) & (th > 0) & (P[:, 2] >= floor)
        ids[:] = _DOME
        return np.where(hit, th, np.inf), ids, (P[:, 2] - ctr[2]) / rs
