"""COCO23 keypoints for SMPL-topology meshes (6,890 vertices, 24 joints).

The keypoint regressor is a sparse ``(23, V)`` matrix applied to the *posed*
vertices. Rows of joints (shoulders, elbows, wrists, hips, knees, ankles) are
SMPL's own ``J_regressor`` rows, i.e. the joint regressor applied to the posed
mesh (the usual practice for SMPL keypoints; it differs from the kinematic
joint by a few millimetres under strong bending). Face and foot rows pick one
vertex each.

Vertex indices (0-based, SMPL/SMPL-H body topology), as listed in the public
``vertex_ids`` table of the ``smplx`` package (numbers only; no code is taken):
nose 332, left eye 2800, right eye 6260, left ear 583, right ear 4071,
left big toe 3216, left small toe 3226, left heel 3387, right big toe 6617,
right small toe 6624, right heel 6787. SMPL's left is the subject's left
(+x in SMPL's rest frame). They could not be checked against a real SMPL mesh
here (none is redistributable); ``tests/test_body_io.py`` checks the mapping
against a file of the same layout and the indices' left/right mirror order.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from closecap.keypoints import COCO23_NAMES

SMPL_NUM_VERTICES = 6890
SMPL_NUM_JOINTS = 24
SMPL_JOINT_NAMES: tuple[str, ...] = (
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

# COCO23 name -> ("joint", SMPL joint index) or ("vertex", SMPL vertex index)
SMPL_COCO23_SOURCE: dict[str, tuple[str, int]] = {
    "nose": ("vertex", 332),
    "left_eye": ("vertex", 2800),
    "right_eye": ("vertex", 6260),
    "left_ear": ("vertex", 583),
    "right_ear": ("vertex", 4071),
    "left_shoulder": ("joint", 16),
    "right_shoulder": ("joint", 17),
    "left_elbow": ("joint", 18),
    "right_elbow": ("joint", 19),
    "left_wrist": ("joint", 20),
    "right_wrist": ("joint", 21),
    "left_hip": ("joint", 1),
    "right_hip": ("joint", 2),
    "left_knee": ("joint", 4),
    "right_knee": ("joint", 5),
    "left_ankle": ("joint", 7),
    "right_ankle": ("joint", 8),
    "left_big_toe": ("vertex", 3216),
    "left_small_toe": ("vertex", 3226),
    "left_heel": ("vertex", 3387),
    "right_big_toe": ("vertex", 6617),
    "right_small_toe": ("vertex", 6624),
    "right_heel": ("vertex", 6787),
}


def is_smpl_topology(num_vertices: int, num_joints: int) -> bool:
    """SMPL (24 joints) or SMPL-H (52: SMPL's first 22 body joints, then the fingers)."""
    return num_vertices == SMPL_NUM_VERTICES and num_joints in (SMPL_NUM_JOINTS, 52)


def smpl_keypoint_regressor(j_regressor) -> sp.csr_matrix:
    """COCO23 regressor (23, 6890) over posed SMPL vertices from SMPL's J_regressor (24, 6890)."""
    jr = sp.csr_matrix(j_regressor)
    rows = []
    for name in COCO23_NAMES:
        kind, idx = SMPL_COCO23_SOURCE[name]
        if kind == "joint":
            rows.append(jr[idx])
        else:
            rows.append(sp.csr_matrix(([1.0], ([0], [idx])), shape=(1, jr.shape[1])))
    out = sp.vstack(rows).tocsr()
    out.eliminate_zeros()
    return out.astype(np.float64)
