"""Shelf / Campus calibration in VoxelPose's JSON layout (also used by mmpose).

Layout: ``{"0": {"R": 3x3, "T": 3x1, "fx", "fy", "cx", "cy", "k": 3x1, "p": 2x1}, ..}``.

Rules (VoxelPose's ``project_point_radial``): ``x_cam = R (X - T)``, so ``R`` is
world-to-camera and ``T`` is the camera centre, in millimetres:
``t = -R T / 1000``. Distortion: radial ``k = (k1, k2, k3)`` on ``r^2, r^4, r^6``
and tangential ``p = (p1, p2)`` with ``x_d = x (radial + 2 (p1 y + p2 x)) + p2 r^2``,
which is OpenCV's model with coefficients ``(k1, k2, p1, p2, k3)``. The image size
is not stored (Shelf is 1032x776, Campus 360x288): pass ``image_size`` or it is
estimated from the principal point. Cameras are named by their keys ("0", "1", ..).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from closecap.calib._util import (
    as_array,
    check_file,
    load_json,
    make_camera,
    size_from_principal_point,
)
from closecap.cameras import Camera
from closecap.errors import CalibrationError

MM_PER_M = 1000.0


def is_voxelpose(doc) -> bool:
    return (
        isinstance(doc, dict)
        and len(doc) > 0
        and all(isinstance(v, dict) and {"R", "T", "fx", "cx"} <= set(v) for v in doc.values())
    )


def read_voxelpose(
    path: str | Path, image_size: tuple[int, int] | None = None, doc: dict | None = None
) -> list[Camera]:
    path = check_file(path)
    if doc is None:
        doc = load_json(path)
    if not is_voxelpose(doc):
        raise CalibrationError(
            "not a VoxelPose calibration",
            path=path,
            fix="give a JSON with R, T, fx, fy, cx, cy per camera",
        )
    cams = []
    for name, e in doc.items():
        try:
            R = as_array(e["R"], path, f"camera '{name}' R", (3, 3))
            T = as_array(e["T"], path, f"camera '{name}' T", (3,)) / MM_PER_M
            fx, fy = float(e["fx"]), float(e.get("fy", e["fx"]))
            cx, cy = float(e["cx"]), float(e["cy"])
        except (KeyError, TypeError, ValueError) as err:
            raise CalibrationError(
                f"camera '{name}': bad or missing intrinsics ({err})",
                path=path,
                fix="repair the file",
            ) from err
        k = as_array(e.get("k", [0, 0, 0]), path, f"camera '{name}' k").reshape(-1)
        p = as_array(e.get("p", [0, 0]), path, f"camera '{name}' p").reshape(-1)
        k = np.concatenate([k, np.zeros(3)])[:3]
        p = np.concatenate([p, np.zeros(2)])[:2]
        dist = np.array([k[0], k[1], p[0], p[1], k[2]])
        if not dist.any():
            dist = np.zeros(0)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        if image_size is None:
            w, h = size_from_principal_point(path, name, K, warn=not cams)
        else:
            w, h = image_size
        if not np.all(np.isfinite(R)):
            raise CalibrationError(
                f"camera '{name}': R contains NaN", path=path, fix="recalibrate or fix it"
            )
        cams.append(make_camera(path, str(name), K, dist, R, -R @ T, w, h))
    return cams
