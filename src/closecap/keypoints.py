"""The project's one keypoint layout, ``COCO23``.

Every stage speaks it: detectors, readers of other formats, the tracker, the
body models' keypoint regressors and the fitter. It is COCO-17 followed by the
six COCO-WholeBody foot points. A detector that gives only COCO-17 leaves the
foot rows at confidence 0. Exports convert to OpenPose BODY_25 at the edge
(:mod:`closecap.io.layouts`).
"""

from __future__ import annotations

COCO23_NAMES: tuple[str, ...] = (
    "nose",
    "left_eye",
    "right_eye",
    "left_ear",
    "right_ear",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_big_toe",
    "left_small_toe",
    "left_heel",
    "right_big_toe",
    "right_small_toe",
    "right_heel",
)
NUM_KEYPOINTS = len(COCO23_NAMES)  # 23
COCO17 = slice(0, 17)

# Index of each keypoint's mirror image (left <-> right), for flip tests and swaps.
COCO23_FLIP: tuple[int, ...] = tuple(
    COCO23_NAMES.index(n.replace("left_", "@").replace("right_", "left_").replace("@", "right_"))
    for n in COCO23_NAMES
)

# Limbs for drawing and for the PCP metric: pairs of keypoint indices.
COCO23_LIMBS: tuple[tuple[int, int], ...] = (
    (5, 7),
    (7, 9),
    (6, 8),
    (8, 10),  # arms
    (11, 13),
    (13, 15),
    (12, 14),
    (14, 16),  # legs
    (5, 6),
    (11, 12),
    (5, 11),
    (6, 12),  # torso
    (0, 1),
    (0, 2),
    (1, 3),
    (2, 4),  # face
    (15, 17),
    (15, 18),
    (15, 19),
    (16, 20),
    (16, 21),
    (16, 22),  # feet
)
