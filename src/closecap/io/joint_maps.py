"""Joint correspondences between closecap's layouts and the ground-truth / export marker sets.

One table per outside layout, written out by hand so each row can be checked against the
layout's documentation (``tests/test_eval_cli.py`` re-derives the name tables from
:mod:`closecap.io.layouts`):

* **Pose2Sim markers** (TRC export and TRC ground truth): the marker names and order
  Pose2Sim's ``skeletons.py`` gives its ``BODY_25`` and ``HALPE_26`` trees (the order of
  ``RenderTree``, which is the column order of the ``.trc`` files Pose2Sim writes and of
  its OpenSim marker sets ``Markers_Body25.xml`` / ``Markers_Halpe26.xml``). Eyes and ears
  are not Pose2Sim markers.
* **Shelf / Campus 14 joints** (``actorsGT.mat``): :data:`SHELF14_NAMES` and the COCO
  index of joints 0..11 (:data:`COCO_TO_SHELF12`); the two head joints are synthesised by
  :func:`closecap.eval.metrics.coco_to_shelf14`.
* **CMU Panoptic ``joints19``**: see ``panoptic19`` in :mod:`closecap.io.layouts`.
* **closecap synth** ``gt.npz``: COCO23, the project layout itself.
"""

from __future__ import annotations

# Pose2Sim BODY_25 tree (skeletons.py), as (marker name, OpenPose BODY_25 index).
POSE2SIM_BODY25: tuple[tuple[str, int], ...] = (
    ("CHip", 8),
    ("RHip", 9),
    ("RKnee", 10),
    ("RAnkle", 11),
    ("RBigToe", 22),
    ("RSmallToe", 23),
    ("RHeel", 24),
    ("LHip", 12),
    ("LKnee", 13),
    ("LAnkle", 14),
    ("LBigToe", 19),
    ("LSmallToe", 20),
    ("LHeel", 21),
    ("Neck", 1),
    ("Nose", 0),
    ("RShoulder", 2),
    ("RElbow", 3),
    ("RWrist", 4),
    ("LShoulder", 5),
    ("LElbow", 6),
    ("LWrist", 7),
)

# Pose2Sim HALPE_26 tree, as (marker name, Halpe-26 index).
POSE2SIM_HALPE26: tuple[tuple[str, int], ...] = (
    ("Hip", 19),
    ("RHip", 12),
    ("RKnee", 14),
    ("RAnkle", 16),
    ("RBigToe", 21),
    ("RSmallToe", 23),
    ("RHeel", 25),
    ("LHip", 11),
    ("LKnee", 13),
    ("LAnkle", 15),
    ("LBigToe", 20),
    ("LSmallToe", 22),
    ("LHeel", 24),
    ("Neck", 18),
    ("Head", 17),
    ("Nose", 0),
    ("RShoulder", 6),
    ("RElbow", 8),
    ("RWrist", 10),
    ("LShoulder", 5),
    ("LElbow", 7),
    ("LWrist", 9),
)

# COCO23 index of each Pose2Sim / OpenPose marker name that is a COCO23 joint. CHip, Hip,
# Neck and Head are derived points (midpoints, head top) with no COCO23 joint.
MARKER_TO_COCO23: dict[str, int] = {
    "Nose": 0,
    "LEye": 1,
    "REye": 2,
    "LEar": 3,
    "REar": 4,
    "LShoulder": 5,
    "RShoulder": 6,
    "LElbow": 7,
    "RElbow": 8,
    "LWrist": 9,
    "RWrist": 10,
    "LHip": 11,
    "RHip": 12,
    "LKnee": 13,
    "RKnee": 14,
    "LAnkle": 15,
    "RAnkle": 16,
    "LBigToe": 17,
    "LSmallToe": 18,
    "LHeel": 19,
    "RBigToe": 20,
    "RSmallToe": 21,
    "RHeel": 22,
}

# Shelf/Campus 14-joint layout used by the common evaluation code (mvpose, VoxelPose).
SHELF14_NAMES: tuple[str, ...] = (
    "right_ankle",
    "right_knee",
    "right_hip",
    "left_hip",
    "left_knee",
    "left_ankle",
    "right_wrist",
    "right_elbow",
    "right_shoulder",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "bottom_head",
    "top_head",
)
# COCO index of Shelf joints 0..11 (COCO-17 order, which COCO23 starts with).
COCO_TO_SHELF12: tuple[int, ...] = (16, 14, 12, 11, 13, 15, 10, 8, 6, 5, 7, 9)


def pose2sim_markers(layout: str = "body25") -> tuple[tuple[str, int], ...]:
    """The Pose2Sim marker set ``body25`` or ``halpe26``: (name, index in that layout)."""
    sets = {"body25": POSE2SIM_BODY25, "halpe26": POSE2SIM_HALPE26}
    if layout not in sets:
        raise ValueError(f"no Pose2Sim marker set {layout!r}; known: {', '.join(sets)}")
    return sets[layout]
