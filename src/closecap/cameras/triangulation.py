"""Multi-view triangulation kernels of a :class:`~closecap.cameras.Rig`: confidence-weighted
DLT, RANSAC over view pairs, and trimmed DLT (drop the worst view). Batched over points and
views (no Python loop over either); called through :meth:`closecap.cameras.Rig.triangulate`.

Inputs are ideal normalized coordinates (:meth:`~closecap.cameras.Rig.normalize`); errors
are measured in normalized units and turned into pixels with each view's focal length.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from closecap.cameras.rig import Rig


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


def dlt_basis(Rt: np.ndarray) -> np.ndarray:
    """(..., V, 4, 12) per-view constants of the DLT normal equations, from Rt (..., V, 3, 4).

    With ``r_i`` the rows of ``[R | t]``, a view with weight ``w`` and normalized ``(x, y)``
    adds ``w^2 (a a^T + b b^T)`` to the 4x4 matrix ``A^T A`` of :func:`dlt`, where
    ``a = x r_3 - r_1`` and ``b = y r_3 - r_2`` are its two rows. Expanded, that is linear in
    four features of the view, ``w^2 (x^2 + y^2), w^2 x, w^2 y, w^2``, with the coefficient
    matrices ``r_3 r_3^T``, ``-(r_3 r_1^T + r_1 r_3^T)``, ``-(r_3 r_2^T + r_2 r_3^T)`` and
    ``r_1 r_1^T + r_2 r_2^T``, of which we keep the first three rows (12 numbers): all it
    takes to solve for X. One small matrix product per view then replaces building and
    multiplying the (N, 2V, 4) rows.
    """
    r1, r2, r3 = Rt[..., 0, :], Rt[..., 1, :], Rt[..., 2, :]

    def outer(
        a: np.ndarray, b: np.ndarray
    ) -> np.ndarray:  # the first three rows of a b^T, flattened: (..., V, 12)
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


def trimmed_layout(basis: np.ndarray) -> np.ndarray:
    """(4 V, 12) :func:`dlt_basis` (V, 4, 12) in the layout of :func:`trimmed`.

    Rows feature by feature, then view by view, so that ``features (N, 4 V) @ layout`` is
    one matrix product for all views (at these sizes NumPy's cost is per call, not per
    element); each row's 3x4 block holds ``[A + r I | -b]`` of the system ``A X = -b``: the
    last column negated, and the relative ridge ``r = 1e-9 trace(A)`` (linear in the
    features too) on the diagonal.
    """
    V = len(basis)
    G = basis.transpose(1, 0, 2).reshape(4 * V, 3, 4).copy()
    trace = G[:, 0, 0] + G[:, 1, 1] + G[:, 2, 2]
    G[:, :, 3] *= -1.0
    G[:, [0, 1, 2], [0, 1, 2]] += 1e-9 * trace[:, None]
    return np.ascontiguousarray(G.reshape(4 * V, 12))


def _dlt_terms(basis: np.ndarray, xy: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per-view contributions (..., V, N, 12) to the normal equations of :func:`dlt`.

    basis (V, 4, 12) from :func:`dlt_basis`, xy (..., V, N, 2), w (..., V, N).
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


def _errors_by_point(P_cat: np.ndarray, X: np.ndarray, xy: np.ndarray) -> tuple:
    """Normalized reprojection errors and depths (..., N, V), views last (contiguous).

    P_cat (4, 3 V) (:attr:`Rig.P_cat`), X (..., N, 3), xy (N, V, 2).
    """
    V = P_cat.shape[1] // 3
    lead = X.shape[:-1]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # X is NaN / inf for points without two views; their errors are NaN and unused.
        # Every view in one product, camera x, y, z each (n, V) contiguous
        # (one product with [X, 1]: cheaper than a product and a sum when the output is
        # large, as for RANSAC's pair hypotheses)
        Xh = np.ones((int(np.prod(lead)), 4))
        Xh[:, :3] = X.reshape(-1, 3)
        Xc = (Xh @ P_cat).reshape(lead + (3, V))
        z = Xc[..., 2, :]
        ex = Xc[..., 0, :] / z - xy[..., 0]
        ey = Xc[..., 1, :] / z - xy[..., 1]
    return np.sqrt(ex * ex + ey * ey), z


def _quality(conf: np.ndarray, err_px: np.ndarray, z: np.ndarray, sigma_px: float) -> np.ndarray:
    """(N,) quality in [0, 1]: mean confidence of the used views x exp(-(rms/sigma)^2 / 2).

    conf, err_px, z (V, N). Zero where fewer than two views have confidence or the point
    lies behind a used camera.
    """
    used = conf > 0
    n = used.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = conf.sum(0) / np.maximum(n, 1)
        rms = np.sqrt(np.where(used, err_px * err_px, 0.0).sum(0) / np.maximum(n, 1))
    q = np.clip(mean_conf, 0.0, 1.0) * np.exp(-0.5 * (rms / sigma_px) ** 2)
    bad = (n < 2) | np.any(used & ~(z > 0), axis=0) | ~np.isfinite(q)
    return np.where(bad, 0.0, q)


def _dlt_with_errors(rig: Rig, nxy: np.ndarray, w: np.ndarray) -> tuple:
    """X (n, 3), normalized errors (V, n) and depths (V, n) of the weighted DLT."""
    X = _solve_terms(_dlt_terms(rig.basis, nxy, w).sum(-3))
    err, z = _errors_by_point(rig.P_cat, X, nxy.transpose(1, 0, 2))
    return X, err.T, z.T


def _finish(
    X: np.ndarray,
    w: np.ndarray,
    err: np.ndarray,
    z: np.ndarray,
    inliers: np.ndarray,
    focal: np.ndarray,
    sigma_px: float,
) -> tuple[np.ndarray, np.ndarray]:
    q = _quality(w, err * focal[:, None], z, sigma_px)
    ok = inliers.sum(0) >= 2
    X[~ok] = np.nan
    return np.concatenate([X, q[:, None]], axis=1), inliers & ok


def dlt(rig: Rig, nxy: np.ndarray, conf: np.ndarray, sigma_px: float) -> tuple:
    """Confidence-weighted linear triangulation of every view.

    nxy (V, N, 2) normalized, conf (V, N) weights (0 = unused). Each view gives two rows
    ``w (x r3 - r1) . [X, 1] = 0``, ``w (y r3 - r2) . [X, 1] = 0`` (``r_i`` the rows of
    ``[R | t]``); with the homogeneous coordinate fixed to 1 this is a 3x3 least-squares
    problem per point (Hartley & Sturm's "linear-LS"), whose normal equations (assembled
    per view with :func:`dlt_basis`) are solved in closed form. Normalized coordinates
    keep the rows well scaled. Returns (N, 4) and inliers (V, N) as
    :meth:`~closecap.cameras.Rig.triangulate`.
    """
    X, err, z = _dlt_with_errors(rig, nxy, conf)
    return _finish(X, conf, err, z, conf > 0, rig.focal, sigma_px)


def _pair_consensus(rig: Rig, nxy: np.ndarray, valid: np.ndarray, thr: np.ndarray) -> np.ndarray:
    """Inlier views (V, n) of the best two-view hypothesis per point, all pairs batched.

    nxy (V, n, 2) normalized, valid (V, n), thr (V, 1) normalized threshold. The winner
    has the most views within the threshold; ties go to the lowest truncated error.
    """
    V, n = valid.shape
    pairs = rig.pairs  # (C, 2)
    pair_ok = valid[pairs].all(axis=1)  # (C, n)
    # each view's unit-weight normal equations once, then summed per pair
    terms = _dlt_terms(rig.basis, nxy, np.ones((V, n)))  # (V, n, 12)
    Xh = _solve_terms(terms[pairs[:, 0]] + terms[pairs[:, 1]])  # (C, n, 3)
    # views last (contiguous) for the (C, n, V) arrays and their sums over the views
    e, z = _errors_by_point(rig.P_cat, Xh, nxy.transpose(1, 0, 2))
    inl = valid.T & (z > 0) & (e < thr.T)
    count = np.where(pair_ok, inl.sum(2), -1)  # (C, n)
    cost = np.where(inl, e / thr.T, 1.0).sum(2)  # truncated error, < V
    best = np.argmax(count * (V + 1.0) - cost, axis=0)
    cols = np.arange(n)
    return inl[best, cols].T & (count[best, cols] >= 2)


def ransac(
    rig: Rig, nxy: np.ndarray, conf: np.ndarray, threshold_px: float, sigma_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulation that rejects outlier views (exhaustive RANSAC over view pairs).

    nxy (V, N, 2) normalized, conf (V, N) weights (0 = unused). Points whose all-view DLT
    already lies within ``threshold_px`` of every view keep all their views. For the
    others, every pair of views with confidence is triangulated (all pairs and points in
    one batch); the pair whose solution has the most views within the threshold wins
    (ties: the lowest summed, truncated error), the point is re-triangulated from those
    inliers, and the inlier set is refreshed twice against the refined point. Returns
    (N, 4) (quality from the inlier views) and inliers (V, N) as
    :meth:`~closecap.cameras.Rig.triangulate`.
    """
    V, N = conf.shape
    valid = conf > 0
    if V < 2 or N == 0:
        return np.concatenate([np.full((N, 3), np.nan), np.zeros((N, 1))], axis=1), valid & False
    thr = threshold_px / rig.focal[:, None]  # (V, 1) threshold in normalized units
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
    return _finish(X, np.where(inliers, conf, 0.0), err, zz, inliers, rig.focal, sigma_px)


def trimmed(
    rig: Rig,
    xy: np.ndarray,
    w: np.ndarray,
    threshold_px: float,
    iterations: int = 2,
    sigma_px: float = 10.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Fast robust triangulation: weighted DLT, then drop the worst view while it is an
    outlier.

    xy (N, V, 2) normalized, w (N, V) weights (0 = unused): the points-first layout
    (per point, all views contiguous). A view adds ``w (a a^T + b b^T)`` (weight ``w``, not
    ``w^2`` as in :func:`dlt`) to the point's normal equations, assembled in one product
    with :func:`trimmed_layout` and solved with ``np.linalg.solve`` (cheaper than the
    closed form below a few hundred points). Each of ``iterations`` rounds removes, per
    point, the one view with the largest reprojection error if it exceeds
    ``threshold_px`` and at least three views remain, then re-solves the points that lost
    one. :func:`ransac` is the reference it is tested against. Returns (N, 4) and inliers
    (N, V) as :meth:`~closecap.cameras.Rig.triangulate` (points first).
    """
    N, V = w.shape
    feats = np.empty((N, 4, V))  # per view: x^2 + y^2, x, y, 1 (weighted below)
    feats[:, 1:3] = xy.transpose(0, 2, 1)
    x, y = feats[:, 1], feats[:, 2]
    np.add(x * x, y * y, out=feats[:, 0])
    feats[:, 3] = 1.0
    xc = as_complex(xy)  # (N, V)
    used = w > 0
    wu = np.where(used, w, 0.0)
    nused = used.sum(1)
    basis = rig.trimmed_basis
    X = _solve_rows((feats * wu[:, None]).reshape(N, 4 * V) @ basis)
    err = _view_errors(rig.P_cat, X, xc)
    thr_inv = rig.focal / threshold_px  # (V,) 1 / outlier threshold in normalized units
    for _ in range(iterations):
        rel = np.where(used, err * thr_inv, -1.0)
        worst = rel.argmax(1)
        drop = np.flatnonzero((rel.max(1) > 1) & (nused >= 3))
        if not len(drop):
            break
        # only the points that lost a view are solved again
        used[drop, worst[drop]] = False
        wu[drop, worst[drop]] = 0.0
        nused[drop] -= 1
        X[drop] = _solve_rows((feats[drop] * wu[drop][:, None]).reshape(-1, 4 * V) @ basis)
        err[drop] = _view_errors(rig.P_cat, X[drop], xc[drop])
    n = np.maximum(nused, 1)
    # non-finite errors (behind a camera; a singular system gives NaN) count as 1e6 px,
    # which makes the quality exactly 0 (exp(-1e12 / (2 V sigma^2)) underflows); such
    # views are never inliers, whatever the threshold
    err_px = err * rig.focal
    capped = np.fmin(err_px, 1e6)
    rms2 = np.where(used, capped * capped, 0.0).sum(1) / n
    q = np.minimum(wu.sum(1) / n, 1.0) * np.exp(rms2 * (-0.5 / sigma_px**2))
    out = np.concatenate([X, q[:, None]], 1)
    ok = nused >= 2
    out[~ok] = (np.nan, np.nan, np.nan, 0.0)
    return out, used & (err_px < threshold_px) & ok[:, None]


def as_complex(xy: np.ndarray) -> np.ndarray:
    """(..., 2) real points -> (...) complex ``x + i y`` (a view when contiguous).

    2D differences and distances are then one NumPy call each (``abs`` is ``hypot``).
    """
    return np.ascontiguousarray(xy, dtype=float).view(np.complex128)[..., 0]


def _view_errors(P_cat: np.ndarray, X: np.ndarray, xc: np.ndarray) -> np.ndarray:
    """(n, V) normalized reprojection errors of points X (n, 3) against xc (n, V) complex
    normalized coordinates; +inf where the point is not in front of the camera."""
    Xc = (X @ P_cat[:3] + P_cat[3]).reshape(len(X), 3, P_cat.shape[1] // 3)
    x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    front = z > 0.0
    zz = np.where(front, z, np.nan)  # NaN: no division warnings
    proj = np.empty(z.shape, dtype=np.complex128)
    np.divide(x, zz, out=proj.real)
    np.divide(y, zz, out=proj.imag)
    return np.where(front, np.abs(proj - xc), np.inf)


def _solve_rows(M: np.ndarray) -> np.ndarray:
    """Solve the (N, 3, 3) systems of ``M`` (N, 12) = ``[A + r I | -b]`` row by row (from
    :func:`trimmed_layout`) for X (N, 3).

    The relative 1e-9 ridge ``r`` and the absolute 1e-21 added here (below the precision of
    any point seen by a view) keep singular systems (fewer than two views; their quality
    is 0 anyway) from stopping the batch.
    """
    Ab = (M + _RIDGE).reshape(-1, 3, 4)
    return np.linalg.solve(Ab[:, :, :3], Ab[:, :, 3:])[..., 0]


_RIDGE = np.zeros(12)
_RIDGE[[0, 5, 10]] = 1e-21
