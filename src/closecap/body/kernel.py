"""The fast kernel: points (keypoints, joints) and their Jacobians from folded tables.

The maths is that of :mod:`closecap.body.jacobian` (folded regressor, world-frame
rotation derivatives ``Omega_i``, lever arms ``C_ki - Wsub_ki Gt_i``); the kernel runs it
in one of two memory layouts, the ``layout`` argument of :func:`tree_plan` (the point
plans and the posed transforms carry it on):

- ``"bodies"``, batch first, for a few bodies (the fitter evaluates one or two people
  thousands of times, so the cost is the number of NumPy calls): every step is one call
  over all joints or all (point, ancestor) pairs. World transforms by pointer jumping:
  each node's 4x4 transform is multiplied by its ancestor's 1, 2, 4, ... levels up, so a
  tree of depth D takes ``ceil(log2 D)`` products over all joints; every (point,
  ancestor) block ``-[d]x Omega_i`` is one batched 3x3 product.
- ``"components"``, components first and the batch innermost, for large batches:
  rotations ``(3, 3, N, B)``, points ``(3, N, B)``, so each component is one contiguous
  ``(N, B)`` block, an elementwise pass runs over ``N * B`` values at once and a 3x3
  product is one ``einsum`` (one per tree level). The (point, ancestor) pairs sit on a
  grid of slots so that ``Omega_i`` broadcasts over them; shape products run per group
  of points that share few joints.

Both keep the joints in the tree's level order (:class:`closecap.body.lbs.TreeOrder`),
with ``Rh`` as one more node after the last joint (a joint above the roots, turning
about ``Th``), form the pair parts ``c_p = [Grot_j | Gt_j] [M_p + S_p beta + P_p p; W_p]``
in one product, the lever arms and the points in one product over ``[c; t]``, and
gather the mostly-zero dense result (B, K, 3, ncol) in one pass from a table of its
nonzero entries ``[cross products | shape products | constants | 0]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from closecap.body.jacobian import (
    FoldedPoints,
    finish_result_index,
    level_order_tables,
    shape_entries,
)
from closecap.body.lbs import TreeOrder
from closecap.body.rotation import (
    _SKEW_MAP,
    rotmat_and_left_jacobian_cf,
    rotvec_to_rotmat,
    rotvec_to_rotmat_and_left_jacobian,
)

LAYOUTS = ("bodies", "components")
_NEG_SKEW = -_SKEW_MAP  # d (..., 3) @ _NEG_SKEW = -[d]x flattened
_EYE3 = np.eye(3)
_CROSS = ((1, 2, 2, 1), (2, 0, 0, 2), (0, 1, 1, 0))  # row r = w[i] d[di] - w[j] d[dj]


@dataclass(frozen=True)
class TreePlan:
    """The kinematic tree in level order, for :func:`transforms`.

    perm/inv/spans/num_roots as in :class:`TreeOrder`. bone0 the bone vectors
    ``J_j - J_parent(j)`` (roots: ``J_root``) of the mean shape in metres and bone_js
    their shape derivative: "bodies" (J, 3) and (nb, J*3) with columns (level position,
    component); "components" (3, J, 1) and (3*J, nb) with rows (component, level
    position). "bodies" only: nodes are the J joints, then ``[R(Rh) | Th]`` (node J,
    every root's parent), then the identity (node J+1, its own parent); jumps per
    pointer-jumping round the (J+2,) ancestor of each node; parent (J+1,) the parent
    node of each joint and of Rh. "components" only: pose_rows (3*J,) the columns of
    ``poses`` in (component, level position) order.
    """

    layout: str
    perm: np.ndarray
    inv: np.ndarray
    spans: tuple[tuple[int, int, np.ndarray], ...]
    num_roots: int
    bone0: np.ndarray
    bone_js: np.ndarray
    jumps: tuple[np.ndarray, ...] = ()
    parent: np.ndarray | None = None
    pose_rows: np.ndarray | None = None

    @property
    def num_joints(self) -> int:
        return len(self.perm)

    @property
    def inv_rh(self) -> np.ndarray:
        """(J + 1,) level position of each joint, then J for Rh."""
        return np.append(self.inv, self.num_joints)


def tree_plan(order: TreeOrder, j0: np.ndarray, js: np.ndarray, layout: str) -> TreePlan:
    """Plan for a tree; j0 (J, 3) rest joints, js (J, 3, nb) their shape derivative."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    nj, nb = js.shape[0], js.shape[2]
    bone0 = order.bone_matrix @ j0  # (J, 3), rows in level order
    bone_js = np.einsum("ij,jcn->icn", order.bone_matrix, js)  # (J, 3, nb)
    tree: dict[str, Any] = dict(
        perm=order.perm, inv=order.inv, spans=order.spans, num_roots=order.num_roots
    )
    if layout == "components":
        return TreePlan(
            layout,
            **tree,
            bone0=np.ascontiguousarray(bone0.T[:, :, None]),
            bone_js=np.ascontiguousarray(bone_js.transpose(1, 0, 2).reshape(3 * nj, nb)),
            pose_rows=(order.perm[None, :] * 3 + np.arange(3)[:, None]).ravel(),
        )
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
        layout,
        **tree,
        bone0=bone0,
        bone_js=np.ascontiguousarray(bone_js.reshape(nj * 3, nb).T),
        jumps=tuple(jumps),
        parent=parent,
    )


@dataclass(frozen=True)
class Posed:
    """World transforms of a batch, joints in level order then Rh (nodes as in TreePlan).

    "bodies": local (B, J + 1, 3, 3) local rotations, then R(Rh); frame (B, J + 2, 4, 4)
    world transforms (metres); omega (B, J + 1, 3, 3) = parent world rotation @ Jl(r_j),
    then Jl(Rh), or None without derivatives.
    "components": local (3, 7, J + 1, B) per joint ``[R_j | bone_j | Jl(r_j)]`` (local
    rotation, bone vector in metres, SO(3) left Jacobian), for Rh ``[R(Rh) | 0 | Jl(Rh)]``;
    frame (3, 7, J + 1, B) = parent world rotation @ local with the parent's world
    position added to column 3: ``[Grot_j | Gt_j | Omega_j]``, for Rh
    ``[R(Rh) | Th | Jl(Rh)]``; 4 columns instead of 7 without derivatives; omega None.
    A change ``dr`` of joint j's rotation vector turns its subtree by the world angle
    ``Omega_j @ dr`` about ``Gt_j``.
    """

    layout: str
    local: np.ndarray
    frame: np.ndarray
    omega: np.ndarray | None = None

    @property
    def num_joints(self) -> int:
        return self.local.shape[1 if self.layout == "bodies" else 2] - 1

    def joints(self, tree: TreePlan) -> np.ndarray:
        """World joint positions (B, J, 3) in joint order."""
        if self.layout == "bodies":
            return self.frame[:, :, :3, 3][:, tree.inv]
        return np.ascontiguousarray(self.frame[:, 3, tree.inv].transpose(2, 1, 0))

    def local_rot(self, tree: TreePlan) -> np.ndarray:
        """Local rotations (B, J, 3, 3) in joint order."""
        if self.layout == "bodies":
            return self.local[:, tree.inv]
        return self.local[:, :3, tree.inv].transpose(3, 2, 0, 1)

    def world_rot(self, tree: TreePlan) -> np.ndarray:
        """World rotations (B, J, 3, 3) in joint order."""
        if self.layout == "bodies":
            return self.frame[:, tree.inv, :3, :3]
        return self.frame[:, :3, tree.inv].transpose(3, 2, 0, 1)


def transforms(
    tree: TreePlan,
    poses: np.ndarray,
    betas: np.ndarray,
    rh: np.ndarray,
    th: np.ndarray,
    derivatives: bool = True,
) -> Posed:
    """World transforms; poses (B, J*3), betas (B, nb), Rh, Th (B, 3).

    ``derivatives=False`` leaves out ``Omega`` (points only, no Jacobian).
    """
    b, nj, dt = poses.shape[0], tree.num_joints, poses.dtype
    if tree.layout == "components":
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
        _matmul_cf(local[:, :3, nj:], local[:, :, :nr], out=frame[:, :, :nr])
        frame[:, 3, :nr] += th.T[:, None]
        for start, stop, ppos in tree.spans:  # one product per tree level
            _matmul_cf(frame[:, :3, ppos], local[:, :, start:stop], out=frame[:, :, start:stop])
            frame[:, 3, start:stop] += frame[:, 3, ppos]
        return Posed(tree.layout, local, frame)
    rv = np.empty((b, nj + 1, 3), dtype=dt)
    rv[:, :nj] = poses.reshape(b, nj, 3)[:, tree.perm]
    rv[:, nj] = rh
    if derivatives:
        rot, jl = rotvec_to_rotmat_and_left_jacobian(rv)
    else:
        rot, jl = rotvec_to_rotmat(rv), None
    g = np.zeros((b, nj + 2, 4, 4), dtype=dt)
    g[:, : nj + 1, :3, :3] = rot
    g[:, :nj, :3, 3] = (betas @ tree.bone_js).reshape(b, nj, 3) + tree.bone0
    g[:, nj, :3, 3] = th
    g[:, nj + 1, :3, :3] = _EYE3
    g[..., 3, 3] = 1.0
    # (np.take gathers along an axis at half the cost of fancy indexing here)
    for anc in tree.jumps:  # after round k each node holds the product of 2^k levels
        g = np.matmul(np.take(g, anc, axis=1), g)
    omega: np.ndarray | None = None
    if jl is not None:
        assert tree.parent is not None  # every "bodies" plan carries it
        omega = np.matmul(np.take(g[:, :, :3, :3], tree.parent, axis=1), jl)
    return Posed(tree.layout, rot, g, omega)


def _matmul_cf(a: np.ndarray, b: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Matrix products, components first: (3, 3, N, B) @ (3, M, N, B); N may broadcast."""
    return np.einsum("cenb,ednb->cdnb", a, b, out=out)


@dataclass(frozen=True)
class PointPlan:
    """A folded point regressor (:class:`FoldedPoints`) arranged for :func:`points_jacobian`.

    layout as the tree plan's. Pairs p (point, joint): pj (P,) level position of the
    joint; the pair terms "bodies": pS (nb, P*3), pP (np, P*3) or None with columns
    (pair, component), pM (P, 3), pW (P,); "components": pS (3*P, nb), pP (3*P, np) or
    None with rows (component, pair), pM (3, P, 1), pW (P, 1).
    lever (S + K, P + J + 1) maps ``[c; t]`` (t: joints in level order, then Th) to the
    lever arms of num_slots ancestor slots, then to the points ``x_k = sum_p c_p`` (the
    last K rows); point_sum (K, P) those sums alone. "bodies": dense, one slot per
    ancestor pair, ai (S,) the slots' joints (level positions, J: Rh), shape_mat
    (K*nb, (J+1)*3) maps the world rotations (level order, then R(Rh)) to the shape
    Jacobian. "components": CSR; joints with similar numbers of pairs form a slot group
    ``(joints (n,) level positions (J for Rh), slots per joint s, first slot, first
    table row)`` whose pairs are padded to s slots per joint (zero lever rows), so that
    Omega_i broadcasts over them; shape_groups, per group of points that share few
    joints, ``(joints (n,) level positions, matrix (k_g*nb, 3n), first table row)``.
    Result: per body a table of ``table_size`` entries ``[cross products | shape
    products | constants | 0]``; index (K*3*ncol,) the table entry of every entry of the
    flattened (K, 3, ncol) Jacobian; consts (C,) the constants.
    """

    layout: str
    num_points: int
    num_params: int
    pj: np.ndarray
    pS: np.ndarray
    pM: np.ndarray
    pW: np.ndarray
    pP: np.ndarray | None
    lever: np.ndarray | sp.csr_matrix
    point_sum: np.ndarray | sp.csr_matrix
    num_slots: int
    consts: np.ndarray
    table_size: int
    index: np.ndarray
    ai: np.ndarray | None = None
    shape_mat: np.ndarray | None = None
    slot_groups: tuple[tuple[np.ndarray, int, int, int], ...] = ()
    shape_groups: tuple[tuple[np.ndarray, np.ndarray, int], ...] = ()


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
# batch 256 (the timings behind it: docs/body_models.md, "Fast keypoints and Jacobians")
_SLOT_OVERHEAD = 4.0
# one shape product call with its gather costs about what 12 (point, joint) units of
# product cost at batch 256 (same section)
_GROUP_OVERHEAD = 12.0


def point_plan(fp: FoldedPoints, tree: TreePlan) -> PointPlan:
    """Arrange a folded regressor for the tree plan's layout (see :class:`PointPlan`)."""
    nk, nj, nb, ncol = fp.num_points, fp.num_joints, fp.num_betas, fp.num_params
    npair, na = len(fp.pk), len(fp.ak)
    inv_rh = tree.inv_rh
    lever, shape_mat = level_order_tables(fp, inv_rh)
    index = np.full(nk * 3 * ncol, -1, dtype=np.int64)
    if tree.layout == "bodies":
        index[fp.aidx] = np.arange(9 * na)  # the table starts with the 3x3 blocks
        entries = shape_entries(fp, np.arange(nk))  # then (k, beta, component)
        index[entries] = 9 * na + np.arange(len(entries))
        return _point_plan(
            fp,
            tree,
            index,
            9 * na + len(entries),
            pS=np.ascontiguousarray(fp.pS.T),
            pM=fp.pM[..., 0],
            pW=fp.pW[:, 0, 0],
            pP=None if fp.pP is None else np.ascontiguousarray(fp.pP.T),
            lever=np.concatenate([lever, np.pad(fp.ksum, ((0, 0), (0, nj + 1)))]),
            point_sum=fp.ksum,
            num_slots=na,
            ai=inv_rh[fp.ai],
            shape_mat=shape_mat,
        )
    # ancestor pairs onto the slot grid; the table starts with each group's cross products
    aidx = fp.aidx.reshape(na, 9)  # result entries of pair a's block (row, column)
    slot_of = np.empty(na, dtype=np.int64)
    counts = np.bincount(fp.ai, minlength=nj + 1)
    slot_groups, nslot, nrow = [], 0, 0
    for joints in _slot_groups(counts, _SLOT_OVERHEAD):
        width = int(counts[joints].max())
        slot_groups.append((inv_rh[joints], width, nslot, nrow))
        for jpos, joint in enumerate(joints):
            pairs = np.flatnonzero(fp.ai == joint)
            rank = np.arange(len(pairs))
            slot_of[pairs] = nslot + jpos * width + rank
            # table row of entry e = (row, column): nrow + (e * n + jpos) * width + rank
            e = np.arange(9)
            index[aidx[pairs]] = nrow + (e[None] * len(joints) + jpos) * width + rank[:, None]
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
        index[rows] = nrow + np.arange(len(rows))
        nrow += len(rows)
    by_component = lambda a: np.ascontiguousarray(  # noqa: E731  rows (pair, c) -> (c, pair)
        a.reshape(npair, 3, -1).transpose(1, 0, 2).reshape(3 * npair, -1)
    )
    return _point_plan(
        fp,
        tree,
        index,
        nrow,
        pS=by_component(fp.pS),
        pM=np.ascontiguousarray(fp.pM[..., 0].T[:, :, None]),
        pW=fp.pW[:, 0].copy(),
        pP=None if fp.pP is None else by_component(fp.pP),
        lever=sp.csr_matrix(lever_grid),
        point_sum=sp.csr_matrix(fp.ksum),
        num_slots=nslot,
        slot_groups=tuple(slot_groups),
        shape_groups=tuple(groups),
    )


def _point_plan(fp: FoldedPoints, tree: TreePlan, index: np.ndarray, start: int, **arrays):
    """The plan, once the layout's arrays are made and its table filled up to ``start``."""
    consts, size = finish_result_index(fp, index, start)
    return PointPlan(
        layout=tree.layout,
        num_points=fp.num_points,
        num_params=fp.num_params,
        pj=tree.inv[fp.pj],
        consts=consts,
        table_size=size,
        index=index,
        **arrays,
    )


def _pair_parts(
    plan: PointPlan,
    posed: Posed,
    betas: np.ndarray,
    pfeat: np.ndarray | None,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Pair parts ``c_p = [Grot_j | Gt_j] @ [M_p + S_p beta + P_p pfeat; W_p]``: "bodies"
    (B, P, 3), "components" (3, P, B) (into ``out`` when given)."""
    b, npair = betas.shape[0], len(plan.pj)
    if plan.layout == "bodies":
        q = np.empty((b, npair, 4, 1), dtype=betas.dtype)
        q[:, :, :3, 0] = (betas @ plan.pS).reshape(b, npair, 3) + plan.pM
        if plan.pP is not None and pfeat is not None:
            q[:, :, :3, 0] += (pfeat @ plan.pP).reshape(b, npair, 3)
        q[:, :, 3, 0] = plan.pW
        return np.matmul(np.take(posed.frame[:, :, :3], plan.pj, axis=1), q)[..., 0]
    q = np.empty((4, npair, b), dtype=betas.dtype)
    np.add((plan.pS @ betas.T).reshape(3, npair, b), plan.pM, out=q[:3])
    if plan.pP is not None and pfeat is not None:
        q[:3] += (plan.pP @ pfeat.T).reshape(3, npair, b)
    q[3] = plan.pW
    return np.einsum("cdpb,dpb->cpb", posed.frame[:, :4, plan.pj], q, out=out)


def points(
    plan: PointPlan, posed: Posed, betas: np.ndarray, pfeat: np.ndarray | None = None
) -> np.ndarray:
    """Points (B, K, 3) only; posed may come without derivatives."""
    if plan.layout == "bodies":
        return plan.point_sum @ _pair_parts(plan, posed, betas, pfeat)
    b, npair = betas.shape[0], len(plan.pj)
    c = np.empty((npair, 3, b), dtype=betas.dtype)
    _pair_parts(plan, posed, betas, pfeat, c.transpose(1, 0, 2))
    x = (plan.point_sum @ c.reshape(npair, 3 * b)).reshape(-1, 3, b)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def points_jacobian(
    plan: PointPlan,
    posed: Posed,
    betas: np.ndarray,
    pfeat: np.ndarray | None = None,
    columns: ColumnIndex | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Points (B, K, 3) and d points / d [poses, betas, Rh, Th] (B, K, 3, ncol).

    betas (B, nb); pfeat (B, np) pose-corrective feature or None. The Jacobian is
    contiguous for "bodies" and a view of a batch-last array for "components". Pose
    correctives are in the points, not in this Jacobian (the caller adds that part, see
    :func:`closecap.body.jacobian.corrective_jacobian`). columns ("bodies" only): the
    Jacobian's columns alone (:func:`column_index`), (B, K, 3, len(columns)).
    """
    b, dt, ns = betas.shape[0], betas.dtype, plan.num_slots
    npair, nj = len(plan.pj), posed.num_joints
    if plan.layout == "bodies":
        ct = np.empty((b, npair + nj + 1, 3), dtype=dt)
        ct[:, :npair] = _pair_parts(plan, posed, betas, pfeat)
        ct[:, npair:] = posed.frame[:, : nj + 1, :3, 3]
        dvec = plan.lever @ ct  # (B, S + K, 3): lever arms, then the points
        table = np.empty((b, plan.table_size), dtype=dt)
        skew = (dvec[:, :ns] @ _NEG_SKEW.astype(dt, copy=False)).reshape(b, ns, 3, 3)
        blocks = table[:, : 9 * ns].reshape(b, ns, 3, 3)
        assert posed.omega is not None and plan.ai is not None  # derivatives, "bodies"
        np.matmul(skew, np.take(posed.omega, plan.ai, axis=1), out=blocks)
        if columns is None or columns.needs_shape:  # (else not read)
            rhs = posed.frame[:, : nj + 1, :3, :3].transpose(1, 3, 2, 0)
            rs = (plan.shape_mat @ rhs.reshape((nj + 1) * 3, 3 * b)).reshape(-1, 3, b)
            nsh = rs.shape[0] * 3  # rows (k, beta), then (c, b)
            table[:, 9 * ns : 9 * ns + nsh] = rs.transpose(2, 0, 1).reshape(b, nsh)
        return dvec[:, ns:], _gather(plan, table, b, columns)
    assert columns is None, "columns of the components layout"
    # [c; t] rows (pair or joint, component): the lever arms are one sparse product
    ct = np.empty((npair + nj + 1, 3, b), dtype=dt)
    _pair_parts(plan, posed, betas, pfeat, ct[:npair].transpose(1, 0, 2))
    ct[npair:] = posed.frame[:, 3].transpose(1, 0, 2)
    dvec = (plan.lever @ ct.reshape(-1, 3 * b)).reshape(-1, 3, b).transpose(1, 0, 2)
    table = np.empty((plan.table_size, b), dtype=dt)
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
    rows_first = np.ascontiguousarray(posed.frame[:, :3].transpose(2, 1, 0, 3))  # (J+1, 3, 3, B)
    for cols, mat, start in plan.shape_groups:
        rhs = np.take(rows_first, cols, axis=0).reshape(len(cols) * 3, 3 * b)
        np.matmul(mat, rhs, out=table[start : start + mat.shape[0] * 3].reshape(-1, 3 * b))
    x = dvec[:, ns:]
    return np.ascontiguousarray(x.transpose(2, 1, 0)), _gather(plan, table, b)


def _gather(
    plan: PointPlan, table: np.ndarray, b: int, columns: ColumnIndex | None = None
) -> np.ndarray:
    """The dense Jacobian (B, K, 3, ncol) from a table whose constants and zero line are
    filled in here: one gather (batch first for "bodies", batch last for "components");
    with ``columns`` ("bodies") those columns alone."""
    nc = len(plan.consts)
    by_body = plan.layout == "bodies"
    t = table if by_body else table.T
    t[:, -1 - nc : -1] = plan.consts
    t[:, -1] = 0.0
    if columns is not None:
        return np.take(table, columns.index, axis=1).reshape(b, plan.num_points, 3, -1)
    out = np.take(table, plan.index, axis=1) if by_body else np.take(table, plan.index, axis=0).T
    return out.reshape(b, plan.num_points, 3, plan.num_params)


@dataclass(frozen=True)
class ColumnIndex:
    """Some columns of a "bodies" point plan's Jacobian: index (K*3*n,) the table entries
    of the flattened (K, 3, n) result; needs_shape: whether any is a shape product."""

    index: np.ndarray
    needs_shape: bool


def column_index(plan: PointPlan, columns: np.ndarray) -> ColumnIndex:
    """The :class:`ColumnIndex` of ``columns`` (n,) (indices into [poses, betas, Rh, Th])
    of a "bodies" point plan."""
    assert plan.layout == "bodies" and plan.shape_mat is not None
    full = plan.index.reshape(plan.num_points, 3, plan.num_params)
    index = np.ascontiguousarray(full[:, :, np.asarray(columns, int)]).reshape(-1)
    start = 9 * plan.num_slots  # the shape products' entries of the table
    stop = start + 3 * plan.shape_mat.shape[0]
    return ColumnIndex(index, bool(np.any((index >= start) & (index < stop))))
