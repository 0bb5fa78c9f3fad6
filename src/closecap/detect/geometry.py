"""Letterboxing, its inverse, and non-maximum suppression: pure NumPy/OpenCV.

Letterbox: the image is scaled by one factor ``scale`` (aspect ratio kept) and
padded to the model input with grey (114); a pixel ``(x, y)`` of the original
image lands at ``(x * scale + pad_x, y * scale + pad_y)`` in the input. The
rounding rules follow ultralytics' ``LetterBox`` (centred padding) so results
match its own pre-processing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

PAD_VALUE = 114


@dataclass(frozen=True)
class Letterbox:
    """Geometry of one letterbox transform.

    src_size / dst_size: (width, height) of the original image and of the model
    input; resized: (width, height) of the scaled image inside the input;
    scale: input pixels per original pixel; pad_x, pad_y: left and top padding
    in input pixels.
    """

    src_size: tuple[int, int]
    dst_size: tuple[int, int]
    resized: tuple[int, int]
    scale: float
    pad_x: int
    pad_y: int

    def to_input(self, xy: np.ndarray) -> np.ndarray:
        """Original pixels (..., 2) -> model input pixels (..., 2)."""
        xy = np.asarray(xy, dtype=float)
        return xy * self.scale + np.array([self.pad_x, self.pad_y], dtype=float)

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """Model input pixels (..., 2) -> original pixels (..., 2)."""
        xy = np.asarray(xy, dtype=float)
        return (xy - np.array([self.pad_x, self.pad_y], dtype=float)) / self.scale


def letterbox_geometry(src_size: tuple[int, int], dst_size: tuple[int, int]) -> Letterbox:
    """The letterbox of an image of ``src_size`` (w, h) into ``dst_size`` (w, h)."""
    sw, sh = (int(v) for v in src_size)
    dw, dh = (int(v) for v in dst_size)
    if min(sw, sh, dw, dh) <= 0:
        raise ValueError(f"sizes must be positive, got {src_size} -> {dst_size}")
    scale = min(dw / sw, dh / sh)
    rw, rh = min(dw, round(sw * scale)), min(dh, round(sh * scale))
    # ultralytics: top = round(dh/2 - 0.1), left = round(dw/2 - 0.1)
    pad_x = round((dw - rw) / 2 - 0.1)
    pad_y = round((dh - rh) / 2 - 0.1)
    return Letterbox((sw, sh), (dw, dh), (rw, rh), float(scale), int(pad_x), int(pad_y))


def letterbox_image(image: np.ndarray, box: Letterbox, out: np.ndarray | None = None) -> np.ndarray:
    """Resize ``image`` (H, W, 3) uint8 into the letterbox input (h, w, 3) uint8.

    ``out``: an optional reusable (h, w, 3) uint8 buffer (its padding must hold
    ``PAD_VALUE`` already, e.g. from an earlier call); the image part is overwritten.
    """
    dw, dh = box.dst_size
    if out is None:
        out = np.full((dh, dw, 3), PAD_VALUE, dtype=np.uint8)
    rw, rh = box.resized
    if (image.shape[1], image.shape[0]) == (rw, rh):
        resized = image
    else:
        resized = cv2.resize(image, (rw, rh), interpolation=cv2.INTER_LINEAR)
    out[box.pad_y : box.pad_y + rh, box.pad_x : box.pad_x + rw] = resized
    return out


def input_size_for(
    src_size: tuple[int, int], long_side: int = 640, stride: int = 32
) -> tuple[int, int]:
    """Smallest model input (w, h), multiples of ``stride``, for ``src_size`` (w, h)
    at ``long_side`` pixels along the image's longer side (a 1088x1920 portrait
    frame gives (384, 640); a 1920x1080 one (640, 384))."""
    sw, sh = (int(v) for v in src_size)
    long_side = int(math.ceil(long_side / stride) * stride)
    scale = long_side / max(sw, sh)
    w = int(math.ceil(round(sw * scale) / stride) * stride)
    h = int(math.ceil(round(sh * scale) / stride) * stride)
    return (min(max(w, stride), long_side), min(max(h, stride), long_side))


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one box (4,) with boxes (N, 4), all x0, y0, x1, y1; (N,)."""
    x0 = np.maximum(box[0], boxes[:, 0])
    y0 = np.maximum(box[1], boxes[:, 1])
    x1 = np.minimum(box[2], boxes[:, 2])
    y1 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / np.maximum(area + areas - inter, 1e-12)


# COCO keypoint OKS constants (per-keypoint sigmas of the 17 body keypoints).
COCO17_SIGMAS = (
    np.array(
        [
            0.26,
            0.25,
            0.25,
            0.35,
            0.35,
            0.79,
            0.79,
            0.72,
            0.72,
            0.62,
            0.62,
            1.07,
            1.07,
            0.87,
            0.87,
            0.89,
            0.89,
        ]
    )
    / 10.0
)


def keypoint_oks(
    kp: np.ndarray,
    others: np.ndarray,
    area: float,
    min_conf: float = 0.5,
    sigmas: np.ndarray = COCO17_SIGMAS,
) -> np.ndarray:
    """COCO object keypoint similarity of one skeleton with others.

    kp: (K, 3) x, y, confidence; others: (N, K, 3); area: object scale s^2 (box
    area, pixels^2). Averages exp(-d^2 / (2 s^2 (2 sigma)^2)) over keypoints that
    are confident (> min_conf) in both; 1.0 where no keypoint is (treat as the same
    person, i.e. plain box NMS). Returns (N,) in [0, 1].
    """
    d2 = ((others[:, :, :2] - kp[None, :, :2]) ** 2).sum(-1)  # (N, K)
    k2 = (2 * sigmas[: kp.shape[0]]) ** 2
    e = np.exp(-d2 / (2 * max(float(area), 1.0) * k2[None]))
    ok = (others[:, :, 2] > min_conf) & (kp[None, :, 2] > min_conf)
    n = ok.sum(1)
    return np.where(n > 0, (e * ok).sum(1) / np.maximum(n, 1), 1.0)


def nms(
    boxes: np.ndarray,
    scores: np.ndarray,
    iou_threshold: float = 0.7,
    max_keep: int = 300,
    keypoints: np.ndarray | None = None,
    oks_threshold: float | None = None,
) -> np.ndarray:
    """Greedy non-maximum suppression, optionally pose-aware.

    boxes: (N, 4) x0, y0, x1, y1; scores: (N,). A box is dropped when its IoU
    with a higher-scoring kept box exceeds ``iou_threshold`` - and, when
    ``keypoints`` (N, K, 3) and ``oks_threshold`` are given, only if its skeleton
    also matches that box's (OKS > ``oks_threshold``): two people in close contact
    have overlapping boxes but different skeletons, and both are kept.
    Returns the kept indices (M,), by descending score (ties: lower index first).
    """
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    scores = np.asarray(scores, dtype=float).reshape(-1)
    pose_aware = keypoints is not None and oks_threshold is not None
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while order.size and len(keep) < max_keep:
        i = int(order[0])
        keep.append(i)
        if order.size == 1:
            break
        rest = order[1:]
        same = box_iou(boxes[i], boxes[rest]) > iou_threshold
        if pose_aware and same.any():
            area = (boxes[i, 2] - boxes[i, 0]) * (boxes[i, 3] - boxes[i, 1])
            cand = rest[same]
            same[same] = keypoint_oks(keypoints[i], keypoints[cand], area) > oks_threshold
        order = rest[~same]
    return np.asarray(keep, dtype=np.int64)


def xywh_to_xyxy(xywh: np.ndarray) -> np.ndarray:
    """Centre x, y, width, height (..., 4) -> corners x0, y0, x1, y1 (..., 4)."""
    xywh = np.asarray(xywh, dtype=float)
    half = xywh[..., 2:4] / 2
    return np.concatenate([xywh[..., :2] - half, xywh[..., :2] + half], axis=-1)
