"""Colour appearance of a detection (optional cue when images are given)."""

from __future__ import annotations

import cv2
import numpy as np

from closecap.types import Person2D

TORSO = (5, 6, 11, 12)  # shoulders and hips (COCO23)


def box_histogram(image: np.ndarray, person: Person2D, bins: int = 8) -> np.ndarray | None:
    """Normalised hue-saturation histogram (bins*bins,) of the torso region.

    image: (H, W, 3) BGR uint8. The torso box is spanned by the confident
    shoulders and hips; returns None when fewer than 3 of them are confident
    or the box is empty.
    """
    kp = np.asarray(person.keypoints)
    ok = kp[list(TORSO), 2] > 0.1
    if ok.sum() < 3:
        return None
    xy = kp[list(TORSO)][ok, :2]
    h, w = image.shape[:2]
    x0, y0 = np.clip(np.floor(xy.min(0)).astype(int), 0, [w - 1, h - 1])
    x1, y1 = np.clip(np.ceil(xy.max(0)).astype(int), 0, [w, h])
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    hsv = cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2HSV)
    hist = cv2.calcHist([hsv], [0, 1], None, [bins, bins], [0, 180, 0, 256]).ravel()
    s = hist.sum()
    return hist / s if s > 0 else None
