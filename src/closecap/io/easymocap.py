"""EasyMocap-compatible per-frame results: ``smpl/%06d.json`` and ``keypoints3d/%06d.json``.

``smpl/000012.json`` is a list with one object per person::

    [{"id": 0, "Rh": [[rx, ry, rz]], "Th": [[tx, ty, tz]],
      "poses": [[p0, ..., p_{3J-1}]], "shapes": [[b0, ..., b_{nb-1}]]}, ...]

(each value a list holding one list, as EasyMocap writes it; readers also
accept a flat list). ``Rh`` is the global rotation (axis-angle, radians),
``Th`` the global translation in metres, ``poses`` the per-joint axis-angle
with the root's three values zero, ``shapes`` the shape coefficients.

``keypoints3d/000012.json`` is a list ``[{"id": 0, "keypoints3d": [[x, y, z, c] * 25]}]``
with the 25 rows in OpenPose BODY_25 order, metres, in the calibration's world
frame; ``c`` is a confidence in [0, 1] (0 = not available).
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from closecap.errors import InputError
from closecap.io.atomic import atomic_write_json
from closecap.io.flat import flat_numbers
from closecap.io.jsonfile import load_json
from closecap.io.layouts import coco23_to_body25
from closecap.io.naming import natural_sorted
from closecap.types import BodyParams, FrameBodies

SMPL_DIR = "smpl"
KEYPOINTS3D_DIR = "keypoints3d"


def frame_file(out_dir: str | Path, kind: str, frame: int) -> Path:
    """``out_dir/kind/%06d.json`` for frame ``frame`` (kind = "smpl" or "keypoints3d")."""
    return Path(out_dir) / kind / f"{int(frame):06d}.json"


def _nested(values) -> list[list[float]]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if not np.isfinite(arr).all():
        raise ValueError("body parameters contain NaN or inf; refusing to write them")
    return [[float(v) for v in arr]]


def smpl_document(bodies: FrameBodies) -> list[dict]:
    """The ``smpl/%06d.json`` list for one frame."""
    return [
        {
            "id": int(b.id),
            "Rh": _nested(b.Rh),
            "Th": _nested(b.Th),
            "poses": _nested(b.poses),
            "shapes": _nested(b.shapes),
        }
        for b in bodies.people
    ]


def write_smpl_frame(out_dir: str | Path, bodies: FrameBodies) -> Path:
    """Write ``out_dir/smpl/%06d.json`` for ``bodies.frame`` atomically; returns the path."""
    path = frame_file(out_dir, SMPL_DIR, bodies.frame)
    atomic_write_json(path, smpl_document(bodies))
    return path


def _frame_from_name(path: Path) -> int:
    nums = re.findall(r"\d+", path.stem)
    if not nums:
        raise InputError(
            "file name has no frame number", path=path, fix="name frames like 000012.json"
        )
    return int(nums[-1])


def _vector(entry: dict, key: str, path: Path, i: int) -> np.ndarray:
    """``entry[key]`` as a flat float vector: a list of numbers, or a list holding one such
    list (EasyMocap's ``[[...]]``); InputError otherwise or when a value is NaN/inf."""
    if key not in entry:
        raise InputError(
            f'person {i} has no "{key}"', path=path, fix="write the file with closecap or EasyMocap"
        )
    value = entry[key]
    if isinstance(value, list) and len(value) == 1 and isinstance(value[0], list):
        value = value[0]
    arr = flat_numbers(value, path, f'person {i} "{key}"', fix="check the file is not corrupted")
    if not np.isfinite(arr).all():
        raise InputError(
            f'person {i}: "{key}" holds NaN or inf',
            path=path,
            fix="check the file is not corrupted",
        )
    return arr


_MAX_ID = 2**31 - 1


def _person_id(entry: dict, path: Path, i: int, seen: set[int]) -> int:
    """The person's ``id`` (default: its position): an integer in [0, 2**31) met once."""
    pid = entry.get("id", i)
    if type(pid) is not int or not 0 <= pid <= _MAX_ID:
        raise InputError(
            f"person {i}: id is {pid!r:.40}, not an integer in 0..{_MAX_ID}",
            path=path,
            fix="person ids are non-negative integers",
        )
    if pid in seen:
        raise InputError(
            f"person id {pid} appears twice", path=path, fix="give each person of a frame one id"
        )
    seen.add(pid)
    return pid


def read_smpl_frame(path: str | Path, frame: int | None = None) -> FrameBodies:
    """Read one ``smpl/%06d.json`` (frame number from the name unless given).

    Extra keys (EasyMocap's ``expression``, ...) go into ``BodyParams.extra``.
    """
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, list):
        raise InputError(
            "expected a list of people",
            path=path,
            fix="check this is an EasyMocap smpl/*.json file",
        )
    people = []
    seen: set[int] = set()
    for i, entry in enumerate(data):
        if not isinstance(entry, dict):
            raise InputError(f"person {i} is not an object", path=path, fix="check the file")
        pid = _person_id(entry, path, i, seen)
        rh, th = _vector(entry, "Rh", path, i), _vector(entry, "Th", path, i)
        if rh.size != 3 or th.size != 3:
            raise InputError(
                f"person {i}: Rh and Th need 3 numbers each", path=path, fix="check the file"
            )
        poses = _vector(entry, "poses", path, i)
        if poses.size % 3:
            raise InputError(
                f"person {i}: poses has {poses.size} numbers, not 3 per joint",
                path=path,
                fix="check the file",
            )
        extra = {k: v for k, v in entry.items() if k not in ("id", "Rh", "Th", "poses", "shapes")}
        people.append(
            BodyParams(
                id=pid,
                poses=poses,
                shapes=_vector(entry, "shapes", path, i),
                Rh=rh,
                Th=th,
                extra=extra,
            )
        )
    return FrameBodies(
        frame=_frame_from_name(path) if frame is None else int(frame), people=tuple(people)
    )


def keypoints3d_document(people: Mapping[int, np.ndarray]) -> list[dict]:
    """The ``keypoints3d/%06d.json`` list for {person id: keypoints}.

    keypoints: (23, 4) COCO23 x, y, z in metres + confidence (converted to
    BODY_25: Neck and MidHip are midpoints of shoulders / hips), or (25, 4)
    already in BODY_25 order.
    """
    out = []
    for pid, kps in sorted(people.items()):
        kps = np.asarray(kps, dtype=float)
        if kps.shape == (23, 4):
            kps = coco23_to_body25(kps)
        elif kps.shape != (25, 4):
            raise ValueError(f"person {pid}: keypoints must be (23, 4) or (25, 4), got {kps.shape}")
        kps = kps.copy()
        bad = ~np.isfinite(kps).all(axis=1)
        kps[bad] = 0.0  # a joint that could not be computed: confidence 0
        out.append({"id": int(pid), "keypoints3d": [[float(v) for v in row] for row in kps]})
    return out


def write_keypoints3d_frame(
    out_dir: str | Path, frame: int, people: Mapping[int, np.ndarray]
) -> Path:
    """Write ``out_dir/keypoints3d/%06d.json`` atomically (see :func:`keypoints3d_document`)."""
    path = frame_file(out_dir, KEYPOINTS3D_DIR, frame)
    atomic_write_json(path, keypoints3d_document(people))
    return path


def read_keypoints3d_frame(path: str | Path) -> dict[int, np.ndarray]:
    """Read one ``keypoints3d/%06d.json``: {person id: (25, 4) BODY_25 x, y, z, c}.

    Files with 3 columns (no confidence) get confidence 1.
    """
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, list):
        raise InputError(
            "expected a list of people",
            path=path,
            fix="check this is an EasyMocap keypoints3d/*.json file",
        )
    out: dict[int, np.ndarray] = {}
    for i, entry in enumerate(data):
        if not isinstance(entry, dict):
            raise InputError(f"person {i} is not an object", path=path, fix="check the file")
        pid = _person_id(entry, path, i, set(out))
        if "keypoints3d" not in entry:
            raise InputError(f'person {i} has no "keypoints3d"', path=path, fix="check the file")
        rows = entry["keypoints3d"]
        if not isinstance(rows, list) or not all(isinstance(r, list) for r in rows):
            raise InputError(
                f"person {i}: keypoints3d is not a list of rows x, y, z[, c]",
                path=path,
                fix="check the file is not corrupted",
            )
        widths = {len(r) for r in rows}
        if len(widths) > 1 or not widths <= {3, 4}:
            raise InputError(
                f"person {i}: keypoints3d must be rows of x, y, z[, c] "
                f"(found rows of {sorted(widths)} numbers)",
                path=path,
                fix="check the file",
            )
        flat = flat_numbers(
            [v for r in rows for v in r], path, f"person {i} keypoints3d", fix="check the file"
        )
        kps = flat.reshape(len(rows), widths.pop() if widths else 4)
        if not np.isfinite(kps).all():
            raise InputError(
                f"person {i}: keypoints3d holds NaN or inf",
                path=path,
                fix="write 0, 0, 0, 0 for a joint not available",
            )
        if kps.shape[1] == 3:
            kps = np.concatenate([kps, np.ones((len(kps), 1))], axis=1)
        out[pid] = kps
    return out


def read_smpl_dir(out_dir: str | Path) -> Iterator[FrameBodies]:
    """Every ``out_dir/smpl/*.json`` in frame order, one frame at a time."""
    folder = Path(out_dir) / SMPL_DIR
    if not folder.is_dir():
        raise InputError(
            "no smpl/ folder here",
            path=Path(out_dir),
            fix="point to a closecap or EasyMocap output folder",
        )
    for p in natural_sorted(folder.glob("*.json"), key=lambda p: p.name):
        yield read_smpl_frame(p)
