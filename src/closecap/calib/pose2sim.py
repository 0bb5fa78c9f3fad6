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

import sys
from pathlib import Path

import cv2
import numpy as np

from closecap.calib._util import as_array, check_file, make_camera, read_text
from closecap.cameras import Camera
from closecap.errors import CalibrationError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib


def parse_toml(path: Path) -> dict:
    try:
        return tomllib.loads(read_text(path))
    except tomllib.TOMLDecodeError as err:
        raise CalibrationError(f"malformed TOML ({err})", path=path, fix="repair the file") from err


def is_pose2sim(doc: dict) -> bool:
    return any(isinstance(v, dict) and "matrix" in v for v in doc.values())


def read_pose2sim(path: str | Path) -> list[Camera]:
    """Read a Pose2Sim / AniPose ``Calib.toml``."""
    path = check_file(path)
    doc = parse_toml(path)
    cams = []
    for key, table in doc.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        name = str(table.get("name", key))
        for field in ("matrix", "size", "rotation", "translation"):
            if field not in table:
                raise CalibrationError(
                    f"camera '{name}' has no '{field}'", path=path, fix=f"add {field} to [{key}]"
                )
        K = as_array(table["matrix"], path, f"[{key}] matrix", (3, 3))
        size = as_array(table["size"], path, f"[{key}] size", (2,))
        rvec = as_array(table["rotation"], path, f"[{key}] rotation", (3,))
        t = as_array(table["translation"], path, f"[{key}] translation", (3,))
        dist = as_array(table.get("distortions", []), path, f"[{key}] distortions").reshape(-1)
        model = "fisheye" if table.get("fisheye", False) else "pinhole"
        if not np.all(np.isfinite(rvec)):
            raise CalibrationError(
                f"camera '{name}': rotation contains NaN", path=path, fix="recalibrate or fix it"
            )
        R = cv2.Rodrigues(rvec.reshape(3, 1))[0]
        w, h = (int(round(v)) for v in size)
        cams.append(make_camera(path, name, K, dist, R, t, w, h, model))
    if not cams:
        raise CalibrationError(
            "no camera tables",
            path=path,
            fix="add [cam] tables with matrix, size, rotation, translation",
        )
    return cams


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
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for cam in cams:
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
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
