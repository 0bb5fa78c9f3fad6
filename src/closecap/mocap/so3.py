"""Rotation helpers for the mocap readers and the retargeting (pure NumPy).

All functions take any leading batch shape ``(...)``. Rotation matrices act on
column vectors (``x' = R @ x``). Axis-angle vectors (``rotvec``) have the
angle in radians as their norm.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Below this angle the closed forms lose precision; second-order Taylor terms take over.
_SMALL = 1e-6


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[v]x`` of vectors ``(..., 3)`` -> ``(..., 3, 3)``."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def _coeffs(theta: np.ndarray):
    """sin(t)/t, (1-cos t)/t^2, (t - sin t)/t^3, stable near zero."""
    small = theta < _SMALL
    t = np.where(small, 1.0, theta)
    t2 = t * t
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t2)
    c = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (t - np.sin(t)) / (t2 * t))
    return a, b, c


def rotvec_to_rotmat(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: ``(..., 3)`` axis-angle -> ``(..., 3, 3)``."""
    rotvec = np.asarray(rotvec, dtype=float)
    theta = np.linalg.norm(rotvec, axis=-1)
    a, b, _ = _coeffs(theta)
    K = skew(rotvec)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def rotmat_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotvec_to_rotmat`, angles in [0, pi]; ``(..., 3, 3)`` -> ``(..., 3)``.

    Uses SciPy's quaternion route, which stays accurate near 0 and pi.
    """
    R = np.asarray(R, dtype=float)
    out = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec()
    return out.reshape(R.shape[:-2] + (3,))


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` as (w, x, y, z), normalised here -> ``(..., 3, 3)``."""
    q = np.asarray(q, dtype=float)
    xyzw = q.reshape(-1, 4)[:, [1, 2, 3, 0]]
    return Rotation.from_quat(xyzw).as_matrix().reshape(q.shape[:-1] + (3, 3))


def axis_rotmat(axis: str, angle: np.ndarray) -> np.ndarray:
    """Rotation about a coordinate axis ``'X' | 'Y' | 'Z'`` by ``angle (...)`` radians."""
    angle = np.asarray(angle, dtype=float)
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    ax = axis.upper()
    if ax == "X":
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif ax == "Y":
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    elif ax == "Z":
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    else:
        raise ValueError(f"unknown axis {axis!r}")
    return np.stack([np.stack(r, -1) for r in rows], -2)


def euler_to_rotmat(angles: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic product ``R = R_order[0] @ R_order[1] @ ...``; ``angles (..., n)`` radians.

    This is the BVH convention: channels listed as ``Zrotation Xrotation Yrotation``
    give ``R = Rz @ Rx @ Ry``.
    """
    angles = np.asarray(angles, dtype=float)
    R = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for i, ax in enumerate(order):
        R = R @ axis_rotmat(ax, angles[..., i])
    return R


def so3_right_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """Right Jacobian: ``exp(r + d) ~ exp(r) exp(Jr d)``; ``(..., 3)`` -> ``(..., 3, 3)``."""
    rotvec = np.asarray(rotvec, dtype=float)
    theta = np.linalg.norm(rotvec, axis=-1)
    _, b, c = _coeffs(theta)
    K = skew(rotvec)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye - b[..., None, None] * K + c[..., None, None] * (K @ K)


def so3_left_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """Left Jacobian ``Jl`` with ``exp(r + d) ~ exp(Jl d) exp(r)``; equals ``Jr(-r)``."""
    return so3_right_jacobian(-np.asarray(rotvec, dtype=float))


# Mocap files are Y up; closecap's world is Z up. This proper rotation (+90 deg about X)
# maps (x, y, z)_Yup -> (x, -z, y)_Zup, so the mocap's up axis becomes +Z.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
