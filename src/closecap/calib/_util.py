"""Helpers shared by the calibration readers: file checks, number parsing, and
building :class:`~closecap.cameras.Camera` objects with errors that name the file.

Every reader goes through the same checks here, so hostile input gets the same answer in
every format: files over MAX_FILE_BYTES are refused before parsing; JSON and numbers that
overflow or nest too deep are one-line errors; camera names must be safe as one file name
(:func:`closecap.io.naming.unsafe_name_reason`, checked by :func:`camera_name`) and unique
(also ignoring case); image sizes are integers in 1..MAX_IMAGE_SIDE; and
:func:`finish_rig` refuses a camera centre more than MAX_CAMERA_DISTANCE_M from the world
origin. Each Camera validates its own values (:class:`closecap.cameras.Camera`).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from closecap.cameras import Camera
from closecap.cameras.camera import MAX_IMAGE_SIDE
from closecap.errors import CalibrationError, InputError
from closecap.io.jsonfile import parse_json
from closecap.io.naming import SAFE_NAME_RULE, unsafe_name_reason

log = logging.getLogger(__name__)

# Calibration files are small (a 500-camera Pose2Sim file is ~0.5 MB; CMU Panoptic's
# 511-camera JSON 0.25 MB); larger files are refused before they are parsed.
MAX_FILE_BYTES = 16 * 2**20
# A camera centre farther than this from the world origin is a unit mistake (mm as m) or
# a broken file; such rigs also cannot be drawn or fitted in float32.
MAX_CAMERA_DISTANCE_M = 1e4


def one_line(text: object, limit: int = 200) -> str:
    """``str(text)`` with line breaks and other control characters escaped, shortened to
    ``limit`` characters: safe inside a one-line error message."""
    out = "".join(ch if ch.isprintable() else ascii(ch)[1:-1] for ch in str(text))
    return out if len(out) <= limit else out[: limit - 3] + "..."


def shown(name: object) -> str:
    """A camera name quoted for a message (control characters escaped by repr)."""
    text = str(name)
    return repr(text[:80]) + ("..." if len(text) > 80 else "")


def check_file(path: str | Path) -> Path:
    """The path as a Path; InputError if it does not exist or is not a readable file."""
    path = Path(path)
    if not path.exists():
        raise InputError("calibration file not found", path=path, fix="check the path")
    if not path.is_file():
        raise InputError(
            "expected a calibration file, got a folder", path=path, fix="give the file itself"
        )
    return path


def read_text(path: Path) -> str:
    """The file as text (UTF-8; bad bytes become U+FFFD); InputError when it is unreadable
    or larger than MAX_FILE_BYTES."""
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise InputError(
                f"{size / 2**20:.1f} MB is too large for a calibration file "
                f"(at most {MAX_FILE_BYTES // 2**20} MB)",
                path=path,
                fix="give the calibration file itself",
            )
        with path.open("rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as err:
        raise InputError(
            f"cannot read the file ({one_line(err.strerror or err)})",
            path=path,
            fix="check its permissions",
        ) from err
    if len(data) > MAX_FILE_BYTES:
        raise InputError(
            f"too large for a calibration file (at most {MAX_FILE_BYTES // 2**20} MB)",
            path=path,
            fix="give the calibration file itself",
        )
    return data.decode("utf-8", errors="replace").removeprefix("\ufeff")


def load_json(path: Path, text: str | None = None):
    """Parse a calibration JSON file (or its already read ``text``) as every JSON input is
    parsed (:func:`closecap.io.jsonfile.parse_json`), refusing it as a CalibrationError."""
    return parse_json(read_text(path) if text is None else text, path, error=CalibrationError)


def as_array(value, path: Path, what: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Float array from nested lists (or a string holding JSON lists); CalibrationError else.

    shape: reshape to it (the element count must match).
    """
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except (ValueError, RecursionError) as err:
            raise CalibrationError(
                f"{what}: not a list of numbers", path=path, fix="repair the file"
            ) from err
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError, RecursionError) as err:
        raise CalibrationError(
            f"{what}: not a list of numbers", path=path, fix="repair the file"
        ) from err
    if shape is not None:
        if arr.size != int(np.prod(shape)):
            raise CalibrationError(
                f"{what}: {arr.size} values, expected {int(np.prod(shape))}",
                path=path,
                fix="repair the file",
            )
        arr = arr.reshape(shape)
    return arr


def number(value, path: Path, what: str) -> float:
    """A finite float from a number or numeric string; CalibrationError else."""
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError) as err:
        raise CalibrationError(
            f"{what}: {one_line(value, 40)!r} is not a number", path=path, fix="repair the file"
        ) from err
    if not math.isfinite(out):
        raise CalibrationError(
            f"{what} is {one_line(value, 40)}, not a finite number",
            path=path,
            fix="recalibrate or fix it",
        )
    return out


def image_side(value, path: Path, what: str) -> int:
    """An image width or height in pixels: a finite number in 1..MAX_IMAGE_SIDE, rounded."""
    side = number(value, path, what)
    if not 1 <= side <= MAX_IMAGE_SIDE:
        raise CalibrationError(
            f"{what} is {side:g} pixels",
            path=path,
            fix=f"give an image size between 1 and {MAX_IMAGE_SIDE} pixels",
        )
    return int(round(side))


def camera_name(value, path: Path) -> str:
    """A camera name from a file, checked to be safe as one file / folder name.

    Numbers (a Pose2Sim ``name = 1``) become their text. InputError naming the file, the
    name and the rule otherwise: a name becomes ``keypoints/<name>/`` and similar paths.
    """
    name = value if isinstance(value, str) else str(value)
    reason = unsafe_name_reason(name)
    if reason is not None:
        raise InputError(
            f"camera name {shown(name)} is not allowed: {reason}",
            path=path,
            fix=f"rename the camera in the file ({SAFE_NAME_RULE})",
        )
    return name


def make_camera(path: Path, name, K, dist, R, t, width, height, model="pinhole") -> Camera:
    """Camera(...) with a checked name and image size, whose errors also name the file."""
    name = camera_name(name, path)
    width = image_side(width, path, f"camera {shown(name)}: image width")
    height = image_side(height, path, f"camera {shown(name)}: image height")
    try:
        return Camera(name, K, dist, R, t, width, height, model)
    except CalibrationError as err:
        message = str(err)
        if err.fix:
            message = message.removesuffix(f" ({err.fix})")
        raise CalibrationError(message, path=path, fix=err.fix) from err


def finish_rig(cams: list[Camera], path: Path) -> list[Camera]:
    """The cameras of one file, checked as a rig: at least one camera, unique names (also
    ignoring case: they become folder names) and every centre within
    MAX_CAMERA_DISTANCE_M of the world origin."""
    if not cams:
        raise CalibrationError("no cameras", path=path, fix="add at least one camera")
    seen: dict[str, str] = {}
    for cam in cams:
        key = cam.name.casefold()
        if key in seen:
            same = seen[key] == cam.name
            raise InputError(
                f"two cameras are named {shown(cam.name)}"
                if same
                else f"cameras {shown(seen[key])} and {shown(cam.name)} differ only in case",
                path=path,
                fix="give every camera its own name",
            )
        seen[key] = cam.name
    for cam in cams:
        with np.errstate(over="ignore", invalid="ignore"):
            dist = float(np.linalg.norm(cam.center))
        if not dist <= MAX_CAMERA_DISTANCE_M:
            raise CalibrationError(
                f"camera {shown(cam.name)} is {dist:.3g} m from the world origin "
                f"(at most {MAX_CAMERA_DISTANCE_M:g} m)",
                path=path,
                fix="check the translation's unit (metres) and sign",
            )
    return cams


def size_from_principal_point(path: Path, name: str, K: np.ndarray, warn: bool = True):
    """Image size (w, h) guessed as twice the principal point, for formats that do not
    store it; logs one warning when ``warn``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K[:2, 2])):
        raise CalibrationError(
            f"camera {shown(name)}: K is not a finite 3x3 matrix",
            path=path,
            fix="give a 3x3 camera matrix",
        )
    w, h = 2 * K[0, 2], 2 * K[1, 2]
    if not (1 <= w <= MAX_IMAGE_SIDE and 1 <= h <= MAX_IMAGE_SIDE):
        raise CalibrationError(
            f"camera {shown(name)}: no image size stored and the principal point "
            f"({K[0, 2]:g}, {K[1, 2]:g}) gives none",
            path=path,
            fix="pass image_size (CLI: --image-size WxH)",
        )
    w, h = int(round(w)), int(round(h))
    if warn:
        log.warning(
            "%s: no image size stored; using twice the principal point (camera '%s': %dx%d)"
            " - pass image_size (CLI: --image-size WxH) to set it",
            path,
            name,
            w,
            h,
        )
    return w, h


def select_cameras(cams: list[Camera], names: Sequence[str] | None, path: Path) -> list[Camera]:
    """The cameras called ``names``, in that order; all when names is None."""
    if names is None:
        return cams
    by_name = {c.name: c for c in cams}
    missing = [n for n in names if n not in by_name]
    if missing:
        have = sorted(by_name)
        have = ", ".join(have[:12]) + (f", ... ({len(have)} in all)" if len(have) > 12 else "")
        raise CalibrationError(
            f"no camera named {', '.join(shown(m) for m in missing)} in this calibration",
            path=path,
            fix=f"use one of: {have}",
        )
    return [by_name[n] for n in names]
