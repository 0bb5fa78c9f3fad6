"""EasyMocap / OpenCV FileStorage calibration: ``intri.yml`` + ``extri.yml``.

Layout (one entry per camera name listed in ``names``)::

    intri.yml: names: [..]; K_<name>: 3x3; dist_<name>: 1x5 (k1 k2 p1 p2 k3, 1x4 or
               1x8 also read); optional H_<name>, W_<name> (image size, pixels)
    extri.yml: names: [..]; R_<name>: 3x1 Rodrigues vector; Rot_<name>: 3x3 rotation;
               T_<name>: 3x1 translation, metres

Both are world-to-camera (OpenCV, ``x_cam = R X + t``), so no conversion is needed.
``Rot_`` is preferred over ``R_`` when both are present. Files are parsed and written by
:mod:`closecap.calib.opencv_yaml` (not ``cv2.FileStorage``, whose parser overruns its
buffer on a matrix whose ``data`` does not match ``rows`` x ``cols``); the written files
read back in ``cv2.FileStorage`` (and so EasyMocap), also for names OpenCV's writer refuses
(``cam.01``, non-ASCII). Both files are built in memory and then written atomically, so a
failure never leaves a truncated file. EasyMocap itself does not always store the image
size: then it is estimated as twice the principal point (a warning says so) unless
``image_size`` is given.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from closecap.calib import opencv_yaml
from closecap.calib._util import (
    camera_name,
    check_file,
    finish_rig,
    make_camera,
    read_text,
    shown,
    size_from_principal_point,
)
from closecap.cameras import Camera
from closecap.errors import CalibrationError
from closecap.io.atomic import atomic_write_text

INTRI, EXTRI = "intri.yml", "extri.yml"


def easymocap_paths(path: str | Path) -> tuple[Path, Path]:
    """(intri.yml, extri.yml) from a folder or either file of the pair."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    return folder / INTRI, folder / EXTRI


def _load(path: Path, text: str | None = None) -> dict:
    check_file(path)
    return opencv_yaml.load(read_text(path) if text is None else text, path)


def _names(doc: dict, path: Path) -> list[str]:
    node = doc.get("names")
    if not isinstance(node, list):
        raise CalibrationError(
            "no 'names' list", path=path, fix="list the camera names under 'names:'"
        )
    out = []
    for item in node:
        if isinstance(item, float) and item.is_integer() and abs(item) < 1e15:
            item = str(int(item))  # an unquoted number, as cv2.FileStorage reads it
        out.append(camera_name(item, path))
    return out


def _mat(doc: dict, key: str, path: Path, required: bool = True, size: int | None = None):
    """The entry ``key`` as a flat float array (a matrix, a number or a list of numbers);
    size: the number of values it must hold."""
    node = doc.get(key)
    if node is None:
        if required:
            raise CalibrationError(
                f"missing entry {shown(key)}",
                path=path,
                fix=f"add {key} or remove the camera from 'names'",
            )
        return None
    if isinstance(node, float):
        node = [node]
    if isinstance(node, list) and all(isinstance(v, float) for v in node):
        node = np.array(node, dtype=np.float64)
    if not isinstance(node, np.ndarray):
        raise CalibrationError(f"entry {shown(key)} is not a matrix", path=path, fix="repair it")
    flat = node.reshape(-1)
    if size is not None and flat.size != size:
        raise CalibrationError(
            f"entry {shown(key)} holds {flat.size} values, expected {size}",
            path=path,
            fix="repair it",
        )
    return flat


def read_easymocap(
    path: str | Path, image_size: tuple[int, int] | None = None, text: str | None = None
) -> list[Camera]:
    """Read ``intri.yml`` + ``extri.yml`` (path: their folder or either file).

    text: the already read text of ``intri.yml`` (saves reading it twice).
    """
    intri_path, extri_path = easymocap_paths(path)
    intri, extri = _load(intri_path, text), _load(extri_path)
    names = _names(intri, intri_path)
    extri_names = set(_names(extri, extri_path))
    cams = []
    for name in names:
        if name not in extri_names:
            raise CalibrationError(
                f"camera {shown(name)} is in {INTRI} but not in {EXTRI}",
                path=extri_path,
                fix="calibrate its extrinsics or remove it from intri.yml",
            )
        K = _mat(intri, f"K_{name}", intri_path, size=9).reshape(3, 3)
        dist = _mat(intri, f"dist_{name}", intri_path, required=False)
        dist = np.zeros(5) if dist is None else dist
        if dist.size == 5 and not dist.any():
            dist = np.zeros(0)
        Rot = _mat(extri, f"Rot_{name}", extri_path, required=False, size=9)
        if Rot is None:
            rvec = _mat(extri, f"R_{name}", extri_path, size=3)
            if not np.all(np.isfinite(rvec)):
                raise CalibrationError(
                    f"camera {shown(name)}: R_{name} contains NaN or infinite values",
                    path=extri_path,
                    fix="recalibrate or fix it",
                )
            Rot = cv2.Rodrigues(rvec.reshape(3, 1))[0]
        Rot = Rot.reshape(3, 3)
        T = _mat(extri, f"T_{name}", extri_path, size=3)
        H = _mat(intri, f"H_{name}", intri_path, required=False, size=1)
        W = _mat(intri, f"W_{name}", intri_path, required=False, size=1)
        if image_size is not None:
            w, h = image_size
        elif H is not None and W is not None:
            w, h = W[0], H[0]
        else:
            w, h = size_from_principal_point(intri_path, name, K, warn=not cams)
        cams.append(make_camera(intri_path, name, K, dist, Rot, T, w, h))
    return finish_rig(cams, intri_path)


def write_easymocap(cams: list[Camera], path: str | Path) -> tuple[Path, Path]:
    """Write ``intri.yml`` and ``extri.yml`` into a folder (or next to the named file).

    Distortion is written as 1x5 (k1 k2 p1 p2 k3) when the camera has 0, 4 or 5
    coefficients, 1x8 otherwise; fisheye cameras cannot be written (EasyMocap has no
    fisheye flag). Both texts are built first and each file is replaced atomically, so
    an error leaves the old files (or none), never a truncated one. Returns the two paths.
    """
    path = Path(path)
    if path.suffix in (".yml", ".yaml"):
        path = path.parent
    for cam in cams:
        camera_name(cam.name, path)
        if cam.model != "pinhole":
            raise CalibrationError(
                f"camera {shown(cam.name)} is {cam.model}; EasyMocap files hold pinhole "
                "cameras only",
                path=path,
                fix="write a Pose2Sim .toml instead",
            )
    names = [cam.name for cam in cams]
    intri: list[tuple[str, object]] = [("names", names)]
    extri: list[tuple[str, object]] = [("names", names)]
    for cam in cams:
        dist = np.zeros(8 if cam.dist.size == 8 else 5)
        dist[: cam.dist.size] = cam.dist
        intri += [
            (f"K_{cam.name}", np.array(cam.K)),
            (f"dist_{cam.name}", dist.reshape(1, -1)),
            (f"H_{cam.name}", int(cam.height)),
            (f"W_{cam.name}", int(cam.width)),
        ]
        extri += [
            (f"R_{cam.name}", cv2.Rodrigues(np.array(cam.R))[0]),
            (f"Rot_{cam.name}", np.array(cam.R)),
            (f"T_{cam.name}", np.array(cam.t).reshape(3, 1)),
        ]
    intri_text, extri_text = opencv_yaml.dump(intri), opencv_yaml.dump(extri)
    intri_path, extri_path = path / INTRI, path / EXTRI
    atomic_write_text(intri_path, intri_text)
    atomic_write_text(extri_path, extri_text)
    return intri_path, extri_path
