"""Per-view temporal tracking of the paper (Eq. 1-4), plus a keypoint-only stand-in.

A view's tracker holds one :class:`Slot` per label. Each frame the slots are
matched to the view's new detections by the Hungarian algorithm maximising
``T = Pd + Bo`` (Eq. 3, from :mod:`closecap.track.orb`) or, without images,
the keypoint analogue :func:`keypoint_similarity`. A slot that finds no
detection carries its pose from the previous frame with every confidence
penalised by Eq. 4, ``C(c_i) = c_i * mean(c)``, for at most ``carry_frames``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from closecap.track import orb
from closecap.track.hungarian import assign_max_score


@dataclass(frozen=True)
class Slot:
    """One label's pose in one view.

    keypoints: (K, 3) pixels + confidence, or None when the label has no pose.
    box: (4,) person box. detection: index into the frame's detections of
    this view, or -1 when the pose was carried. age: frames carried.
    """

    keypoints: np.ndarray | None = None
    box: np.ndarray | None = None
    detection: int = -1
    age: int = 0


def penalize(keypoints: np.ndarray) -> np.ndarray:
    """Eq. 4: every confidence times the pose's mean confidence; (K, 3)."""
    out = np.array(keypoints, dtype=float)
    out[:, 2] = out[:, 2] * out[:, 2].mean()
    return out


def keypoint_similarity(
    kp_a: np.ndarray, box_a: np.ndarray, kp_b: np.ndarray, box_b: np.ndarray, frac: float
) -> np.ndarray:
    """Image-free stand-in for Eq. 3 when no images are given: (A, B).

    Sum over keypoints of ``exp(-d^2 / (2 s^2))`` with ``s`` the keypoint box
    side of Eq. 1 (``frac`` x person box size) - the share of a keypoint box
    that "moves" with the keypoint - plus the IoU of the person boxes (for Eq. 2).
    """
    size = frac * np.maximum(box_a[:, 2] - box_a[:, 0], box_a[:, 3] - box_a[:, 1])
    d2 = ((kp_a[:, None, :, :2] - kp_b[None, :, :, :2]) ** 2).sum(-1)
    ok = (kp_a[:, None, :, 2] > 0) & (kp_b[None, :, :, 2] > 0)
    s2 = np.maximum(size, 1.0)[:, None, None] ** 2
    pd = np.where(ok, np.exp(-0.5 * d2 / s2), 0.0).sum(-1)
    return pd + box_iou(box_a, box_b)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over union (A, B) of boxes (A, 4) and (B, 4)."""
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(hi - lo, 0, None).prod(-1)
    area_a = np.clip(a[:, 2:] - a[:, :2], 0, None).prod(-1)
    area_b = np.clip(b[:, 2:] - b[:, :2], 0, None).prod(-1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def temporal_scores(
    slots: list[Slot],
    kps: np.ndarray,
    boxes: np.ndarray,
    frac: float,
    prev_feats: orb.Features | None = None,
    feats: orb.Features | None = None,
) -> np.ndarray:
    """T (S, D) between the slots' poses and the D detections (kps (D, K, 3), boxes (D, 4)).

    With features of the previous and the current image: Eq. 3 ``Pd + Bo``;
    else :func:`keypoint_similarity`. Slots without a pose score -inf.
    """
    S, D = len(slots), len(kps)
    out = np.full((S, D), -np.inf)
    live = [i for i, s in enumerate(slots) if s.keypoints is not None]
    if not live or D == 0:
        return out
    ka = np.stack([np.asarray(slots[i].keypoints) for i in live])
    ba = np.stack([np.asarray(slots[i].box) for i in live])
    if prev_feats is not None and feats is not None:
        m = orb.match_features(prev_feats, feats)
        sc = orb.pose_similarity(prev_feats, feats, m, ka, ba, kps, boxes, frac)
        sc = sc + orb.box_similarity(prev_feats, feats, m, ba, boxes)
    else:
        sc = keypoint_similarity(ka, ba, kps, boxes, frac)
    out[live] = sc
    return out


def temporal_step(
    slots: list[Slot],
    kps: np.ndarray,
    boxes: np.ndarray,
    scores: np.ndarray,
    carry_frames: int,
) -> list[Slot]:
    """Advance one view's slots by one frame given the T scores (S, D).

    Matched slots take their detection; unmatched slots carry the penalised
    previous pose (Eq. 4) up to ``carry_frames`` frames; unmatched detections
    fill slots that have no pose, in detection order.
    """
    new: list[Slot | None] = [None] * len(slots)
    used: set[int] = set()
    for s, d in assign_max_score(scores, floor=0.0):
        new[s] = Slot(kps[d], boxes[d], d, 0)
        used.add(d)
    free_dets = [d for d in range(len(kps)) if d not in used]
    for s, old in enumerate(slots):
        if new[s] is not None:
            continue
        if old.keypoints is not None and old.age < carry_frames:
            new[s] = Slot(penalize(old.keypoints), old.box, -1, old.age + 1)
        elif free_dets:
            d = free_dets.pop(0)
            new[s] = Slot(kps[d], boxes[d], d, 0)
        else:
            new[s] = Slot()
    return [s if s is not None else Slot() for s in new]
