"""Pose2Sim / AniPose ``Calib.toml``.

Layout: one table per camera plus an optional ``[metadata]`` table::

    [cam_01]
    name = "cam01"
    size = [ 1088.0, 1920.0]                 # width, height in pixels
    matrix = [ [ fx, 0.0, cx], [ 0.0, fy, cy], [ 0.0, 0.0, 1.0]]
    distortions = [ k1, k2, p1, p2]          # fisheye: k1 k2 k3 k4
    rotation = [ rx, ry, rz]                 # Rodrigues vector, world -> camera
    translation = [ tx, ty, tz]              # metres, world -> camera
    fisheye = false

The extrinsics are already OpenCV world-to-camera (``x_cam = R X + t``), in metres.
Read with ``tomllib`` (``tomli`` before Python 3.11); written by hand in the layout
Pose2Sim writes, with every float at full (``repr``) precision.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from closecap.calib._util import (
    as_array,
    camera_name,
    check_file,
    finish_rig,
    make_camera,
    one_line,
    read_text,
    shown,
)
from closecap.cameras import Camera
from closecap.errors import CalibrationError
from closecap.io.atomic import atomic_write_text
from closecap.io.tomlfile import parse_toml as toml_text


def parse_toml(path: Path, text: str | None = None) -> dict:
    """Parse a TOML calibration file (or its already read ``text``) as a CalibrationError
    when malformed (:func:`closecap.io.tomlfile.parse_toml`)."""
    return toml_text(read_text(path) if text is None else text, path, error=CalibrationError)


def is_pose2sim(doc: dict) -> bool:
    return any(isinstance(v, dict) and "matrix" in v for v in doc.values())


def read_pose2sim(path: str | Path, doc: dict | None = None) -> list[Camera]:
    """Read a Pose2Sim / AniPose ``Calib.toml`` (doc: the file already parsed)."""
    path = check_file(path)
    if doc is None:
        doc = parse_toml(path)
    cams = []
    for key, table in doc.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        name = camera_name(table.get("name", key), path)
        where = f"[{one_line(key, 60)}]"
        for field in ("matrix", "size", "rotation", "translation"):
            if field not in table:
                raise CalibrationError(
                    f"camera {shown(name)} has no '{field}'",
                    path=path,
                    fix=f"add {field} to {where}",
                )
        K = as_array(table["matrix"], path, f"{where} matrix", (3, 3))
        size = as_array(table["size"], path, f"{where} size", (2,))
        rvec = as_array(table["rotation"], path, f"{where} rotation", (3,))
        t = as_array(table["translation"], path, f"{where} translation", (3,))
        dist = as_array(table.get("distortions", []), path, f"{where} distortions").reshape(-1)
        fisheye = table.get("fisheye", False)
        if not isinstance(fisheye, (bool, int)) or fisheye not in (0, 1):
            raise CalibrationError(
                f"{where} fisheye is not true or false", path=path, fix="write true or false"
            )
        model = "fisheye" if fisheye else "pinhole"
        if not np.all(np.isfinite(rvec)):
            raise CalibrationError(
                f"camera {shown(name)}: rotation contains NaN or infinite values",
                path=path,
                fix="recalibrate or fix it",
            )
        R = cv2.Rodrigues(rvec.reshape(3, 1))[0]
        cams.append(make_camera(path, name, K, dist, R, t, size[0], size[1], model))
    if not cams:
        raise CalibrationError(
            "no camera tables",
            path=path,
            fix="add [cam] tables with matrix, size, rotation, translation",
        )
    return finish_rig(cams, path)


def _floats(values) -> str:
    return "[ " + ", ".join(repr(float(v)) for v in np.asarray(values).reshape(-1)) + "]"


def _toml_key(name: str) -> str:
    bare = name.replace("_", "").replace("-", "").isalnum() and name.isascii()
    return name if bare else '"' + name.replace("\\", "\\\\").replace('"', '\\"') + '"'


def write_pose2sim(cams: list[Camera], path: str | Path) -> Path:
    """Write cameras as a Pose2Sim ``.toml`` (all distortion coefficients kept)."""
    path = Path(path)
    if path.suffix != ".toml":
        path = path / "Calib.toml"
    lines = []
    for cam in cams:
        camera_name(cam.name, path)
        rvec = cv2.Rodrigues(np.array(cam.R))[0].reshape(-1)
        K = cam.K
        name = cam.name.replace("\\", "\\\\").replace('"', '\\"')
        lines += [
            f"[{_toml_key(cam.name)}]",
            f'name = "{name}"',
            f"size = {_floats([cam.width, cam.height])}",
            "matrix = [ " + ", ".join(_floats(row) for row in K) + "]",
            f"distortions = {_floats(cam.dist if cam.dist.size else np.zeros(4))}",
            f"rotation = {_floats(rvec)}",
            f"translation = {_floats(cam.t)}",
            f"fisheye = {'true' if cam.model == 'fisheye' else 'false'}",
            "",
        ]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", ""]
    atomic_write_text(path, "\n".join(lines))
    return path
