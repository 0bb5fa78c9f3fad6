"""The data term's kernels (the terms themselves: :mod:`closecap.fit.energy`).

Data term (paper Eq. 10): per view ``v`` and keypoint ``i`` the error between
the pinhole projection of the model keypoint and the observed 2D keypoint,
both in *undistorted* pixels (observations are undistorted once per frame
with :meth:`closecap.cameras.Rig.undistort`; the model side then needs no
distortion Jacobian). The error goes through the Geman-McClure square-root
residual (:mod:`closecap.fit.robust`) and is weighted by ``sqrt(c_i)`` so its
energy is ``c_i * sigma^2 * rho_sigma(e)``.

Because keypoints enter only through their 3D positions, the data term is
reduced to a 3x3 information matrix per keypoint first and only then pushed
through the body Jacobian: ``H = sum_k dX_k^T C_k dX_k``. This costs
``K * 3 * P^2`` instead of ``V * K * 2 * P^2``.

Shapes: ``B`` units (person-frames), ``V`` views, ``K`` keypoints, ``P``
parameters of one unit.
"""

from __future__ import annotations

import numpy as np

from closecap.cameras import Rig  # the views' projection: Rig.M, Rig.m


def project_points(rig: Rig, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of (B, K, 3) world points into all views.

    Returns uv (B, V, K, 2) undistorted pixels and depth (B, V, K) (p[2], metres for
    a K with K[2] = (0, 0, 1)).
    """
    p = np.matmul(X[:, None], rig.M.transpose(0, 2, 1)[None]) + rig.m[None, :, None, :]
    z = p[..., 2]
    zs = np.where(z > 1e-6, z, 1e-6)
    return p[..., :2] / zs[..., None], z


def reprojection_blocks(
    rig: Rig,
    X: np.ndarray,
    obs: np.ndarray,
    weight: np.ndarray,
    sigma: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust reprojection residuals and their derivative w.r.t. the 3D keypoints.

    X: (B, K, 3) model keypoints, world metres. obs: (B, V, K, 2) undistorted pixels.
    weight: (B, V, K) confidence times view weight (0 = unused). sigma: (B, V) pixels.
    Returns r (B, V, K, 2) weighted square-root GM residuals, A (B, V, K, 2, 3) = dr/dX,
    and the raw pixel error norms e (B, V, K).
    """
    p = np.matmul(X[:, None], rig.M.transpose(0, 2, 1)[None])
    p += rig.m[None, :, None, :]
    z = p[..., 2]
    valid = z > 1e-3
    inv_z = 1.0 / np.where(valid, z, 1.0)
    uv = p[..., :2] * inv_z[..., None]
    M = rig.M[None, :, None]  # (1, V, 1, 3, 3)
    dn = M[..., :2, :] - uv[..., :, None] * M[..., 2:3, :]  # z * d uv / dX
    err = uv - obs
    e0, e1 = err[..., 0], err[..., 1]
    # Geman-McClure square-root residual (robust.gm_sqrt_residual) fused with the chain
    # rule: r = sigma e / s, dr/dX = sigma / s (duv - e (e^T duv) / s^2), s^2 = sigma^2 + |e|^2
    # (the 1/z of duv applied once, to the scale)
    sq = e0 * e0 + e1 * e1
    s2 = np.square(sigma)[:, :, None] + sq
    scale = sigma[:, :, None] * np.sqrt(np.where(valid, weight, 0.0) / s2)
    r = err * scale[..., None]
    q = (e0[..., None] * dn[..., 0, :] + e1[..., None] * dn[..., 1, :]) / s2[..., None]
    A = (dn - err[..., :, None] * q[..., None, :]) * (scale * inv_z)[..., None, None]
    return r, A, np.sqrt(sq)


def reprojection_energy(
    rig: Rig, X: np.ndarray, obs: np.ndarray, weight: np.ndarray, sigma: np.ndarray
) -> float:
    """sum |r|^2 of :func:`reprojection_blocks`' residuals (no derivatives); same inputs."""
    p = np.matmul(X[:, None], rig.M.transpose(0, 2, 1)[None]) + rig.m[None, :, None, :]
    z = p[..., 2]
    valid = z > 1e-3
    err = p[..., :2] / np.where(valid, z, 1.0)[..., None] - obs
    sq = np.einsum("...i,...i->...", err, err)
    s2 = np.square(sigma)[:, :, None]
    return float(np.sum(np.where(valid, weight, 0.0) * s2 * sq / (s2 + sq)))


def reduce_to_keypoints(r: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per keypoint 3D information: C (B, K, 3, 3) = sum_v A^T A, c (B, K, 3) = sum_v A^T r."""
    n, v, k = A.shape[:3]
    At = A.transpose(0, 2, 1, 3, 4).reshape(n, k, v * 2, 3)
    rt = r.transpose(0, 2, 1, 3).reshape(n, k, v * 2, 1)
    Att = At.transpose(0, 1, 3, 2)
    return np.matmul(Att, At), np.matmul(Att, rt)[..., 0]


def push_through(C: np.ndarray, c: np.ndarray, dX: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normal equations of a keypoint term: dX (B, K, 3, P) -> H (B, P, P), g (B, P)."""
    b, k, _, p = dX.shape
    flat = dX.reshape(b, k * 3, p)
    T = np.matmul(C, dX).reshape(b, k * 3, p)
    H = np.matmul(flat.transpose(0, 2, 1), T)
    g = np.matmul(flat.transpose(0, 2, 1), c.reshape(b, k * 3, 1))[..., 0]
    return H, g
