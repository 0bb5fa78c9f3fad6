"""Rotation conversions used by the exporters (axis-angle in radians)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def rotvec_to_quat_xyzw(rotvecs: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 4) unit quaternions x, y, z, w (glTF order)."""
    rotvecs = np.asarray(rotvecs, dtype=float)
    q = Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_quat()
    return q.reshape(rotvecs.shape[:-1] + (4,))


def make_quat_continuous(quats: np.ndarray) -> np.ndarray:
    """Flip signs along axis 0 (time) so consecutive quaternions are in one hemisphere.

    quats: (T, ..., 4). Interpolators (glTF LINEAR = slerp) then take the short way.
    """
    q = np.array(quats, dtype=float, copy=True)
    for i in range(1, q.shape[0]):
        dot = np.sum(q[i] * q[i - 1], axis=-1, keepdims=True)
        q[i] = np.where(dot < 0, -q[i], q[i])
    return q


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking unit vector ``a`` onto unit vector ``b`` (shortest arc)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: rotate pi about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0, 1.0, 0])
        return Rotation.from_rotvec(np.pi * axis / np.linalg.norm(axis)).as_matrix()
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)
