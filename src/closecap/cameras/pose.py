"""Virtual camera placement: a pose looking at a point, a focal length from a field of view."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def look_at(
    center: np.ndarray | Sequence[float],
    target: np.ndarray | Sequence[float],
    up: np.ndarray | Sequence[float] = (0.0, 0.0, 1.0),
) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R (3, 3), t (3,)) of a camera at ``center`` looking at ``target``
    (world metres).

    The image x axis points right and y down, with the world ``up`` appearing up.
    """
    c = np.asarray(center, dtype=float)
    f = np.asarray(target, dtype=float) - c
    f /= np.linalg.norm(f)
    x = np.cross(f, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:  # looking straight up/down: any right vector
        x = np.cross(f, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    R = np.stack([x, y, f])
    return R, -R @ c


def focal_from_fov(width: int, fov_deg: float) -> float:
    """Focal length in pixels for a horizontal field of view in degrees."""
    return 0.5 * width / np.tan(np.radians(fov_deg) / 2)
