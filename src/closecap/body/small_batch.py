"""Keypoints and their Jacobians for a few bodies (the fitter's case), in few NumPy calls.

The maths is that of :mod:`closecap.body.jacobian`; this is the kernel for small batches
(one to a few people, evaluated thousands of times per sequence), where the cost is the
number of NumPy calls, not arithmetic. Arrays are batch-first, joints in the tree's
level order (:class:`closecap.body.lbs.TreeOrder`), and every step is one call over all
joints or all (point, ancestor) pairs:

- world transforms by pointer jumping: each node's 4x4 transform is multiplied by its
  ancestor's 1, 2, 4, ... levels up, so a tree of depth D takes ``ceil(log2 D)``
  products over all joints instead of one per level;
- pair parts ``c_p = [Grot_j | Gt_j] [M_p + S_p beta; W_p]`` in one product, lever arms
  and the points in one matrix product over ``[c; t]``;
- every (point, ancestor) block ``-[d]x Omega_i`` as one batched 3x3 product;
- the dense result gathered from a small table of its nonzero columns.

See :mod:`closecap.body.batched` for large batches (components first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from closecap.body.jacobian import (
    FoldedPoints,
    finish_result_index,
    level_order_tables,
    shape_entries,
)
from closecap.body.lbs import TreeOrder
from closecap.body.rotation import (
    _SKEW_MAP,
    rotvec_to_rotmat,
    rotvec_to_rotmat_and_left_jacobian,
)

_NEG_SKEW = -_SKEW_MAP  # d (..., 3) @ _NEG_SKEW = -[d]x flattened
_EYE3 = np.eye(3)


@dataclass(frozen=True)
class TreePlan:
    """The kinematic tree for :func:`transforms`.

    perm/inv as in :class:`TreeOrder`; bone0 (J, 3) bone vectors ``J_j - J_parent(j)``
    (roots: ``J_root``) of the mean shape in metres, level order, and bone_js_t (nb, J*3)
    their shape derivative. Nodes: the J joints in level order, then ``[R(Rh) | Th]``
    (node J, every root's parent), then the identity (node J+1, its own parent). jumps:
    per pointer-jumping round the (J+2,) ancestor of each node; parent (J+1,) the parent
    node of each joint and of Rh (whose parent is the identity).
    """

    perm: np.ndarray
    inv: np.ndarray
    bone0: np.ndarray
    bone_js_t: np.ndarray
    jumps: tuple[np.ndarray, ...]
    parent: np.ndarray

    @property
    def num_joints(self) -> int:
        return len(self.perm)


def tree_plan(order: TreeOrder, j0: np.ndarray, js: np.ndarray) -> TreePlan:
    """Plan for a tree; j0 (J, 3) rest joints, js (J, 3, nb) their shape derivative."""
    nj, nb = js.shape[0], js.shape[2]
    bone = order.bone_matrix  # rows level order, columns joints
    parent = np.full(nj + 1, nj + 1)
    parent[: order.num_roots] = nj
    for start, stop, ppos in order.spans:
        parent[start:stop] = ppos
    anc = np.append(parent, nj + 1)
    anc[nj] = nj + 1
    jumps, reach = [], 1
    while reach <= len(order.spans) + 1:  # the deepest joint is spans + 1 nodes below [Rh|Th]
        jumps.append(anc)
        anc = anc[anc]
        reach *= 2
    return TreePlan(
        perm=order.perm,
        inv=order.inv,
        bone0=bone @ j0,
        bone_js_t=np.ascontiguousarray(np.einsum("ij,jcn->icn", bone, js).reshape(nj * 3, nb).T),
        jumps=tuple(jumps),
        parent=parent,
    )


@dataclass(frozen=True)
class Posed:
    """World transforms of a few bodies, batch-first, nodes as in :class:`TreePlan`.

    rot (B, J + 1, 3, 3) local rotations, then R(Rh); g (B, J + 2, 4, 4) world transforms
    (metres); omega (B, J + 1, 3, 3) = parent world rotation @ Jl(r_j), then Jl(Rh), or
    None when the transforms were made without derivatives.
    """

    rot: np.ndarray
    g: np.ndarray
    omega: np.ndarray | None

    def joints(self, tree: TreePlan) -> np.ndarray:
        """World joint positions (B, J, 3) in joint order."""
        return self.g[:, :, :3, 3][:, tree.inv]

    def local_rot(self, tree: TreePlan) -> np.ndarray:
        """Local rotations (B, J, 3, 3) in joint order."""
        return self.rot[:, tree.inv]

    def world_rot(self, tree: TreePlan) -> np.ndarray:
        """World rotations (B, J, 3, 3) in joint order."""
        return self.g[:, tree.inv, :3, :3]


def transforms(
    tree: TreePlan,
    poses: np.ndarray,
    betas: np.ndarray,
    rh: np.ndarray,
    th: np.ndarray,
    derivatives: bool = True,
) -> Posed:
    """World transforms; poses (B, J*3), betas (B, nb), Rh, Th (B, 3).

    ``derivatives=False`` skips ``omega`` (points only, no Jacobian).
    """
    b, nj = poses.shape[0], tree.num_joints
    rv = np.empty((b, nj + 1, 3), dtype=poses.dtype)
    rv[:, :nj] = poses.reshape(b, nj, 3)[:, tree.perm]
    rv[:, nj] = rh
    if derivatives:
        rot, jl = rotvec_to_rotmat_and_left_jacobian(rv)
    else:
        rot, jl = rotvec_to_rotmat(rv), None
    g = np.zeros((b, nj + 2, 4, 4), dtype=poses.dtype)
    g[:, : nj + 1, :3, :3] = rot
    g[:, :nj, :3, 3] = (betas @ tree.bone_js_t).reshape(b, nj, 3) + tree.bone0
    g[:, nj, :3, 3] = th
    g[:, nj + 1, :3, :3] = _EYE3
    g[..., 3, 3] = 1.0
    # (np.take gathers along an axis at half the cost of fancy indexing here)
    for anc in tree.jumps:  # after round k each node holds the product of 2^k levels
        g = np.matmul(np.take(g, anc, axis=1), g)
    omega = None if jl is None else np.matmul(np.take(g[:, :, :3, :3], tree.parent, axis=1), jl)
    return Posed(rot=rot, g=g, omega=omega)


@dataclass(frozen=True)
class PointPlan:
    """A folded point regressor arranged for :func:`points_jacobian`.

    Pairs p: pj (P,) level position of the joint; pS_t (nb, P*3) and pP_t (np, P*3) or
    None, columns (pair, component); pM (P, 3); pW (P,). lever (A + K, P + J + 1) maps
    ``[c; t]`` (t: joints in level order, then Th) to the lever arms of the ancestor
    pairs, then to the points; ai (A,) the pairs' joints (level positions, J: Rh).
    shape_mat (K*nb, (J+1)*3) maps world rotations (level order, then R(Rh)) to the shape
    Jacobian. Result: a table ``[blocks (pair, row, column) | shape (k, beta, component) |
    constants | 0]`` of ``num_cols`` columns and ``col_index`` (K*3*ncol,) the table column
    of each result entry; ``consts`` (C,) the constant columns.
    """

    num_points: int
    num_params: int
    pj: np.ndarray
    pS_t: np.ndarray
    pM: np.ndarray
    pW: np.ndarray
    pP_t: np.ndarray | None
    lever: np.ndarray
    ai: np.ndarray
    shape_mat: np.ndarray
    consts: np.ndarray
    num_cols: int
    col_index: np.ndarray


def point_plan(fp: FoldedPoints, tree: TreePlan) -> PointPlan:
    """Arrange a folded regressor for a few bodies (see :class:`PointPlan`)."""
    nk, nj, ncol = fp.num_points, fp.num_joints, fp.num_params
    na = len(fp.ak)
    inv_rh = np.append(tree.inv, nj)
    lever, shape_mat = level_order_tables(fp, inv_rh)
    col_index = np.full(nk * 3 * ncol, -1, dtype=np.int64)
    col_index[fp.aidx] = np.arange(9 * na)
    cols = shape_entries(fp, np.arange(nk))  # table columns (k, beta, component)
    col_index[cols] = 9 * na + np.arange(len(cols))
    consts, num_cols = finish_result_index(fp, col_index, 9 * na + len(cols))
    return PointPlan(
        num_points=nk,
        num_params=ncol,
        pj=tree.inv[fp.pj],
        pS_t=np.ascontiguousarray(fp.pS.T),
        pM=fp.pM[..., 0],
        pW=fp.pW[:, 0, 0],
        pP_t=None if fp.pP is None else np.ascontiguousarray(fp.pP.T),
        lever=np.concatenate([lever, np.pad(fp.ksum, ((0, 0), (0, nj + 1)))]),
        ai=inv_rh[fp.ai],
        shape_mat=shape_mat,
        consts=consts,
        num_cols=num_cols,
        col_index=col_index,
    )


def _pair_parts(
    plan: PointPlan, posed: Posed, betas: np.ndarray, pfeat: np.ndarray | None
) -> np.ndarray:
    """(B, P, 3) pair parts ``c_p = [Grot_j | Gt_j] @ [M_p + S_p beta + P_p pfeat; W_p]``."""
    b, npair = betas.shape[0], len(plan.pj)
    q = np.empty((b, npair, 4, 1), dtype=betas.dtype)
    q[:, :, :3, 0] = (betas @ plan.pS_t).reshape(b, npair, 3) + plan.pM
    if plan.pP_t is not None and pfeat is not None:
        q[:, :, :3, 0] += (pfeat @ plan.pP_t).reshape(b, npair, 3)
    q[:, :, 3, 0] = plan.pW
    return np.matmul(np.take(posed.g[:, :, :3], plan.pj, axis=1), q)[..., 0]


def points(
    plan: PointPlan, posed: Posed, betas: np.ndarray, pfeat: np.ndarray | None = None
) -> np.ndarray:
    """Points (B, K, 3) only; posed may come without derivatives."""
    npair = len(plan.pj)
    return plan.lever[len(plan.ai) :, :npair] @ _pair_parts(plan, posed, betas, pfeat)


def points_jacobian(
    plan: PointPlan, posed: Posed, betas: np.ndarray, pfeat: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Points (B, K, 3) and d points / d [poses, betas, Rh, Th] (B, K, 3, ncol), contiguous.

    betas (B, nb); pfeat (B, np) pose-corrective feature or None. Pose correctives are in
    the points, not in this Jacobian (see :func:`closecap.body.jacobian.corrective_jacobian`).
    """
    b, npair = betas.shape[0], len(plan.pj)
    nj, na, nk = posed.rot.shape[1] - 1, len(plan.ai), plan.num_points
    ct = np.empty((b, npair + nj + 1, 3), dtype=betas.dtype)
    ct[:, :npair] = _pair_parts(plan, posed, betas, pfeat)
    ct[:, npair:] = posed.g[:, : nj + 1, :3, 3]
    dvec = plan.lever @ ct  # (B, A + K, 3): lever arms, then the points
    table = np.empty((b, plan.num_cols), dtype=betas.dtype)
    skew = (dvec[:, :na] @ _NEG_SKEW.astype(dvec.dtype, copy=False)).reshape(b, na, 3, 3)
    np.matmul(
        skew, np.take(posed.omega, plan.ai, axis=1), out=table[:, : 9 * na].reshape(b, na, 3, 3)
    )
    rhs = posed.g[:, : nj + 1, :3, :3].transpose(1, 3, 2, 0).reshape((nj + 1) * 3, 3 * b)
    rs = (plan.shape_mat @ rhs).reshape(-1, 3, b)  # rows (k, beta), then (c, b)
    nsh = rs.shape[0] * 3
    table[:, 9 * na : 9 * na + nsh] = rs.transpose(2, 0, 1).reshape(b, nsh)
    table[:, 9 * na + nsh : -1] = plan.consts
    table[:, -1] = 0.0
    out = np.take(table, plan.col_index, axis=1).reshape(b, nk, 3, plan.num_params)
    return dvec[:, na:], out
