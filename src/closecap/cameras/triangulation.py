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
        raise ValueError(f"points2d must have shape (V={len(cams)}, N, 3), got {points2d.shape}")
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


def _dlt_basis(Rt: np.ndarray) -> np.ndarray:
    """(..., V, 4, 12) per-view constants of the DLT normal equations, from Rt (..., V, 3, 4).

    With ``r_i`` the rows of ``[R | t]``, a view with weight ``w`` and normalized ``(x, y)``
    adds ``w^2 (a a^T + b b^T)`` to the 4x4 matrix ``A^T A`` of :func:`_dlt`, where
    ``a = x r_3 - r_1`` and ``b = y r_3 - r_2`` are its two rows. Expanded, that is linear in
    four features of the view, ``w^2 (x^2 + y^2), w^2 x, w^2 y, w^2``, with the coefficient
    matrices ``r_3 r_3^T``, ``-(r_3 r_1^T + r_1 r_3^T)``, ``-(r_3 r_2^T + r_2 r_3^T)`` and
    ``r_1 r_1^T + r_2 r_2^T``, of which we keep the first three rows (12 numbers): all it
    takes to solve for X. One small matrix product per view then replaces building and
    multiplying the (N, 2V, 4) rows.
    """
    r1, r2, r3 = Rt[..., 0, :], Rt[..., 1, :], Rt[..., 2, :]

    def outer(a, b):  # the first three rows of a b^T, flattened: (..., V, 12)
        return (a[..., :3, None] * b[..., None, :]).reshape(a.shape[:-1] + (12,))

    return np.stack(
        [
            outer(r3, r3),
            -(outer(r3, r1) + outer(r1, r3)),
            -(outer(r3, r2) + outer(r2, r3)),
            outer(r1, r1) + outer(r2, r2),
        ],
        axis=-2,
    )


def _dlt_terms(basis: np.ndarray, xy: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per-view contributions (..., V, N, 12) to the normal equations of :func:`_dlt`.

    basis (..., V, 4, 12) from :func:`_dlt_basis`, xy (..., V, N, 2), w (..., V, N).
    """
    w2 = w * w
    x, y = xy[..., 0], xy[..., 1]
    feats = np.empty(w2.shape + (4,))  # (..., V, N, 4)
    np.multiply(w2, x * x + y * y, out=feats[..., 0])
    np.multiply(w2, x, out=feats[..., 1])
    np.multiply(w2, y, out=feats[..., 2])
    feats[..., 3] = w2
    return feats @ basis


def _solve_terms(M: np.ndarray) -> np.ndarray:
    """X (..., N, 3) from summed :func:`_dlt_terms` (..., N, 12)."""
    M = M.reshape(M.shape[:-1] + (3, 4))
    return _solve_sym3(M[..., :3], -M[..., 3])


def _rig_basis(rig: _Rig) -> np.ndarray:
    """:func:`_dlt_basis` of a stacked rig, kept while the rig is (rigs are cached)."""
    hit = _BASIS_CACHE.get(id(rig))
    if hit is None or hit[0] is not rig:
        if len(_BASIS_CACHE) >= 16:
            _BASIS_CACHE.pop(next(iter(_BASIS_CACHE)))
        hit = _BASIS_CACHE[id(rig)] = (rig, _dlt_basis(rig.Rt))
    return hit[1]


_BASIS_CACHE: dict[int, tuple[_Rig, np.ndarray]] = {}


def _dlt(Rt: np.ndarray, xy: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted linear (DLT) triangulation in normalized coordinates.

    Rt (..., V, 3, 4), xy (..., V, N, 2), w (..., V, N) -> X (..., N, 3).
    Each view gives two rows ``w (x r3 - r1) . [X, 1] = 0``, ``w (y r3 - r2) . [X, 1] = 0``
    (``r_i`` the rows of ``[R | t]``); with the homogeneous coordinate fixed to 1 this is
    a 3x3 least-squares problem per point (Hartley & Sturm's "linear-LS"), whose normal
    equations (the matrix ``A^T A``, assembled per view by :func:`_dlt_basis`) are solved
    in closed form. Normalized coordinates keep the rows well scaled.
    """
    return _solve_terms(_dlt_terms(_dlt_basis(Rt), xy, w).sum(-3))


def _normalized_errors(Rt: np.ndarray, X: np.ndarray, xy: np.ndarray) -> tuple:
    """Reprojection residual norm in normalized units (V, N) and depth (V, N).

    Rt (V, 3, 4), X (..., N, 3), xy (V, N, 2); a leading batch of X broadcasts to
    (..., V, N).
    """
    err, z = _errors_by_point(Rt, X, xy.transpose(1, 0, 2))
    return np.swapaxes(err, -1, -2), np.swapaxes(z, -1, -2)


def _errors_by_point(Rt: np.ndarray, X: np.ndarray, xy: np.ndarray) -> tuple:
    """:func:`_normalized_errors` with the views last: X (..., N, 3) and xy (N, V, 2) give
    errors and depths (..., N, V), contiguous."""
    V = len(Rt)
    lead = X.shape[:-1]
    Xh = np.ones((int(np.prod(lead)), 4))
    Xh[:, :3] = X.reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # X is NaN / inf for points without two views; their errors are NaN and unused.
        # Every view in one product, camera x, y, z each (n, V) contiguous
        Xc = (Xh @ Rt.transpose(2, 1, 0).reshape(4, 3 * V)).reshape(lead + (3, V))
        z = Xc[..., 2, :]
        ex = Xc[..., 0, :] / z - xy[..., 0]
        ey = Xc[..., 1, :] / z - xy[..., 1]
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


def triangulate(cams: Sequence[Camera], points2d: np.ndarray, sigma_px: float = 10.0) -> np.ndarray:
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
    X, err, z = _dlt_with_errors(rig, nxy, conf)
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
    pairs = _pairs(V)  # (C, 2)
    pair_ok = valid[pairs].all(axis=1)  # (C, n)
    # each view's unit-weight normal equations once, then summed per pair
    terms = _dlt_terms(_rig_basis(rig), nxy, np.ones((V, n)))  # (V, n, 12)
    Xh = _solve_terms(terms[pairs[:, 0]] + terms[pairs[:, 1]])  # (C, n, 3)
    # views last (contiguous) for the (C, n, V) arrays and their sums over the views
    e, z = _errors_by_point(rig.Rt, Xh, nxy.transpose(1, 0, 2))
    inl = valid.T & (z > 0) & (e < thr.T)
    count = np.where(pair_ok, inl.sum(2), -1)  # (C, n)
    cost = np.where(inl, e / thr.T, 1.0).sum(2)  # truncated error, < V
    best = np.argmax(count * (V + 1.0) - cost, axis=0)
    cols = np.arange(n)
    return inl[best, cols].T & (count[best, cols] >= 2)


_PAIRS: dict[int, np.ndarray] = {}


def _pairs(V: int) -> np.ndarray:
    """(C, 2) all view pairs ``a < b`` in lexicographic order."""
    if V not in _PAIRS:
        _PAIRS[V] = np.array(list(combinations(range(V), 2)), dtype=int).reshape(-1, 2)
    return _PAIRS[V]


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
    X = _solve_terms(_dlt_terms(_rig_basis(rig), nxy, w).sum(-3))
    err, z = _normalized_errors(rig.Rt, X, nxy)
    return X, err, z
