"""Colour appearance of a detection (optional cue when images are given).

A detection's descriptor is two normalised histograms laid end to end (:data:`BLOCKS`), one
of the torso box (shoulders and hips) and one of the thigh box (hips and knees). Each has
``bins * bins`` hue-saturation bins for the coloured pixels and ``bins`` value bins for the
grey ones (saturation or value below :data:`GREY`, where the hue is noise): hue tells
coloured clothes apart, the value bins tell black from grey and white, and the thighs tell
trousers from shorts or a skirt. A block whose region is not seen is all zeros and is left
out of :func:`appearance_distance`.
"""

from __future__ import annotations

import cv2
import numpy as np

from closecap.types import Person2D

TORSO = (5, 6, 11, 12)  # shoulders and hips (COCO23)
THIGHS = (11, 12, 13, 14)  # hips and knees
BINS = 8
GREY = 40  # saturation or value (0-255) below which a pixel counts as grey
# (start, stop, weight) of each block of a descriptor of ``BINS`` bins: torso, thighs.
# The torso counts twice the thighs (larger, less often occluded).
BLOCKS: tuple[tuple[int, int, float], ...] = (
    (0, BINS * BINS + BINS, 1.0),
    (BINS * BINS + BINS, 2 * (BINS * BINS + BINS), 0.5),
)
SIZE = BLOCKS[-1][1]


def _region(
    image: np.ndarray, kp: np.ndarray, joints: tuple[int, ...], bins: int
) -> np.ndarray | None:
    """Normalised histogram (bins*bins + bins,) of the box spanned by ``joints``: hue and
    saturation of the coloured pixels, value of the grey ones."""
    ok = kp[list(joints), 2] > 0.1
    if ok.sum() < 3:
        return None
    xy = kp[list(joints)][ok, :2]
    h, w = image.shape[:2]
    x0, y0 = np.clip(np.floor(xy.min(0)).astype(int), 0, [w - 1, h - 1])
    x1, y1 = np.clip(np.ceil(xy.max(0)).astype(int), 0, [w, h])
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    hsv = cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2HSV)
    colour = ((hsv[..., 1] >= GREY) & (hsv[..., 2] >= GREY)).astype(np.uint8)
    hs = cv2.calcHist([hsv], [0, 1], colour, [bins, bins], [0, 180, 0, 256]).ravel()
    v = cv2.calcHist([hsv], [2], 1 - colour, [bins], [0, 256]).ravel()
    out = np.concatenate([hs, v])
    return out / out.sum()


def box_histogram(image: np.ndarray, person: Person2D, bins: int = BINS) -> np.ndarray | None:
    """Colour descriptor (2 * (bins*bins + bins),) of a detection: torso and thigh
    histograms (see the module docstring), each summing to 1 or all zeros.

    image: (H, W, 3) BGR uint8. Returns None when the torso is not seen (fewer than 3
    confident shoulders and hips, or an empty box).
    """
    kp = np.asarray(person.keypoints)
    torso = _region(image, kp, TORSO, bins)
    if torso is None:
        return None
    thighs = _region(image, kp, THIGHS, bins)
    return np.concatenate([torso, thighs if thighs is not None else np.zeros_like(torso)])


def appearance_distance(a: np.ndarray | None, b: np.ndarray | None) -> float:
    """Distance in [0, 1] between two descriptors of :func:`box_histogram` (or of
    averages of them): the weighted mean over the blocks both have of the Hellinger
    distance of the renormalised block histograms; 0 when unknown (either is None or
    no block is shared). Descriptors of another length are compared as one histogram."""
    if a is None or b is None:
        return 0.0
    blocks = BLOCKS if len(a) == len(b) == SIZE else ((0, len(a), 1.0),)
    total = weight = 0.0
    for lo, hi, w in blocks:
        x, y = a[lo:hi], b[lo:hi]
        sx, sy = float(x.sum()), float(y.sum())
        if sx <= 0 or sy <= 0:
            continue
        bc = float(np.sum(np.sqrt(x * y))) / np.sqrt(sx * sy)
        total += w * np.sqrt(max(0.0, 1.0 - bc))
        weight += w
    return total / weight if weight > 0 else 0.0
