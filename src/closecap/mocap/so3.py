"""Rotation helpers for the mocap readers and the retargeting (pure NumPy).

All functions take any leading batch shape ``(...)``. Rotation matrices act on
column vectors (``x' = R @ x``). Axis-angle vectors (``rotvec``) have the
angle in radians as their norm.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Rodrigues' formula, its inverse, the cross-product matrix and the left Jacobian are
# those of the body model (one implementation, exact near zero and pi).
from closecap.body.rotation import (
    rotmat_to_rotvec,
    rotvec_to_rotmat,
    skew,
    so3_left_jacobian,
)

__all__ = [
    "rotmat_to_rotvec",
    "rotvec_to_rotmat",
    "skew",
    "so3_left_jacobian",
    "so3_right_jacobian",
    "quat_to_rotmat",
    "axis_rotmat",
    "euler_to_rotmat",
    "Y_UP_TO_Z_UP",
]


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
    """Right Jacobian: ``exp(r + d) ~ exp(r) exp(Jr d)``; equals ``Jl(-r)``.
    ``(..., 3)`` -> ``(..., 3, 3)``."""
    return so3_left_jacobian(-np.asarray(rotvec, dtype=float))


# Mocap files are Y up; closecap's world is Z up. This proper rotation (+90 deg about X)
# maps (x, y, z)_Yup -> (x, -z, y)_Zup, so the mocap's up axis becomes +Z.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
