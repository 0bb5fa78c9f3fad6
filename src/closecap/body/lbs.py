"""Linear blend skinning (SMPL-style), pure array functions.

Conventions (those of SMPL): the rest pose has identity joint orientations;
joint ``j`` turns by ``R_j`` (axis-angle ``poses[3j:3j+3]``) relative to its
parent, about its *rest* position ``J_j`` (a linear function of the shaped rest
vertices). The root turns about its own rest position ``J_root``, which is not
moved. With ``G_j`` the 4x4 global transform of joint ``j``,

    G_root = [R_root | J_root],   G_j = G_parent(j) @ [R_j | J_j - J_parent(j)],
    v'     = sum_j w_vj * (Grot_j @ (v_posed - J_j) + Gt_j),

and the posed joints are ``Gt_j``. Shapes: ``B`` batch, ``V`` vertices,
``J`` joints, ``nb`` betas. Lengths in metres, angles in radians.
"""

from __future__ import annotations

import numpy as np


def tree_levels(parents: np.ndarray) -> list[np.ndarray]:
    """Joints grouped by depth, ``[roots, their children, ...]``; parents (J,), -1 at roots."""
    parents = np.asarray(parents, dtype=np.int64)
    depth = np.full(len(parents), -1)
    for _ in range(len(parents) + 1):
        for j, p in enumerate(parents):
            if depth[j] < 0 and (p < 0 or depth[p] >= 0):
                depth[j] = 0 if p < 0 else depth[p] + 1
    if (depth < 0).any():
        raise ValueError("kinematic tree has a cycle")
    return [np.flatnonzero(depth == d) for d in range(depth.max() + 1)]


def subtree_matrix(parents: np.ndarray) -> np.ndarray:
    """(J, J) 0/1 matrix ``S[j, i] = 1`` when joint j is i or a descendant of i."""
    parents = np.asarray(parents, dtype=np.int64)
    n = len(parents)
    s = np.zeros((n, n))
    for j in range(n):
        i = j
        while i >= 0:
            s[j, i] = 1.0
            i = parents[i]
    return s


def shape_blend(v_template: np.ndarray, shapedirs: np.ndarray, betas: np.ndarray) -> np.ndarray:
    """Shaped rest vertices; v_template (V, 3), shapedirs (V, 3, nb), betas (B, nb) -> (B, V, 3)."""
    v, _, nb = shapedirs.shape
    offs = (shapedirs.reshape(v * 3, nb) @ betas.T).T.reshape(-1, v, 3)
    return v_template[None] + offs


def pose_feature(rotmats: np.ndarray) -> np.ndarray:
    """SMPL pose-corrective input: (R_j - I) for j >= 1, row-major; (B, J, 3, 3) -> (B, (J-1)*9)."""
    b = rotmats.shape[0]
    return (rotmats[:, 1:] - np.eye(3)).reshape(b, -1)


def global_transforms(
    rotmats: np.ndarray, joints: np.ndarray, parents: np.ndarray, levels: list[np.ndarray],
    root_rot: np.ndarray | None = None, root_t: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Global rotation (B, J, 3, 3) and translation (B, J, 3) of every joint.

    rotmats: (B, J, 3, 3) local rotations; joints: (B, J, 3) rest joints. The optional
    root_rot (B, 3, 3) and root_t (B, 3) place the model in the world (``R(Rh)``, ``Th``):
    the result is then ``[root_rot | root_t] @ G_j``. Processes one tree level at a time,
    so the Python loop runs over depth (about 9 for SMPL), not over joints.
    """
    g_rot = np.empty_like(rotmats)
    g_t = np.empty_like(joints)
    roots = levels[0]
    if root_rot is None:
        g_rot[:, roots] = rotmats[:, roots]
        g_t[:, roots] = joints[:, roots]
    else:
        g_rot[:, roots] = root_rot[:, None] @ rotmats[:, roots]
        g_t[:, roots] = (root_rot[:, None] @ joints[:, roots, :, None])[..., 0] + root_t[:, None]
    offsets = (joints - joints[:, np.maximum(parents, 0)])[..., None]  # bone vectors
    for lvl in levels[1:]:
        p = parents[lvl]
        pr = g_rot[:, p]
        g_rot[:, lvl] = pr @ rotmats[:, lvl]
        g_t[:, lvl] = (pr @ offsets[:, lvl])[..., 0] + g_t[:, p]
    return g_rot, g_t


def skin(
    weights: np.ndarray, g_rot: np.ndarray, g_t: np.ndarray, joints: np.ndarray,
    v_posed: np.ndarray,
) -> np.ndarray:
    """Blend-skinned vertices (B, V, 3).

    weights (V, J); g_rot (B, J, 3, 3), g_t (B, J, 3) from :func:`global_transforms`;
    joints (B, J, 3) rest joints; v_posed (B, V, 3) rest vertices with correctives.
    """
    b, nj = g_t.shape[:2]
    a_t = g_t - np.einsum("bjcd,bjd->bjc", g_rot, joints)
    a = np.concatenate([g_rot, a_t[..., None]], axis=-1).reshape(b, nj, 12)
    t = (weights @ a).reshape(b, -1, 3, 4)  # (B, V, 3, 4) blended transforms
    return np.einsum("bvcd,bvd->bvc", t[..., :3], v_posed) + t[..., 3]
