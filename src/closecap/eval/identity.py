"""Identity metrics: identity switches (CLEAR-MOT) and IDF1 (Ristani et al. 2016).

Works on any per-frame pairing of true and predicted people: per view in 2D (the
listed detections of one camera) or per person in 3D. The caller gives, per frame,
the true ids, the predicted ids and a distance matrix between them; pairs farther
than ``threshold`` never match.

* **Identity switches**: per frame, true and predicted people are matched by the
  Hungarian method on the distances (pairs over the threshold excluded). A switch
  is counted whenever a true person is matched to a different predicted id than at
  its previous match (CLEAR-MOT, Bernardin & Stiefelhagen 2008).
* **IDF1**: one global one-to-one matching between true and predicted
  trajectories maximising the number of frames where both are present and within
  the threshold (IDTP). ``IDF1 = 2 IDTP / (num true detections + num predicted
  detections)``; also IDP = IDTP / predicted and IDR = IDTP / true.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclass(frozen=True)
class IdentityFrame:
    """One frame: gt_ids (Pg,), pred_ids (Pp,) ints, dist (Pg, Pp) (np.inf = never)."""

    gt_ids: np.ndarray
    pred_ids: np.ndarray
    dist: np.ndarray


@dataclass(frozen=True)
class IdentityScores:
    switches: int
    idf1: float
    idp: float
    idr: float
    idtp: int
    num_gt: int
    num_pred: int
    matched: int  # frame-level matches (for MOTA-like recall)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _frame_match(fr: IdentityFrame, threshold: float) -> list[tuple[int, int]]:
    d = np.asarray(fr.dist, dtype=float)
    if d.size == 0:
        return []
    cost = np.where(np.isfinite(d) & (d <= threshold), d, 1e12)
    rows, cols = linear_sum_assignment(cost)
    return [
        (int(fr.gt_ids[r]), int(fr.pred_ids[c]))
        for r, c in zip(rows, cols, strict=True)
        if cost[r, c] < 1e12
    ]


def identity_scores(frames: list[IdentityFrame], threshold: float) -> IdentityScores:
    """Identity switches and IDF1 over a sequence; see the module docstring."""
    last: dict[int, int] = {}
    switches = 0
    matched = 0
    num_gt = 0
    num_pred = 0
    gt_set: dict[int, int] = {}
    pr_set: dict[int, int] = {}
    pairs: list[tuple[int, int, int, int]] = []  # (frame, gt_id, pred_id) within threshold
    for f, fr in enumerate(frames):
        gt_ids = np.asarray(fr.gt_ids, dtype=int)
        pred_ids = np.asarray(fr.pred_ids, dtype=int)
        num_gt += len(gt_ids)
        num_pred += len(pred_ids)
        for g in gt_ids:
            gt_set.setdefault(int(g), len(gt_set))
        for p in pred_ids:
            pr_set.setdefault(int(p), len(pr_set))
        for g, p in _frame_match(fr, threshold):
            matched += 1
            if g in last and last[g] != p:
                switches += 1
            last[g] = p
        d = np.asarray(fr.dist, dtype=float)
        ok = np.isfinite(d) & (d <= threshold)
        for r, c in zip(*np.nonzero(ok), strict=True):
            pairs.append((f, int(gt_ids[r]), int(pred_ids[c]), 1))
    # Global trajectory matching: count co-present frames within the threshold.
    idtp = 0
    if gt_set and pr_set and pairs:
        score = np.zeros((len(gt_set), len(pr_set)))
        seen = set()
        for f, g, p, _ in pairs:
            key = (f, g, p)
            if key in seen:  # a duplicate id inside one frame counts once
                continue
            seen.add(key)
            score[gt_set[g], pr_set[p]] += 1
        rows, cols = linear_sum_assignment(-score)
        idtp = int(score[rows, cols].sum())
    denom = num_gt + num_pred
    return IdentityScores(
        switches=switches,
        idf1=2.0 * idtp / denom if denom else float("nan"),
        idp=idtp / num_pred if num_pred else float("nan"),
        idr=idtp / num_gt if num_gt else float("nan"),
        idtp=idtp,
        num_gt=num_gt,
        num_pred=num_pred,
        matched=matched,
    )


def keypoint_distance_matrix(
    gt: np.ndarray, pred: np.ndarray, gt_valid: np.ndarray | None = None
) -> np.ndarray:
    """Mean distance between every true and predicted person over the true valid joints.

    gt: (Pg, K, D), pred: (Pp, K, D) (D = 2 pixels or 3 metres). gt_valid: (Pg, K).
    Returns (Pg, Pp); np.inf where a true person has no valid joint.
    """
    gt = np.asarray(gt, dtype=float)
    pred = np.asarray(pred, dtype=float)
    if len(gt) == 0 or len(pred) == 0:
        return np.zeros((len(gt), len(pred)))
    d = np.linalg.norm(gt[:, None] - pred[None], axis=-1)  # (Pg, Pp, K)
    w = np.ones(gt.shape[:2], bool) if gt_valid is None else np.asarray(gt_valid, bool)
    w = w[:, None, :] & np.isfinite(d)
    n = w.sum(-1)
    s = np.where(w, d, 0.0).sum(-1)
    return np.where(n > 0, s / np.maximum(n, 1), np.inf)


def detection_frames_2d(
    gt_view_ids: list[list[np.ndarray]], pred_view_ids: list[list[np.ndarray]]
) -> list[list[IdentityFrame]]:
    """Per-view 2D identity frames from listed detections.

    gt_view_ids[f][v]: (D,) true identity of each listed detection of view v in frame f
    (-1 = false positive). pred_view_ids[f][v]: (D,) identity the tracker gave each
    listed detection (-1 = not assigned). A true and a predicted person pair up (distance
    0) when they refer to the same detection. Returns frames[v][f].
    """
    num_views = len(gt_view_ids[0]) if gt_view_ids else 0
    out: list[list[IdentityFrame]] = [[] for _ in range(num_views)]
    for gt_f, pr_f in zip(gt_view_ids, pred_view_ids, strict=True):
        for v in range(num_views):
            g = np.asarray(gt_f[v], dtype=int)
            p = np.asarray(pr_f[v], dtype=int)
            gi = np.nonzero(g >= 0)[0]
            pi = np.nonzero(p >= 0)[0]
            dist = np.where(gi[:, None] == pi[None, :], 0.0, np.inf)
            out[v].append(IdentityFrame(g[gi], p[pi], dist))
    return out
