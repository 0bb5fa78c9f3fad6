"""Keypoint layouts and explicit conversion tables to and from ``COCO23``.

Every reader converts into the project's one layout, ``COCO23`` (COCO-17 then
six foot points, :mod:`closecap.keypoints`), right at the edge; exports convert
back (OpenPose BODY_25 for EasyMocap-style output). The tables below are
written out by index on purpose, so a reader can check each row against the
layout's documentation; ``tests/test_io_layouts.py`` re-derives every table
from the joint names and checks they agree.

Layouts (``K`` keypoints, numbers per person in a flat ``x, y, c`` list):

=============  ====  =======  =====================================================
name           K     numbers  source
=============  ====  =======  =====================================================
``body25``     25    75       OpenPose BODY_25
``coco18``     18    54       OpenPose COCO (COCO-17 + Neck, OpenPose order)
``coco17``     17    51       MS-COCO keypoints (also YOLO, MMPose, AlphaPose COCO)
``coco23``     23    69       this project: COCO-17 + 6 foot points
``halpe26``    26    78       AlphaPose Halpe-26 (COCO-17 + head, neck, hip, feet)
``panoptic19`` 19    57       CMU Panoptic ``joints19`` (COCO-19)
``halpe136``   136   408      AlphaPose Halpe-136 (Halpe-26 body + face + hands)
``wholebody``  133   399      COCO-WholeBody (COCO-17 + feet + face + hands)
=============  ====  =======  =====================================================

A joint the source does not have comes out with every column 0 (so
confidence 0, "not detected"). Negative confidences (Panoptic writes -1 for a
missing joint) are clamped to 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from closecap.keypoints import COCO23_NAMES, NUM_KEYPOINTS

BODY25_NAMES: tuple[str, ...] = (
    "Nose",
    "Neck",
    "RShoulder",
    "RElbow",
    "RWrist",
    "LShoulder",
    "LElbow",
    "LWrist",
    "MidHip",
    "RHip",
    "RKnee",
    "RAnkle",
    "LHip",
    "LKnee",
    "LAnkle",
    "REye",
    "LEye",
    "REar",
    "LEar",
    "LBigToe",
    "LSmallToe",
    "LHeel",
    "RBigToe",
    "RSmallToe",
    "RHeel",
)
COCO18_NAMES: tuple[str, ...] = (
    "Nose",
    "Neck",
    "RShoulder",
    "RElbow",
    "RWrist",
    "LShoulder",
    "LElbow",
    "LWrist",
    "RHip",
    "RKnee",
    "RAnkle",
    "LHip",
    "LKnee",
    "LAnkle",
    "REye",
    "LEye",
    "REar",
    "LEar",
)
COCO17_NAMES: tuple[str, ...] = COCO23_NAMES[:17]
HALPE26_NAMES: tuple[str, ...] = (
    "Nose",
    "LEye",
    "REye",
    "LEar",
    "REar",
    "LShoulder",
    "RShoulder",
    "LElbow",
    "RElbow",
    "LWrist",
    "RWrist",
    "LHip",
    "RHip",
    "LKnee",
    "RKnee",
    "LAnkle",
    "RAnkle",
    "Head",
    "Neck",
    "Hip",
    "LBigToe",
    "RBigToe",
    "LSmallToe",
    "RSmallToe",
    "LHeel",
    "RHeel",
)
PANOPTIC19_NAMES: tuple[str, ...] = (
    "Neck",
    "Nose",
    "BodyCenter",
    "lShoulder",
    "lElbow",
    "lWrist",
    "lHip",
    "lKnee",
    "lAnkle",
    "rShoulder",
    "rElbow",
    "rWrist",
    "rHip",
    "rKnee",
    "rAnkle",
    "lEye",
    "lEar",
    "rEye",
    "rEar",
)

_ = -1  # "the source has no such joint"

# For each COCO23 joint (rows in COCO23 order), the index in the source layout.
#            nose leye reye lear rear lsho rsho lelb relb lwri rwri lhip rhip lkne rkne lank rank
#            lbtoe lstoe lheel rbtoe rstoe rheel
_TO_COCO23: dict[str, tuple[int, ...]] = {
    "coco23": tuple(range(23)),
    "coco17": tuple(range(17)) + (_, _, _, _, _, _),
    "wholebody": tuple(range(23)),  # COCO-WholeBody 17..22 are the same six foot points
    "body25": (0, 16, 15, 18, 17, 5, 2, 6, 3, 7, 4, 12, 9, 13, 10, 14, 11, 19, 20, 21, 22, 23, 24),
    "coco18": (0, 15, 14, 17, 16, 5, 2, 6, 3, 7, 4, 11, 8, 12, 9, 13, 10, _, _, _, _, _, _),
    "halpe26": tuple(range(17)) + (20, 22, 24, 21, 23, 25),
    "halpe136": tuple(range(17)) + (20, 22, 24, 21, 23, 25),
    "panoptic19": (1, 15, 17, 16, 18, 3, 9, 4, 10, 5, 11, 6, 12, 7, 13, 8, 14, _, _, _, _, _, _),
}

# For each joint of a target layout, where it comes from in COCO23: (i,) copies
# joint i, (i, j) is the midpoint of i and j with confidence min(c_i, c_j), and
# () is a joint COCO23 cannot provide (all columns 0).
_SHOULDERS, _HIPS = (5, 6), (11, 12)
_FROM_COCO23: dict[str, tuple[tuple[int, ...], ...]] = {
    "coco23": tuple((i,) for i in range(23)),
    "coco17": tuple((i,) for i in range(17)),
    "body25": (
        (0,),
        _SHOULDERS,
        (6,),
        (8,),
        (10,),
        (5,),
        (7,),
        (9,),
        _HIPS,
        (12,),
        (14,),
        (16,),
        (11,),
        (13,),
        (15,),
        (2,),
        (1,),
        (4,),
        (3,),
        (17,),
        (18,),
        (19,),
        (20,),
        (21,),
        (22,),
    ),
    "coco18": (
        (0,),
        _SHOULDERS,
        (6,),
        (8,),
        (10,),
        (5,),
        (7,),
        (9,),
        (12,),
        (14,),
        (16,),
        (11,),
        (13,),
        (15,),
        (2,),
        (1,),
        (4,),
        (3,),
    ),
    "halpe26": tuple((i,) for i in range(17))
    + ((), _SHOULDERS, _HIPS, (17,), (20,), (18,), (21,), (19,), (22,)),
    "panoptic19": (
        _SHOULDERS,
        (0,),
        _HIPS,
        (5,),
        (7,),
        (9,),
        (11,),
        (13,),
        (15,),
        (6,),
        (8,),
        (10,),
        (12,),
        (14,),
        (16,),
        (1,),
        (3,),
        (2,),
        (4,),
    ),
}


@dataclass(frozen=True)
class Layout:
    """A named keypoint layout: ``num_keypoints`` joints with ``names``."""

    name: str
    num_keypoints: int
    names: tuple[str, ...] | None  # None for the large whole-body layouts (only 23 rows used)

    @property
    def numbers_per_person(self) -> int:
        """Length of the flat ``x, y, c`` list of one person."""
        return 3 * self.num_keypoints


LAYOUTS: dict[str, Layout] = {
    "body25": Layout("body25", 25, BODY25_NAMES),
    "coco18": Layout("coco18", 18, COCO18_NAMES),
    "coco17": Layout("coco17", 17, COCO17_NAMES),
    "coco23": Layout("coco23", 23, COCO23_NAMES),
    "halpe26": Layout("halpe26", 26, HALPE26_NAMES),
    "panoptic19": Layout("panoptic19", 19, PANOPTIC19_NAMES),
    "halpe136": Layout("halpe136", 136, None),
    "wholebody": Layout("wholebody", 133, None),
}

_ALIASES = {
    "body25": "body25",
    "openpose": "body25",
    "op25": "body25",
    "coco18": "coco18",
    "openposecoco": "coco18",
    "coco17": "coco17",
    "coco": "coco17",
    "yolo": "coco17",
    "coco23": "coco23",
    "halpe26": "halpe26",
    "halpe": "halpe26",
    "alphapose": "halpe26",
    "panoptic19": "panoptic19",
    "panoptic": "panoptic19",
    "joints19": "panoptic19",
    "coco19": "panoptic19",
    "halpe136": "halpe136",
    "wholebody": "wholebody",
    "cocowholebody": "wholebody",
    "wholebody133": "wholebody",
}

_BY_COUNT = {layout.num_keypoints: name for name, layout in LAYOUTS.items()}


def layout_names() -> tuple[str, ...]:
    """Canonical names of every known layout."""
    return tuple(LAYOUTS)


def get_layout(name: str) -> Layout:
    """Layout by name or alias (case, ``_`` and ``-`` ignored); ValueError if unknown."""
    key = _ALIASES.get(name.lower().replace("_", "").replace("-", "").replace(" ", ""))
    if key is None:
        raise ValueError(f"unknown keypoint layout {name!r}; known: {', '.join(LAYOUTS)}")
    return LAYOUTS[key]


def layout_for_count(num_keypoints: int) -> str | None:
    """Layout name for a number of keypoints per person, or None if none has it."""
    return _BY_COUNT.get(int(num_keypoints))


def detect_layout(num_numbers: int, channels: int = 3) -> str | None:
    """Layout of a flat per-person list of ``num_numbers`` values (``channels`` per joint).

    75 -> body25, 54 -> coco18, 51 -> coco17, 78 -> halpe26, 69 -> coco23,
    57 -> panoptic19, 408 -> halpe136, 399 -> wholebody; None when no layout fits.
    """
    if num_numbers <= 0 or num_numbers % channels:
        return None
    return layout_for_count(num_numbers // channels)


def to_coco23_table(layout: str) -> np.ndarray:
    """(23,) int index into the source layout per COCO23 joint, -1 where missing."""
    name = get_layout(layout).name
    return np.array(_TO_COCO23[name], dtype=int)


def to_coco23(kps: np.ndarray, layout: str) -> np.ndarray:
    """Convert keypoints of ``layout`` into COCO23.

    kps: (..., K_src, C) with the confidence last (C = 3 for x, y, c in pixels,
        C = 4 for x, y, z, c). K_src must be the layout's keypoint count.
    Returns (..., 23, C) float64; joints the layout lacks are all 0, and negative
    confidences (a "missing" marker in some formats) become 0.
    """
    lay = get_layout(layout)
    kps = np.asarray(kps, dtype=float)
    if kps.ndim < 2 or kps.shape[-2] != lay.num_keypoints:
        raise ValueError(
            f"layout {lay.name} has {lay.num_keypoints} keypoints, got an array of shape "
            f"{kps.shape}"
        )
    table = np.array(_TO_COCO23[lay.name], dtype=int)
    out = np.zeros(kps.shape[:-2] + (NUM_KEYPOINTS, kps.shape[-1]))
    have = table >= 0
    out[..., have, :] = kps[..., table[have], :]
    out[..., -1] = np.maximum(out[..., -1], 0.0)
    return out


def from_coco23(kps: np.ndarray, layout: str) -> np.ndarray:
    """Convert COCO23 keypoints (..., 23, C) into ``layout`` (..., K, C).

    Joints the target has but COCO23 lacks are derived where that is standard:
    Neck = midpoint of the shoulders, MidHip / Hip / BodyCenter = midpoint of the
    hips, with confidence the smaller of the two. Halpe's ``Head`` top has no
    source and comes out as zeros. The whole-body layouts cannot be written.
    """
    lay = get_layout(layout)
    if lay.name not in _FROM_COCO23:
        raise ValueError(f"cannot convert COCO23 into {lay.name}")
    kps = np.asarray(kps, dtype=float)
    if kps.ndim < 2 or kps.shape[-2] != NUM_KEYPOINTS:
        raise ValueError(f"expected COCO23 keypoints (..., 23, C), got shape {kps.shape}")
    rows = _FROM_COCO23[lay.name]
    out = np.zeros(kps.shape[:-2] + (len(rows), kps.shape[-1]))
    for k, src in enumerate(rows):
        if len(src) == 1:
            out[..., k, :] = kps[..., src[0], :]
        elif len(src) == 2:
            a, b = kps[..., src[0], :], kps[..., src[1], :]
            out[..., k, :-1] = 0.5 * (a[..., :-1] + b[..., :-1])
            out[..., k, -1] = np.minimum(a[..., -1], b[..., -1])
    return out


def coco23_to_body25(kps: np.ndarray) -> np.ndarray:
    """COCO23 (..., 23, C) -> OpenPose BODY_25 (..., 25, C).

    Neck = mean of the shoulders, MidHip = mean of the hips (confidence = min of
    the two); the six foot points map to BODY_25's big toe, small toe and heel.
    """
    return from_coco23(kps, "body25")


def convert(kps: np.ndarray, src: str, dst: str) -> np.ndarray:
    """Convert (..., K_src, C) from layout ``src`` to ``dst`` through COCO23."""
    if get_layout(src).name == get_layout(dst).name:
        return np.asarray(kps, dtype=float).copy()
    return from_coco23(to_coco23(kps, src), dst)
