"""EasyMocap / OpenCV FileStorage calibration: ``intri.yml`` + ``extri.yml``.

Layout (one entry per camera name listed in ``names``)::

    intri.yml: names: [..]; K_<name>: 3x3; dist_<name>: 1x5 (k1 k2 p1 p2 k3, 1x4 or
               1x8 also read); optional H_<name>, W_<name> (image size, pixels)
    extri.yml: names: [..]; R_<name>: 3x1 Rodrigues vector; Rot_<name>: 3x3 rotation;
               T_<name>: 3x1 translation, metres

Both are world-to-camera (OpenCV, ``x_cam = R X + t``), so no conversion is needed.
``Rot_`` is preferred over ``R_`` when both are present. Files are read and written with
``cv2.FileStorage``. EasyMocap itself does not always store the image size: then it is
estimated as twice the principal point (a warning says so) unless ``image_size`` is given.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from closecap.calib._util import check_file, make_camera, size_from_principal_point
from closecap.cameras import Camera
from closecap.errors import CalibrationError, InputError

INTRI, EXTRI = "intri.yml", "extri.yml"


def easymocap_paths(path: str | Path) -> tuple[Path, Path]:
    """(intri.yml, extri.yml) from a folder or either file of the pair."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    return folder / INTRI, folder / EXTRI


def _open(path: Path) -> cv2.FileStorage:
    check_file(path)
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as err:  # cv2 raises SystemError on bad YAML
        raise CalibrationError(
            "not a readable OpenCV FileStorage YAML file", path=path, fix="repair the file"
        ) from err
    if not fs.isOpened():
        raise InputError("cannot open the file", path=path, fix="check it exists and is YAML")
    return fs


def _names(fs: cv2.FileStorage, path: Path) -> list[str]:
    node = fs.getNode("names")
    if node.empty() or not node.isSeq():
        raise CalibrationError(
            "no 'names' list", path=path, fix="list the camera names under 'names:'"
        )
    out = []
    for i in range(node.size()):
        item = node.at(i)
        out.append(item.string() if item.isString() else str(int(item.real())))
    return out


def _mat(fs: cv2.FileStorage, key: str, path: Path, required: bool = True):
    node = fs.getNode(key)
    if node.empty():
        if required:
            raise CalibrationError(
                f"missing entry '{key}'",
                path=path,
                fix=f"add {key} or remove the camera from 'names'",
            )
        return None
    if node.isReal() or node.isInt():
        return np.array([node.real()])
    mat = node.mat()
    if mat is None:
        raise CalibrationError(f"entry '{key}' is not a matrix", path=path, fix="repair it")
    return np.asarray(mat, dtype=np.float64)


def read_easymocap(path: str | Path, image_size: tuple[int, int] | None = None) -> list[Camera]:
    """Read ``intri.yml`` + ``extri.yml`` (path: their folder or either file)."""
    intri_path, extri_path = easymocap_paths(path)
    intri, extri = _open(intri_path), _open(extri_path)
    try:
        names = _names(intri, intri_path)
        extri_names = set(_names(extri, extri_path))
        cams = []
        for name in names:
            if name not in extri_names:
                raise CalibrationError(
                    f"camera '{name}' is in {INTRI} but not in {EXTRI}",
                    path=extri_path,
                    fix="calibrate its extrinsics or remove it from intri.yml",
                )
            K = _mat(intri, f"K_{name}", intri_path)
            dist = _mat(intri, f"dist_{name}", intri_path, required=False)
            dist = np.zeros(5) if dist is None else dist.reshape(-1)
            if dist.size == 5 and not dist.any():
                dist = np.zeros(0)
            Rot = _mat(extri, f"Rot_{name}", extri_path, required=False)
            if Rot is None:
                rvec = _mat(extri, f"R_{name}", extri_path).reshape(3, 1)
                Rot = cv2.Rodrigues(rvec)[0]
            T = _mat(extri, f"T_{name}", extri_path).reshape(-1)
            H = _mat(intri, f"H_{name}", intri_path, required=False)
            W = _mat(intri, f"W_{name}", intri_path, required=False)
            if image_size is not None:
                w, h = image_size
            elif H is not None and W is not None:
                w, h = int(W[0]), int(H[0])
            else:
                K3 = np.asarray(K).reshape(3, 3)
                w, h = size_from_principal_point(intri_path, name, K3, warn=not cams)
            cams.append(make_camera(intri_path, name, K, dist, Rot, T, w, h))
        return cams
    finally:
        intri.release()
        extri.release()


def write_easymocap(cams: list[Camera], path: str | Path) -> tuple[Path, Path]:
    """Write ``intri.yml`` and ``extri.yml`` into a folder (or next to the named file).

    Distortion is written as 1x5 (k1 k2 p1 p2 k3) when the camera has 0, 4 or 5
    coefficients, 1x8 otherwise; fisheye cameras cannot be written (EasyMocap has no
    fisheye flag). Returns the two paths.
    """
    path = Path(path)
    if path.suffix in (".yml", ".yaml"):
        path = path.parent
    for cam in cams:
        if cam.model != "pinhole":
            raise CalibrationError(
                f"camera '{cam.name}' is {cam.model}; EasyMocap files hold pinhole cameras only",
                path=path,
                fix="write a Pose2Sim .toml instead",
            )
    path.mkdir(parents=True, exist_ok=True)
    intri_path, extri_path = path / INTRI, path / EXTRI
    intri = cv2.FileStorage(str(intri_path), cv2.FILE_STORAGE_WRITE)
    extri = cv2.FileStorage(str(extri_path), cv2.FILE_STORAGE_WRITE)
    try:
        for fs in (intri, extri):
            fs.startWriteStruct("names", cv2.FileNode_SEQ)
            for cam in cams:
                fs.write("", cam.name)
            fs.endWriteStruct()
        for cam in cams:
            dist = np.zeros(8 if cam.dist.size == 8 else 5)
            dist[: cam.dist.size] = cam.dist
            intri.write(f"K_{cam.name}", np.array(cam.K))
            intri.write(f"dist_{cam.name}", dist.reshape(1, -1))
            intri.write(f"H_{cam.name}", int(cam.height))
            intri.write(f"W_{cam.name}", int(cam.width))
            extri.write(f"R_{cam.name}", cv2.Rodrigues(np.array(cam.R))[0])
            extri.write(f"Rot_{cam.name}", np.array(cam.R))
            extri.write(f"T_{cam.name}", np.array(cam.t).reshape(3, 1))
    finally:
        intri.release()
        extri.release()
    return intri_path, extri_path
