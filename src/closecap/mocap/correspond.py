"""Correspondence tables: mocap joints -> body-model joints, per skeleton family.

Model joints are named in the SMPL-like canonical set below (``left_knee``,
...); a model whose names differ maps onto it through :func:`canonical_name`.
Each table row is ``(model joint, mocap joint, weight)``. A *direction* row
``(model joint, (mocap from, mocap to), weight)`` places the target for an
extremity (feet, hands) along the mocap segment at the model's own bone length,
since the mocap has no joint at the same place (e.g. the DAZ skeleton of the
salsa files has a toe tip but no ball-of-foot joint).

Weights: limbs 1; feet 0.7, hands 0.5 (direction rows); head 0.7; the pelvis
0.1 and the neck 0.3, because their definitions differ most between skeletons
(the CMU root sits ~10 cm above the hip centres, the default model's pelvis
~2 cm): weighted fully they pull the hips and shoulders off by centimetres.

Families (detected from the joint names):

- ``cmu_asf``: the CMU ASF tree (ASF/AMC files and the expmap clips): joints at
  bone starts, ``lfemur`` = hip, ``ltibia`` = knee, ``lfoot`` = ankle.
- ``cmu_bvh``: cgspeed BVH conversions (``LeftHip``, ``LeftKnee``, ...).
- ``daz``: the DAZ/Poser BVH naming of the salsa files (``lThigh``, ``lShin``, ...).
"""

from __future__ import annotations

import re

from closecap.errors import InputError

CANONICAL_JOINTS: tuple[str, ...] = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
)

# Extra spellings seen in body-model files, after lower-casing and removing "_", "-", " ".
_ALIASES = {
    "hips": "pelvis",
    "root": "pelvis",
    "hip": "pelvis",
    "lhip": "left_hip",
    "rhip": "right_hip",
    "leftupleg": "left_hip",
    "rightupleg": "right_hip",
    "lknee": "left_knee",
    "rknee": "right_knee",
    "leftleg": "left_knee",
    "rightleg": "right_knee",
    "lankle": "left_ankle",
    "rankle": "right_ankle",
    "lfoot": "left_foot",
    "rfoot": "right_foot",
    "lefttoebase": "left_foot",
    "righttoebase": "right_foot",
    "lefttoe": "left_foot",
    "righttoe": "right_foot",
    "lcollar": "left_collar",
    "rcollar": "right_collar",
    "leftclavicle": "left_collar",
    "rightclavicle": "right_collar",
    "lshoulder": "left_shoulder",
    "rshoulder": "right_shoulder",
    "leftarm": "left_shoulder",
    "rightarm": "right_shoulder",
    "lelbow": "left_elbow",
    "relbow": "right_elbow",
    "leftforearm": "left_elbow",
    "rightforearm": "right_elbow",
    "lwrist": "left_wrist",
    "rwrist": "right_wrist",
    "lhand": "left_hand",
    "rhand": "right_hand",
    "spine": "spine1",
    "spine01": "spine1",
    "spine02": "spine2",
    "spine03": "spine3",
    "neck01": "neck",
}


def canonical_name(name: str) -> str | None:
    """Canonical joint name for a model joint name, or None if it is none of them."""
    low = name.lower()
    if low in CANONICAL_JOINTS:
        return low
    key = re.sub(r"[^a-z0-9]", "", low)
    for c in CANONICAL_JOINTS:
        if key == c.replace("_", ""):
            return c
    return _ALIASES.get(key)


def _sided(rows_left: list, left: str, right: str) -> list:
    """Mirror left-side rows to the right side by replacing name prefixes."""
    out = []
    for model_j, mocap_j, w in rows_left:
        out.append((model_j, mocap_j, w))
        mj = model_j.replace("left_", "right_")
        if isinstance(mocap_j, tuple):
            mm = tuple(_swap(m, left, right) for m in mocap_j)
        else:
            mm = _swap(mocap_j, left, right)
        out.append((mj, mm, w))
    return out


def _swap(name: str, left: str, right: str) -> str:
    return right + name[len(left) :] if name.startswith(left) else name


TABLES: dict[str, list] = {
    "cmu_asf": [
        ("pelvis", "root", 0.1),
        ("neck", "lowerneck", 0.3),
        ("head", "head", 0.7),
    ]
    + _sided(
        [
            ("left_hip", "lfemur", 1.0),
            ("left_knee", "ltibia", 1.0),
            ("left_ankle", "lfoot", 1.0),
            ("left_foot", "ltoes", 0.7),
            ("left_shoulder", "lhumerus", 1.0),
            ("left_elbow", "lradius", 1.0),
            ("left_wrist", "lwrist", 1.0),
            ("left_hand", ("lwrist", "lfingers"), 0.5),
        ],
        "l",
        "r",
    ),
    "cmu_bvh": [
        ("pelvis", "Hips", 0.1),
        ("neck", "lowerneck", 0.3),
        ("head", "Head", 0.7),
    ]
    + _sided(
        [
            ("left_hip", "LeftHip", 1.0),
            ("left_knee", "LeftKnee", 1.0),
            ("left_ankle", "LeftAnkle", 1.0),
            ("left_foot", "LeftToe", 0.7),
            ("left_shoulder", "LeftShoulder", 1.0),
            ("left_elbow", "LeftElbow", 1.0),
            ("left_wrist", "LeftWrist", 1.0),
            ("left_hand", ("LeftWrist", "LFingers"), 0.5),
        ],
        "Left",
        "Right",
    ),
    "daz": [
        ("pelvis", "hip", 0.1),
        ("neck", "neck", 0.3),
        ("head", "head", 0.7),
    ]
    + _sided(
        [
            ("left_hip", "lThigh", 1.0),
            ("left_knee", "lShin", 1.0),
            ("left_ankle", "lFoot", 1.0),
            ("left_foot", ("lFoot", "lFoot_end"), 0.7),
            ("left_shoulder", "lShldr", 1.0),
            ("left_elbow", "lForeArm", 1.0),
            ("left_wrist", "lHand", 1.0),
            ("left_hand", ("lHand", "lMid1"), 0.5),
        ],
        "l",
        "r",
    ),
}
# The cgspeed BVH names its hand end "LFingers"/"RFingers" (capital L/R), fix the mirror.
TABLES["cmu_bvh"] = [
    (
        m,
        tuple("RFingers" if x == "LFingers" and m.startswith("right") else x for x in j)
        if isinstance(j, tuple)
        else j,
        w,
    )
    for m, j, w in TABLES["cmu_bvh"]
]

_MARKERS = {"cmu_asf": "lfemur", "cmu_bvh": "LeftHip", "daz": "lThigh"}


def detect_family(joint_names: tuple[str, ...]) -> str:
    """Skeleton family of a mocap clip from its joint names (see module docstring)."""
    names = set(joint_names)
    for fam, marker in _MARKERS.items():
        if marker in names:
            return fam
    raise InputError(
        "unknown mocap skeleton: no lfemur, LeftHip or lThigh joint",
        fix="retargeting knows the CMU ASF, cgspeed BVH and DAZ (salsa) skeletons; "
        "add a table to closecap.mocap.correspond.TABLES for others",
    )
