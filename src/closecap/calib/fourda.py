"""4D-Association (Zhang et al. CVPR 2020) ``calibration.json``.

Layout: ``{"<name>": {"K": 3x3 or 9 values, "RT": 3x4 or 12 values, "imgSize": [w, h]},
..}`` with optional distortion under ``"distCoeff"`` (OpenCV order).
``RT = [R | t]`` is OpenCV world-to-camera, already in metres.
"""

from __future__ import annotations

from pathlib import Path

from closecap.calib._util import (
    as_array,
    camera_name,
    check_file,
    finish_rig,
    load_json,
    make_camera,
    shown,
)
from closecap.cameras import Camera
from closecap.errors import CalibrationError


def is_fourda(doc) -> bool:
    return (
        isinstance(doc, dict)
        and len(doc) > 0
        and all(isinstance(v, dict) and {"K", "RT"} <= set(v) for v in doc.values())
    )


def read_fourda(path: str | Path, doc: dict | None = None) -> list[Camera]:
    path = check_file(path)
    if doc is None:
        doc = load_json(path)
    if not is_fourda(doc):
        raise CalibrationError(
            "not a 4D-Association calibration",
            path=path,
            fix="give a JSON with K, RT, imgSize per camera",
        )
    cams = []
    for key, e in doc.items():
        name = camera_name(key, path)
        what = f"camera {shown(name)}"
        K = as_array(e["K"], path, f"{what} K", (3, 3))
        RT = as_array(e["RT"], path, f"{what} RT", (3, 4))
        if "imgSize" not in e:
            raise CalibrationError(
                f"{what} has no imgSize", path=path, fix="add imgSize: [width, height]"
            )
        size = as_array(e["imgSize"], path, f"{what} imgSize", (2,))
        dist = as_array(e.get("distCoeff", e.get("distCoef", [])), path, f"{what} dist")
        cams.append(
            make_camera(path, name, K, dist.reshape(-1), RT[:, :3], RT[:, 3], size[0], size[1])
        )
    return finish_rig(cams, path)
