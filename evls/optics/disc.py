"""Sub-pixel centres of the blue disc markers, with the perspective/refraction bias removed.

An operator's click lands within a few pixels of a disc; the camera fit needs its centre to
~0.1 px. :func:`refine_disc` finds the blue disc near the click, takes the coverage-weighted
centroid of its image (anti-aliased edge pixels count by how much of them is blue, which is
what makes the centroid sub-pixel), and then removes the **centroid bias**: the centroid of an
imaged disc is not the image of the disc's centre. Perspective (the near side of the disc is
magnified more), the fish-eye's radial compression and, for the discs under water, refraction
all skew the image; localization.md §2 puts the bias at 0.2–0.5 px, more than the centroid's
noise. With a camera guess the disc's boundary circle is projected through the same forward
model as everything else, the centroid of that predicted image is computed, and the
difference ``predicted centroid − projected centre`` is subtracted.

The discs are assumed horizontal (floating at the surface, or hanging level at depth D),
centred on the marker's world position.

:func:`refine_markers` alternates the camera fit and the refinement, since each needs the
other: the bias depends on the camera pose, the pose on the refined centres.

Frames and units: raw image pixels (OpenCV convention, the centre of the top-left pixel is
(0, 0)); ``map`` metres; image values in digital numbers (DN, 0–255).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from evls.optics.camera import RefractiveCamera
from evls.optics.camera_fit import CameraFit, fit_camera
from evls.optics.lens import Lens
from evls.optics.markers import MarkerSpec
from evls.optics.refraction import N_WATER

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

MIN_CONTRAST_DN = 15.0
"""Least blue dominance (DN) of a disc over its surroundings to count as found."""

MIN_AREA_PX = 12.0
"""Smallest blob (px²) taken for a disc."""

_BOUNDARY_SAMPLES = 1440
"""Points on the projected boundary circle: the polygon's centroid then matches the smooth
curve's to ~1e-6 px."""


@dataclass(frozen=True)
class DiscFit:
    """A refined disc marker.

    Attributes:
        center_px: refined image of the disc's centre, raw px (``centroid_px − bias_px``).
        centroid_px: coverage-weighted centroid of the disc's image, raw px.
        bias_px: predicted (centroid − image of the centre) that was subtracted, px; (0, 0)
            without a camera guess.
        area_px: coverage-weighted area of the blob, px².
        predicted_area_px: area of the disc's predicted image, px² (None without a camera).
        contrast_dn: blue dominance of the disc over its surroundings, DN.
        quality: 0–1: contrast over 10σ of the noise (capped at 1) × how well the disc is
            explained: by the aligned prediction (1 − relative coverage mismatch) with a
            camera, by a filled ellipse of the same moments without.
    """

    center_px: tuple[float, float]
    centroid_px: tuple[float, float]
    bias_px: tuple[float, float]
    area_px: float
    predicted_area_px: float | None
    contrast_dn: float
    quality: float


def blue_dominance(image_bgr: npt.NDArray[np.generic]) -> npt.NDArray[np.float32]:
    """``B − max(G, R)`` per pixel (DN): high on blue, ~0 on grey, white and glare."""
    img = np.asarray(image_bgr, dtype=np.float32)
    return img[..., 0] - np.maximum(img[..., 1], img[..., 2])


@dataclass(frozen=True)
class DiscCandidate:
    """A blue disc found without a click: a suggestion for the operator, not a refined centre.

    Attributes:
        center_px: the centre of the disc's largest inscribed circle, raw px (within ~1 px of
            the centre of a whole disc, 2–3 px of a lower disc partly hidden behind the one
            above it; a click there is then refined by :func:`refine_disc`).
        radius_px: that circle's radius, px.
    """

    center_px: tuple[float, float]
    radius_px: float


def find_disc_candidates(image_bgr: npt.NDArray[np.generic], *, min_radius_px: float = 3.0,
                         max_count: int = 24) -> list[DiscCandidate]:
    """Every blue disc in the image, largest first (the calibration page's auto-suggest).

    A global threshold on the blue dominance (halfway between the image's median and its
    99.9th percentile, and at least twice :data:`MIN_CONTRAST_DN`), then the peaks of the
    distance transform of the blue mask: a surface disc and the disc below it often touch in
    the image and form one blob, but each keeps its own inscribed-circle peak. Peaks under a
    third of the largest radius are left out (fragments of a disc cut by glare or a tape).

    Args:
        image_bgr: (H, W, 3) raw camera image, BGR.
        min_radius_px: smallest inscribed radius taken for a disc, px.
        max_count: at most this many candidates.

    Returns:
        The candidates, by decreasing radius.
    """
    img = np.asarray(image_bgr)
    if img.ndim != 3 or img.shape[2] < 3:
        return []
    dom = blue_dominance(img[..., :3])
    lo, hi = np.percentile(dom, [50.0, 99.9])
    thr = max(2.0 * MIN_CONTRAST_DN, 0.5 * float(lo + hi))
    mask = (dom > thr).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    peaks = (dist >= min_radius_px) & (dist >= cv2.dilate(dist, np.ones((5, 5), np.uint8)))
    ys, xs = np.nonzero(peaks)
    order = np.argsort(-dist[ys, xs], kind="stable")
    out: list[DiscCandidate] = []
    for k in order:
        x, y, r = float(xs[k]), float(ys[k]), float(dist[ys[k], xs[k]])
        if out and r < out[0].radius_px / 3.0:
            break
        # A plateau or a ridge has many maxima: keep one per disc (none inside a bigger one).
        if any(math.hypot(x - c.center_px[0], y - c.center_px[1]) < max(r, c.radius_px)
               for c in out):
            continue
        out.append(DiscCandidate((x, y), r))
        if len(out) >= max_count:
            break
    return out


_DISC_IMAGES: dict[tuple[int, tuple[float, ...], float],
                   tuple[RefractiveCamera, tuple[FloatArray, float, FloatArray]]] = {}
"""disc_image's answers for the camera in use (start-up refines the same eight discs on 20
frames with one camera guess: 8 predictions of 7 neighbours each per frame, all the same)."""


def _disc_image_of(camera: RefractiveCamera, world: FloatArray, diameter_m: float,
                   ) -> tuple[FloatArray, float, FloatArray]:
    """:func:`disc_image`, remembered per camera object (read-only arrays)."""
    key = (id(camera), tuple(float(v) for v in world), float(diameter_m))
    hit = _DISC_IMAGES.get(key)
    if hit is not None and hit[0] is camera:  # the very object: an id is reused after GC
        return hit[1]
    b, area, c = disc_image(camera, world, diameter_m)
    b.setflags(write=False)
    c.setflags(write=False)
    if len(_DISC_IMAGES) >= 256:
        _DISC_IMAGES.clear()
    _DISC_IMAGES[key] = (camera, (b, area, c))
    return b, area, c


def disc_image(camera: RefractiveCamera, marker_world: npt.ArrayLike, diameter_m: float,
               ) -> tuple[FloatArray, float, FloatArray]:
    """The predicted image of a horizontal disc: boundary polygon, area and area centroid.

    Args:
        camera: the camera (through refraction for a disc below the surface).
        marker_world: (3,) the disc's centre in ``map``, m.
        diameter_m: the disc's diameter, m.

    Returns:
        ``(boundary (K, 2) px, area px², centroid (2,) px)``.
    """
    c = np.asarray(marker_world, dtype=np.float64)
    phi = np.linspace(0.0, 2.0 * np.pi, _BOUNDARY_SAMPLES, endpoint=False)
    r = 0.5 * diameter_m
    ring = np.c_[c[0] + r * np.cos(phi), c[1] + r * np.sin(phi), np.full(phi.size, c[2])]
    b = camera.project(ring)
    # Shoelace: a uniform region's intensity centroid is its area centroid.
    x, y = b[:, 0], b[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = 0.5 * float(np.sum(cross))
    cx = float(np.sum((x + xn) * cross)) / (6.0 * area)
    cy = float(np.sum((y + yn) * cross)) / (6.0 * area)
    return b, abs(area), np.array([cx, cy])


def refine_disc(
    image_bgr: npt.NDArray[np.generic],
    click_px: npt.ArrayLike,
    camera_guess: RefractiveCamera | None,
    marker_world: npt.ArrayLike,
    diameter_m: float = 0.3,
    n: float | None = None,
    *,
    search_radius_px: float = 25.0,
    others: Sequence[tuple[npt.ArrayLike, float]] = (),
    reasons: list[str] | None = None,
) -> DiscFit | None:
    """Find the blue disc under or near a click and return its bias-corrected centre.

    Detection: blue-dominance image ``B − max(G, R)`` in a window around the click; a
    threshold halfway between the disc's and the background's levels (Otsu, then one isodata
    step); the connected component containing the click, or else the one nearest to it within
    ``search_radius_px``.

    Without a camera the centre is the component's coverage-weighted centroid (interior pixels
    weigh 1, the edge band its fractional blue coverage), uncorrected.

    With a camera the disc's image is predicted (its boundary circle projected, anti-aliased
    coverage by 8×8 supersampled polygon fill) and aligned to the observation: the same
    window, built around the predicted image and shifted by the current offset, measures the
    coverage-weighted centroid of both the image and the prediction, and the offset moves by
    their difference until it stops (2–4 rounds). The result is the projected centre plus the
    offset, which for an isolated disc is exactly ``centroid − (predicted centroid −
    projected centre)``. ``others`` lets the same prediction handle neighbours: in the default
    layout a surface disc and the disc 1 m below it image only ~1 px apart (and overlap for a
    tilted camera); pixels of the other discs' predicted images are left out of the window in
    both the measurement and the prediction, and discs higher up (nearer the camera) hide the
    parts of this one behind them.

    Args:
        image_bgr: (H, W, 3) raw camera image, BGR, uint8 or float DN.
        click_px: (2,) where the operator clicked, raw px.
        camera_guess: a camera for the bias model (and the expected disc size); None skips
            the correction.
        marker_world: (3,) the disc's centre in ``map``, m.
        diameter_m: the disc's diameter, m.
        n: refractive index for the bias model (default: the camera's).
        search_radius_px: how far from the click the disc's nearest pixel may be, px.
        others: the other discs in view, as ``(world centre (3,), diameter m)``; used only with
            a camera.
        reasons: if given, the reason for a ``None`` result is appended to it.

    Returns:
        A :class:`DiscFit`, or None if no disc was found (reason in ``reasons``).
    """

    def fail(why: str) -> None:
        if reasons is not None:
            reasons.append(why)
        logger.debug("refine_disc: %s", why)

    img = np.asarray(image_bgr)
    if img.ndim != 3 or img.shape[2] < 3:
        fail(f"need a colour image (H, W, 3), got shape {img.shape}")
        return None
    H, W = img.shape[:2]
    click = np.asarray(click_px, dtype=np.float64).ravel()[:2]
    world = np.asarray(marker_world, dtype=np.float64).ravel()[:3]
    cam = camera_guess
    if cam is not None and n is not None and n != cam.n:
        cam = dataclasses.replace(cam, n=float(n))
    pred: tuple[FloatArray, float, FloatArray] | None = None
    if cam is not None:
        pred = _disc_image_of(cam, world, diameter_m)
        if not np.all(np.isfinite(pred[0])):
            pred = None
    # Window: the click's search radius plus a whole disc either way (its expected radius
    # from the model, else a generous default that is grown if the blob reaches the edge).
    r_exp = 60.0
    if pred is not None:
        r_exp = float(np.max(np.hypot(*(pred[0] - pred[2]).T)))
    half = int(np.ceil(search_radius_px + 2.0 * r_exp + 8.0))
    for _ in range(3):
        found = _find_blob(img, click, half, search_radius_px)
        if isinstance(found, str):
            fail(found)
            return None
        blob = found
        if not blob.touches_window or pred is not None:
            break
        half *= 2
    else:
        fail("the blob is larger than the search window: is this a disc?")
        return None
    comp, dom, x0, y0 = blob.mask, blob.dom, blob.x0, blob.y0
    x1, y1 = x0 + dom.shape[1], y0 + dom.shape[0]
    if ((x0 == 0 and _touches(comp, "left")) or (y0 == 0 and _touches(comp, "top"))
            or (x1 == W and _touches(comp, "right")) or (y1 == H and _touches(comp, "bottom"))):
        fail("the disc is cut by the image border")
        return None

    k3 = np.ones((3, 3), np.uint8)
    inner = cv2.erode(comp, k3, iterations=2).astype(bool)
    if inner.sum() < 4:
        fail("the blob is too small to measure")
        return None
    # The background's blue level, per pixel: the tank behind a disc is rarely uniform (a
    # floor seen through metres of blue-green water, debris, the wall), and a single level
    # would give the ring of background pixels next to the disc a one-sided weight — 10 DN
    # on one side moves the centroid by ~0.5 px. Inpainting every blue blob from its
    # surroundings gives the local level under each edge pixel.
    blue = cv2.dilate(blob.blue, k3, iterations=3)
    bgmap = cv2.inpaint(dom, blue, 5, cv2.INPAINT_TELEA).astype(np.float64)
    fg = float(np.median(dom[inner]))
    contrast = fg - float(np.median(bgmap[inner]))
    if contrast < MIN_CONTRAST_DN:
        fail(f"too little blue contrast ({contrast:.1f} DN)")
        return None
    noise = blob.noise_dn + 1e-6
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    # Observed coverage: the fraction of each pixel that is disc, linear in the blue level
    # between the local background and the disc. A symmetric blur preserves the first moment,
    # so a window a few px wider than the disc holds the centroid of the blurred image.
    # The disc's own level is not uniform either (vignetting, the light's fall-off with the
    # path in water: ~2 DN across a disc of 45 DN contrast). Interior pixels therefore weigh
    # exactly 1 — with a single level the dim side would read < 1 and pull the centroid
    # ~0.1 px towards the bright side — and each edge pixel is scaled by the nearest interior
    # level.
    fgmap = _nearest_interior_level(dom, inner)
    span = np.maximum(fgmap - bgmap, MIN_CONTRAST_DN)
    cov_obs = np.clip((dom - bgmap) / span, 0.0, 1.0)
    cov_obs[inner] = 1.0

    if pred is None or cam is None:
        band = cv2.dilate(comp, k3, iterations=2).astype(bool)
        w = np.where(band, cov_obs, 0.0)
        area = float(w.sum())
        if area < MIN_AREA_PX:
            fail(f"the blob is too small ({area:.1f} px²)")
            return None
        cx, cy = float(np.sum(w * xx)) / area, float(np.sum(w * yy)) / area
        shape = _ellipse_fill(w, xx - cx, yy - cy, area)
        quality = min(1.0, contrast / (10.0 * noise)) * shape
        return DiscFit((cx, cy), (cx, cy), (0.0, 0.0), area, None, contrast, float(quality))

    centre_px = cam.project(world[None])[0]
    polys: list[tuple[FloatArray, bool]] = []  # (boundary px, in front of this disc)
    for ow, od in others:
        o = np.asarray(ow, dtype=np.float64).ravel()[:3]
        if np.allclose(o, world):
            continue
        b = _disc_image_of(cam, o, od)[0]
        if np.all(np.isfinite(b)) and _bbox_overlaps(b, x0, y0, x1, y1):
            polys.append((b, bool(o[2] > world[2])))
    # Start: an isolated blob of the predicted size tells the offset at once; a merged or
    # clipped one does not, and then the camera guess itself is the better start.
    ratio = float(comp.sum()) / max(pred[1], 1e-9)
    iso_w = np.where(cv2.dilate(comp, k3, iterations=2) > 0, cov_obs, 0.0)
    delta = np.zeros(2)
    if 0.8 < ratio < 1.25 and not polys:
        a = float(iso_w.sum())
        delta = np.array([np.sum(iso_w * xx) / a, np.sum(iso_w * yy) / a]) - pred[2]
    grow = 6
    obs_c = pred_c = centre_px + delta
    vis = win = np.zeros_like(cov_obs)
    for _ in range(10):
        vis, excl = _predicted_coverage(pred[0] + delta, [(b + delta, f) for b, f in polys],
                                        x0, y0, dom.shape)
        if vis.sum() < MIN_AREA_PX:
            fail("the disc is hidden behind another marker")
            return None
        win = (cv2.dilate((vis > 0.02).astype(np.uint8), k3, iterations=grow) > 0) & ~excl
        sw_o, sw_p = float(np.sum(cov_obs[win])), float(np.sum(vis[win]))
        if sw_o < MIN_AREA_PX:
            fail("no disc where the model puts it (is the camera guess far off?)")
            return None
        obs_c = np.array([np.sum(cov_obs[win] * xx[win]), np.sum(cov_obs[win] * yy[win])]) / sw_o
        pred_c = np.array([np.sum(vis[win] * xx[win]), np.sum(vis[win] * yy[win])]) / sw_p
        step = obs_c - pred_c
        delta = delta + step
        grow = 3
        if float(np.hypot(*step)) < 1e-4:
            break
    if float(np.hypot(*delta)) > search_radius_px + r_exp:
        fail(f"the model and the image disagree by {np.hypot(*delta):.0f} px")
        return None
    # pred_c is the model's centroid in the window, at the previous offset; the step since
    # then is the measured correction, so centre = obs_c − (pred_c − (centre + delta_prev)).
    bias = pred_c - (centre_px + delta - (obs_c - pred_c))
    area = float(np.sum(cov_obs[win]))
    mismatch = float(np.sum(np.abs(cov_obs[win] - vis[win]))) / max(float(np.sum(vis[win])), 1e-9)
    # How well the aligned prediction explains the image (1 = perfectly), times contrast.
    quality = min(1.0, contrast / (10.0 * noise)) * max(0.0, 1.0 - mismatch)
    centre = obs_c - bias
    return DiscFit(
        center_px=(float(centre[0]), float(centre[1])),
        centroid_px=(float(obs_c[0]), float(obs_c[1])),
        bias_px=(float(bias[0]), float(bias[1])),
        area_px=area,
        predicted_area_px=float(pred[1]),
        contrast_dn=contrast,
        quality=float(quality),
    )


def _nearest_interior_level(dom: npt.NDArray[np.float32], inner: npt.NDArray[np.bool_],
                            ) -> FloatArray:
    """Per pixel, the (5×5-smoothed) blue level of the nearest interior pixel of the disc."""
    m = inner.astype(np.float32)
    k = (5, 5)
    num = cv2.boxFilter(dom * m, -1, k, normalize=False)
    den = cv2.boxFilter(m, -1, k, normalize=False)
    smooth = np.where(den > 0, num / np.maximum(den, 1e-6), dom)
    # Distance transform to the interior, labelling each pixel by its nearest interior pixel.
    _, labels = cv2.distanceTransformWithLabels((~inner).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(inner)
    # Labels number the zero (interior) pixels in raster order, from 1.
    lut = np.zeros(len(ys) + 1)
    lut[1:] = smooth[ys, xs]
    return lut[labels]


def _ellipse_fill(w: FloatArray, dx: FloatArray, dy: FloatArray, area: float) -> float:
    """Area over the area of the ellipse with the same second moments (1 for a filled
    ellipse, less for rings, crescents and merged blobs)."""
    sxx = float(np.sum(w * dx * dx)) / area
    syy = float(np.sum(w * dy * dy)) / area
    sxy = float(np.sum(w * dx * dy)) / area
    ell = 4.0 * np.pi * float(np.sqrt(max(sxx * syy - sxy * sxy, 1e-12)))
    return min(area / ell, ell / area)


def _bbox_overlaps(b: FloatArray, x0: int, y0: int, x1: int, y1: int) -> bool:
    lo, hi = b.min(axis=0), b.max(axis=0)
    return bool(hi[0] >= x0 - 4 and lo[0] <= x1 + 4 and hi[1] >= y0 - 4 and lo[1] <= y1 + 4)


_SS = 8
"""Supersampling factor of the predicted coverage (per axis)."""


def _coverage(poly: FloatArray, x0: int, y0: int, shape: tuple[int, ...]) -> FloatArray:
    """Anti-aliased coverage (0–1) of a polygon (px) on the window whose top-left pixel is
    (x0, y0): an 8×8 supersampled fill, vertices at 1/256 of a sub-pixel."""
    h, w = shape[:2]
    out = np.zeros((h, w))
    lo = np.maximum(np.floor(poly.min(axis=0)).astype(int) - 1, [x0, y0])
    hi = np.minimum(np.ceil(poly.max(axis=0)).astype(int) + 2, [x0 + w, y0 + h])
    if np.any(hi <= lo):
        return out
    bw, bh = hi - lo
    canvas = np.zeros((bh * _SS, bw * _SS), np.uint8)
    # Sub-pixel J of pixel j covers [j − ½ + J/S, j − ½ + (J+1)/S); its centre is at canvas
    # coordinate J, so a pixel-space x maps to (x − lo + ½)·S − ½.
    pts = np.round(((poly - lo + 0.5) * _SS - 0.5) * 256.0).astype(np.int32)
    cv2.fillPoly(canvas, [pts.reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=8)
    # Box-average the sub-pixels (INTER_AREA with an integer factor is exactly that, ~10× faster
    # than a numpy mean over reshaped axes).
    cov = cv2.resize(canvas.astype(np.float32), (bw, bh), interpolation=cv2.INTER_AREA)
    out[lo[1] - y0:hi[1] - y0, lo[0] - x0:hi[0] - x0] = cov
    return out


def _predicted_coverage(
    this: FloatArray, others: Sequence[tuple[FloatArray, bool]], x0: int, y0: int,
    shape: tuple[int, ...],
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """This disc's predicted visible coverage, and the pixels to leave out (other discs)."""
    cov = _coverage(this, x0, y0, shape)
    front = np.zeros_like(cov)
    excl = np.zeros(cov.shape, dtype=bool)
    for b, in_front in others:
        c = _coverage(b, x0, y0, shape)
        if in_front:
            front = np.maximum(front, c)
            seen = c
        else:
            seen = c * (1.0 - cov)
        excl |= seen > 0.02
    vis = cov * (1.0 - front)
    if excl.any():
        k3 = np.ones((3, 3), np.uint8)
        excl = cv2.dilate(excl.astype(np.uint8), k3, iterations=2) > 0
        excl &= ~(vis >= 0.98)  # never cut into this disc's own clear interior
    return vis, excl


@dataclass(frozen=True)
class _Blob:
    """The blue component picked near a click, in its search window."""

    mask: npt.NDArray[np.uint8]  # (h, w) 1 on the component
    dom: npt.NDArray[np.float32]  # (h, w) blue dominance, DN
    x0: int  # window's top-left pixel in the image
    y0: int
    blue: npt.NDArray[np.uint8]  # (h, w) 1 on every blue blob in the window
    level_bg: float  # median dominance of the window's background class, DN
    noise_dn: float  # robust σ of the background, DN
    touches_window: bool  # the component reaches the window's inner edge


def _find_blob(img: npt.NDArray[np.generic], click: FloatArray, half: int,
               search: float) -> str | _Blob:
    """Threshold the window around the click and pick the disc's component.

    Returns:
        A failure reason, or the :class:`_Blob`.
    """
    H, W = img.shape[:2]
    cx, cy = int(np.rint(click[0])), int(np.rint(click[1]))
    x0, y0 = max(0, cx - half), max(0, cy - half)
    x1, y1 = min(W, cx + half + 1), min(H, cy + half + 1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return "the click is outside the image"
    dom = blue_dominance(img[y0:y1, x0:x1, :3])
    # Otsu on the dominance, then one isodata step to the midpoint of the two classes'
    # medians; an empty search area has no second class and fails the contrast test.
    lo, hi = float(dom.min()), float(dom.max())
    if hi - lo < MIN_CONTRAST_DN:
        return "no blue near the click"
    d8 = np.clip((dom - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    t8, _ = cv2.threshold(d8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    thr = lo + t8 * (hi - lo) / 255.0
    above, below = dom[dom > thr], dom[dom <= thr]
    if above.size == 0 or below.size == 0:
        return "no blue near the click"
    level_fg, level_bg = float(np.median(above)), float(np.median(below))
    if level_fg - level_bg < MIN_CONTRAST_DN:
        return f"no blue near the click (contrast {level_fg - level_bg:.1f} DN)"
    thr = 0.5 * (level_fg + level_bg)
    bgpx = dom[dom <= thr]
    level_bg = float(np.median(bgpx))
    noise = 1.4826 * float(np.median(np.abs(bgpx - level_bg)))
    mask = (dom > thr).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count <= 1:
        return "no blue blob near the click"
    # The component under the click, else the nearest one (by its nearest pixel).
    lx, ly = cx - x0, cy - y0
    pick = int(labels[ly, lx]) if 0 <= ly < labels.shape[0] and 0 <= lx < labels.shape[1] else 0
    if pick == 0:
        ys, xs = np.nonzero(labels)
        d2 = (xs - lx) ** 2 + (ys - ly) ** 2
        j = int(np.argmin(d2))
        if d2[j] > search * search:
            return f"no blue blob within {search:.0f} px of the click"
        pick = int(labels[ys[j], xs[j]])
    if stats[pick, cv2.CC_STAT_AREA] < MIN_AREA_PX:
        return "the blue blob near the click is too small for a disc"
    comp = (labels == pick).astype(np.uint8)
    sx, sy = stats[pick, cv2.CC_STAT_LEFT], stats[pick, cv2.CC_STAT_TOP]
    sw, sh = stats[pick, cv2.CC_STAT_WIDTH], stats[pick, cv2.CC_STAT_HEIGHT]
    margin = 8  # room for the edge band and the background ring around the blob
    touches = bool((sx < margin and x0 > 0) or (sy < margin and y0 > 0)
                   or (sx + sw > comp.shape[1] - margin and x1 < W)
                   or (sy + sh > comp.shape[0] - margin and y1 < H))
    return _Blob(comp, dom, x0, y0, mask, level_bg, noise, touches)


def _touches(comp: npt.NDArray[np.uint8], side: str) -> bool:
    """Whether the component reaches the given edge of its window (within 2 px)."""
    if side == "left":
        return bool(comp[:, :2].any())
    if side == "right":
        return bool(comp[:, -2:].any())
    if side == "top":
        return bool(comp[:2].any())
    return bool(comp[-2:].any())


def refine_markers(
    image_bgr: npt.NDArray[np.generic],
    markers_with_clicks: Sequence[MarkerSpec],
    lens: Lens,
    n: float = N_WATER,
    *,
    diameter_m: float = 0.3,
    iterations: int = 2,
    search_radius_px: float = 25.0,
    reasons: dict[str, str] | None = None,
) -> tuple[list[MarkerSpec], CameraFit]:
    """Clicks → refined disc centres and the camera fit, alternating the two.

    Fit the camera to the clicks; refine every disc with that camera's bias model; re-fit on
    the refined centres; repeat ``iterations`` times (the bias changes by far less than its
    own size between rounds, so two rounds converge). A marker whose disc is not found keeps
    its click, with a warning in the log.

    Args:
        image_bgr: (H, W, 3) raw camera image, BGR.
        markers_with_clicks: markers with world positions and clicked pixels (raw px).
        lens: the camera's intrinsics.
        n: refractive index of the water.
        diameter_m: the discs' diameter, m.
        iterations: refine ↔ fit rounds.
        search_radius_px: see :func:`refine_disc`.
        reasons: if given, filled with ``{name: why}`` for each marker whose disc was not found
            in the last round (those keep their click).

    Returns:
        ``(markers with refined pixels, the final CameraFit)``.
    """
    current = list(markers_with_clicks)
    # Every disc is a neighbour of every other: a surface disc and the one below it image
    # about a pixel apart in the default layout.
    others = [(m.world, diameter_m) for m in current]
    fit = fit_camera(lens, current, n)
    for _ in range(max(1, iterations)):
        if reasons is not None:
            reasons.clear()
        refined: list[MarkerSpec] = []
        for m in current:
            if m.pixel is None:
                refined.append(m)
                continue
            why: list[str] = []
            d = refine_disc(image_bgr, m.pixel, fit.camera, m.world, diameter_m,
                            search_radius_px=search_radius_px, others=others, reasons=why)
            if d is None:
                logger.warning("marker %s: disc not found (%s); keeping the click", m.name,
                               why[0] if why else "?")
                if reasons is not None:
                    reasons[m.name] = why[0] if why else "disc not found"
                refined.append(m)
            else:
                refined.append(MarkerSpec(m.name, m.world, d.center_px))
        current = refined
        fit = fit_camera(lens, current, n, initial=fit.camera)
    return current, fit


class MarkerAverager:
    """Marker centres refined over many frames, robust to glare and ripple.

    One frame is not enough where the surface moves: ripple shifts the lower discs' images by
    up to a pixel from frame to frame, and a specular glint can sit on a disc for seconds (at
    Naraha one covered P4' and moved its refined centre by 7 px). So each marker is refined on
    many frames with the current camera's bias model; frames where saturated glare touches the
    disc, or where its blob's area strays from that marker's full area (something over part of
    it: the vehicle passing above a lower disc, a glint), are dropped, and the median of the rest
    is its centre. (The full area is the 90th percentile over frames, not the predicted disc: a
    lower disc partly hidden behind the one above it always shows less than its full area.) Of
    the rest, the densest cluster of centres is kept, as the disc does not move; a marker that
    still sits off where the other seven put it is left out of the fit.

    Args:
        markers: markers with clicked (or previously refined) pixels.
        lens: the camera's intrinsics.
        n: refractive index of the water.
        diameter_m: disc diameter, m.
        glare_dn: a pixel whose three channels all exceed this is glare.
        area_tol: a frame's area may differ from the marker's full area by this fraction.
        cluster_px: the clean centres of a marker are those within this distance (px) of the
            one with the most others that near (ripple moves a lower disc's image by ~1 px).
        fit: a camera fit the ``markers`` were already refined with (:func:`refine_markers`):
            the first frame then skips that step.
    """

    def __init__(self, markers: Sequence[MarkerSpec], lens: Lens, n: float = N_WATER, *,
                 diameter_m: float = 0.3, glare_dn: float = 235.0,
                 area_tol: float = 0.08, cluster_px: float = 1.2,
                 fit: CameraFit | None = None) -> None:
        self.lens = lens
        self.cluster_px = cluster_px
        self.n = n
        self.diameter_m = diameter_m
        self.glare_dn = glare_dn
        self.area_tol = area_tol
        self.markers = [m for m in markers if m.pixel is not None]
        # Per marker: (centre u, v, area px², touched by glare) for every frame it was found.
        self.samples: dict[str, list[tuple[float, float, float, bool]]] = {
            m.name: [] for m in self.markers}
        self.fit: CameraFit | None = fit
        self.frames = 0

    def add(self, image_bgr: npt.NDArray[np.generic]) -> None:
        """Refine every marker on one more frame."""
        if self.fit is None:
            refined, self.fit = refine_markers(image_bgr, self.markers, self.lens, self.n,
                                               diameter_m=self.diameter_m)
            self.markers = refined
        self.frames += 1
        others = [(m.world, self.diameter_m) for m in self.markers]
        camera = self.fit.camera
        for m in self.markers:
            assert m.pixel is not None
            d = refine_disc(image_bgr, m.pixel, camera, m.world, self.diameter_m, others=others)
            if d is not None:
                self.samples[m.name].append(
                    (d.center_px[0], d.center_px[1], d.area_px, self._glare(image_bgr, d)))

    def _glare(self, image: npt.NDArray[np.generic], d: DiscFit) -> bool:
        """Saturated white on the disc itself or its rim (a glint, a tape's white band)."""
        area = d.predicted_area_px or d.area_px
        r = math.sqrt(area / math.pi) + 2.0
        u, v = d.centroid_px
        h, w = image.shape[:2]
        x0, x1 = max(int(u - r), 0), min(int(u + r) + 2, w)
        y0, y1 = max(int(v - r), 0), min(int(v + r) + 2, h)
        win = np.asarray(image[y0:y1, x0:x1])
        ys, xs = np.mgrid[y0:y1, x0:x1]
        inside = (xs - u) ** 2 + (ys - v) ** 2 <= r * r
        return bool(np.any((win.min(axis=2) > self.glare_dn) & inside))

    def clean_samples(self, name: str) -> npt.NDArray[np.float64]:
        """(K, 2) the centres of marker ``name`` from the frames that passed, px."""
        rows = self.samples[name]
        if not rows:
            return np.zeros((0, 2))
        a = np.asarray(rows, dtype=np.float64)
        ok = a[:, 3] == 0
        if ok.any():
            # The reference is the disc at its fullest (the 90th percentile of its areas),
            # not the median: the vehicle or another object can sit over it for most of the
            # frames, and then the median is a covered disc too.
            full = float(np.percentile(a[ok, 2], 90))
            ok &= np.abs(a[:, 2] / full - 1.0) <= self.area_tol
        pts = a[ok, :2]
        if len(pts) > 2:
            # The disc does not move: its clean centres agree to the ripple's wobble, while
            # something passing over it drags the centre along with it, frame after frame.
            # Keep the densest cluster (the centres within cluster_px of the sample that has
            # the most such neighbours).
            d = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
            near = d <= self.cluster_px
            pts = pts[near[int(np.argmax(near.sum(axis=1)))]]
        return pts

    def best(self) -> list[MarkerSpec]:
        """Every marker with its best centre: the median of its clean frames, else its first
        frame's refined centre (for methods that need all eight, like the cube baseline)."""
        out = []
        for m in self.markers:
            pts = self.clean_samples(m.name)
            if len(pts):
                med = np.median(pts, axis=0)
                out.append(MarkerSpec(m.name, m.world, (float(med[0]), float(med[1]))))
            else:
                out.append(m)
        return out

    def result(self, min_samples: int = 3) -> tuple[list[MarkerSpec], CameraFit]:
        """Median centres and the camera fitted to them.

        A marker with fewer than ``min_samples`` clean frames (glare sat on it the whole time)
        is left out of the fit — seven good markers beat eight with one wrong by pixels — and
        returned without a pixel; if that would leave fewer than six, every marker keeps its
        best centre instead.
        """
        if self.fit is None:
            raise ValueError("no frame added")
        best = self.best()
        out: list[MarkerSpec] = []
        for m, b in zip(self.markers, best, strict=True):
            n_clean = len(self.clean_samples(m.name))
            if n_clean >= min_samples:
                out.append(b)
            else:
                logger.warning("marker %s: only %d clean frames of %d; left out of the fit",
                               m.name, n_clean, self.frames)
                out.append(MarkerSpec(m.name, m.world, None))
        if sum(m.pixel is not None for m in out) < 6:
            out = best
        fit = fit_camera(self.lens, out, self.n, initial=self.fit.camera)
        diag = fit.diagnose()
        if diag.outlier is not None and sum(m.pixel is not None for m in out) > 6:
            # One disc was covered on most frames (or never found right): seven good markers
            # beat eight with one wrong by pixels.
            logger.warning("marker %s: %.1f px off where the others put it; left out of the "
                           "fit", diag.outlier, diag.outlier_px)
            out = [MarkerSpec(m.name, m.world, None) if m.name == diag.outlier else m
                   for m in out]
            fit = fit_camera(self.lens, out, self.n, initial=fit.camera)
        return out, fit
