"""Robust 3D skeletons of associated people (batched triangulation)."""

from __future__ import annotations

import numpy as np

from closecap import cameras as camlib
from closecap.keypoints import COCO23_LIMBS

# Bones used for the shape signature: arms, legs, shoulder and hip widths, torso sides.
SIGNATURE_BONES: tuple[tuple[int, int], ...] = COCO23_LIMBS[:12]
# Their lengths (metres) on an adult of about 1.70 m, for the plausibility check.
REFERENCE_BONES = np.array([0.29, 0.26, 0.29, 0.26, 0.42, 0.42, 0.42, 0.42, 0.36, 0.22,
                            0.50, 0.50])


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
    cams, people2d: np.ndarray, outlier_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate every person's keypoints in one batched call of
    :func:`closecap.cameras.triangulate_robust` (RANSAC over view pairs).

    people2d: (P, V, K, 3) distorted pixels and confidence.
    Returns points (P, K, 4) (xyz metres, quality in [0, 1]; 0 = not
    triangulated) and the inlier mask (P, V, K).
    """
    P, V, K = people2d.shape[:3]
    if P == 0:
        return np.zeros((0, K, 4)), np.zeros((0, V, K), dtype=bool)
    pts = people2d.transpose(1, 0, 2, 3).reshape(V, P * K, 3)
    X, inl = camlib.triangulate_robust(cams, pts, threshold_px=outlier_px)
    X = np.asarray(X, dtype=float).reshape(P, K, 4)
    inl = np.asarray(inl, dtype=bool).reshape(V, P, K).transpose(1, 0, 2)
    return _clean(X), inl


def _clean(X: np.ndarray) -> np.ndarray:
    bad = ~np.isfinite(X).all(-1) | ~(X[..., 3] > 0)
    X = X.copy()
    X[bad] = 0.0
    X[..., 3] = np.clip(X[..., 3], 0.0, 1.0)
    return X


def triangulate_trimmed(
    Rt: np.ndarray, focal: np.ndarray, nxy: np.ndarray, conf: np.ndarray, outlier_px: float,
    iterations: int = 2, sigma_px: float = 10.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Fast robust triangulation: weighted DLT, then drop the worst view while it is an outlier.

    Rt: (V, 3, 4) world-to-camera; focal: (V,) pixels; nxy: (P, V, K, 2)
    undistorted normalized coordinates; conf: (P, V, K) weights (0 = unused).
    Each of ``iterations`` rounds removes, per point, the one view with the
    largest reprojection error if it exceeds ``outlier_px`` and at least three
    views remain, then re-solves. The association already removed gross
    mismatches, so this handles the odd wrong keypoint; the exhaustive
    :func:`triangulate_people` (RANSAC) is the reference it is tested against.
    Returns (P, K, 4) as :func:`triangulate_people` and inliers (P, V, K).
    The quality is mean inlier confidence x exp(-rms^2 / (2 sigma_px^2)),
    as in :func:`closecap.cameras.triangulate`.
    """
    P, V, K = conf.shape
    w = np.where(np.isfinite(nxy).all(-1), conf, 0.0)
    xy = np.nan_to_num(nxy).transpose(0, 2, 1, 3).reshape(P * K, V, 2)
    w = w.transpose(0, 2, 1).reshape(P * K, V)
    r0, r1, r2 = Rt[:, 0], Rt[:, 1], Rt[:, 2]  # (V, 4)
    a = xy[..., 0:1] * r2 - r0  # (N, V, 4)
    b = xy[..., 1:2] * r2 - r1
    A = np.concatenate([a, b], 1)  # (N, 2V, 4)
    thr = outlier_px / focal  # (V,)
    used = w > 0
    for it in range(iterations + 1):
        sw = np.sqrt(np.where(used, w, 0.0))
        Aw = A * np.concatenate([sw, sw], 1)[..., None]
        M = Aw.transpose(0, 2, 1) @ Aw  # (N, 4, 4) normal equations of the DLT rows
        X = _solve3(M[:, :3, :3], -M[:, :3, 3])  # inhomogeneous least squares (w = 1)
        Xc = X @ Rt[:, :, :3].transpose(0, 2, 1) + Rt[:, None, :, 3]  # (V, N, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.hypot(Xc[..., 0] / Xc[..., 2] - xy[..., 0].T, Xc[..., 1] / Xc[..., 2]
                           - xy[..., 1].T).T  # (N, V)
        err = np.where(Xc[..., 2].T > 0, err, np.inf)
        if it == iterations:
            break
        rel = np.where(used, err / thr, -1.0)
        worst = np.argmax(rel, axis=1)
        drop = (rel[np.arange(len(rel)), worst] > 1) & (used.sum(1) >= 3)
        if not drop.any():
            break
        used[np.flatnonzero(drop), worst[drop]] = False
    n = used.sum(1)
    err_px = np.nan_to_num(err * focal, nan=1e6, posinf=1e6)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = np.where(used, w, 0.0).sum(1) / np.maximum(n, 1)
        rms = np.sqrt(np.where(used, err_px**2, 0.0).sum(1) / np.maximum(n, 1))
    q = np.clip(mean_conf, 0, 1) * np.exp(-0.5 * (rms / sigma_px) ** 2)
    behind = (used & ~np.isfinite(err)).any(1)
    q = np.where((n >= 2) & ~behind, q, 0.0)
    out = np.concatenate([X, q[:, None]], 1).reshape(P, K, 4)
    inl = (used & (err_px < outlier_px)).reshape(P, K, V).transpose(0, 2, 1)
    return _clean(out), inl


def _solve3(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched 3x3 solve ``M x = b``; (N, 3, 3), (N, 3) -> (N, 3).

    A relative 1e-9 ridge keeps singular systems (fewer than two views; their
    quality is 0 anyway) from stopping the batch.
    """
    tr = np.trace(M, axis1=1, axis2=2)
    ridge = (1e-9 * np.maximum(tr, 1e-12))[:, None, None] * np.eye(3)
    return np.linalg.solve(M + ridge, b[..., None])[..., 0]


def bone_lengths(points3d: np.ndarray) -> np.ndarray:
    """Signature bone lengths (..., B) in metres; NaN where a bone end is missing."""
    a = np.array([i for i, _ in SIGNATURE_BONES])
    b = np.array([j for _, j in SIGNATURE_BONES])
    ok = (points3d[..., a, 3] > 0) & (points3d[..., b, 3] > 0)
    d = np.linalg.norm(points3d[..., a, :3] - points3d[..., b, :3], axis=-1)
    return np.where(ok, d, np.nan)


def pelvis(points3d: np.ndarray) -> np.ndarray:
    """Centre (..., 3) of the confident hips, else of all confident keypoints (NaN if none)."""
    ok = points3d[..., 3] > 0
    hips = np.zeros_like(ok)
    hips[..., 11:13] = ok[..., 11:13]
    use = np.where(hips.any(-1, keepdims=True), hips, ok).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (use[..., None] * points3d[..., :3]).sum(-2) / use.sum(-1)[..., None]


def keypoint_distance(a: np.ndarray, b: np.ndarray, min_shared: int = 3) -> np.ndarray:
    """Median 3D distance (metres) over keypoints valid in both; (Pa, Pb), inf if too few.

    The median ignores the few keypoints a bad triangulation gets wrong.
    """
    both = (a[:, None, :, 3] > 0) & (b[None, :, :, 3] > 0)
    d = np.linalg.norm(a[:, None, :, :3] - b[None, :, :, :3], axis=-1)
    d = np.sort(np.where(both, d, np.inf), axis=-1)
    n = both.sum(-1)
    lo = np.take_along_axis(d, np.maximum((n - 1) // 2, 0)[..., None], -1)[..., 0]
    hi = np.take_along_axis(d, np.maximum(n // 2, 0)[..., None], -1)[..., 0]
    with np.errstate(invalid="ignore"):
        med = 0.5 * (lo + hi)
    return np.where(n >= max(min_shared, 1), med, np.inf)


def plausible(points3d: np.ndarray, low: float = 0.55, high: float = 1.7,
              min_bones: int = 4) -> np.ndarray:
    """(P,) True where a skeleton (P, K, 4) could be a person.

    The median ratio of its signature bone lengths to an adult's must lie in
    [low, high] (children to tall adults), measured on at least ``min_bones``
    bones. Random coincidences of false-positive detections triangulate to
    skeletons of arbitrary size and fail this.
    """
    ratio = bone_lengths(points3d) / REFERENCE_BONES
    ok = np.isfinite(ratio)
    n = ok.sum(-1)
    r = np.sort(np.where(ok, ratio, np.inf), axis=-1)
    lo = np.take_along_axis(r, np.maximum((n - 1) // 2, 0)[..., None], -1)[..., 0]
    hi = np.take_along_axis(r, np.maximum(n // 2, 0)[..., None], -1)[..., 0]
    with np.errstate(invalid="ignore"):
        med = 0.5 * (lo + hi)
    return (n >= min_bones) & (med >= low) & (med <= high)
