"""The camera thumbnail for the panel: a downscaled frame with the detections drawn on it."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from evls.vision.leds import Detections

THUMB_WIDTH = 480


def draw_detections(image: npt.NDArray[np.uint8], det: Detections | None,
                    width: int = THUMB_WIDTH) -> npt.NDArray[np.uint8]:
    """A ``width``-px wide copy of ``image`` with a ring on each detected LED (red, green) and
    the tracker's mode written in the corner."""
    h, w = image.shape[:2]
    s = width / w
    thumb = cv2.resize(image, (width, round(h * s)), interpolation=cv2.INTER_AREA)
    if det is None:
        return thumb
    for d, colour in ((det.red, (60, 60, 255)), (det.green, (60, 255, 60))):
        if d is not None:
            c = (round(d.px[0] * s), round(d.px[1] * s))
            cv2.circle(thumb, c, 7, colour, 1, cv2.LINE_AA)
    cv2.putText(thumb, det.mode, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                cv2.LINE_AA)
    return thumb
