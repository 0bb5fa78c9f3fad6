"""Multi-view triangulation: confidence-weighted DLT and a robust variant that rejects
outlier views. Batched over points and views (no Python loop over either)."""

from __future__ import annotations

from collections.abc import Sequence
from itertools import combinations

import numpy as np

from closecap.cameras.camera import Camera
from closecap.cameras.rig import _normalized, _Rig, _rig, project_rig


def _check_points(cams: Sequence[Camera], points2d: np.ndarray) -> np.ndarray:
    points2d = np.asarray(points2d, dtype=np.float64)
    if points2d.ndim != 3 or points2d.shape[2] != 3 or points2d.shape[0] != len(cams):
        raise ValueError(
            f"points2d must have shape (V={len(cams)}, N, 3), got {points2d.shape}"
        )
    return points2d


def _split(points2d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, N, 3) -> pixels (V, N, 2) with NaN replaced, confidences (V, N) >= 0."""
    finite = np.isfinite(points2d).all(-1)
    conf = np.where(finite, np.clip(points2d[..., 2], 0.0, None), 0.0)
    return np.where(finite[..., None], points2d[..., :2], 0.0), conf


def _solve_sym3(M: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solve symmetric 3x3 systems M (..., 3, 3) x = g (..., 3) by the adjugate.

    Closed form instead of ``np.linalg.solve``: for thousands of tiny systems the
    elementwise formula is several times faster. Singular systems give inf/NaN.
    """
    m00, m01, m02 = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
    m11, m12, m22 = M[..., 1, 1], M[..., 1, 2], M[..., 2, 2]
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    g0, g1, g2 = g[..., 0], g[..., 1], g[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        return np.stack(
            [
                (c00 * g0 + c01 * g1 + c02 * g2) * inv,
                (c01 * g0 + c11 * g1 + c12 * g2) * inv,
                (c02 * g0 + c12 * g1 + c22 * g2) * inv,
            ],
            axis=-1,
        )


def _dlt(Rt: np.ndarray, xy: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted linear (DLT) triangulation in normalized coordinates.

    Rt (..., V, 3, 4), xy (..., V, N, 2), w (..., V, N) -> X (..., N, 3).
    Each view gives two rows ``w (x r3 - r1) . [X, 1] = 0``, ``w (y r3 - r2) . [X, 1] = 0``
    (``r_i`` the rows of ``[R | t]``); with the homogeneous coordinate fixed to 1 this is
    a 3x3 least-squares problem per point (Hartley & Sturm's "linear-LS"), whose normal
    equations are read off the 4x4 matrix ``A^T A`` and solved in closed form.
    Normalized coordinates keep the rows well scaled.
    """
    r = Rt[..., None, :, :]  # (..., V, 1, 3, 4)
    wx = w[..., None]
    ax = (xy[..., 0:1] * r[..., 2, :] - r[..., 0, :]) * wx  # (..., V, N, 4)
    ay = (xy[..., 1:2] * r[..., 2, :] - r[..., 1, :]) * wx
    A = np.swapaxes(np.concatenate([ax, ay], axis=-3), -3, -2)  # (..., N, 2V, 4)
    M = np.swapaxes(A, -1, -2) @ A  # (..., N, 4, 4)
    return _solve_sym3(M[..., :3, :3], -M[..., :3, 3])


def _normalized_errors(Rt: np.ndarray, X: np.ndarray, xy: np.ndarray) -> tuple:
    """Reprojection residual norm in normalized units (V, N) and depth (V, N).

    Rt (V, 3, 4), X (..., N, 3), xy (V, N, 2); a leading batch of X broadcasts to
    (..., V, N).
    """
    Xh = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], axis=-1)[..., None, :, :]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # X is NaN / inf for points without two views; their errors are NaN and unused
        Xc = Xh @ np.swapaxes(Rt, -1, -2)  # (..., V, N, 3)
        z = Xc[..., 2]
        ex = Xc[..., 0] / z - xy[..., 0]
        ey = Xc[..., 1] / z - xy[..., 1]
    return np.sqrt(ex * ex + ey * ey), z


def _quality(conf: np.ndarray, err_px: np.ndarray, z: np.ndarray, sigma_px: float) -> np.ndarray:
    """(N,) quality in [0, 1]: mean confidence of the used views x exp(-(rms/sigma)^2 / 2).

    Zero where fewer than two views have confidence or the point lies behind a used camera.
    """
    used = conf > 0
    n = used.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = conf.sum(0) / np.maximum(n, 1)
        rms = np.sqrt(np.where(used, err_px * err_px, 0.0).sum(0) / np.maximum(n, 1))
    q = np.clip(mean_conf, 0.0, 1.0) * np.exp(-0.5 * (rms / sigma_px) ** 2)
    bad = (n < 2) | np.any(used & ~(z > 0), axis=0) | ~np.isfinite(q)
    return np.where(bad, 0.0, q)


def triangulate(
    cams: Sequence[Camera], points2d: np.ndarray, sigma_px: float = 10.0
) -> np.ndarray:
    """Confidence-weighted linear (DLT) triangulation of N points seen in V views.

    cams: V cameras. points2d: (V, N, 3) x, y in distorted pixels and a confidence;
    views with confidence <= 0 (or non-finite values) are ignored, others are weighted
    by it. Returns (N, 4): x, y, z in world metres and a quality in [0, 1] = mean
    confidence of the used views times ``exp(-rms^2 / (2 sigma_px^2))`` of their
    reprojection error (pixels, measured on the undistorted image); quality 0 where the
    point lies behind a used camera, and quality 0 with xyz NaN where fewer than two
    views have confidence.
    """
    points2d = _check_points(cams, points2d)
    xy, conf = _split(points2d)
    rig = _rig(cams)
    nxy = _normalized(cams, rig, xy)
    X = _dlt(rig.Rt, nxy, conf)
    err, z = _normalized_errors(rig.Rt, X, nxy)
    q = _quality(conf, err * rig.focal, z, sigma_px)
    X[(conf > 0).sum(0) < 2] = np.nan
    return np.concatenate([X, q[:, None]], axis=1)


def reprojection_errors(cams: Sequence[Camera], X: np.ndarray, points2d: np.ndarray) -> np.ndarray:
    """Distance in pixels (V, N) between ``project(cams[v], X[:, :3])`` and points2d[v, :, :2].

    NaN where the point is behind the camera or not finite.
    """
    proj = project_rig(cams, np.asarray(X)[:, :3])
    return np.linalg.norm(proj - np.asarray(points2d)[..., :2], axis=-1)


def _pair_consensus(rig: _Rig, nxy: np.ndarray, valid: np.ndarray, thr: np.ndarray) -> np.ndarray:
    """Inlier views (V, n) of the best two-view hypothesis per point, all pairs batched.

    nxy (V, n, 2) normalized, valid (V, n), thr (V, 1) normalized threshold. The winner
    has the most views within the threshold; ties go to the lowest truncated error.
    """
    V, n = valid.shape
    pairs = np.array(list(combinations(range(V), 2)))  # (C, 2)
    pair_ok = valid[pairs].all(axis=1)  # (C, n)
    Xh = _dlt(rig.Rt[pairs], nxy[pairs], np.ones((len(pairs), 2, n)))  # (C, n, 3)
    e, z = _normalized_errors(rig.Rt, Xh, nxy)  # (C, V, n)
    inl = valid & (z > 0) & (e < thr)
    count = np.where(pair_ok, inl.sum(1), -1)  # (C, n)
    cost = np.where(inl, e / thr, 1.0).sum(1)  # truncated error, < V
    best = np.argmax(count * (V + 1.0) - cost, axis=0)
    cols = np.arange(n)
    return inl[best, :, cols].T & (count[best, cols] >= 2)


def triangulate_robust(
    cams: Sequence[Camera],
    points2d: np.ndarray,
    threshold_px: float = 20.0,
    sigma_px: float = 10.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulation that rejects outlier views (exhaustive RANSAC over view pairs).

    Points whose all-view DLT already lies within ``threshold_px`` of every view keep all
    their views. For the others, every pair of views with confidence is triangulated (all
    pairs and points in one batch); the pair whose solution has the most views within
    the threshold wins (ties: the lowest summed, truncated error), the point is
    re-triangulated from those inliers, and the inlier set is refreshed twice against the
    refined point.

    cams: V cameras. points2d: (V, N, 3) distorted pixels + confidence.
    Returns (N, 4) as :func:`triangulate` (quality from the inlier views) and the
    inlier mask (V, N) bool; a point with fewer than two inlier views gets xyz NaN,
    quality 0 and no inliers.
    """
    points2d = _check_points(cams, points2d)
    V, N = points2d.shape[:2]
    xy, conf = _split(points2d)
    valid = conf > 0
    if V < 2 or N == 0:
        return np.concatenate([np.full((N, 3), np.nan), np.zeros((N, 1))], axis=1), valid & False
    rig = _rig(cams)
    nxy = _normalized(cams, rig, xy)
    thr = threshold_px / rig.focal  # (V, 1) threshold in normalized units

    X, err, zz = _dlt_with_errors(rig, nxy, conf)
    agree = valid & (zz > 0) & (err < thr)
    enough = valid.sum(0) >= 2
    clean = np.all(agree == valid, axis=0) & enough
    inliers = valid & clean
    todo = np.flatnonzero(~clean & enough)
    if todo.size:
        nx_t, conf_t, valid_t = nxy[:, todo], conf[:, todo], valid[:, todo]
        inl_t = _pair_consensus(rig, nx_t, valid_t, thr)
        for _ in range(2):
            _, err_t, z_t = _dlt_with_errors(rig, nx_t, np.where(inl_t, conf_t, 0.0))
            refreshed = valid_t & (z_t > 0) & (err_t < thr)
            keep = (inl_t.sum(0) >= 2) & (refreshed.sum(0) >= 2)
            inl_t = np.where(keep, refreshed, inl_t)
        X_t, err_t, z_t = _dlt_with_errors(rig, nx_t, np.where(inl_t, conf_t, 0.0))
        inliers[:, todo], X[todo], err[:, todo], zz[:, todo] = inl_t, X_t, err_t, z_t
    w = np.where(inliers, conf, 0.0)
    q = _quality(w, err * rig.focal, zz, sigma_px)
    ok = inliers.sum(0) >= 2
    X[~ok] = np.nan
    return np.concatenate([X, q[:, None]], axis=1), inliers & ok


def _dlt_with_errors(rig: _Rig, nxy: np.ndarray, w: np.ndarray) -> tuple:
    """X (n, 3), normalized errors (V, n) and depths (V, n) of the weighted DLT."""
    X = _dlt(rig.Rt, nxy, w)
    err, z = _normalized_errors(rig.Rt, X, nxy)
    return X, err, z
