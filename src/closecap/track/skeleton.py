"""Robust 3D skeletons of associated people (batched triangulation)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from closecap import cameras as camlib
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


def trimmed_basis(Rt: np.ndarray) -> np.ndarray:
    """(4 V, 12) per-view constants of the DLT normal equations, from ``Rt`` (V, 3, 4).

    With ``r_i`` the rows of ``[R | t]``, a view with weight ``w`` and normalized
    ``(x, y)`` adds ``w (a a^T + b b^T)`` to the point's 4x4 normal matrix, where
    ``a = x r_2 - r_0`` and ``b = y r_2 - r_1`` are its two DLT rows. Expanded, that is
    ``w (x^2 + y^2) r_2 r_2^T - w x (r_2 r_0^T + r_0 r_2^T) - w y (r_2 r_1^T + r_1 r_2^T)
    + w (r_0 r_0^T + r_1 r_1^T)``: linear in four features per view, ``w (x^2 + y^2), w x,
    w y, w``. So the first three rows of every point's normal matrix (all it takes to
    solve for X) are one product ``features (N, 4 V) @ basis (4 V, 12)`` instead of
    building and multiplying the (N, 2 V, 4) DLT rows: at these sizes NumPy's cost is
    per call, not per element. The product gives, row by row, ``[A + r I | -b]`` for the
    system ``A X = -b``: the last column negated, and the relative ridge
    ``r = 1e-9 trace(A)`` (linear in the features too) on the diagonal.
    """
    r0, r1, r2 = Rt[:, 0], Rt[:, 1], Rt[:, 2]

    def outer(a, b):  # (V, 3, 4): the first three rows of a b^T
        return a[:, :3, None] * b[:, None, :]

    G = np.stack(
        [
            outer(r2, r2),
            -(outer(r2, r0) + outer(r0, r2)),
            -(outer(r2, r1) + outer(r1, r2)),
            outer(r0, r0) + outer(r1, r1),
        ]
    )
    G = G.reshape(4 * len(Rt), 3, 4)
    trace = G[:, 0, 0] + G[:, 1, 1] + G[:, 2, 2]
    G[:, :, 3] *= -1.0
    G[:, [0, 1, 2], [0, 1, 2]] += 1e-9 * trace[:, None]
    return np.ascontiguousarray(G.reshape(4 * len(Rt), 12))


def triangulate_trimmed(
    Rt: np.ndarray,
    focal: np.ndarray,
    nxy: np.ndarray,
    conf: np.ndarray,
    outlier_px: float,
    iterations: int = 2,
    sigma_px: float = 10.0,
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
    finite = np.isfinite(nxy).all(-1)
    w = np.where(finite, conf, 0.0).transpose(0, 2, 1).reshape(P * K, V)
    xy = np.where(finite[..., None], nxy, 0.0).transpose(0, 2, 1, 3).reshape(P * K, V, 2)
    X, inl = trimmed_points(TrimmedRig.from_rt(Rt, focal), xy, w, outlier_px, iterations, sigma_px)
    return X.reshape(P, K, 4), inl.reshape(P, K, V).transpose(0, 2, 1)


@dataclass(frozen=True)
class TrimmedRig:
    """Per-rig constants of :func:`trimmed_points` (compute once per calibration).

    basis: (4 V, 12) :func:`trimmed_basis`. Rcat: (3, 3 V) and tcat: (3 V,) with
    ``(X @ Rcat + tcat).reshape(N, 3, V)`` the camera coordinates of world points X
    (N, 3) in every view (one matrix product for all views), x, y and z each a
    contiguous (N, V) block (element-wise work then runs along the views, not along
    pairs of coordinates). focal: (V,) pixels.
    """

    basis: np.ndarray
    Rcat: np.ndarray
    tcat: np.ndarray
    focal: np.ndarray

    @classmethod
    def from_rt(cls, Rt: np.ndarray, focal: np.ndarray) -> TrimmedRig:
        V = len(Rt)
        return cls(
            basis=trimmed_basis(Rt),
            Rcat=np.ascontiguousarray(Rt[:, :, :3].transpose(2, 1, 0).reshape(3, 3 * V)),
            tcat=np.ascontiguousarray(Rt[:, :, 3].T.reshape(3 * V)),
            focal=np.asarray(focal, dtype=float),
        )


def as_complex(xy: np.ndarray) -> np.ndarray:
    """(..., 2) real points -> (...) complex ``x + i y`` (a view when contiguous).

    2D differences and distances are then one NumPy call each (``abs`` is ``hypot``).
    """
    return np.ascontiguousarray(xy, dtype=float).view(np.complex128)[..., 0]


def trimmed_points(
    rig: TrimmedRig,
    xy: np.ndarray,
    w: np.ndarray,
    outlier_px: float,
    iterations: int = 2,
    sigma_px: float = 10.0,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`triangulate_trimmed` on N points in the flat layout its callers can build
    directly: xy (N, V, 2) finite normalized coordinates, w (N, V) weights (0 = unused).
    Returns (N, 4) (xyz metres and quality, zero where not triangulated) and inliers (N, V).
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
    X = _solve_rows((feats * wu[:, None]).reshape(N, 4 * V) @ rig.basis)
    err = _view_errors(rig, X, xc)
    thr_inv = rig.focal / outlier_px  # (V,) 1 / outlier threshold in normalized units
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
        X[drop] = _solve_rows((feats[drop] * wu[drop][:, None]).reshape(-1, 4 * V) @ rig.basis)
        err[drop] = _view_errors(rig, X[drop], xc[drop])
    n = np.maximum(nused, 1)
    # non-finite errors (behind a camera; a singular system gives NaN) count as 1e6 px,
    # which makes the quality exactly 0 (exp(-1e12 / (2 V sigma^2)) underflows): such
    # points are not triangulated, and such views never inliers
    err_px = np.fmin(err * rig.focal, 1e6)
    rms2 = np.where(used, err_px * err_px, 0.0).sum(1) / n
    q = np.minimum(wu.sum(1) / n, 1.0) * np.exp(rms2 * (-0.5 / sigma_px**2))
    ok = (nused >= 2) & (q > 0)
    out = np.where(ok[:, None], np.concatenate([X, q[:, None]], 1), 0.0)
    return out, used & (err_px < outlier_px)


def _view_errors(rig: TrimmedRig, X: np.ndarray, xc: np.ndarray) -> np.ndarray:
    """(n, V) normalized reprojection errors of points X (n, 3) against xc (n, V) complex
    normalized coordinates; +inf where the point is not in front of the camera."""
    Xc = (X @ rig.Rcat + rig.tcat).reshape(len(X), 3, len(rig.focal))
    return _image_distance(Xc[:, 0], Xc[:, 1], Xc[:, 2], xc, 0.0, np.inf)


def _image_distance(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, xc: np.ndarray, min_depth: float, behind: float
) -> np.ndarray:
    """Distance between the projections ``(x / z, y / z)`` of camera coordinates x, y, z
    (...) and complex normalized coordinates xc (broadcastable); ``behind`` where
    ``z <= min_depth``. The projections are written straight into a complex array."""
    front = z > min_depth
    zz = np.where(front, z, np.nan)  # NaN: no division warnings
    proj = np.empty(z.shape, dtype=np.complex128)
    np.divide(x, zz, out=proj.real)
    np.divide(y, zz, out=proj.imag)
    return np.where(front, np.abs(proj - xc), behind)


def _solve_rows(M: np.ndarray) -> np.ndarray:
    """Solve the (N, 3, 3) systems of ``M`` (N, 12) = ``[A + r I | -b]`` row by row (from
    :func:`trimmed_basis`) for X (N, 3).

    The relative 1e-9 ridge ``r`` and the absolute 1e-21 added here (below the precision of
    any point seen by a view) keep singular systems (fewer than two views; their quality
    is 0 anyway) from stopping the batch.
    """
    Ab = (M + _RIDGE).reshape(-1, 3, 4)
    return np.linalg.solve(Ab[:, :, :3], Ab[:, :, 3:])[..., 0]


_RIDGE = np.zeros(12)
_RIDGE[[0, 5, 10]] = 1e-21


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
    points3d: np.ndarray, low: float = 0.55, high: float = 1.7, min_bones: int = 4
) -> np.ndarray:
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
    med = _middle(r, n)
    return (n >= min_bones) & (med >= low) & (med <= high)
