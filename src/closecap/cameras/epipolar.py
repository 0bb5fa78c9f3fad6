"""Epipolar geometry of a camera pair: fundamental matrix and point-to-line distance."""

from __future__ import annotations

import numpy as np

from closecap.cameras.camera import Camera


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def fundamental_matrix(cam_a: Camera, cam_b: Camera) -> np.ndarray:
    """(3, 3) fundamental matrix for ideal (undistorted) pixels: ``x_b^T F x_a = 0``.

    Normalised to unit Frobenius norm.
    """
    R_ab = cam_b.R @ cam_a.R.T
    t_ab = cam_b.t - R_ab @ cam_a.t
    E = _skew(t_ab) @ R_ab
    F = cam_b.K_inv.T @ E @ cam_a.K_inv
    return F / np.linalg.norm(F)


def symmetric_distance(
    F: np.ndarray, xa: np.ndarray, xb: np.ndarray, scale_a: float = 1.0, scale_b: float = 1.0
) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance (...,) for ``x_b^T F x_a = 0``.

    xa (..., 2) in view a, xb (..., 2) in view b, both ideal (undistorted) pixels. The
    mean of the distance of xa to the line ``F^T xb`` times ``scale_a`` and of xb to the
    line ``F xa`` times ``scale_b`` (pixels for scales 1; ``1 / focal`` gives normalized
    units).
    """
    xa = np.asarray(xa, dtype=np.float64)
    xb = np.asarray(xb, dtype=np.float64)
    ha = np.concatenate([xa, np.ones(xa.shape[:-1] + (1,))], axis=-1)
    hb = np.concatenate([xb, np.ones(xb.shape[:-1] + (1,))], axis=-1)
    la = ha @ F.T  # lines in b
    lb = hb @ F  # lines in a
    num = np.abs(np.sum(hb * la, axis=-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        db = num / np.hypot(la[..., 0], la[..., 1])
        da = num / np.hypot(lb[..., 0], lb[..., 1])
    return 0.5 * (scale_a * da + scale_b * db)
