"""Image-feature similarities of the paper's tracker (Eq. 1, 2, 5-7).

Features are detected once per image (inside the person boxes only, on an
image resized by ``scale``) and matched once per image pair; every box or
keypoint-box similarity is then a count of features and matches inside boxes,
computed for all box pairs in one batched product.

* Eq. 1 ``Pd`` (pose distance of PoseFlow [XLW*18]): for every keypoint a box
  of ``frac`` x the person box size; ``sum_i n_i / m_i`` with ``m_i`` the
  features of frame 1 in keypoint box i and ``n_i`` those matched into the
  keypoint box i of the pose in frame 2.
* Eq. 2 ``Bo = BI / BU``: matches between the two person boxes over all
  features in the two boxes.
* Eq. 5 ``Bd``: features of B1 matched into B2 over the features of B2.
* Eq. 6/7 use the ratio "matches into the other view's box / features in this
  view's box" (:func:`match_ratio`).

Temporal matching uses ORB (binary, Hamming, cross-checked) as in the paper.
Cross-view evidence (Eq. 5-7) comes from :mod:`closecap.track.matching`, whose
SIFT / ASIFT / ORB options use these features.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Features:
    """points: (M, 2) pixel positions in the full-size image; descriptors: (M, D)."""

    points: np.ndarray
    descriptors: np.ndarray | None
    kind: str

    @property
    def n(self) -> int:
        return len(self.points)


def _detector(kind: str, nfeatures: int):
    if kind == "orb":
        return cv2.ORB.create(nfeatures=nfeatures, fastThreshold=7)
    return cv2.SIFT.create(nfeatures=nfeatures)


def detect_features(
    image: np.ndarray,
    boxes: np.ndarray,
    kind: str = "orb",
    nfeatures: int = 3000,
    scale: float = 0.5,
    margin: float = 0.1,
) -> Features:
    """Detect ORB or SIFT features inside the person ``boxes`` (B, 4) of a BGR image.

    An image that failed to decode (None) has no features.
    """
    if image is None:
        return Features(points=np.zeros((0, 2)), descriptors=None, kind=kind)
    h, w = image.shape[:2]
    small = (
        cv2.resize(
            image,
            (max(1, round(w * scale)), max(1, round(h * scale))),
            interpolation=cv2.INTER_AREA,
        )
        if scale != 1
        else image
    )
    gray = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY) if small.ndim == 3 else small
    mask = np.zeros(gray.shape, np.uint8)
    for b in np.asarray(boxes, dtype=float).reshape(-1, 4):
        pad = margin * np.array([b[2] - b[0], b[3] - b[1]])
        x0, y0 = np.floor((b[:2] - pad) * scale).astype(int)
        x1, y1 = np.ceil((b[2:] + pad) * scale).astype(int)
        mask[max(y0, 0) : max(y1, 0), max(x0, 0) : max(x1, 0)] = 255
    kps, desc = _detector(kind, nfeatures).detectAndCompute(gray, mask)
    pts = np.array([k.pt for k in kps], dtype=float).reshape(-1, 2) / scale
    return Features(points=pts, descriptors=desc, kind=kind)


def match_features(a: Features, b: Features, ratio: float | None = None) -> np.ndarray:
    """Matches (M, 2) of indices into ``a`` and ``b``.

    ratio None: mutual nearest neighbours (cross-check); else Lowe's ratio test.
    """
    if a.n == 0 or b.n == 0 or a.descriptors is None or b.descriptors is None:
        return np.zeros((0, 2), dtype=int)
    norm = cv2.NORM_HAMMING if a.kind == "orb" else cv2.NORM_L2
    if ratio is None:
        m = cv2.BFMatcher(norm, crossCheck=True).match(a.descriptors, b.descriptors)
        return np.array([[x.queryIdx, x.trainIdx] for x in m], dtype=int).reshape(-1, 2)
    if b.n < 2:
        return np.zeros((0, 2), dtype=int)
    knn = cv2.BFMatcher(norm).knnMatch(a.descriptors, b.descriptors, k=2)
    good = [p[0] for p in knn if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    return np.array([[x.queryIdx, x.trainIdx] for x in good], dtype=int).reshape(-1, 2)


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(..., M) bool: point m lies in box (..., 4) x0 y0 x1 y1."""
    p = points.reshape((1,) * (boxes.ndim - 1) + points.shape)
    b = boxes[..., None, :]
    return (
        (p[..., 0] >= b[..., 0])
        & (p[..., 0] <= b[..., 2])
        & (p[..., 1] >= b[..., 1])
        & (p[..., 1] <= b[..., 3])
    )


def keypoint_boxes(keypoints: np.ndarray, boxes: np.ndarray, frac: float) -> np.ndarray:
    """Square boxes (P, K, 4) of side ``frac * max(box w, h)`` around each keypoint.

    keypoints: (P, K, 3); boxes: (P, 4). Undetected keypoints (confidence 0)
    get an empty box.
    """
    size = frac * np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    half = 0.5 * size[:, None, None]
    xy = keypoints[..., :2]
    out = np.concatenate([xy - half, xy + half], -1)
    out[keypoints[..., 2] <= 0] = np.array([1.0, 1.0, 0.0, 0.0])  # x0 > x1: empty
    return out


def pair_counts(in_a: np.ndarray, in_b: np.ndarray, matches: np.ndarray) -> np.ndarray:
    """Matches with their ends in box a and box b: (..., A, B) from (..., A, Ma), (..., B, Mb)."""
    if len(matches) == 0:
        return np.zeros(in_a.shape[:-1] + (in_b.shape[-2],))
    ea = in_a[..., matches[:, 0]].astype(float)
    eb = in_b[..., matches[:, 1]].astype(float)
    return ea @ np.swapaxes(eb, -1, -2)


def pose_similarity(
    fa: Features,
    fb: Features,
    matches: np.ndarray,
    kp_a: np.ndarray,
    box_a: np.ndarray,
    kp_b: np.ndarray,
    box_b: np.ndarray,
    frac: float,
) -> np.ndarray:
    """Eq. 1, Pd for all pose pairs: (A, B); kp_*: (P, K, 3), box_*: (P, 4)."""
    ka = keypoint_boxes(kp_a, box_a, frac).transpose(1, 0, 2)  # (K, A, 4)
    kb = keypoint_boxes(kp_b, box_b, frac).transpose(1, 0, 2)
    in_a = points_in_boxes(fa.points, ka)  # (K, A, Ma)
    in_b = points_in_boxes(fb.points, kb)
    n = pair_counts(in_a, in_b, matches)  # (K, A, B)
    m = in_a.sum(-1)[..., None]  # (K, A, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(m > 0, n / m, 0.0)
    return r.sum(0)


def box_similarity(
    fa: Features, fb: Features, matches: np.ndarray, box_a: np.ndarray, box_b: np.ndarray
) -> np.ndarray:
    """Eq. 2, Bo = BI / BU for all box pairs: (A, B)."""
    in_a = points_in_boxes(fa.points, box_a)
    in_b = points_in_boxes(fb.points, box_b)
    bi = pair_counts(in_a, in_b, matches)
    bu = in_a.sum(-1)[:, None] + in_b.sum(-1)[None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(bu > 0, bi / bu, 0.0)


def match_ratio(
    fa: Features,
    fb: Features,
    matches: np.ndarray,
    box_a: np.ndarray,
    box_b: np.ndarray,
    per: str = "a",
) -> np.ndarray:
    """Matched features between box pairs over the features of box a (or b): (A, B).

    ``per="b"`` is Eq. 5's Bd(B1 = box a, B2 = box b); ``per="a"`` the ratio of
    Eq. 6-7 (matches of B^v over the features of B^v).
    """
    in_a = points_in_boxes(fa.points, box_a)
    in_b = points_in_boxes(fb.points, box_b)
    c = pair_counts(in_a, in_b, matches)
    den = in_a.sum(-1)[:, None] if per == "a" else in_b.sum(-1)[None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, c / den, 0.0)
