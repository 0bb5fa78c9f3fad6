"""Settings of a ``closecap run`` job: typed dataclasses, built once at the edge.

A TOML file (``--config FILE.toml``, see ``examples/config.toml``) holds the
same settings as the command line, in sections named after the stages:
``[input]``, ``[detect]``, ``[track]``, ``[fit]``, ``[export]``. Keys of
``[track]`` and ``[fit]`` are the fields of :class:`closecap.track.TrackConfig`
and :class:`closecap.fit.FitConfig`. Command-line options override the file.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path

from closecap.errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

STAGES = ("detect", "track", "fit", "export")


@dataclass(frozen=True)
class DetectOptions:
    """backend: "onnx" (CPU default) or "torch"; weights: a ``.pt``/``.onnx`` or None (default
    YOLO11n-pose); conf: minimum person score; long_side: model input size in pixels;
    precision: onnx graph "fp32" (default) or "int8" (see docs/detection.md)."""

    backend: str = "onnx"
    weights: str | None = None
    conf: float = 0.25
    long_side: int = 640
    precision: str = "fp32"


@dataclass(frozen=True)
class ExportOptions:
    """What the export stage writes into the output folder.

    glb: animated scene ``scene.glb``. bvh: one ``bvh/person_<id>.bvh`` each.
    npz: one ``people/person_<id>.npz`` each (whole sequence). meshes: "none", "obj"
    or "ply" (one mesh per person per frame in ``meshes/``). overlays: "none",
    "thumbs" (a few frames per view) or "all" (every frame of every view, plus one
    overlay video per view). renders: images of the scene from several viewpoints.
    report: ``report.html``. overlay_scale: overlay image size relative to the camera's.
    """

    glb: bool = True
    bvh: bool = True
    npz: bool = True
    meshes: str = "none"
    overlays: str = "thumbs"
    renders: bool = True
    report: bool = True
    overlay_scale: float = 0.5
    thumbnails_per_view: int = 3

    def __post_init__(self):
        if self.meshes not in ("none", "obj", "ply"):
            raise ValueError(f"meshes must be none, obj or ply, got {self.meshes!r}")
        if self.overlays not in ("none", "thumbs", "all"):
            raise ValueError(f"overlays must be none, thumbs or all, got {self.overlays!r}")


@dataclass(frozen=True)
class RunConfig:
    """One job. Exactly one of ``videos``, ``images``, ``keypoints`` gives the input
    (``videos``/``images`` may be given with ``keypoints`` to draw overlays).

    videos / images: a folder holding one video / image folder per camera, or one path per view.
    keypoints: a folder of OpenPose JSON per view (skips detection).
    calib: calibration file (any supported format). model: "default" or a model file.
    from_stage / until_stage: run only this range of STAGES (earlier results are read back).
    redo: the range's finished frames are recomputed (``--from`` given) instead of resumed.
    frames: optional (start, stop) range of frame indices.
    allow_truncate: views of different lengths are cut to the shortest instead of failing.
    """

    out: Path
    calib: Path
    videos: tuple[Path, ...] = ()
    images: tuple[Path, ...] = ()
    keypoints: Path | None = None
    model: str = "default"
    from_stage: str = "detect"
    until_stage: str = "export"
    redo: bool = False
    frames: tuple[int, int] | None = None
    allow_truncate: bool = False
    detect: DetectOptions = field(default_factory=DetectOptions)
    track: object = None  # closecap.track.TrackConfig
    fit: object = None  # closecap.fit.FitConfig
    export: ExportOptions = field(default_factory=ExportOptions)

    def stage_range(self) -> tuple[str, ...]:
        a, b = STAGES.index(self.from_stage), STAGES.index(self.until_stage)
        if a > b:
            raise InputError(
                f"--from {self.from_stage} comes after --until {self.until_stage}",
                fix=f"stages run in the order {', '.join(STAGES)}",
            )
        return STAGES[a : b + 1]


def read_toml(path: str | Path) -> dict:
    """Parse a TOML settings file; InputError naming the file on any problem."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise InputError("config file not found", path=path, fix="check the path") from None
    except tomllib.TOMLDecodeError as err:
        raise InputError(
            f"not valid TOML ({err})", path=path, fix="fix the syntax; see examples/config.toml"
        ) from None


def apply_section(obj, values: dict, path: Path | str, section: str):
    """``dataclasses.replace`` with the keys of one TOML section, checked by name and type."""
    names = {f.name: f for f in dataclasses.fields(obj)}
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise InputError(
            f"unknown key(s) {', '.join(unknown)} in [{section}]",
            path=path,
            fix=f"valid keys: {', '.join(sorted(names))}",
        )
    clean = {}
    for k, v in values.items():
        cur = getattr(obj, k)
        if isinstance(v, list):
            v = tuple(v)
        if isinstance(cur, bool) and not isinstance(v, bool):
            raise InputError(
                f"[{section}] {k} must be true or false", path=path, fix="write true or false"
            )
        if (
            isinstance(cur, (int, float))
            and not isinstance(cur, bool)
            and not isinstance(v, (int, float))
        ):
            raise InputError(
                f"[{section}] {k} must be a number, got {v!r}", path=path, fix="write a number"
            )
        clean[k] = float(v) if isinstance(cur, float) and isinstance(v, int) else v
    try:
        return dataclasses.replace(obj, **clean)
    except (TypeError, ValueError) as err:
        raise InputError(f"[{section}] {err}", path=path, fix="see examples/config.toml") from None
