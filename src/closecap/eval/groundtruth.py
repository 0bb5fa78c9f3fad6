"""Ground-truth readers for ``closecap eval``: synth ``gt.npz``, Shelf/Campus ``actorsGT.mat``,
CMU Panoptic ``hdPose3d`` JSON and Pose2Sim ``.trc``.

Each reader returns a :class:`GroundTruth`: per frame number and true person, 3D joints in
world metres (NaN = not available) in one of two joint spaces,

* ``coco23``: the project layout (synth, Panoptic ``joints19`` through the ``panoptic19``
  table, Pose2Sim markers by name through :data:`closecap.io.joint_maps.MARKER_TO_COCO23`);
* ``shelf14``: the 14 Shelf/Campus joints (:data:`closecap.io.joint_maps.SHELF14_NAMES`);
  predictions are brought to it by :func:`closecap.eval.metrics.coco_to_shelf14`.

Formats (:func:`detect_format` picks by extension, then content):

===========  =========================================================================
``synth``    ``gt.npz`` of ``closecap synth``: ``keypoints3d`` (F, P, 23, 3) m, frames
             0..F-1, ``ids``, ``fps``, and ``vertices`` (F, P, V, 3) when written with
             ``--vertices``
``shelf``    ``actorsGT.mat``: ``actor3D`` (1, A) cells of (F, 1) cells, each a (14, 3)
             array in metres or empty when the actor is absent; frame f = image f (0-based)
``panoptic`` a ``hdPose3d_stage1_coco19`` folder (or its sequence folder, or one
             ``body3DScene_<frame>.json``): ``bodies[].id``, ``joints19`` in cm, confidence
             -1 = missing; frame number from the file name
``trc``      a Pose2Sim ``.trc`` (one person) or a folder of them (one person each, in
             name order): ``Units`` m or mm, Y up; read back into the Z-up world by
             undoing Pose2Sim's ``zup2yup`` (``trc_axes="pose2sim"``) or kept as they are
             (``trc_axes="none"``)
===========  =========================================================================
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.io import loadmat

from closecap.errors import InputError
from closecap.eval.panoptic import joints19_to_coco23
from closecap.export.trc import ZUP_TO_YUP
from closecap.io.joint_maps import MARKER_TO_COCO23, SHELF14_NAMES
from closecap.io.jsonfile import load_json
from closecap.io.naming import natural_sorted
from closecap.keypoints import COCO23_NAMES

FORMATS = ("synth", "shelf", "panoptic", "trc")


@dataclass(frozen=True)
class GroundTruth:
    """True 3D joints: keypoints (F, P, K, 3) world metres (NaN = absent / not available)
    for frame numbers ``frames`` (F,) and true people ``ids`` (P,); ``space`` is
    ``coco23`` or ``shelf14``; vertices (F, P, V, 3) metres or None."""

    format: str
    space: str
    frames: np.ndarray
    ids: np.ndarray
    keypoints: np.ndarray
    fps: float | None = None
    vertices: np.ndarray | None = None

    @property
    def joint_names(self) -> tuple[str, ...]:
        return SHELF14_NAMES if self.space == "shelf14" else COCO23_NAMES


@dataclass(frozen=True)
class TrcData:
    """A TRC file: marker names (M,), frame numbers (F,), times (F,) s, markers (F, M, 3)
    metres in the file's axes (NaN = empty field), rate in Hz."""

    names: tuple[str, ...]
    frames: np.ndarray
    times: np.ndarray
    markers: np.ndarray
    rate: float


def _bad(path: Path, what: str, fix: str) -> InputError:
    return InputError(f"cannot read ground truth: {what}", path=path, fix=fix)


def _panoptic_files(path: Path) -> list[Path]:
    for d in (path, path / "hdPose3d_stage1_coco19"):
        files = list(d.glob("body3DScene_*.json")) if d.is_dir() else []
        if files:
            return natural_sorted(files, key=lambda p: p.name)
    return []


def detect_format(path: str | Path) -> str:
    """``synth``, ``shelf``, ``panoptic`` or ``trc`` for a ground-truth file or folder."""
    path = Path(path)
    if not path.exists():
        raise InputError("ground truth not found", path=path, fix="check the --gt path")
    if path.is_dir():
        if any(path.glob("*.trc")):
            return "trc"
        if _panoptic_files(path):
            return "panoptic"
        if (path / "gt.npz").is_file():
            return "synth"
        raise _bad(
            path,
            "a folder with no .trc, body3DScene_*.json or gt.npz",
            "give gt.npz, actorsGT.mat, a Panoptic hdPose3d folder or a .trc file",
        )
    suffix = path.suffix.lower()
    by_suffix = {".npz": "synth", ".mat": "shelf", ".json": "panoptic", ".trc": "trc"}
    if suffix in by_suffix:
        return by_suffix[suffix]
    with path.open("rb") as fh:
        head = fh.read(128)
    if head.startswith(b"PathFileType"):
        return "trc"
    if head.startswith(b"MATLAB"):
        return "shelf"
    if head.startswith(b"PK"):
        return "synth"
    raise _bad(
        path,
        "unknown format",
        "give gt.npz, actorsGT.mat, a Panoptic body3DScene JSON or a .trc file",
    )


def read_ground_truth(
    path: str | Path, fmt: str = "auto", trc_axes: str = "pose2sim"
) -> GroundTruth:
    """Read ground truth of format ``fmt`` (``auto``: :func:`detect_format`)."""
    path = Path(path)
    fmt = detect_format(path) if fmt == "auto" else fmt
    if fmt == "synth":
        return read_synth_gt(path / "gt.npz" if path.is_dir() else path)
    if fmt == "shelf":
        return read_shelf_gt(path)
    if fmt == "panoptic":
        return read_panoptic_gt(path)
    if fmt == "trc":
        return read_trc_gt(path, trc_axes)
    raise ValueError(f"unknown ground-truth format {fmt!r}; known: {', '.join(FORMATS)}")


def read_synth_gt(path: str | Path) -> GroundTruth:
    """``closecap synth``'s ``gt.npz``."""
    path = Path(path)
    fix = "give the gt.npz written by closecap synth"
    try:
        with np.load(path, allow_pickle=False) as z:
            kp = np.asarray(z["keypoints3d"], dtype=float)
            ids = np.asarray(z["ids"], dtype=int) if "ids" in z else np.arange(kp.shape[1])
            fps = float(z["fps"]) if "fps" in z else None
            verts = np.asarray(z["vertices"], dtype=float) if "vertices" in z else None
    except KeyError as err:
        raise _bad(path, f"no {err} array", fix) from err
    except (OSError, ValueError) as err:
        raise _bad(path, f"not a readable npz ({err})", fix) from err
    if kp.ndim != 4 or kp.shape[2:] != (23, 3) or len(ids) != kp.shape[1]:
        raise _bad(path, f"keypoints3d has shape {kp.shape}, not (F, P, 23, 3)", fix)
    if verts is not None and verts.shape[:2] != kp.shape[:2]:
        verts = None
    return GroundTruth("synth", "coco23", np.arange(len(kp)), ids, kp, fps, verts)


def read_shelf_gt(path: str | Path) -> GroundTruth:
    """Shelf / Campus ``actorsGT.mat`` (14 joints per actor, metres)."""

    path = Path(path)
    fix = "give the dataset's actorsGT.mat"
    try:
        actors = loadmat(str(path))["actor3D"]
    except KeyError as err:
        raise _bad(path, "no actor3D variable", fix) from err
    except (OSError, ValueError, NotImplementedError, TypeError) as err:
        raise _bad(path, f"not a readable MATLAB file ({err})", fix) from err
    cells = np.asarray(actors, dtype=object).reshape(-1)
    if not len(cells):
        raise _bad(path, "actor3D is empty", fix)
    per_actor = [np.asarray(c, dtype=object).reshape(-1) for c in cells]
    F = max(len(a) for a in per_actor)
    kp = np.full((F, len(per_actor), 14, 3), np.nan)
    for a, frames in enumerate(per_actor):
        for f, cell in enumerate(frames):
            arr = np.asarray(cell[0] if cell.dtype == object and cell.size == 1 else cell)
            if arr.size == 0:
                continue
            if arr.shape != (14, 3):
                raise _bad(path, f"actor {a} frame {f} has shape {arr.shape}, not (14, 3)", fix)
            kp[f, a] = arr.astype(float)
    return GroundTruth("shelf", "shelf14", np.arange(F), np.arange(len(per_actor)), kp)


def read_panoptic_gt(path: str | Path) -> GroundTruth:
    """CMU Panoptic ``hdPose3d_stage1_coco19`` JSON: a folder or one file."""
    path = Path(path)
    files = [path] if path.is_file() else _panoptic_files(path)
    fix = "give a hdPose3d_stage1_coco19 folder or a body3DScene_<frame>.json"
    if not files:
        raise _bad(path, "no body3DScene_*.json files", fix)
    frames, bodies = [], []
    for f in files:
        nums = re.findall(r"\d+", f.stem)
        if not nums:
            raise _bad(f, "no frame number in the file name", fix)
        data = load_json(f)
        if not isinstance(data, dict) or not isinstance(data.get("bodies"), list):
            raise _bad(f, 'no "bodies" list', fix)
        people = {}
        for b in data["bodies"]:
            try:
                j = np.asarray(b["joints19"], dtype=float).reshape(19, 4)
                people[int(b["id"])] = joints19_to_coco23(j)
            except (KeyError, TypeError, ValueError) as err:
                raise _bad(f, f"a body without id / 19 x 4 joints19 ({err})", fix) from err
        frames.append(int(nums[-1]))
        bodies.append(people)
    ids = sorted({i for b in bodies for i in b})
    kp = np.full((len(files), len(ids), 23, 3), np.nan)
    for t, people in enumerate(bodies):
        for pid, k in people.items():
            kp[t, ids.index(pid)] = k
    return GroundTruth("panoptic", "coco23", np.array(frames), np.array(ids), kp, 29.97)


def _trc_floats(fields: list[str], path: Path, line_no: int) -> list[float]:
    try:
        return [float(v) if v.strip() else np.nan for v in fields]
    except ValueError as err:
        raise _bad(path, f"line {line_no}: {err}", "check the TRC file") from err


def read_trc(path: str | Path) -> TrcData:
    """Read a TRC file (Pose2Sim, OpenSim, Vicon/Qualisys exports): see :class:`TrcData`.

    Units ``mm`` are converted to metres; empty fields are NaN; blank lines are skipped.
    """
    path = Path(path)
    fix = "give a TRC file (PathFileType 4) as Pose2Sim or OpenSim writes it"
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as err:
        raise _bad(path, f"cannot read ({err.strerror or err})", fix) from err
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise _bad(path, "no TRC header (PathFileType ...)", fix)
    keys = lines[1].split("\t")
    values = lines[2].split("\t")
    header = dict(zip([k.strip() for k in keys], [v.strip() for v in values], strict=False))
    try:
        rate = float(header.get("DataRate") or header.get("CameraRate"))
    except (TypeError, ValueError) as err:
        raise _bad(path, "no DataRate in the header", fix) from err
    units = header.get("Units", "m").lower()
    scale = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}.get(units)
    if scale is None:
        raise _bad(path, f"unknown Units {units!r}", "TRC units must be m, cm or mm")
    names = tuple(n.strip() for n in lines[3].split("\t")[2::3] if n.strip())
    if not names:
        raise _bad(path, "no marker names on line 4", fix)
    M = len(names)
    frames, times, rows = [], [], []
    for no, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        nums = _trc_floats(line.split("\t"), path, no)
        nums = nums + [np.nan] * (2 + 3 * M - len(nums))
        if not np.isfinite(nums[0]):
            raise _bad(path, f"line {no}: no frame number", fix)
        frames.append(int(nums[0]))
        times.append(nums[1])
        rows.append(nums[2 : 2 + 3 * M])
    if not rows:
        raise _bad(path, "no data rows", fix)
    markers = np.asarray(rows, dtype=float).reshape(len(rows), M, 3) * scale
    return TrcData(names, np.array(frames), np.array(times), markers, rate)


def _trc_files(path: Path) -> list[Path]:
    if path.is_dir():
        files = natural_sorted(path.glob("*.trc"), key=lambda p: p.name)
        if not files:
            raise _bad(path, "no .trc files in the folder", "give a .trc file or a folder of them")
        return files
    return [path]


def read_trc_gt(path: str | Path, trc_axes: str = "pose2sim") -> GroundTruth:
    """Pose2Sim TRC file(s): one person per file, markers matched to COCO23 by name."""
    path = Path(path)
    if trc_axes not in ("pose2sim", "none"):
        raise ValueError(f"trc_axes must be 'pose2sim' or 'none', not {trc_axes!r}")
    data = [read_trc(f) for f in _trc_files(path)]
    frames = np.array(sorted({int(f) for d in data for f in d.frames}))
    kp = np.full((len(frames), len(data), 23, 3), np.nan)
    for p, (d, f) in enumerate(zip(data, _trc_files(path), strict=True)):
        cols = [(MARKER_TO_COCO23[n], m) for m, n in enumerate(d.names) if n in MARKER_TO_COCO23]
        if not cols:
            raise _bad(
                f, "no marker named as a COCO joint (Nose, LShoulder, ...)", "use Pose2Sim names"
            )
        xyz = d.markers if trc_axes == "none" else d.markers @ ZUP_TO_YUP  # = R^T x per row
        rows = np.searchsorted(frames, d.frames)
        for k, m in cols:
            kp[rows, p, k] = xyz[:, m]
    rate = data[0].rate if data else None
    return GroundTruth("trc", "coco23", frames, np.arange(len(data)), kp, rate)
