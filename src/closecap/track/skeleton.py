"""Robust 3D skeletons of associated people (batched triangulation)."""

from __future__ import annotations

import numpy as np

from closecap.cameras import Rig
from closecap.cameras.rig import Method
from closecap.keypoints import COCO23_LIMBS

# Bones used for the shape signature: arms, legs, shoulder and hip widths, torso sides.
SIGNATURE_BONES: tuple[tuple[int, int], ...] = COCO23_LIMBS[:12]
# Their lengths (metres) on an adult of about 1.70 m, for the plausibility check.
REFERENCE_BONES = np.array([0.29, 0.26, 0.29, 0.26, 0.42, 0.42, 0.42, 0.42, 0.36, 0.22, 0.50, 0.50])


def gather_views(
    keypoints: np.ndarray, view: np.ndarray, clusters: list[list[int]], num_views: int
) -> np.ndarray:
    """Per-person per-view 2D keypoints from clusters of flat detections.

    keypoints: (N, K, 3); view: (N,); clusters: P lists of detection indices.
    Returns (P, V, K, 3), confidence 0 where the person has no detection.
    """
    P, K = len(clusters), keypoints.shape[1]
    out = np.zeros((P, num_views, K, 3))
    for p, mem in enumerate(clusters):
        if mem:
            out[p, view[mem]] = keypoints[mem]
    return out


def triangulate_people(
    rig: Rig, people2d: np.ndarray, outlier_px: float, method: Method = "ransac"
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate every person's keypoints in one batched :meth:`Rig.triangulate` call.

    people2d: (P, V, K, 3) distorted pixels and confidence; method: ``"ransac"`` (over
    view pairs) or ``"trimmed"``, with outliers farther than ``outlier_px`` from a view.
    Returns points (P, K, 4) (xyz metres, quality in [0, 1]; all 0 = not triangulated)
    and the inlier mask (P, V, K).
    """
    P, V, K = people2d.shape[:3]
    if P == 0:
        return np.zeros((0, K, 4)), np.zeros((0, V, K), dtype=bool)
    pts = people2d.transpose(1, 0, 2, 3).reshape(V, P * K, 3)
    X, inl = rig.triangulate(pts, method, threshold_px=outlier_px)
    X = np.where(X[:, 3:] > 0, X, 0.0)  # quality > 0: finite xyz, quality in (0, 1]
    return X.reshape(P, K, 4), inl.reshape(V, P, K).transpose(1, 0, 2)


_BONE_A = np.array([i for i, _ in SIGNATURE_BONES])
_BONE_B = np.array([j for _, j in SIGNATURE_BONES])
_HIPS = np.zeros(23, dtype=bool)
_HIPS[11:13] = True


def bone_lengths(points3d: np.ndarray) -> np.ndarray:
    """Signature bone lengths (..., B) in metres; NaN where a bone end is missing."""
    a = points3d[..., _BONE_A, :]
    b = points3d[..., _BONE_B, :]
    s = a[..., :3] - b[..., :3]
    d = np.sqrt((s * s).sum(-1))
    return np.where((a[..., 3] > 0) & (b[..., 3] > 0), d, np.nan)


def pelvis(points3d: np.ndarray) -> np.ndarray:
    """Centre (..., 3) of the confident hips, else of all confident keypoints (NaN if none)."""
    ok = points3d[..., 3] > 0
    if ok.shape[-1] == len(_HIPS):
        hips = ok & _HIPS
    else:
        hips = np.zeros_like(ok)
        hips[..., 11:13] = ok[..., 11:13]
    use = np.where(hips.any(-1, keepdims=True), hips, ok).astype(float)
    total = (use[..., None] * points3d[..., :3]).sum(-2)
    n = use.sum(-1)[..., None]
    return np.divide(total, n, where=n > 0, out=np.full(total.shape, np.nan))


def keypoint_distance(a: np.ndarray, b: np.ndarray, min_shared: int = 3) -> np.ndarray:
    """Median 3D distance (metres) over keypoints valid in both; (Pa, Pb), inf if too few.

    The median ignores the few keypoints a bad triangulation gets wrong.
    """
    both = (a[:, None, :, 3] > 0) & (b[None, :, :, 3] > 0)
    s = a[:, None, :, :3] - b[None, :, :, :3]
    d = np.sort(np.where(both, np.sqrt((s * s).sum(-1)), np.inf), axis=-1)
    n = both.sum(-1)
    return np.where(n >= max(min_shared, 1), _middle(d, n), np.inf)


def _middle(sorted_: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Median (...) of the first ``n`` (...) values of ``sorted_`` (..., K) along the last
    axis (the rest are +inf): the mean of the values at ``(n - 1) // 2`` and ``n // 2``."""
    flat = sorted_.reshape(-1, sorted_.shape[-1])
    rows = np.arange(len(flat))
    n = n.reshape(-1)
    lo = flat[rows, np.maximum((n - 1) // 2, 0)]
    hi = flat[rows, n // 2]
    return (0.5 * (lo + hi)).reshape(sorted_.shape[:-1])


def plausible(
    points3d: np.ndarray, low: float = 0.55, high: float = 1.7, min_bones: int = 3
) -> np.ndarray:
    """(P,) True where a skeleton (P, K, 4) could be a person.

    The median ratio of its signature bone lengths to an adult's must lie in
    [low, high] (children to tall adults), measured on at least ``min_bones``
    bones. Random coincidences of false-positive detections triangulate to
    skeletons of arbitrary size and fail this. With two views a person half
    hidden by a partner has few keypoints seen by both views, hence few bones.
    """
    ratio = bone_lengths(points3d) / REFERENCE_BONES
    ok = np.isfinite(ratio)
    n = ok.sum(-1)
    r = np.sort(np.where(ok, ratio, np.inf), axis=-1)
    med = _middle(r, n)
    return (n >= min_bones) & (med >= low) & (med <= high)
