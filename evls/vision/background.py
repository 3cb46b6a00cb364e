"""The static scene behind the vehicle: a per-pixel background for the LED tracker.

The camera does not move, and most of what it sees does not either: the tank, the markers, and
a measuring tape floating across the water. The tracker measures an LED as light *added* to
what is behind it; against a per-pixel background, a same-coloured static thing next to the
strip (the tape's red band) cancels, and the strip's bloom over it counts as the strip's light,
so the centroid stays symmetric where a window's single background level would merge the two.

:class:`StaticBackground` takes a few frames spread over the first seconds, leaves out the
pixels around the vehicle in each (from that frame's LED detections) and around glare, and
returns the per-pixel median of the rest: the vehicle and moving glare drop out. Pixels the
vehicle covered in more than half of the frames have no background (the tracker falls back to
its window level there). Images are (H, W, 3) uint8 BGR raw frames; pixels, px.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

from evls.vision.leds import Detections

U8Image = npt.NDArray[np.uint8]


class StaticBackground:
    """Per-pixel median of a few frames, the vehicle left out.

    Args:
        max_frames: frames kept (memory: 6 MB each at 1080p).
        radius_sep: the vehicle is taken to lie within this many LED separations (plus
            ``margin_px``) of the midpoint of its two LEDs …
        margin_px: … (its body, the bloom, px).
        glare_dn: pixels this bright in all three channels are glare, left out with …
        halo_px: … this much around them (px).
    """

    def __init__(self, max_frames: int = 10, radius_sep: float = 2.0,
                 margin_px: float = 15.0, glare_dn: int = 200, halo_px: int = 12) -> None:
        self.max_frames = max_frames
        self.glare_dn = glare_dn
        self._halo = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * halo_px + 1,) * 2)
        self.radius_sep = radius_sep
        self.margin_px = margin_px
        self._frames: list[U8Image] = []
        self._masks: list[U8Image] = []

    @property
    def frames(self) -> int:
        return len(self._frames)

    def add(self, image: U8Image, det: Detections) -> bool:
        """One more frame, with its detections; False (not taken) when full, or when the
        vehicle's place in it is unknown (neither LED found)."""
        if len(self._frames) >= self.max_frames:
            return False
        pts = [d.px for d in (det.red, det.green) if d is not None]
        if not pts:
            return False
        mask = np.zeros(image.shape[:2], np.uint8)
        if len(pts) == 2:
            (ru, rv), (gu, gv) = pts
            sep = math.hypot(gu - ru, gv - rv)
            c = ((ru + gu) / 2, (rv + gv) / 2)
        else:
            sep, c = 30.0, pts[0]  # one LED: a generous disc around it
        r = self.radius_sep * sep + self.margin_px
        cv2.circle(mask, (round(c[0]), round(c[1])), max(1, round(r)), 255, -1)
        # Glare, with its halo: it moves slowly, and a glint that sat still over the start-up
        # must not become part of the scene (the water there would look dark against it).
        white = cv2.inRange(image, (self.glare_dn,) * 3, (255, 255, 255))
        if cv2.countNonZero(white):
            mask |= cv2.dilate(white, self._halo)
        self._frames.append(image.copy())
        self._masks.append(mask)
        return True

    def result(self) -> tuple[U8Image, U8Image] | None:
        """``(background, valid)``: the per-pixel median (3×3 mean, as the tracker measures)
        and where it holds (255) — or None with fewer than 3 frames."""
        k = len(self._frames)
        if k < 3:
            return None
        # Per pixel, its masked samples are replaced by 0 and 255 in turn: as many below every
        # value as above (to one), so the median of the K values is that of the unmasked ones
        # (to one rank).
        rank = np.zeros(self._masks[0].shape, np.uint8)  # masked samples so far, per pixel
        filled: list[U8Image] = []
        for image, mask in zip(self._frames, self._masks, strict=True):
            rank += mask > 0
            fill = np.where(rank & 1, 0, 255).astype(np.uint8)
            cv2.copyTo(cv2.merge((fill, fill, fill)), mask, image)  # our own copy: in place
            filled.append(image)
        # The median by sorting the K frames pixel by pixel (odd-even transposition: K rounds
        # of compare-exchange, each a cv2.min and cv2.max over whole frames) — ~10× faster
        # than np.partition along a stacked axis, and the same values.
        for r in range(k):
            for i in range(r % 2, k - 1, 2):
                filled[i], filled[i + 1] = (cv2.min(filled[i], filled[i + 1]),
                                            cv2.max(filled[i], filled[i + 1]))
        median = filled[k // 2]
        valid = np.where(rank < (k + 1) // 2, 255, 0).astype(np.uint8)  # masked in < half
        self._frames.clear()
        self._masks.clear()
        bg = cv2.blur(median, (3, 3), borderType=cv2.BORDER_REPLICATE)
        return bg, valid
