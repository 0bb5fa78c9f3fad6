"""Synthetic SMPL-layout models and an independent LBS reference, shared by the body tests.

The reference (:func:`reference_lbs`) is written from SMPL's published equations with
4x4 homogeneous matrices, one joint at a time, and scipy's rotations: it shares no
code with ``closecap.body``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

SMPL_PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
)


def random_parents(nj: int, rng) -> np.ndarray:
    parents = np.full(nj, -1)
    for j in range(1, nj):
        parents[j] = rng.integers(0, j)
    return parents


def make_model_arrays(nv=50, nj=5, nb=4, posedirs=True, parents=None, seed=0, keypoints=True):
    """Random SMPL-layout arrays (a dict of the .npz keys), rest mesh roughly 1.7 m tall."""
    rng = np.random.default_rng(seed)
    parents = random_parents(nj, rng) if parents is None else np.asarray(parents)
    v_template = rng.uniform([-0.3, 0.0, -0.15], [0.3, 1.7, 0.15], size=(nv, 3))
    jreg = np.zeros((nj, nv))
    for j in range(nj):
        idx = rng.choice(nv, size=min(8, nv), replace=False)
        w = rng.uniform(0.1, 1.0, len(idx))
        jreg[j, idx] = w / w.sum()
    weights = np.zeros((nv, nj))
    for v in range(nv):
        idx = rng.choice(nj, size=min(3, nj), replace=False)
        w = rng.uniform(0.1, 1.0, len(idx))
        weights[v, idx] = w / w.sum()
    kt = np.zeros((2, nj), dtype=np.uint32)
    kt[0] = np.where(parents < 0, 4294967295, parents).astype(np.uint32)
    kt[1] = np.arange(nj)
    data = {
        "v_template": v_template,
        "shapedirs": rng.normal(scale=0.02, size=(nv, 3, nb)),
        "J_regressor": jreg,
        "weights": weights,
        "kintree_table": kt,
        "f": rng.integers(0, nv, size=(2 * nv, 3)),
    }
    if posedirs:
        data["posedirs"] = rng.normal(scale=0.01, size=(nv, 3, (nj - 1) * 9))
    if keypoints:
        kreg = np.zeros((23, nv))
        for k in range(23):
            idx = rng.choice(nv, size=min(5, nv), replace=False)
            w = rng.uniform(0.1, 1.0, len(idx))
            kreg[k, idx] = w / w.sum()
        data["keypoint_regressor"] = kreg
    return data


def make_smpl_arrays(seed=0, posedirs=True, nb=10):
    """A random model with SMPL's sizes (6,890 vertices, 24 joints) and no keypoint regressor."""
    return make_model_arrays(
        nv=6890, nj=24, nb=nb, posedirs=posedirs, parents=SMPL_PARENTS, seed=seed, keypoints=False
    )


def reference_lbs(data, poses, betas, Rh, Th):
    """Independent SMPL forward for one body: vertices (V, 3), joints (J, 3), world frame."""
    kt = np.asarray(data["kintree_table"]).astype(np.int64)
    parents = np.where(kt[0] >= len(kt[0]), -1, kt[0])
    nb = len(betas)
    v_shaped = data["v_template"] + data["shapedirs"][:, :, :nb] @ betas
    jrest = data["J_regressor"] @ v_shaped
    rots = Rotation.from_rotvec(np.asarray(poses).reshape(-1, 3)).as_matrix()
    v_posed = v_shaped
    if "posedirs" in data:
        feat = np.concatenate([(r - np.eye(3)).ravel() for r in rots[1:]])
        v_posed = v_shaped + data["posedirs"] @ feat
    nj = len(parents)
    glob = [None] * nj
    for j in range(nj):  # parents precede children in these files
        local = np.eye(4)
        local[:3, :3] = rots[j]
        local[:3, 3] = jrest[j] - (jrest[parents[j]] if parents[j] >= 0 else 0)
        glob[j] = local if parents[j] < 0 else glob[parents[j]] @ local
    world = np.eye(4)
    world[:3, :3] = Rotation.from_rotvec(Rh).as_matrix()
    world[:3, 3] = Th
    skin = []
    for j in range(nj):
        unrest = np.eye(4)
        unrest[:3, 3] = -jrest[j]
        skin.append(world @ glob[j] @ unrest)
    skin = np.stack(skin)  # (J, 4, 4)
    w = data["weights"] / data["weights"].sum(1, keepdims=True)
    blended = np.einsum("vj,jab->vab", w, skin)
    vh = np.concatenate([v_posed, np.ones((len(v_posed), 1))], axis=1)
    verts = np.einsum("vab,vb->va", blended, vh)[:, :3]
    joints = np.stack([(world @ g)[:3, 3] for g in glob])
    return verts, joints


def test_reference_zero_pose_is_shaped_rest_mesh():
    data = make_model_arrays(seed=3)
    betas = np.array([0.5, -1.0, 0.2, 0.0])
    v, _ = reference_lbs(data, np.zeros(15), betas, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(v, data["v_template"] + data["shapedirs"] @ betas, atol=1e-12)
