"""Qualisys QTM calibration export (``.qca.txt``, XML).

Layout: ``<calibration><cameras><camera serial=.. model=..>`` with children
``<fov_video left right top bottom>``, ``<transform x y z r11 .. r33>`` and
``<intrinsic focalLengthU/V centerPointU/V radialDistortion1..3
tangentalDistortion1..2>``.

Conversion rules (Pose2Sim's ``calib_qca_fun`` except for the distortion, checked by
triangulating detected people in the 4 views of Pose2Sim's Demo and against a checkerboard
calibration of its cameras, see ``docs/calibration.md``):

- Only cameras whose ``model`` contains ``video`` or ``none`` are kept (not marker-only
  cameras), in natural order of their serial (``cam2`` before ``cam10``); the serial
  is the camera name.
- Image size: ``right - left + 1`` by ``bottom - top + 1`` of ``fov_video``.
- Intrinsics are in sensor sub-pixel units, 64 per pixel: ``fx = focalLengthU / 64``,
  ``fy = focalLengthV / 64``, ``cx = centerPointU / 64 - left``,
  ``cy = centerPointV / 64 - top``.
- Distortion ``k1 k2 p1 p2 [k3]`` = ``radialDistortion1, radialDistortion2,
  tangentalDistortion1, tangentalDistortion2 [, radialDistortion3]``, dimensionless and
  used as written (``k3`` only when non-zero). Pose2Sim divides them by 64 as well; a
  checkerboard calibration of the Demo cameras from their own intrinsic images gives
  k1 = -0.03 .. -0.05 and k2 = 0.01 .. 0.15, the values as written, not 1/64 of them
  (``tests/test_calib_qualisys.py``, ``docs/calibration.md``).
- ``transform`` gives the camera centre ``C = (x, y, z)`` in mm and a matrix
  ``M = [[r11 r12 r13], [r21 r22 r23], [r31 r32 r33]]`` whose rows are the QTM camera
  axes in world coordinates (so ``M`` maps world to the QTM camera frame, which looks
  down its -z axis with +y up). OpenCV's camera looks down +z with +y down, a rotation
  by pi about x: ``R = diag(1, -1, -1) @ M`` and ``t = -R @ C / 1000`` (metres).
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from closecap.calib._util import (
    camera_name,
    check_file,
    finish_rig,
    make_camera,
    number,
    one_line,
    read_text,
    shown,
)
from closecap.cameras import Camera
from closecap.errors import CalibrationError

SUBPIXELS_PER_PIXEL = 64.0
# Pose2Sim divides the distortion coefficients by 64 too; the Demo's checkerboard images
# show that they are dimensionless and meant as written (see the module docstring).
DISTORTION_SCALE = 1.0
_FLIP = np.diag([1.0, -1.0, -1.0])  # rotation by pi about the camera x axis


def is_qualisys(text: str) -> bool:
    head = text[:4096]
    return "<calibration" in head and "<cameras" in text and "<intrinsic" in text


def _natural_key(name: str):
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", name)]


def _float(elem: ET.Element, key: str, path: Path, cam: str) -> float:
    value = elem.get(key)
    if value is None:
        raise CalibrationError(
            f"camera {shown(cam)}: <{elem.tag}> has no '{key}'",
            path=path,
            fix="export the calibration again from QTM",
        )
    return number(value, path, f"camera {shown(cam)}: {key}")


def read_qualisys(path: str | Path, text: str | None = None) -> list[Camera]:
    """Read a Qualisys ``.qca.txt`` calibration into OpenCV cameras (metres).

    text: the file's already read text.
    """
    path = check_file(path)
    try:
        root = ET.fromstring(read_text(path) if text is None else text)
    except ET.ParseError as err:
        raise CalibrationError(
            f"malformed XML ({one_line(err)})", path=path, fix="repair the file"
        ) from err
    elems = root.findall("cameras/camera")
    video = [e for e in elems if any(m in e.get("model", "").lower() for m in ("video", "none"))]
    elems = sorted(video or elems, key=lambda e: _natural_key(e.get("serial", "")))
    cams = []
    for i, elem in enumerate(elems):
        name = camera_name(elem.get("serial") or f"cam{i + 1:02d}", path)
        fov, tr, intr = elem.find("fov_video"), elem.find("transform"), elem.find("intrinsic")
        if fov is None or tr is None or intr is None:
            raise CalibrationError(
                f"camera '{name}' lacks fov_video, transform or intrinsic",
                path=path,
                fix="export the calibration again from QTM",
            )

        def f(e, k, name=name):
            return _float(e, k, path, name)

        left, top = f(fov, "left"), f(fov, "top")
        width = f(fov, "right") - left + 1
        height = f(fov, "bottom") - top + 1
        s = SUBPIXELS_PER_PIXEL
        K = np.array(
            [
                [f(intr, "focalLengthU") / s, 0.0, f(intr, "centerPointU") / s - left],
                [0.0, f(intr, "focalLengthV") / s, f(intr, "centerPointV") / s - top],
                [0.0, 0.0, 1.0],
            ]
        )
        k3 = f(intr, "radialDistortion3") if "radialDistortion3" in intr.attrib else 0.0
        dist = DISTORTION_SCALE * np.array(
            [
                f(intr, "radialDistortion1"),
                f(intr, "radialDistortion2"),
                f(intr, "tangentalDistortion1"),
                f(intr, "tangentalDistortion2"),
            ]
            + ([k3] if k3 else [])
        )
        M = np.array([[f(tr, f"r{r}{c}") for c in (1, 2, 3)] for r in (1, 2, 3)])
        center = np.array([f(tr, "x"), f(tr, "y"), f(tr, "z")]) / 1000.0
        R = _FLIP @ M
        with np.errstate(over="ignore", invalid="ignore"):
            t = -R @ center
        cams.append(make_camera(path, name, K, dist, R, t, width, height))
    if not cams:
        raise CalibrationError(
            "no <camera> entries", path=path, fix="export the calibration again from QTM"
        )
    return finish_rig(cams, path)
