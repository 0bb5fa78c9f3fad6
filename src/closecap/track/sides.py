"""Left and right of a person seen by two views: evidence over time, and the facing.

With two views a detector's left/right swap in one view is hard to see in the geometry
of one frame: on a ring of cameras at one height the epipolar lines are nearly
horizontal, and so is most of the offset between a person's left and right keypoints,
so a view paired with its sides swapped still lies close to the other view's epipolar
lines. Triangulated that way, a person is *partly mirrored*: each left/right pair's
midpoint stays, its offset is skewed (an oblique reflection in the plane of the two
viewing directions), and the skeleton ends up 0.1-0.3 m from both the truth and the
mirrored truth. Once a track has such a skeleton, the next frame's detections are
oriented to agree with its prediction, and the error is carried for good.

What tells the two pairings apart is where the left/right offsets are not horizontal
(a raised arm, a bent leg): measured on the sparse-rig benchmark scenes, the consistent
pairing's epipolar cost is 0.2-0.6 times the swapped one's in 90 % of the frames, but
above it in 1-2 % and between 0.75 and 1 in 5-15 % for a person facing a camera.
:func:`pair_costs` gives both costs of a two-view cluster, :func:`update_evidence`
accumulates their log ratio per track with a decay, and the tracker re-pairs the views
when the sum says the current pairing is the swapped one (:data:`EVIDENCE_GATE`).

Which of the two consistent pairings (a person or its mirror image) is right, geometry
cannot say at all: swapping both views alike changes no cost. The detector's labels
decide where most views carry them; where exactly half do (two views, one swapped) the
:func:`facing` of the skeleton decides, accumulated the same way: the nose, the knees and
the toes lie in front of a person, and "in front" follows from the labels (up x (right -
left)); a mirrored skeleton has them behind.
"""

from __future__ import annotations

import numpy as np

from closecap.cameras import Rig
from closecap.keypoints import COCO23_FLIP
from closecap.track.geometric import FlatDetections

# Decay of the accumulated evidence per frame a track's two-view cluster is seen (about
# five frames of memory); the gate on the accumulated log cost ratio above which the
# current pairing is taken for the swapped one (a ratio of 2 in one frame, or about 1.2
# over five); the clip on one frame's log ratio; and the prior added to it each frame
# for the detector's own pairing (its labels are right in most frames).
EVIDENCE_DECAY = 0.8
EVIDENCE_GATE = 0.7
EVIDENCE_CLIP = 2.0
LABEL_PRIOR = 0.1
# The accumulated facing (cosines, decayed like the evidence) below which a two-view
# person is taken for mirrored.
FACING_GATE = -1.0

_L_SHOULDER, _R_SHOULDER, _L_HIP, _R_HIP = 5, 6, 11, 12
_KNEES = ((11, 13, 15), (12, 14, 16))  # (hip, knee, ankle) of each side
_FEET = ((17, 19), (20, 22))  # (big toe, heel) of each side


def pair_costs(
    det: FlatDetections,
    rig: Rig,
    a: np.ndarray,
    b: np.ndarray,
    clip: float,
    min_shared: int,
) -> np.ndarray:
    """(M, 2) robust symmetric epipolar costs of the detection pairs ``(a[i], b[i])``
    (flat indices, different views) as they are, and with one side's left and right
    swapped.

    The same cost as :func:`~closecap.track.geometric.epipolar_costs` (normalised units,
    each keypoint clipped at ``clip``, weighted by the product of the confidences), for
    the given pairs only; +inf where the pair shares fewer than ``min_shared`` keypoints.
    """
    M = len(a)
    if M == 0:
        return np.zeros((0, 2))
    K = det.keypoints.shape[1]
    perms = np.stack([np.arange(K), np.asarray(COCO23_FLIP[:K])])  # (2, K)
    xa = np.ones((M, 3, K))
    xa[:, :2] = det.undistorted[a].transpose(0, 2, 1)
    xb = np.ones((M, 3, K))
    xb[:, :2] = det.undistorted[b].transpose(0, 2, 1)
    va, vb = det.view[a], det.view[b]
    la = rig.F[va, vb] @ xa  # (M, 3, K): lines of a's keypoints in b's image
    lb = rig.F[vb, va] @ xb  # lines of b's keypoints in a's image
    sa = 1.0 / (np.maximum(np.hypot(la[:, 0], la[:, 1]), 1e-12) * rig.focal[vb][:, None])
    sb = 1.0 / (np.maximum(np.hypot(lb[:, 0], lb[:, 1]), 1e-12) * rig.focal[va][:, None])
    # pairing s: a's keypoint k with b's keypoint perms[s, k]
    d_b = np.abs((la[:, None] * xb[:, :, perms].transpose(0, 2, 1, 3)).sum(2)) * sa[:, None]
    lbp = lb[:, :, perms].transpose(0, 2, 1, 3)  # (M, 2, 3, K)
    d_a = np.abs((lbp * xa[:, None]).sum(2)) * sb[:, perms]
    d = np.minimum(0.5 * (d_a + d_b), clip)  # (M, 2, K)
    ca = det.keypoints[a, :, 2]
    w = ca[:, None, :] * det.keypoints[b][:, perms, 2]
    cost = (w * d).sum(-1) / np.maximum(w.sum(-1), 1e-12)
    return np.where((w != 0).sum(-1) >= min_shared, cost, np.inf)


def log_ratio(costs: np.ndarray) -> np.ndarray:
    """(M,) one frame's evidence that a pairing is the swapped one: the log of its cost
    over the alternative's (:func:`pair_costs`), clipped at +-``EVIDENCE_CLIP``; 0 where
    either cost is unknown."""
    plain, swapped = costs[:, 0], costs[:, 1]
    ok = np.isfinite(plain) & np.isfinite(swapped) & (plain > 0) & (swapped > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.log(np.where(ok, plain, 1.0) / np.where(ok, swapped, 1.0))
    return np.clip(np.where(ok, r, 0.0), -EVIDENCE_CLIP, EVIDENCE_CLIP)


def update_evidence(previous: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Accumulated evidence: ``EVIDENCE_DECAY * previous + frame`` (both (M,))."""
    return EVIDENCE_DECAY * previous + frame


def facing(points3d: np.ndarray) -> np.ndarray:
    """(P,) cosine between the forward direction the left/right labels give and the
    one the body's shape gives; NaN where unknown.

    points3d: (P, K, 4) skeletons (COCO23 order, metres, quality 0 = missing). The
    labels' forward is ``up x (right - left)`` over the shoulders and hips (up: hips'
    centre to shoulders' centre); the shape's is the sum of the nose's offset from the
    shoulders' centre, each knee's from the middle of its hip and ankle, and each big
    toe's from its heel, less its component along up. About 1 for a person, -1 for a
    mirrored one (left and right exchanged).
    """
    P, K = points3d.shape[:2]
    if P == 0 or K <= _R_HIP:
        return np.full(P, np.nan)
    X = points3d[..., :3]
    ok = points3d[..., 3] > 0

    def centre(i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        w = ok[:, [i, j]].astype(float)
        n = w.sum(1)
        c = (w[:, :, None] * X[:, [i, j]]).sum(1) / np.maximum(n, 1)[:, None]
        return c, n > 0

    shoulders, has_s = centre(_L_SHOULDER, _R_SHOULDER)
    hips, has_h = centre(_L_HIP, _R_HIP)
    up = shoulders - hips
    lateral = np.zeros((P, 3))
    for left, right in ((_L_SHOULDER, _R_SHOULDER), (_L_HIP, _R_HIP)):
        both = ok[:, left] & ok[:, right]
        lateral += np.where(both[:, None], X[:, right] - X[:, left], 0.0)
    ahead = np.where((ok[:, 0] & has_s)[:, None], X[:, 0] - shoulders, 0.0)
    for hip, knee, ankle in _KNEES:
        if ankle < K:
            seen = ok[:, hip] & ok[:, knee] & ok[:, ankle]
            mid = 0.5 * (X[:, hip] + X[:, ankle])
            ahead += np.where(seen[:, None], X[:, knee] - mid, 0.0)
    for toe, heel in _FEET:
        if heel < K:
            seen = ok[:, toe] & ok[:, heel]
            ahead += np.where(seen[:, None], X[:, toe] - X[:, heel], 0.0)
    uu = (up * up).sum(1)
    good = has_s & has_h & (uu > 1e-6)
    ahead -= up * ((ahead * up).sum(1) / np.maximum(uu, 1e-12))[:, None]
    forward = np.cross(up, lateral)
    norm = np.linalg.norm(forward, axis=1) * np.linalg.norm(ahead, axis=1)
    good &= norm > 1e-9
    return np.where(good, (forward * ahead).sum(1) / np.maximum(norm, 1e-12), np.nan)
