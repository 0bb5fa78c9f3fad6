"""Calibration readers and writers; every format converts into
:class:`closecap.cameras.Camera` (OpenCV convention, metres) here, at the edge.

Supported (format auto-detected by content, see ``docs/calibration.md``):

=============  ==========================================  ======  =====
name           files                                        read    write
=============  ==========================================  ======  =====
``easymocap``  ``intri.yml`` + ``extri.yml`` (or folder)     yes     yes
``pose2sim``   ``Calib.toml`` (Pose2Sim / AniPose)           yes     yes
``qualisys``   ``*.qca.txt`` (QTM XML export)                yes     no
``panoptic``   CMU Panoptic ``calibration_*.json``           yes     no
``voxelpose``  Shelf / Campus VoxelPose / mmpose JSON        yes     no
``fourda``     4D-Association ``calibration.json``           yes     no
=============  ==========================================  ======  =====
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from closecap.calib._util import check_file, load_json, read_text, select_cameras
from closecap.calib.easymocap import easymocap_paths, read_easymocap, write_easymocap
from closecap.calib.fourda import is_fourda, read_fourda
from closecap.calib.panoptic import is_panoptic, read_panoptic
from closecap.calib.pose2sim import is_pose2sim, parse_toml, read_pose2sim, write_pose2sim
from closecap.calib.qualisys import is_qualisys, read_qualisys
from closecap.calib.voxelpose import is_voxelpose, read_voxelpose
from closecap.cameras import Camera
from closecap.errors import CalibrationError, InputError

__all__ = [
    "READ_FORMATS",
    "WRITE_FORMATS",
    "detect_format",
    "load_calibration",
    "read_calibration",
    "write_calibration",
    "format_for_output",
]

READ_FORMATS = ("easymocap", "pose2sim", "qualisys", "panoptic", "voxelpose", "fourda")
WRITE_FORMATS = ("easymocap", "pose2sim")
_FIX_UNKNOWN = (
    "give intri.yml/extri.yml, a Pose2Sim .toml, a Qualisys .qca.txt, or a Panoptic, "
    "VoxelPose or 4D-Association .json"
)


def _resolve(path: str | Path) -> Path:
    path = Path(path)
    if path.is_dir():
        intri, extri = easymocap_paths(path)
        if intri.exists() or extri.exists():
            return intri
        tomls = sorted(path.glob("*.toml"))
        qcas = sorted(path.glob("*.qca.txt"))
        found = [p for p in tomls + qcas if p.is_file()]
        if len(found) == 1:
            return found[0]
        raise InputError(
            "no single calibration file in this folder",
            path=path,
            fix="give the calibration file itself",
        )
    return check_file(path)


def _load(path: Path) -> tuple[str, str, object]:
    """(format, text, parsed JSON/TOML document or None) of a resolved calibration file;
    the file is read and parsed once."""
    text = read_text(path)
    stripped = text.lstrip()
    if stripped.startswith("%YAML") or "!!opencv-matrix" in text[:20000]:
        return "easymocap", text, None
    if stripped.startswith("<"):
        if is_qualisys(text):
            return "qualisys", text, None
    elif stripped.startswith("{"):
        doc = load_json(path, text)
        for name, test in (
            ("panoptic", is_panoptic),
            ("fourda", is_fourda),
            ("voxelpose", is_voxelpose),
        ):
            if test(doc):
                return name, text, doc
    else:  # TOML (a Pose2Sim file starts with "[cam_01]") or unknown
        try:
            doc = parse_toml(path, text)
        except CalibrationError:
            if stripped.startswith("["):  # looks like TOML: say what is wrong with it
                raise
            doc = None
        if doc is not None and is_pose2sim(doc):
            return "pose2sim", text, doc
    raise CalibrationError("unknown calibration format", path=path, fix=_FIX_UNKNOWN)


def detect_format(path: str | Path) -> str:
    """The calibration format of a file or folder (one of READ_FORMATS), by content."""
    return _load(_resolve(path))[0]


def read_calibration(
    path: str | Path,
    cameras: str | Sequence[str] | None = None,
    image_size: tuple[int, int] | None = None,
) -> list[Camera]:
    """Read any supported calibration (see :func:`load_calibration`) into a list of
    cameras."""
    return load_calibration(path, cameras, image_size)[1]


def load_calibration(
    path: str | Path,
    cameras: str | Sequence[str] | None = None,
    image_size: tuple[int, int] | None = None,
) -> tuple[str, list[Camera]]:
    """(format, cameras) of any supported calibration; the format is found by content and
    the file is read and parsed once.

    path: a calibration file, or a folder holding ``intri.yml`` + ``extri.yml`` (or one
        ``.toml`` / ``.qca.txt``).
    cameras: camera names to keep, in that order (missing names raise CalibrationError);
        for Panoptic also a camera type (``"hd"``, the default, ``"vga"``,
        ``"kinect-color"``) or ``"all"``.
    image_size: (width, height) for formats that do not store it (VoxelPose; EasyMocap
        files without H_/W_); otherwise it is estimated from the principal point.

    Every camera is checked (:mod:`closecap.calib._util`): names safe as one file name and
    unique, finite values, a rotation, image sizes in range, centres within 10 km of the
    world origin. Any problem is a one-line :class:`CloseCapError` naming the file.
    """
    path = _resolve(path)
    fmt, text, doc = _load(path)
    if isinstance(cameras, str) and fmt != "panoptic":
        cameras = [cameras]
    if fmt == "panoptic":
        return fmt, read_panoptic(path, "hd" if cameras is None else cameras, doc=doc)
    if fmt == "easymocap":
        intri = easymocap_paths(path)[0]
        cams = read_easymocap(path, image_size, text=text if path == intri else None)
    elif fmt == "pose2sim":
        cams = read_pose2sim(path, doc=doc)
    elif fmt == "qualisys":
        cams = read_qualisys(path, text=text)
    elif fmt == "voxelpose":
        cams = read_voxelpose(path, image_size, doc=doc)
    else:
        cams = read_fourda(path, doc=doc)
    return fmt, select_cameras(cams, None if cameras is None else list(cameras), path)


def format_for_output(path: str | Path) -> str:
    """Writer format chosen from an output name: ``.toml`` -> pose2sim; a folder,
    ``intri.yml`` / ``extri.yml`` (or any ``.yml``) -> easymocap."""
    path = Path(path)
    if path.suffix == ".toml":
        return "pose2sim"
    if path.suffix in (".yml", ".yaml") or path.suffix == "" or path.is_dir():
        return "easymocap"
    raise CalibrationError(
        f"cannot tell the output format from the name '{path.name}'",
        path=path,
        fix="end it in .toml (Pose2Sim) or give a folder / intri.yml (EasyMocap)",
    )


def write_calibration(
    cams: Sequence[Camera], path: str | Path, fmt: str | None = None
) -> list[Path]:
    """Write cameras as ``fmt`` (``"pose2sim"`` or ``"easymocap"``; None: from the name).

    Returns the files written.
    """
    fmt = format_for_output(path) if fmt is None else fmt
    if fmt == "pose2sim":
        return [write_pose2sim(list(cams), path)]
    if fmt == "easymocap":
        return list(write_easymocap(list(cams), path))
    raise CalibrationError(
        f"cannot write the format '{fmt}'", path=path, fix=f"use one of {', '.join(WRITE_FORMATS)}"
    )
