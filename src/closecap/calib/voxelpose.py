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
    camera_name,
    check_file,
    finish_rig,
    load_json,
    make_camera,
    number,
    shown,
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
    for key, e in doc.items():
        name = camera_name(key, path)
        what = f"camera {shown(name)}"
        R = as_array(e["R"], path, f"{what} R", (3, 3))
        T = as_array(e["T"], path, f"{what} T", (3,)) / MM_PER_M
        fx = number(e["fx"], path, f"{what} fx")
        fy = number(e.get("fy", e["fx"]), path, f"{what} fy")
        if "cy" not in e:
            raise CalibrationError(f"{what} has no cy", path=path, fix="add cy")
        cx, cy = number(e["cx"], path, f"{what} cx"), number(e["cy"], path, f"{what} cy")
        k = as_array(e.get("k", [0, 0, 0]), path, f"{what} k").reshape(-1)
        p = as_array(e.get("p", [0, 0]), path, f"{what} p").reshape(-1)
        k = np.concatenate([k, np.zeros(3)])[:3]
        p = np.concatenate([p, np.zeros(2)])[:2]
        dist = np.array([k[0], k[1], p[0], p[1], k[2]])
        if not dist.any():
            dist = np.zeros(0)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        if not np.all(np.isfinite(R)) or not np.all(np.isfinite(T)):
            raise CalibrationError(
                f"{what}: R or T contains NaN or infinite values",
                path=path,
                fix="recalibrate or fix it",
            )
        if image_size is None:
            w, h = size_from_principal_point(path, name, K, warn=not cams)
        else:
            w, h = image_size
        with np.errstate(over="ignore", invalid="ignore"):
            t = -R @ T
        cams.append(make_camera(path, name, K, dist, R, t, w, h))
    return finish_rig(cams, path)
