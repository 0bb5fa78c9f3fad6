"""Person crops and horizontal flips for a second detector pass: pure NumPy/OpenCV.

A crop is a region of the image with the aspect ratio of the model input, around one
person's box grown by a margin, resampled into the input (parts outside the image are
grey, like letterbox padding). A pixel ``(x, y)`` of the image lands at
``((x - x0) * scale, (y - y0) * scale)`` in the input.

A flipped input (mirrored left to right) gives a second opinion on the same person:
its raw output is mirrored back (x -> width - x) and its keypoints renamed left <->
right (COCO-17 order), so it decodes like the plain one; :func:`merge_flipped` pairs
the people of both and averages their keypoints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from closecap.detect.geometry import PAD_VALUE, box_iou, keypoint_oks
from closecap.keypoints import COCO23_FLIP
from closecap.types import Person2D

# COCO-17 left/right renaming (the first 17 rows of the COCO23 one).
COCO17_FLIP = np.asarray(COCO23_FLIP[:17])


@dataclass(frozen=True)
class Crop:
    """Geometry of one crop: image region ``x0, y0`` (top-left, image pixels), ``scale``
    input pixels per image pixel, ``dst_size`` (w, h) of the model input, ``src_size``
    (w, h) of the whole image (detections are clipped to it)."""

    x0: float
    y0: float
    scale: float
    dst_size: tuple[int, int]
    src_size: tuple[int, int]

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """Model input pixels (..., 2) -> image pixels (..., 2)."""
        xy = np.asarray(xy, dtype=float)
        return xy / self.scale + np.array([self.x0, self.y0])

    def to_input(self, xy: np.ndarray) -> np.ndarray:
        """Image pixels (..., 2) -> model input pixels (..., 2)."""
        xy = np.asarray(xy, dtype=float)
        return (xy - np.array([self.x0, self.y0])) * self.scale

    @property
    def region(self) -> np.ndarray:
        """(4,) x0, y0, x1, y1 of the image region the crop covers (image pixels)."""
        w, h = self.dst_size
        return np.array([self.x0, self.y0, self.x0 + w / self.scale, self.y0 + h / self.scale])


def crop_for_box(
    box: np.ndarray,
    input_size: tuple[int, int],
    image_size: tuple[int, int],
    margin: float = 0.15,
) -> Crop:
    """The crop of input ``input_size`` (w, h) around ``box`` (x0, y0, x1, y1, image
    pixels) grown by ``margin`` of its width and height on each side, centred on the box;
    the region has the input's aspect ratio (the box's shorter side relative to it gets
    more context)."""
    b = np.asarray(box, dtype=float).reshape(4)
    w_in, h_in = (int(v) for v in input_size)
    bw = max(b[2] - b[0], 1.0) * (1 + 2 * margin)
    bh = max(b[3] - b[1], 1.0) * (1 + 2 * margin)
    scale = min(w_in / bw, h_in / bh)
    cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
    x0 = cx - w_in / scale / 2
    y0 = cy - h_in / scale / 2
    return Crop(float(x0), float(y0), float(scale), (w_in, h_in), tuple(image_size))  # type: ignore[arg-type]


def crop_image(image: np.ndarray, crop: Crop, out: np.ndarray | None = None) -> np.ndarray:
    """Resample ``crop`` of ``image`` (H, W, 3) uint8 into an (h, w, 3) uint8 input
    (``out`` if given); outside the image: ``PAD_VALUE``.

    Pixel centres are aligned as ``cv2.resize`` aligns them in the full pass's letterbox
    (input pixel u shows image point ``(u + 0.5) / scale - 0.5 + x0``), so a crop shows
    the detector what the full pass's input shows at the same scale, and its keypoints
    map back as the full pass's do (``u / scale + x0``: the network learned that offset)."""
    w, h = crop.dst_size
    s = crop.scale
    c = 0.5 * s - 0.5
    m = np.array([[s, 0.0, c - s * crop.x0], [0.0, s, c - s * crop.y0]])
    dst = np.empty((h, w, 3), np.uint8) if out is None else out
    cv2.warpAffine(
        image,
        m,
        (w, h),
        dst=dst,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(PAD_VALUE, PAD_VALUE, PAD_VALUE),
    )
    return dst


def unflip_raw(raw: np.ndarray, width: int, num_keypoints: int = 17) -> np.ndarray:
    """Raw output (C, A) of a mirrored input, mapped back to the unmirrored input:
    x -> ``width`` - x for the box centre and every keypoint, keypoints renamed left <->
    right (COCO-17 order when ``num_keypoints`` is 17, else only mirrored)."""
    out = np.array(raw, dtype=np.float32, copy=True)
    out[0] = width - out[0]
    kp = out[5 : 5 + 3 * num_keypoints].reshape(num_keypoints, 3, -1)
    kp[:, 0] = width - kp[:, 0]
    if num_keypoints == len(COCO17_FLIP):
        kp[:] = kp[COCO17_FLIP]
    return out


def mean_person(a: Person2D, b: Person2D) -> Person2D:
    """The keypoint average of two detections of one person: positions weighted by
    confidence, confidences and scores averaged, box of ``a``."""
    ka, kb = np.asarray(a.keypoints, float), np.asarray(b.keypoints, float)
    wa, wb = ka[:, 2:3] + 1e-6, kb[:, 2:3] + 1e-6
    kp = np.empty_like(ka)
    kp[:, :2] = (ka[:, :2] * wa + kb[:, :2] * wb) / (wa + wb)
    kp[:, 2] = (ka[:, 2] + kb[:, 2]) / 2
    return Person2D(keypoints=kp, box=a.box, score=(a.score + b.score) / 2)


def merge_flipped(
    plain: Sequence[Person2D], flipped: Sequence[Person2D], min_iou: float = 0.5
) -> list[Person2D]:
    """``plain`` with each person averaged (:func:`mean_person`) with its counterpart in
    ``flipped`` (greedy by box IoU >= ``min_iou``); people without one kept as they are."""
    out = list(plain)
    if not plain or not flipped:
        return out
    pa = np.array([p.bbox() for p in plain])
    pb = np.array([p.bbox() for p in flipped])
    iou = np.stack([box_iou(b, pb) for b in pa])  # (A, B)
    used_a, used_b = set(), set()
    for flat in np.argsort(-iou, axis=None):
        i, j = divmod(int(flat), len(flipped))
        if iou[i, j] < min_iou:
            break
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        out[i] = mean_person(plain[i], flipped[j])
    return out


def pick_person(
    people: Sequence[Person2D], box: np.ndarray, min_iou: float = 0.3
) -> Person2D | None:
    """The person of ``people`` whose box overlaps ``box`` (x0, y0, x1, y1) most, or
    None when none overlaps it by ``min_iou``."""
    if not people:
        return None
    iou = box_iou(np.asarray(box, float), np.array([p.bbox() for p in people]))
    k = int(np.argmax(iou))
    return people[k] if iou[k] >= min_iou else None


def same_person(a: Person2D, b: Person2D, iou: float = 0.7, oks: float = 0.5) -> bool:
    """Two detections of one person: boxes overlapping by ``iou`` and skeletons agreeing
    (keypoint OKS above ``oks``), the pose-aware NMS rule."""
    ba, bb = a.bbox(), b.bbox()
    if box_iou(ba, bb[None])[0] <= iou:
        return False
    area = float((ba[2] - ba[0]) * (ba[3] - ba[1]))
    ka = np.asarray(a.keypoints, float)[:17]
    kb = np.asarray(b.keypoints, float)[None, :17]
    return bool(keypoint_oks(ka, kb, area)[0] > oks)
