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

from dataclasses import dataclass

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
    return (rotmats[:, 1:] - np.eye(3, dtype=rotmats.dtype)).reshape(b, -1)


@dataclass(frozen=True)
class TreeOrder:
    """Joints reordered level by level, so each level is one contiguous slice.

    perm (J,): joint at each position; inv (J,): position of each joint; spans: per level
    below the roots ``(start, stop, parent_positions)``; num_roots: size of level 0.
    """

    perm: np.ndarray
    inv: np.ndarray
    spans: tuple[tuple[int, int, np.ndarray], ...]
    num_roots: int
    parents: np.ndarray
    bone_matrix: np.ndarray  # (J, J): bone vectors J_j - J_parent(j) (root: J_root), in perm order


def tree_order(parents: np.ndarray) -> TreeOrder:
    """The level-by-level order of a kinematic tree (see :class:`TreeOrder`)."""
    parents = np.asarray(parents, dtype=np.int64)
    levels = tree_levels(parents)
    perm = np.concatenate(levels)
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    spans, start = [], len(levels[0])
    for lvl in levels[1:]:
        spans.append((start, start + len(lvl), inv[parents[lvl]]))
        start += len(lvl)
    bones = np.eye(len(parents))
    child = np.flatnonzero(parents >= 0)
    bones[child, parents[child]] = -1.0
    return TreeOrder(
        perm=perm,
        inv=inv,
        spans=tuple(spans),
        num_roots=len(levels[0]),
        parents=parents,
        bone_matrix=bones[perm],
    )


def global_transforms(
    rotmats: np.ndarray,
    joints: np.ndarray,
    order: TreeOrder,
    root_rot: np.ndarray | None = None,
    root_t: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Global rotation (B, J, 3, 3) and translation (B, J, 3) of every joint.

    rotmats: (B, J, 3, 3) local rotations; joints: (B, J, 3) rest joints; order from
    :func:`tree_order`. The optional root_rot (B, 3, 3) and root_t (B, 3) place the model
    in the world (``R(Rh)``, ``Th``): the result is then ``[root_rot | root_t] @ G_j``.
    Homogeneous 4x4 locals ``[R_j | J_j - J_parent]`` are chained one tree level at a
    time (about 9 products for SMPL's tree), each level a contiguous slice.
    """
    b, nj = rotmats.shape[:2]
    local = np.zeros((b, nj, 4, 4), dtype=rotmats.dtype)
    local[..., :3, :3] = rotmats[:, order.perm]
    local[..., :3, 3] = order.bone_matrix @ joints
    local[..., 3, 3] = 1.0
    g = np.empty_like(local)
    nr = order.num_roots
    if root_rot is None:
        g[:, :nr] = local[:, :nr]
    else:
        world = np.zeros((b, 1, 4, 4), dtype=rotmats.dtype)
        world[:, 0, :3, :3] = root_rot
        world[:, 0, :3, 3] = root_t
        world[:, 0, 3, 3] = 1.0
        np.matmul(world, local[:, :nr], out=g[:, :nr])
    for start, stop, ppos in order.spans:
        np.matmul(g[:, ppos], local[:, start:stop], out=g[:, start:stop])
    g = g[:, order.inv]
    return g[..., :3, :3], g[..., :3, 3]


def skin(
    weights: np.ndarray,
    g_rot: np.ndarray,
    g_t: np.ndarray,
    joints: np.ndarray,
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
