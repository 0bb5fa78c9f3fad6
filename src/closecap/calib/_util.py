"""Helpers shared by the calibration readers: file checks, number parsing, and
building :class:`~closecap.cameras.Camera` objects with errors that name the file."""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from closecap.cameras import Camera
from closecap.errors import CalibrationError, InputError

log = logging.getLogger(__name__)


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
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise InputError(
            f"cannot read the file ({err.strerror})", path=path, fix="check its permissions"
        ) from err


def load_json(path: Path):
    try:
        return json.loads(read_text(path))
    except json.JSONDecodeError as err:
        raise CalibrationError(
            f"malformed JSON (line {err.lineno}: {err.msg})", path=path, fix="repair the file"
        ) from err


def as_array(value, path: Path, what: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Float array from nested lists (or a string holding JSON lists); CalibrationError else.

    shape: reshape to it (the element count must match).
    """
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError as err:
            raise CalibrationError(
                f"{what}: not a list of numbers", path=path, fix="repair the file"
            ) from err
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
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


def make_camera(path: Path, name: str, K, dist, R, t, width, height, model="pinhole") -> Camera:
    """Camera(...) whose CalibrationError also names the file."""
    try:
        return Camera(name, K, dist, R, t, width, height, model)
    except CalibrationError as err:
        message = str(err)
        if err.fix:
            message = message.removesuffix(f" ({err.fix})")
        raise CalibrationError(message, path=path, fix=err.fix) from err


def size_from_principal_point(path: Path, name: str, K: np.ndarray, warn: bool = True):
    """Image size (w, h) guessed as twice the principal point, for formats that do not
    store it; logs one warning when ``warn``."""
    w, h = int(round(2 * K[0, 2])), int(round(2 * K[1, 2]))
    if warn:
        log.warning(
            "%s: no image size stored; using twice the principal point (camera '%s': %dx%d)"
            " - pass image_size (CLI: --image-size WxH) to set it",
            path,
            name,
            w,
            h,
        )
    return max(w, 1), max(h, 1)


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
            f"no camera named {', '.join(repr(m) for m in missing)} in this calibration",
            path=path,
            fix=f"use one of: {have}",
        )
    return [by_name[n] for n in names]
