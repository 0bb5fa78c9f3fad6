"""CMU Panoptic Studio ``calibration_<sequence>.json``.

Layout: ``{"calibDataSource": .., "cameras": [{"name": "00_03", "type": "hd" | "vga" |
"kinect-color" | .., "resolution": [w, h], "panel": p, "node": n, "K": 3x3,
"distCoef": [k1, k2, p1, p2, k3], "R": 3x3, "t": 3x1}, ..]}``. Some files store the
VGA matrices as strings holding JSON lists; both are read.

Rules: ``R``, ``t`` are OpenCV world-to-camera with ``t`` in centimetres, so
``t_m = t / 100``; the world frame is Panoptic's (y points down, towards the floor) in
metres. ``K`` and ``distCoef`` are OpenCV's. Cameras are chosen by name or type;
the default is every HD camera (type ``hd``, panel 0: ``00_00`` .. ``00_30``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from closecap.calib._util import (
    as_array,
    camera_name,
    check_file,
    finish_rig,
    load_json,
    make_camera,
    one_line,
    select_cameras,
    shown,
)
from closecap.cameras import Camera
from closecap.errors import CalibrationError

CM_PER_M = 100.0


def is_panoptic(doc) -> bool:
    return (
        isinstance(doc, dict)
        and isinstance(doc.get("cameras"), list)
        and any(isinstance(c, dict) and "distCoef" in c for c in doc["cameras"])
    )


def read_panoptic(
    path: str | Path, cameras: str | Sequence[str] | None = "hd", doc: dict | None = None
) -> list[Camera]:
    """Read a Panoptic calibration.

    cameras: a camera type (``"hd"``, ``"vga"``, ``"kinect-color"``), ``"all"`` (or None)
    for every camera, or a list of names (``["00_03", "00_06"]``, kept in that order).
    """
    path = check_file(path)
    if doc is None:
        doc = load_json(path)
    if not is_panoptic(doc):
        raise CalibrationError(
            "not a CMU Panoptic calibration (no 'cameras' list)",
            path=path,
            fix="give a calibration_<sequence>.json",
        )
    entries = doc["cameras"]
    if not all(isinstance(e, dict) for e in entries):
        raise CalibrationError(
            "an entry of 'cameras' is not an object", path=path, fix="repair the file"
        )
    types = {str(e.get("type", "")) for e in entries}
    if cameras == "all":
        names = None
    elif isinstance(cameras, str) and cameras in types:
        entries = [e for e in entries if e.get("type") == cameras]
        names = None
    elif isinstance(cameras, str):
        names = [cameras]
    else:
        names = None if cameras is None else list(cameras)
    if names is not None:
        by_name = {str(e.get("name")): e for e in entries}
        missing = [n for n in names if n not in by_name]
        if missing:
            hd = sorted(one_line(n, 20) for n, e in by_name.items() if e.get("type") == "hd")
            raise CalibrationError(
                f"no camera named {', '.join(shown(m) for m in missing)} in this calibration",
                path=path,
                fix=f"use names such as {', '.join(hd[:6])} or a type "
                f"({', '.join(one_line(t, 20) for t in sorted(types)[:8])}, all)",
            )
        entries = [by_name[n] for n in names]
    cams = []
    for e in entries:
        name = camera_name(e.get("name"), path)
        what = f"camera {shown(name)}"
        try:
            res = as_array(e["resolution"], path, f"{what} resolution", (2,))
            K = as_array(e["K"], path, f"{what} K", (3, 3))
            dist = as_array(e.get("distCoef", []), path, f"{what} distCoef")
            R = as_array(e["R"], path, f"{what} R", (3, 3))
            t = as_array(e["t"], path, f"{what} t", (3,)) / CM_PER_M
        except KeyError as err:
            raise CalibrationError(
                f"{what} has no {shown(err.args[0])}", path=path, fix="repair the file"
            ) from err
        cams.append(make_camera(path, name, K, dist.reshape(-1), R, t, res[0], res[1]))
    cams = select_cameras(cams, names, path)
    if not cams:
        raise CalibrationError(
            f"no cameras of type {shown(cameras)}",
            path=path,
            fix=f"choose one of the types {', '.join(shown(t) for t in sorted(types))} "
            "or camera names",
        )
    return finish_rig(cams, path)
