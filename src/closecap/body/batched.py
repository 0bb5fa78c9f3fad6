"""Keypoints and their Jacobians for large batches, with the components first.

The maths is that of :mod:`closecap.body.jacobian` (folded regressor, world-frame
rotation derivatives ``Omega_i``, lever arms ``C_ki - Wsub_ki Gt_i``); only the memory
layout differs. For a batch of ``B`` people every array keeps its matrix or vector
components outermost and the batch innermost: rotations ``(3, 3, N, B)``, points
``(3, N, B)``. Each component is then one contiguous ``(N, B)`` block, so an
elementwise pass runs over ``N * B`` values at once and a 3x3 product is one ``einsum``
pass; NumPy's per-call cost, which dominates batch-first layouts at this size, is paid a
few dozen times per batch instead of per joint (see :mod:`closecap.body.small_batch` for
a few bodies).

Joints are stored in the tree's level order (:class:`closecap.body.lbs.TreeOrder`) so
that each level of the kinematic chain is a slice, with ``Rh`` as one more entry after
the last joint (a joint above the root, turning about ``Th``).

The dense result (B, K, 3, ncol) is mostly zeros (a point does not depend on joints that
are not its ancestors); it is assembled in one row gather from a small table of the
nonzero rows (cross products, shape products, the constant ``Th`` entries, one zero row),
which writes each output byte once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from closecap.body.jacobian import (
    FoldedPoints,
    finish_result_index,
    level_order_tables,
    shape_entries,
)
from closecap.body.lbs import TreeOrder
from closecap.body.rotation import rotmat_and_left_jacobian_cf


def _matmul(a: np.ndarray, b: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Matrix products, components first: (3, 3, N, B) @ (3, M, N, B); N may broadcast."""
    return np.einsum("cenb,ednb->cdnb", a, b, out=out)


@dataclass(frozen=True)
class TreePlan:
    """The kinematic tree in level order, for :func:`transforms`.

    perm/inv/spans/num_roots as in :class:`TreeOrder`; pose_rows (3*J,) the columns of
    ``poses`` in (component, level position) order; bone0 (3, J, 1) the bone vectors
    ``J_j - J_parent(j)`` (roots: ``J_root``) of the mean shape in metres and bone_js
    (3*J, nb) their shape derivative, rows (component, level position).
    """

    perm: np.ndarray
    inv: np.ndarray
    spans: tuple[tuple[int, int, np.ndarray], ...]
    num_roots: int
    pose_rows: np.ndarray
    bone0: np.ndarray
    bone_js: np.ndarray

    @property
    def num_joints(self) -> int:
        return len(self.perm)

    @property
    def inv_rh(self) -> np.ndarray:
        """(J + 1,) level position of each joint, then J for Rh."""
        return np.append(self.inv, self.num_joints)


def tree_plan(order: TreeOrder, j0: np.ndarray, js: np.ndarray) -> TreePlan:
    """Plan for a tree; j0 (J, 3) rest joints, js (J, 3, nb) their shape derivative."""
    perm, bone = order.perm, order.bone_matrix  # bone: rows level order, columns joints
    nj, nb = js.shape[0], js.shape[2]
    return TreePlan(
        perm=perm,
        inv=order.inv,
        spans=order.spans,
        num_roots=order.num_roots,
        pose_rows=(perm[None, :] * 3 + np.arange(3)[:, None]).ravel(),
        bone0=np.ascontiguousarray((bone @ j0).T[:, :, None]),
        bone_js=np.ascontiguousarray(np.einsum("ij,jcn->cin", bone, js).reshape(3 * nj, nb)),
    )


@dataclass(frozen=True)
class Posed:
    """World transforms of a batch, components first, joints in level order then Rh.

    local (3, 7, J + 1, B): per joint ``[R_j | bone_j | Jl(r_j)]`` (local rotation, bone
    vector ``J_j - J_parent(j)`` in metres, SO(3) left Jacobian), for Rh
    ``[R(Rh) | 0 | Jl(Rh)]``. frame (3, 7, J + 1, B) = parent world rotation @ local, with
    the parent's world position added to column 3: ``[Grot_j | Gt_j | Omega_j]``, for Rh
    ``[R(Rh) | Th | Jl(Rh)]`` (its parent is the identity at the origin). A change ``dr``
    of joint j's rotation vector turns its subtree by the world angle ``Omega_j @ dr``
    about ``Gt_j``. One array per side keeps each tree level one product.
    """

    local: np.ndarray
    frame: np.ndarray

    @property
    def world(self) -> np.ndarray:
        """(3, 3, J + 1, B) world rotations, then R(Rh)."""
        return self.frame[:, :3]

    @property
    def t(self) -> np.ndarray:
        """(3, J + 1, B) world joint positions (metres), then Th."""
        return self.frame[:, 3]

    def joints(self, tree: TreePlan) -> np.ndarray:
        """World joint positions (B, J, 3) in joint order."""
        return np.ascontiguousarray(self.frame[:, 3, tree.inv].transpose(2, 1, 0))

    def local_rot(self, tree: TreePlan) -> np.ndarray:
        """Local rotations (B, J, 3, 3) in joint order."""
        return self.local[:, :3, tree.inv].transpose(3, 2, 0, 1)

    def world_rot(self, tree: TreePlan) -> np.ndarray:
        """World rotations (B, J, 3, 3) in joint order."""
        return self.frame[:, :3, tree.inv].transpose(3, 2, 0, 1)


def transforms(
    tree: TreePlan,
    poses: np.ndarray,
    betas: np.ndarray,
    rh: np.ndarray,
    th: np.ndarray,
    derivatives: bool = True,
) -> Posed:
    """Chain a batch's rotations down the tree; poses (B, J*3), betas (B, nb), Rh, Th (B, 3).

    ``derivatives=False`` leaves out the Omega columns (points only, no Jacobian).
    """
    b, nj, dt = poses.shape[0], tree.num_joints, poses.dtype
    width = 7 if derivatives else 4
    rv = np.empty((3, nj + 1, b), dtype=dt)
    rv[:, :nj] = poses.T[tree.pose_rows].reshape(3, nj, b)
    rv[:, nj] = rh.T
    local = np.empty((3, width, nj + 1, b), dtype=dt)
    rotmat_and_left_jacobian_cf(rv, out=(local[:, :3], local[:, 4:] if derivatives else None))
    np.add((tree.bone_js @ betas.T).reshape(3, nj, b), tree.bone0, out=local[:, 3, :nj])
    local[:, 3, nj] = 0.0
    frame = np.empty((3, width, nj + 1, b), dtype=dt)
    frame[:, :, nj] = local[:, :, nj]
    frame[:, 3, nj] = th.T
    nr = tree.num_roots
    _matmul(local[:, :3, nj:], local[:, :, :nr], out=frame[:, :, :nr])
    frame[:, 3, :nr] += th.T[:, None]
    for start, stop, ppos in tree.spans:
        _matmul(frame[:, :3, ppos], local[:, :, start:stop], out=frame[:, :, start:stop])
        frame[:, 3, start:stop] += frame[:, 3, ppos]
    return Posed(local=local, frame=frame)


@dataclass(frozen=True)
class PointPlan:
    """A folded point regressor (:class:`FoldedPoints`) arranged for :func:`points_jacobian`.

    Pairs p (point, joint): pj (P,) level position of the joint; pS (3*P, nb) and pP
    (3*P, np) or None with rows (component, pair); pM (3, P, 1); pW (P, 1).
    Ancestor pairs a sit on a grid of slots: joints with similar numbers of pairs form a
    slot group ``(joints (n,) level positions (J for Rh), slots s, first slot, first table
    row)`` whose pairs are padded to s slots per joint, so that Omega_i broadcasts over
    them; lever (S + K, P+J+1) CSR from ``[c; t]`` to each slot's lever arm (zero rows for
    padding), then to the points ``x_k = sum_p c_p`` (the last K rows); point_sum (K, P)
    CSR those sums alone (points without the Jacobian).
    Shape: groups of points that share few joints, each ``(joints (n,) level positions
    into ``Posed.world``, matrix (k_g*nb, 3n), first table row)``.
    Result: the table has ``num_rows`` rows ``[cross products per slot group (row,
    column, joint, slot) | shape products | constants | zero]``; ``row_index``
    (K*3*ncol,) picks the table row of every row of the batch-last Jacobian; ``consts``
    (C, 1) the constant rows.
    """

    num_points: int
    num_params: int
    pj: np.ndarray
    pS: np.ndarray
    pM: np.ndarray
    pW: np.ndarray
    pP: np.ndarray | None
    lever: sp.csr_matrix
    point_sum: sp.csr_matrix
    slot_groups: tuple[tuple[np.ndarray, int, int, int], ...]
    num_slots: int
    shape_groups: tuple[tuple[np.ndarray, np.ndarray, int], ...]
    consts: np.ndarray
    num_rows: int
    row_index: np.ndarray


def _shape_groups(support: list[np.ndarray], unit_overhead: float) -> list[list[int]]:
    """Points grouped so that the shape products cost least: greedy merging.

    support: per point, the joints its shape row depends on. A group of k points over
    the union of n joints costs ``k * n + unit_overhead`` (products are k*nb x 3n times
    3n x 3B; the overhead is one gather and one product call, in those units).
    """
    groups = [[k] for k in range(len(support))]
    sets = [set(s.tolist()) for s in support]

    def cost(ks, js):
        return len(ks) * len(js) + unit_overhead

    while len(groups) > 1:
        best = None
        for i in range(len(groups)):
            for j in range(i + 1, len(groups)):
                u = sets[i] | sets[j]
                gain = (
                    cost(groups[i], sets[i])
                    + cost(groups[j], sets[j])
                    - cost(groups[i] + groups[j], u)
                )
                if gain > 0 and (best is None or gain > best[0]):
                    best = (gain, i, j, u)
        if best is None:
            break
        _, i, j, u = best
        groups[i] = groups[i] + groups[j]
        sets[i] = u
        del groups[j], sets[j]
    return [sorted(g) for g in groups]


def _slot_groups(counts: np.ndarray, overhead: float) -> list[np.ndarray]:
    """Joints partitioned into runs of similar pair counts (optimal over sorted runs).

    counts (N,) pairs per joint. A run of n joints padded to its largest count c costs
    ``n * c`` slots plus ``overhead`` slots' worth of NumPy calls; dynamic programming over
    the joints sorted by count finds the cheapest partition. Returns the runs (joint ids).
    """
    order = np.argsort(-counts, kind="stable")
    order = order[counts[order] > 0]
    c = counts[order]
    n = len(order)
    best = np.full(n + 1, np.inf)
    best[0] = 0.0
    cut = np.zeros(n + 1, dtype=np.int64)
    for j in range(1, n + 1):
        for i in range(j):
            cost = best[i] + overhead + (j - i) * c[i]
            if cost < best[j]:
                best[j], cut[j] = cost, i
    runs, j = [], n
    while j > 0:
        runs.append(order[cut[j] : j])
        j = cut[j]
    return runs[::-1]


# one slot group's 10 NumPy calls cost about what 4 padded slots of arithmetic cost at
# batch 256 (measured on the 2-core CPU: ~25 us against ~6 us per slot)
_SLOT_OVERHEAD = 4.0
# one shape product call with its gather costs about what 12 (point, joint) units of
# product cost at batch 256 (measured on the 2-core CPU: ~8 us against ~0.7 us)
_GROUP_OVERHEAD = 12.0


def point_plan(fp: FoldedPoints, tree: TreePlan) -> PointPlan:
    """Arrange a folded regressor for batches (see :class:`PointPlan`)."""
    nk, nj, nb, ncol = fp.num_points, fp.num_joints, fp.num_betas, fp.num_params
    npair, na = len(fp.pk), len(fp.ak)
    inv_rh = tree.inv_rh
    lever, _ = level_order_tables(fp, inv_rh)
    # ancestor pairs onto the slot grid; the table starts with each group's cross products
    row_index = np.full(nk * 3 * ncol, -1, dtype=np.int64)
    aidx = fp.aidx.reshape(na, 9)  # result rows of pair a's entries (row, column)
    slot_of = np.empty(na, dtype=np.int64)
    slot_groups, nslot, nrow = [], 0, 0
    for joints in _slot_groups(np.bincount(fp.ai, minlength=nj + 1), _SLOT_OVERHEAD):
        width = int(np.bincount(fp.ai, minlength=nj + 1)[joints].max())
        slot_groups.append((inv_rh[joints], width, nslot, nrow))
        for jpos, joint in enumerate(joints):
            pairs = np.flatnonzero(fp.ai == joint)
            rank = np.arange(len(pairs))
            slot_of[pairs] = nslot + jpos * width + rank
            # table row of entry e = (row, column): nrow + (e * n + jpos) * width + rank
            e = np.arange(9)
            row_index[aidx[pairs]] = nrow + (e[None] * len(joints) + jpos) * width + rank[:, None]
        nslot += len(joints) * width
        nrow += 9 * len(joints) * width
    lever_grid = np.zeros((nslot + nk, lever.shape[1]))
    lever_grid[slot_of] = lever
    lever_grid[nslot:, :npair] = fp.ksum
    sm = fp.shape_mat.reshape(nk, nb, nj + 1, 3)
    support = [np.flatnonzero(np.abs(sm[k]).sum(axis=(0, 2)) > 0) for k in range(nk)]
    groups = []
    for ks in _shape_groups(support, _GROUP_OVERHEAD):
        js = np.unique(np.concatenate([support[k] for k in ks]))
        mat = np.ascontiguousarray(sm[ks][:, :, js].reshape(len(ks) * nb, len(js) * 3))
        groups.append((inv_rh[js], mat, nrow))
        rows = shape_entries(fp, ks)  # table rows (point in group, beta, component)
        row_index[rows] = nrow + np.arange(len(rows))
        nrow += len(rows)
    consts, num_rows = finish_result_index(fp, row_index, nrow)
    return PointPlan(
        num_points=nk,
        num_params=ncol,
        pj=tree.inv[fp.pj],
        pS=np.ascontiguousarray(
            fp.pS.reshape(npair, 3, nb).transpose(1, 0, 2).reshape(3 * npair, nb)
        ),
        pM=np.ascontiguousarray(fp.pM[..., 0].T[:, :, None]),
        pW=fp.pW[:, 0].copy(),
        pP=None
        if fp.pP is None
        else np.ascontiguousarray(
            fp.pP.reshape(npair, 3, -1).transpose(1, 0, 2).reshape(3 * npair, -1)
        ),
        lever=sp.csr_matrix(lever_grid),
        point_sum=sp.csr_matrix(fp.ksum),
        slot_groups=tuple(slot_groups),
        num_slots=nslot,
        shape_groups=tuple(groups),
        consts=consts[:, None],
        num_rows=num_rows,
        row_index=row_index,
    )


_CROSS = ((1, 2, 2, 1), (2, 0, 0, 2), (0, 1, 1, 0))  # row r = w[i] d[di] - w[j] d[dj]


def _pair_parts(
    plan: PointPlan, posed: Posed, betas: np.ndarray, pfeat: np.ndarray | None, out: np.ndarray
) -> None:
    """Pair parts ``c_p = Grot_j (M_p + S_p beta + P_p pfeat) + W_p Gt_j`` into out (3, P, B).

    One 3x4 affine product ``[Grot_j | Gt_j] @ [q_p; W_p]`` per pair.
    """
    b, npair = betas.shape[0], len(plan.pj)
    q = np.empty((4, npair, b), dtype=betas.dtype)
    np.add((plan.pS @ betas.T).reshape(3, npair, b), plan.pM, out=q[:3])
    if plan.pP is not None and pfeat is not None:
        q[:3] += (plan.pP @ pfeat.T).reshape(3, npair, b)
    q[3] = plan.pW
    np.einsum("cdpb,dpb->cpb", posed.frame[:, :4, plan.pj], q, out=out)


def points(
    plan: PointPlan, posed: Posed, betas: np.ndarray, pfeat: np.ndarray | None = None
) -> np.ndarray:
    """Points (B, K, 3) only; posed may come without derivatives."""
    b, npair = betas.shape[0], len(plan.pj)
    c = np.empty((npair, 3, b), dtype=betas.dtype)
    _pair_parts(plan, posed, betas, pfeat, c.transpose(1, 0, 2))
    x = (plan.point_sum @ c.reshape(npair, 3 * b)).reshape(-1, 3, b)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def points_jacobian(
    plan: PointPlan, posed: Posed, betas: np.ndarray, pfeat: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Points (B, K, 3) and d points / d [poses, betas, Rh, Th] (B, K, 3, ncol).

    betas (B, nb); pfeat (B, np) pose-corrective feature or None. The Jacobian is a view
    of a batch-last array. Pose correctives are in the points, not in this Jacobian
    (the caller adds that part, see :func:`closecap.body.jacobian.corrective_jacobian`).
    """
    b, dt = betas.shape[0], betas.dtype
    npair, nj = len(plan.pj), posed.t.shape[1] - 1
    # [c; t] rows (pair or joint, component): the lever arms are one sparse product
    ct = np.empty((npair + nj + 1, 3, b), dtype=dt)
    _pair_parts(plan, posed, betas, pfeat, ct[:npair].transpose(1, 0, 2))
    ct[npair:] = posed.t.transpose(1, 0, 2)
    dvec = (plan.lever @ ct.reshape(-1, 3 * b)).reshape(-1, 3, b).transpose(1, 0, 2)
    table = np.empty((plan.num_rows, b), dtype=dt)
    # pose and Rh blocks: Omega_i[:, a] x lever arm, per slot group one pass per block row
    # with Omega broadcast over the group's slots
    for joints, width, slot0, row0 in plan.slot_groups:
        n = len(joints)
        om = posed.frame[:, 4:, joints, None]  # (3, 3[a], n, 1, B)
        d = dvec[:, slot0 : slot0 + n * width].reshape(3, 1, n, width, b)
        blocks = table[row0 : row0 + 9 * n * width].reshape(3, 3, n, width, b)
        tmp = np.empty((3, n, width, b), dtype=dt)
        for row, (i, j, di, dj) in enumerate(_CROSS):
            np.multiply(om[i], d[di], out=blocks[row])
            np.multiply(om[j], d[dj], out=tmp)
            blocks[row] -= tmp
    # shape: per group of points, matrix (k_g*nb, 3n) @ world rotations ((j, d), (c, b))
    rows_first = np.ascontiguousarray(posed.world.transpose(2, 1, 0, 3))  # (J+1, 3[d], 3[c], B)
    for cols, mat, start in plan.shape_groups:
        rhs = np.take(rows_first, cols, axis=0).reshape(len(cols) * 3, 3 * b)
        np.matmul(mat, rhs, out=table[start : start + mat.shape[0] * 3].reshape(-1, 3 * b))
    nc = len(plan.consts)
    table[-1 - nc : -1] = plan.consts
    table[-1] = 0.0
    out_t = np.take(table, plan.row_index, axis=0)
    x = dvec[:, plan.num_slots :]
    return (
        np.ascontiguousarray(x.transpose(2, 1, 0)),
        out_t.T.reshape(b, plan.num_points, 3, plan.num_params),
    )
