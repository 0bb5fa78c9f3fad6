"""Settings of a ``closecap run`` job: typed dataclasses, built once at the edge.

A TOML file (``--config FILE.toml``, see ``examples/config.toml``) holds the
same settings as the command line, in sections named after the stages:
``[input]``, ``[calib]``, ``[detect]``, ``[track]``, ``[fit]``, ``[export]``. Keys of
``[track]`` are the fields of :class:`closecap.track.TrackConfig`; keys of ``[fit]``
the fields of :class:`closecap.fit.FitConfig` and the flat names of its groups'
fields (``closecap.fit.config.FLAT_KEYS``: ``sigma_px``, ``collision_weight``, ...),
or a group as a table (``[fit.contact]`` with ``weight = ...``). Command-line options
override the file.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from closecap.detect.stream import DEFAULT_STREAM, StreamConfig
from closecap.errors import CloseCapError, InputError
from closecap.fit.config import FLAT_KEYS, GROUPS, FitConfig
from closecap.io.tomlfile import parse_toml
from closecap.track.config import TrackConfig

STAGES = ("detect", "track", "fit", "export")


@dataclass(frozen=True)
class DetectOptions:
    """backend: "onnx" (CPU default) or "torch"; weights: a ``.pt``/``.onnx`` or None (default
    YOLO11n-pose); conf: minimum person score; long_side: model input size in pixels;
    precision: onnx graph "fp32" (default) or "int8" (see docs/detection.md).
    every, windows, window_height, window_margin, window_step, crops, crop_size, flip,
    keyframes, keyframe_move: where and how the onnx detector runs (full image every N
    frames of a view, windows of the full pass around groups of people or person crops of
    that height in pixels in between, mirrored inputs, the detector on every k-th frame
    only with the frames between interpolated; see
    :class:`closecap.detect.stream.StreamConfig` and docs/detection.md)."""

    backend: str = "onnx"
    weights: str | None = None
    conf: float = 0.25
    long_side: int = 640
    precision: str = "fp32"
    every: int = DEFAULT_STREAM.every
    crops: bool = DEFAULT_STREAM.crops
    crop_size: int = DEFAULT_STREAM.crop_size
    flip: bool = DEFAULT_STREAM.flip
    windows: bool = DEFAULT_STREAM.windows
    window_height: int = DEFAULT_STREAM.window_height
    window_margin: float = DEFAULT_STREAM.window_margin
    window_step: int = DEFAULT_STREAM.window_step
    keyframes: int = DEFAULT_STREAM.keyframes
    keyframe_move: float = DEFAULT_STREAM.keyframe_move

    def stream(self) -> StreamConfig:
        """The detector's :class:`StreamConfig` of these options."""
        return dataclasses.replace(
            DEFAULT_STREAM,
            every=self.every,
            crops=self.crops,
            crop_size=self.crop_size,
            flip=self.flip,
            windows=self.windows,
            window_height=self.window_height,
            window_margin=self.window_margin,
            window_step=self.window_step,
            keyframes=self.keyframes,
            keyframe_move=self.keyframe_move,
        )

    def __post_init__(self):
        if self.backend not in ("onnx", "torch"):
            raise ValueError(f"backend must be onnx or torch, got {self.backend!r}")
        if not 0.0 <= self.conf <= 1.0:
            raise ValueError(f"conf must be in [0, 1], got {self.conf}")
        if not 32 <= self.long_side <= 8192:
            raise ValueError(f"long_side must be 32 ... 8192 pixels, got {self.long_side}")
        self.stream()  # raises ValueError on a bad combination


@dataclass(frozen=True)
class SilhouetteOptions:
    """Foreground masks and their use (:mod:`closecap.detect.masks`).

    mode: "off", "shape" (the sequence shape is refined with silhouettes), "report"
    (masks for the report's quality measures only) or "auto": "shape" with the user's
    masks or background frames, "report" with the segmentation model's or the take's
    masks (on the demo their shape refinement changed precision and recall by at most
    2 points for 55 % more run time, BENCHMARKS.md). masks: a folder of the user's masks;
    background: a folder of frames without people; write: write ``masks/<view>/*.png``;
    weight: the silhouette term's weight (a view's outline as 23 keypoints times it);
    source: without masks or background given, "auto" (the segmentation model where
    installed, else the take's median), "segment" or "take"; limbs: the weight of the
    per-frame limb silhouettes (shins, feet, forearms, hands pulled onto every frame's
    masks, :func:`closecap.fit.frame.fit_jointly`; 0 = off, the default: on the demo they
    gained 1-2 points of precision, lost up to 2 of recall and 3 % of leave-one-view-out
    error, for about 0.8 s of CPU a frame, BENCHMARKS.md); in modes "auto" and "shape".
    """

    mode: str = "auto"
    masks: Path | None = None
    background: Path | None = None
    write: bool = False
    weight: float = 1.0
    source: str = "auto"
    limbs: float = 0.0


@dataclass(frozen=True)
class CalibOptions:
    """The ``[calib]`` settings: the given calibration refined on the run's own people
    (:mod:`closecap.pipeline.refine`).

    refine: after a first tracking pass, a bundle adjustment of the cameras' extrinsics on
    the tracked people's 2D keypoints, in the given world frame; the run then tracks and
    fits with the refined rig (kept only where it lowers the reprojection error by
    ``min_gain``; an exact rig is kept as given). refine_focal: also one focal scale and
    k1, k2 per pinhole camera.
    min_gain: the smallest relative drop of the median reprojection error that is kept.
    max_frames: frames of the take the refinement uses at most (evenly spread).
    """

    refine: bool = True
    refine_focal: bool = False
    min_gain: float = 0.05
    max_frames: int = 300

    def __post_init__(self):
        if not 0.0 <= self.min_gain < 1.0:
            raise ValueError(f"min_gain must be in [0, 1), got {self.min_gain}")
        if self.max_frames < 2:
            raise ValueError(f"max_frames must be 2 or more, got {self.max_frames}")


@dataclass(frozen=True)
class ExportOptions:
    """What the export stage writes into the output folder.

    glb: animated scene ``scene.glb``. bvh: one ``bvh/person_<id>.bvh`` each.
    trc, c3d: one ``trc/person_<id>.trc`` / ``c3d/person_<id>.c3d`` of the 3D keypoints each
    (C3D needs the ``export-c3d`` extra).
    npz: one ``people/person_<id>.npz`` each (whole sequence). meshes: "none", "obj"
    or "ply" (one mesh per person per frame in ``meshes/``). overlays: "none",
    "thumbs" (a few frames per view) or "all" (every frame of every view, plus one
    overlay video per view). renders: images of the scene from several viewpoints.
    report: ``report.html``. overlay_scale: overlay image size relative to the camera's.
    keep_people, drop_ids, merge_ids ("4:1,6:2": 4 becomes 1), export_ids: which people
    are exported (:mod:`closecap.pipeline.people`; None / empty: everyone fitted).
    """

    glb: bool = True
    bvh: bool = True
    trc: bool = True
    c3d: bool = True
    npz: bool = True
    meshes: str = "none"
    overlays: str = "thumbs"
    renders: bool = True
    report: bool = True
    overlay_scale: float = 0.5
    thumbnails_per_view: int = 3
    keep_people: int | None = None
    drop_ids: tuple[int, ...] = ()
    merge_ids: str = ""
    export_ids: tuple[int, ...] = ()

    def __post_init__(self):
        if self.keep_people is not None and self.keep_people < 1:
            raise ValueError(f"keep_people must be 1 or more, got {self.keep_people}")
        if self.meshes not in ("none", "obj", "ply"):
            raise ValueError(f"meshes must be none, obj or ply, got {self.meshes!r}")
        if self.overlays not in ("none", "thumbs", "all"):
            raise ValueError(f"overlays must be none, thumbs or all, got {self.overlays!r}")
        if not 0.0 < self.overlay_scale <= 4.0:
            raise ValueError(f"overlay_scale must be in (0, 4], got {self.overlay_scale}")
        if self.thumbnails_per_view < 0:
            raise ValueError(
                f"thumbnails_per_view must be 0 or more, got {self.thumbnails_per_view}"
            )


@dataclass(frozen=True)
class RunConfig:
    """One job. Exactly one of ``videos``, ``images``, ``keypoints`` gives the input
    (``videos``/``images`` may be given with ``keypoints`` to draw overlays).

    videos / images: a folder holding one video / image folder per camera, or one path per view.
    keypoints: a folder of OpenPose JSON per view (skips detection).
    calib: calibration file (any supported format). model: "default" or a model file.
    from_stage / until_stage: run only this range of STAGES (earlier results are read back).
    redo: the range's finished frames are recomputed (``--from`` given) instead of resumed.
    frames: optional (start, stop) range of frame numbers (frame ``f`` is frame ``f`` of
        every video, the ``f``-th image of every image folder, in every output).
    allow_truncate: views of different lengths are cut to the shortest instead of failing.
    cameras: use only these cameras of the calibration (in this order); empty: all.
    fps: frame rate of image and keypoint input (videos carry their own); None: 30.
    offsets: time offsets of the views: an ``offsets.json`` (``closecap sync``), "auto"
        (synchronised from the detections first), or None (the views are synchronised).
    sync_note: the offsets used, for the report (set by the run).
    refine: the ``[calib]`` settings (``--refine-calib``; :class:`CalibOptions`).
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
    cameras: tuple[str, ...] = ()
    fps: float | None = None
    offsets: str | None = None
    sync_note: str = ""
    detect: DetectOptions = field(default_factory=DetectOptions)
    track: TrackConfig = field(default_factory=TrackConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    export: ExportOptions = field(default_factory=ExportOptions)
    silhouettes: SilhouetteOptions = field(default_factory=SilhouetteOptions)
    refine: CalibOptions = field(default_factory=CalibOptions)

    def stage_range(self) -> tuple[str, ...]:
        a, b = STAGES.index(self.from_stage), STAGES.index(self.until_stage)
        if a > b:
            raise InputError(
                f"--from {self.from_stage} comes after --until {self.until_stage}",
                fix=f"stages run in the order {', '.join(STAGES)}",
            )
        return STAGES[a : b + 1]


MAX_CONFIG_BYTES = 1 << 20  # a settings file is a few hundred bytes; 1 MiB is not one
_MAX_INT = 2**31 - 1  # counts, sizes and iterations: anything larger is a typo


def read_toml(path: str | Path) -> dict:
    """Parse a TOML settings file; InputError naming the file on any problem.

    Every top-level entry must be a section (a table); numbers are checked when a section
    is applied (:func:`apply_section`).
    """
    path = Path(path)
    fix_read = "check the path and the file's permissions"
    try:
        if path.is_dir():
            raise InputError("is a folder, not a TOML file", path=path, fix="give the file")
        if path.stat().st_size > MAX_CONFIG_BYTES:
            raise InputError(
                f"larger than {MAX_CONFIG_BYTES >> 20} MiB, not a settings file",
                path=path,
                fix="check it is the right file; see examples/config.toml",
            )
        with open(path, "rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise InputError("config file not found", path=path, fix="check the path") from None
    except OSError as err:
        raise InputError(
            f"cannot read config file ({err.__class__.__name__}: {err.strerror or err})",
            path=path,
            fix=fix_read,
        ) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise InputError(
            f"not UTF-8 text (byte {err.start})", path=path, fix="save the file as UTF-8"
        ) from None
    doc = parse_toml(text, path, fix="fix the file; see examples/config.toml")
    for key, value in doc.items():
        if not isinstance(value, dict):
            raise InputError(
                f"{key!r} at the top level is not a section",
                path=path,
                fix=f"put settings inside sections, e.g. [input] ... ({key} = ...)",
            )
    return doc


def _base_type(annotation: str) -> str:
    """The type a TOML value must have for a field annotated ``annotation`` (``X | None``
    -> X; None cannot be written in TOML)."""
    parts = [t.strip() for t in str(annotation).split("|") if t.strip() != "None"]
    return parts[0] if len(parts) == 1 else str(annotation)


def _check_number(v, kind: str, where: str, path) -> int | float:
    """A TOML number for a field of ``kind`` "int" or "float": finite, in range."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(
            f"{where} must be {'an integer' if kind == 'int' else 'a number'}, got {v!r:.60}",
            path=path,
            fix="write a number",
        )
    if kind == "int":
        if not isinstance(v, int):
            raise InputError(
                f"{where} must be an integer, got {v!r:.60}", path=path, fix="write e.g. 3"
            )
        if abs(v) > _MAX_INT:
            raise InputError(
                f"{where} = {str(v)[:20]}... is out of range",
                path=path,
                fix=f"write an integer below {_MAX_INT}",
            )
        return v
    try:
        f = float(v)
    except OverflowError:
        f = float("inf")
    if not math.isfinite(f):
        raise InputError(
            f"{where} must be a finite number, got {str(v)[:20]}",
            path=path,
            fix="nan and inf are not settings; write a number",
        )
    return f


def _check_value(v, annotation: str, cur, where: str, path):
    """``v`` checked against the field's annotation (bool, int, float, str, tuples of
    numbers); InputError naming ``where`` and the file otherwise."""
    kind = _base_type(annotation)
    if kind == "bool" or isinstance(cur, bool):
        if not isinstance(v, bool):
            raise InputError(f"{where} must be true or false", path=path, fix="write true or false")
        return v
    if kind in ("int", "float"):
        return _check_number(v, kind, where, path)
    if kind == "str":
        if not isinstance(v, str):
            raise InputError(
                f"{where} must be a string, got {v!r:.60}",
                path=path,
                fix='write it in quotes: "..."',
            )
        return v
    if kind.startswith("tuple[") and kind.endswith("]"):
        items = [t.strip() for t in kind[6:-1].split(",")]
        if items and all(t in ("int", "float") or t == "..." for t in items):
            if not isinstance(v, list):
                raise InputError(
                    f"{where} must be a list of numbers", path=path, fix="write e.g. [1.0, 2.0]"
                )
            fixed = "..." not in items
            if fixed and len(v) != len(items):
                raise InputError(
                    f"{where} must be a list of {len(items)} numbers, got {len(v)}",
                    path=path,
                    fix="see the docs for this key",
                )
            return tuple(
                _check_number(x, items[0 if not fixed else j], f"{where}[{j}]", path)
                for j, x in enumerate(v)
            )
    raise InputError(
        f"{where} cannot be set from a config file",
        path=path,
        fix="remove it; the mode's defaults are used",
    )


_INPUT_PATHS = ("videos", "images", "keypoints", "calib", "out", "model")
INPUT_KEYS = (*_INPUT_PATHS, "frames", "allow_truncate", "cameras", "fps")
_INPUT_EXAMPLES = {
    "videos": '"videos" or ["cam01.mp4", "cam02.mp4"]',
    "images": '"images" or ["cam01", "cam02"]',
    "keypoints": '"keypoints"',
    "calib": '"calibration/Calib.qca.txt"',
    "out": '"out"',
    "model": '"default" (or a path to an SMPL .pkl/.npz)',
}


def check_input_section(values, path: Path | str) -> dict:
    """A copy of the ``[input]`` section with every value checked: paths are strings (or,
    for ``videos`` / ``images``, lists of strings), ``frames`` two integers, ``allow_truncate``
    true or false. Unknown keys are left for the caller to report."""
    if not isinstance(values, dict):
        raise InputError(
            "[input] is not a section", path=path, fix="write [input] then key = value"
        )
    out = dict(values)
    for key in _INPUT_PATHS:
        if key not in out:
            continue
        v = out[key]
        many = key in ("videos", "images") and isinstance(v, list)
        items = v if many else [v]
        if not items or not all(isinstance(x, str) and x and "\x00" not in x for x in items):
            raise InputError(
                f"[input] {key} must be a path in quotes"
                + (" or a list of them" if key in ("videos", "images") else ""),
                path=path,
                fix=f"write e.g. {key} = {_INPUT_EXAMPLES[key]}",
            )
    if "frames" in out:
        v = out["frames"]
        if not (
            isinstance(v, list)
            and len(v) == 2
            and all(type(x) is int and 0 <= x <= _MAX_INT for x in v)
        ):
            raise InputError(
                "[input] frames must be [START, STOP], integers from 0 (frames start at 0)",
                path=path,
                fix="write e.g. frames = [0, 100]",
            )
    if "cameras" in out:
        v = out["cameras"]
        if not (isinstance(v, list) and v and all(isinstance(x, str) and x for x in v)):
            raise InputError(
                "[input] cameras must be a list of camera names",
                path=path,
                fix='write e.g. cameras = ["cam01", "cam02"]',
            )
    if "fps" in out:
        v = out["fps"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 10000:
            raise InputError(
                "[input] fps must be a frame rate above 0", path=path, fix="write e.g. fps = 30"
            )
    if "allow_truncate" in out and not isinstance(out["allow_truncate"], bool):
        raise InputError(
            "[input] allow_truncate must be true or false", path=path, fix="write true or false"
        )
    return out


def apply_section(obj, values: dict, path: Path | str, section: str):
    """``dataclasses.replace`` with the keys of one TOML section, checked by name and type.

    Every value must have its field's type (true/false, an integer in 32-bit range, a
    finite number, a string, a list of numbers); anything else, an unknown key or a value
    the settings refuse is an InputError naming the key and the file.
    """
    if not isinstance(values, dict):
        raise InputError(
            f"[{section}] is not a section", path=path, fix=f"write [{section}] then key = value"
        )
    fields = {f.name: f for f in dataclasses.fields(obj)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise InputError(
            f"unknown key(s) {', '.join(unknown)} in [{section}]",
            path=path,
            fix=f"valid keys: {', '.join(sorted(fields))}",
        )
    clean = {
        k: _check_value(v, str(fields[k].type), getattr(obj, k), f"[{section}] {k}", path)
        for k, v in values.items()
    }
    try:
        return dataclasses.replace(obj, **clean)
    except CloseCapError as err:
        raise InputError(f"[{section}] {err}", path=path) from None
    except (TypeError, ValueError) as err:
        raise InputError(f"[{section}] {err}", path=path, fix="see examples/config.toml") from None


def apply_fit_section(fit, values: dict, path: Path | str):
    """:func:`apply_section` for ``[fit]`` onto a FitConfig: flat keys (``FLAT_KEYS``) and
    group tables go to their group, each checked like a section of its own."""
    unknown = sorted(set(values) - set(fit.keys()))
    if unknown:
        raise InputError(
            f"unknown key(s) {', '.join(unknown)} in [fit]",
            path=path,
            fix=f"valid keys: {', '.join(fit.keys())}",
        )
    top: dict = {}
    groups = {g: getattr(fit, g) for g in GROUPS}
    for k, v in values.items():
        if k in GROUPS:
            if not isinstance(v, dict):
                raise InputError(f"[fit] {k} must be a table", path=path, fix=f"write [fit.{k}]")
            groups[k] = apply_section(groups[k], v, path, f"fit.{k}")
        elif k in FLAT_KEYS:  # a flat key is reported as the user wrote it: [fit] key
            g, name = FLAT_KEYS[k]
            groups[g] = apply_section(groups[g], {name: v}, path, "fit")
        else:
            top[k] = v
    checked = groups
    return dataclasses.replace(apply_section(fit, top, path, "fit"), **checked)
