"""OpenPose JSON: one file per image, ``<view>/<name>_<frame>_keypoints.json``.

Layout of a file (OpenPose 1.x)::

    {"version": 1.3,
     "people": [{"person_id": [-1],
                 "pose_keypoints_2d": [x0, y0, c0, x1, y1, c1, ...],
                 "face_keypoints_2d": [], "hand_left_keypoints_2d": [], ...}]}

``pose_keypoints_2d`` holds BODY_25 (75 numbers), COCO-18 (54) or COCO-17 (51)
keypoints, told apart by length unless a layout is given. closecap's own
writer adds two fields that its readers honour when present:
``"closecap_box": [x0, y0, x1, y1]`` (pixels) and ``"closecap_score": s``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from closecap.errors import InputError
from closecap.io.atomic import atomic_write_json
from closecap.io.flat import person_from_flat, person_to_flat
from closecap.io.jsonfile import load_json
from closecap.io.layouts import get_layout
from closecap.types import Person2D

OPENPOSE_SUFFIX = "_keypoints.json"
WRITABLE_LAYOUTS = ("body25", "coco18", "coco17", "coco23", "halpe26")


def parse_openpose(
    data, path: str | Path, layout: str | None = None
) -> tuple[tuple[Person2D, ...], set[str]]:
    """People of one parsed OpenPose JSON document, in COCO23; plus the layouts found."""
    if not isinstance(data, dict) or not isinstance(data.get("people"), list):
        raise InputError(
            'not an OpenPose keypoint file (no "people" list)',
            path=path,
            fix="point to OpenPose *_keypoints.json files, or an AlphaPose/COCO results file",
        )
    people = []
    found: set[str] = set()
    for i, entry in enumerate(data["people"]):
        if not isinstance(entry, dict):
            raise InputError(
                f"people[{i}] is not an object", path=path, fix="check the file is not corrupted"
            )
        if "pose_keypoints_2d" not in entry:
            raise InputError(
                f'people[{i}] has no "pose_keypoints_2d"',
                path=path,
                fix="write body keypoints with OpenPose (--write_json)",
            )
        values = entry["pose_keypoints_2d"]
        if isinstance(values, list) and not values:  # OpenPose writes [] for parts not run
            continue
        person, name = person_from_flat(
            values,
            path,
            layout=layout,
            box=entry.get("closecap_box"),
            score=entry.get("closecap_score"),
            what=f"people[{i}].pose_keypoints_2d",
            person=f"people[{i}]",
            box_name="closecap_box",
            score_name="closecap_score",
        )
        people.append(person)
        found.add(name)
    return tuple(people), found


def read_openpose_frame(path: str | Path, layout: str | None = None) -> tuple[Person2D, ...]:
    """Read one OpenPose ``*_keypoints.json`` file.

    layout: force a layout (name or alias) instead of detecting it from the length.
    Returns the people of that image, keypoints (23, 3) in COCO23, pixels.
    """
    return parse_openpose(load_json(path, allow_nan=True), path, layout)[0]


def openpose_document(people: Sequence[Person2D], layout: str = "body25") -> dict:
    """The OpenPose JSON document (a dict) for ``people``, keypoints in ``layout``."""
    name = get_layout(layout).name
    if name not in WRITABLE_LAYOUTS:
        raise ValueError(f"cannot write OpenPose files in layout {name}; use {WRITABLE_LAYOUTS}")
    out = []
    for p in people:
        entry = {
            "person_id": [-1],
            "pose_keypoints_2d": person_to_flat(p, name),
            "face_keypoints_2d": [],
            "hand_left_keypoints_2d": [],
            "hand_right_keypoints_2d": [],
            "pose_keypoints_3d": [],
            "face_keypoints_3d": [],
            "hand_left_keypoints_3d": [],
            "hand_right_keypoints_3d": [],
        }
        if p.box is not None:
            entry["closecap_box"] = [float(v) for v in p.box]
        entry["closecap_score"] = float(p.score)
        out.append(entry)
    return {"version": 1.3, "people": out}


def write_openpose_frame(
    path: str | Path, people: Sequence[Person2D], layout: str = "body25"
) -> Path:
    """Write one OpenPose JSON file atomically (parent folders are created).

    people: COCO23 Person2D records. layout: ``body25`` (default, Neck and MidHip
    derived from shoulders and hips), ``coco17``, ``coco18``, ``coco23`` or
    ``halpe26``. Box and score go into ``closecap_box`` / ``closecap_score``.
    """
    path = Path(path)
    atomic_write_json(path, openpose_document(people, layout))
    return path


def openpose_name(view: str, frame: int) -> str:
    """OpenPose's file name for ``frame`` of ``view``: ``cam01_000000000012_keypoints.json``."""
    return f"{view}_{frame:012d}{OPENPOSE_SUFFIX}"
