"""Sparse bundle adjustment of camera poses (and optionally focal lengths and radial
distortion) together with 3D points, from 2D observations in pixels.

Residuals are ``sqrt(w) * (project(cam_v, X_p) - x_obs)`` in distorted pixels for every
observation (view v, point p, pixel x_obs, weight w, e.g. the detector confidence),
minimised by ``scipy.optimize.least_squares`` (trust-region reflective) with a robust
loss whose ``f_scale`` is in pixels, a sparse analytic Jacobian (each residual depends
on one camera and one point; ``cv2.projectPoints`` gives the derivatives) and
``x_scale='jac'``. The first camera of
``fixed`` keeps its pose (the gauge); the scale of the world stays free.

Optional :class:`BoneTerms` add bone-length constancy: one free length per bone of each
person (e.g. one person's left forearm over all frames) and one residual
``weight * (|X_a - X_b| - L_bone)`` per frame, in the same robust loss.

Projection follows :mod:`closecap.cameras`: ``x_cam = R X + t``, pinhole distortion
``k1 k2 p1 p2 k3``. Fisheye cameras are adjusted with their observations undistorted to
ideal pixels (their distortion is then kept as given).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix

from closecap.cameras import Camera, project, undistort_pixels

__all__ = ["BoneTerms", "BundleResult", "bundle_adjust", "project_params", "reprojection_errors"]


@dataclass(frozen=True)
class BundleResult:
    """cameras: adjusted cameras (same names, sizes, models).
    points: (N, 3) adjusted points in the frame of the input cameras.
    errors_before, errors_after: (M,) reprojection error per observation, pixels.
    view: (M,) the camera of each observation.
    """

    cameras: tuple[Camera, ...]
    points: np.ndarray
    errors_before: np.ndarray
    errors_after: np.ndarray
    view: np.ndarray


@dataclass(frozen=True)
class BoneTerms:
    """Bone-length residuals of a bundle adjustment.

    a, b: (B,) int, the two points of each bone observation (indices into the points).
    bone: (B,) int, its length parameter (0..L-1): the same bone of the same person.
    weight: residual per length unit (pixels per world unit makes it comparable to the
    reprojection residuals, e.g. focal / typical depth).
    """

    a: np.ndarray
    b: np.ndarray
    bone: np.ndarray
    weight: float


def _dist5(cam: Camera) -> np.ndarray:
    d = np.zeros(5)
    if cam.model == "pinhole":
        d[: min(5, cam.dist.size)] = cam.dist[:5]
    return d


def project_params(rvec: np.ndarray, t: np.ndarray, intr: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pixels (M, 2) of points X (M, 3) for per-observation camera parameters:
    rvec (M, 3) Rodrigues world->camera, t (M, 3) metres, intr (M, 9) = fx fy cx cy
    k1 k2 p1 p2 k3. Points behind the camera get a large finite residual (z clamped)."""
    theta = np.linalg.norm(rvec, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(theta > 1e-12, rvec / theta, 0.0)
    cos, sin = np.cos(theta), np.sin(theta)
    # Rodrigues: R X = X cos + (k x X) sin + k (k . X)(1 - cos)
    Xc = X * cos + np.cross(k, X) * sin + k * np.sum(k * X, 1, keepdims=True) * (1 - cos) + t
    z = np.maximum(Xc[:, 2], 1e-3)
    x, y = Xc[:, 0] / z, Xc[:, 1] / z
    k1, k2, p1, p2, k3 = (intr[:, i] for i in range(4, 9))
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([intr[:, 0] * xd + intr[:, 2], intr[:, 1] * yd + intr[:, 3]], 1)


def bundle_adjust(
    cams: Sequence[Camera],
    view: np.ndarray,
    point: np.ndarray,
    xy: np.ndarray,
    points: np.ndarray,
    weight: np.ndarray | None = None,
    fixed: Sequence[int] = (0,),
    refine_intrinsics: bool = False,
    loss: str = "soft_l1",
    f_scale: float = 4.0,
    max_nfev: int = 60,
    bones: BoneTerms | None = None,
) -> BundleResult:
    """Adjust camera poses and 3D points to the observations.

    cams: V cameras (initial poses; intrinsics fixed unless ``refine_intrinsics``).
    view, point: (M,) int, the camera and the 3D point of each observation.
    xy: (M, 2) observed distorted pixels. points: (N, 3) initial points, metres.
    weight: (M,) non-negative weights (default 1).
    fixed: cameras whose pose is not adjusted (at least one fixes the gauge).
    refine_intrinsics: also adjust, per pinhole camera, one focal scale (fx and fy
        together) and k1, k2.
    loss, f_scale: robust loss of ``least_squares``; f_scale in pixels.
    bones: optional bone-length constancy residuals (:class:`BoneTerms`).
    """
    view = np.asarray(view, dtype=np.intp)
    residuals, jacobian, x0, unpack, xy, sw, intr_free = _problem(
        cams, view, point, xy, points, weight, fixed, refine_intrinsics, bones
    )
    m2 = 2 * len(view)

    def errors(p):  # unweighted: observations of weight 0 keep their true error
        return np.linalg.norm(residuals(p, False)[:m2].reshape(-1, 2), axis=1)

    before = errors(x0)
    sol = least_squares(
        residuals,
        x0,
        jac=jacobian,
        loss=loss,
        f_scale=f_scale,
        x_scale="jac",
        method="trf",
        tr_solver="lsmr",
        # inexact trust-region steps: a few hundred LSMR iterations are enough for the
        # step direction and keep each iteration cheap on 10^4 points
        tr_options={"maxiter": 200},
        max_nfev=max_nfev,
        xtol=1e-10,
        ftol=1e-8,
    )
    poses, intr, X = unpack(sol.x)
    out = []
    for v, c in enumerate(cams):
        K = np.array([[intr[v, 0], 0, intr[v, 2]], [0, intr[v, 1], intr[v, 3]], [0, 0, 1.0]])
        K[0, 1] = c.K[0, 1]
        dist = c.dist.copy()
        if v in intr_free:
            dist = np.zeros(max(c.dist.size, 4))
            dist[: c.dist.size] = c.dist
            dist[:2] = intr[v, 4:6]
        R = cv2.Rodrigues(poses[v, :3])[0]
        out.append(Camera(c.name, K, dist, R, poses[v, 3:], c.width, c.height, c.model))
    return BundleResult(tuple(out), X, before, errors(sol.x), view)


def _problem(
    cams, view, point, xy, points, weight=None, fixed=(0,), refine_intrinsics=False, bones=None
):
    """The least-squares problem: (residuals, jacobian, x0, unpack, xy, sw, intr_free).
    Parameters: free poses, free intrinsics, points (N, 3), then the bone lengths."""
    V, N = len(cams), len(points)
    view = np.asarray(view, dtype=np.intp)
    point = np.asarray(point, dtype=np.intp)
    xy = np.asarray(xy, dtype=np.float64).copy()
    w = np.ones(len(view)) if weight is None else np.asarray(weight, dtype=np.float64)
    sw = np.sqrt(np.clip(w, 0, None))
    for v, c in enumerate(cams):
        if c.model == "fisheye":  # adjusted on ideal pixels, distortion kept as given
            sel = view == v
            xy[sel] = undistort_pixels(c, xy[sel])
    intr0 = np.array(
        [[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2], *_dist5(c)] for c in cams], dtype=float
    )
    poses0 = np.array(
        [np.concatenate([cv2.Rodrigues(np.asarray(c.R))[0].ravel(), c.t]) for c in cams]
    )
    free = [v for v in range(V) if v not in set(fixed)]
    intr_free = [v for v in range(V) if refine_intrinsics and cams[v].model == "pinhole"]
    nf, ni = 6 * len(free), 3 * len(intr_free)
    pose_col = {v: 6 * i for i, v in enumerate(free)}
    intr_col = {v: nf + 3 * i for i, v in enumerate(intr_free)}

    def unpack(p):
        poses = poses0.copy()
        if free:
            poses[free] = p[:nf].reshape(-1, 6)
        intr = intr0.copy()
        if intr_free:
            q = p[nf : nf + ni].reshape(-1, 3)
            intr[intr_free, :2] *= q[:, :1]
            intr[intr_free, 4:6] = q[:, 1:3]
        X = p[nf + ni : nf + ni + 3 * N].reshape(N, 3)
        return poses, intr, X

    by_view = [np.flatnonzero(view == v) for v in range(V)]

    def _K(intr_v):
        return np.array([[intr_v[0], 0, intr_v[2]], [0, intr_v[1], intr_v[3]], [0, 0, 1.0]])

    def residuals(p, weighted=True):
        poses, intr, X = unpack(p)
        proj = np.empty_like(xy)
        for v, sel in enumerate(by_view):
            if sel.size:
                pts, _ = cv2.projectPoints(
                    X[point[sel]], poses[v, :3], poses[v, 3:], _K(intr[v]), intr[v, 4:]
                )
                proj[sel] = pts.reshape(-1, 2)
        r = ((proj - xy) * (sw[:, None] if weighted else 1.0)).ravel()
        if bones is None:
            return r
        X = p[nf + ni : nf + ni + 3 * N].reshape(N, 3)
        L = p[nf + ni + 3 * N :]
        d = np.linalg.norm(X[bones.a] - X[bones.b], axis=1)
        return np.concatenate([r, bones.weight * (d - L[bones.bone])])

    def jacobian(p):
        # cv2.projectPoints gives d(pixel)/d(rvec, t, fx, fy, cx, cy, k1 k2 p1 p2 k3);
        # d/dX = d/dt @ R since x_cam = R X + t.
        poses, intr, X = unpack(p)
        rows, cols, vals = [], [], []
        for v, sel in enumerate(by_view):
            if not sel.size:
                continue
            _, J = cv2.projectPoints(
                X[point[sel]], poses[v, :3], poses[v, 3:], _K(intr[v]), intr[v, 4:]
            )
            J = J.reshape(len(sel), 2, -1) * sw[sel, None, None]
            r2 = 2 * sel[:, None] + np.arange(2)  # (n, 2) residual rows
            R = cv2.Rodrigues(poses[v, :3])[0]
            blocks = [(J[:, :, 3:6] @ R, nf + ni + 3 * point[sel])]
            if v in pose_col:
                blocks.append((J[:, :, 0:6], np.full(len(sel), pose_col[v])))
            if v in intr_col:
                dq = J[:, :, 6] * intr0[v, 0] + J[:, :, 7] * intr0[v, 1]
                blocks.append(
                    (
                        np.concatenate([dq[:, :, None], J[:, :, 10:12]], 2),
                        np.full(len(sel), intr_col[v]),
                    )
                )
            for block, first in blocks:  # block (n, 2, w); first (n,): column of [:, :, 0]
                rows.append(np.broadcast_to(r2[:, :, None], block.shape).ravel())
                cc = first[:, None, None] + np.arange(block.shape[2])[None, None, :]
                cols.append(np.broadcast_to(cc, block.shape).ravel())
                vals.append(block.ravel())
        nrows = 2 * len(view)
        if bones is not None:
            X = p[nf + ni : nf + ni + 3 * N].reshape(N, 3)
            diff = X[bones.a] - X[bones.b]
            u = diff / np.maximum(np.linalg.norm(diff, axis=1, keepdims=True), 1e-12)
            B = len(bones.a)
            r = nrows + np.arange(B)
            x0col = nf + ni
            for idx, sign in ((bones.a, 1.0), (bones.b, -1.0)):
                rows.append(np.repeat(r, 3))
                cols.append((x0col + 3 * idx[:, None] + np.arange(3)).ravel())
                vals.append((sign * bones.weight * u).ravel())
            rows.append(r)
            cols.append(x0col + 3 * N + bones.bone)
            vals.append(np.full(B, -bones.weight))
            nrows += B
        return coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(nrows, len(p)),
        ).tocsr()

    x0 = np.concatenate(
        [
            poses0[free].ravel(),
            np.column_stack([np.ones(len(intr_free)), intr0[intr_free, 4:6]]).ravel(),
            np.asarray(points, dtype=float).ravel(),
            _initial_lengths(np.asarray(points, dtype=float), bones),
        ]
    )

    return residuals, jacobian, x0, unpack, xy, sw, intr_free


def _initial_lengths(points: np.ndarray, bones: BoneTerms | None) -> np.ndarray:
    """Median initial length of each bone (empty without bones)."""
    if bones is None:
        return np.zeros(0)
    d = np.linalg.norm(points[bones.a] - points[bones.b], axis=1)
    n = int(bones.bone.max()) + 1 if len(bones.bone) else 0
    out = np.zeros(n)
    order = np.argsort(bones.bone, kind="stable")
    starts = np.searchsorted(bones.bone[order], np.arange(n))
    for k, part in enumerate(np.split(d[order], starts[1:])):
        out[k] = np.median(part) if part.size else 0.0
    return out


def reprojection_errors(
    cams: Sequence[Camera], view: np.ndarray, point: np.ndarray, xy: np.ndarray, X: np.ndarray
) -> np.ndarray:
    """(M,) pixel distance between observations xy (M, 2) and the projections of
    points X[point] (metres) by cams[view]."""
    out = np.empty(len(view))
    for v, c in enumerate(cams):
        sel = np.asarray(view) == v
        if sel.any():
            out[sel] = np.linalg.norm(project(c, X[np.asarray(point)[sel]]) - xy[sel], axis=1)
    return out
