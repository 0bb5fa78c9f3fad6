"""Keypoints and joints without the mesh, with analytic Jacobians.

A point regressor ``Kreg`` (K, V) over posed vertices is folded into the
skinning: with ``w`` (V, J) the skinning weights,

    W[k, j] = sum_v Kreg[k, v] w[v, j]                                   (K, J)
    M[k, j] = sum_v Kreg[k, v] w[v, j] v_template[v] - W[k, j] J0[j]      (K, J, 3)
    S[k, j] = sum_v Kreg[k, v] w[v, j] shapedirs[v]  - W[k, j] JS[j]      (K, J, 3, nb)
    P[k, j] = sum_v Kreg[k, v] w[v, j] posedirs[v]                        (K, J, 3, np)

so that a point is ``x_k = sum_j c_kj`` with
``c_kj = Grot_j (M_kj + S_kj beta + P_kj p) + W_kj Gt_j``, where ``(Grot, Gt)``
are the joints' world transforms (``Rh`` and ``Th`` included) and ``p`` the
pose-corrective feature. This equals the regressor applied to the skinned mesh
(skinning weights rows sum to 1). Only the (k, j) pairs with ``W != 0`` are kept.
Posed joints are the points ``Gt_j``: ``W = I``, ``M = S = 0``.

Derivatives, all in the world frame. Turning joint ``i``'s rotation vector by
``dr`` turns everything below ``i`` about ``Gt_i`` by the world angle
``Omega_i dr`` with ``Omega_i = Grot_parent(i) Jl(r_i)`` (``Jl``: SO(3) left
Jacobian; the root's parent rotation is ``R(Rh)``), so column ``a`` is

    d x_k / d r_i[a] = Omega_i[:, a] x (C_ki - Wsub_ki Gt_i),
    C_ki = sum_{j in subtree(i)} c_kj,   Wsub_ki = sum_{j in subtree(i)} W_kj.

Shape: ``d x_k / d beta = sum_j Grot_j S_kj + sum_m Wsub_km Grot_parent(m) BS_m`` with
``BS_m`` the shape derivative of bone offset ``J_m - J_parent(m)``; both sums are one
matrix product over the batch. Global: ``d x / d Rh[a] = Jl(Rh)[:, a] x (x - s_k Th)``
and ``d x / d Th = s_k I`` with ``s_k`` the regressor's row sum (1 for an average).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class FoldedPoints:
    """A point regressor folded into skinning, as sparse (point, joint) pairs; float64.

    Pairs p: ``pk``/``pj`` (P,) point and joint, ``pW`` (P, 1, 1), ``pM`` (P, 3, 1),
    ``pS`` (P*3, nb), ``pP`` (P*3, np) or None; ``ksum`` (K, P) sums pairs into points.
    Ancestor pairs a (the pose Jacobian's nonzero blocks, sorted by joint): ``ak``/``ai``
    (A,), ``aidx`` (A*9,) entries of one body's Jacobian flattened as (K, 3, ncol) that
    block entries (a, row, column) go to; the last K ancestor pairs are ``Rh`` (virtual
    joint J). ``th_rows``/``th_vals``: the constant ``Th`` entries (same flattening).
    ``dsum`` (A, P + J + 1) = ``[subtree sums over pairs | -Wsub at column P + joint]``
    gives the pose Jacobian's lever arms ``C_ki - Wsub_ki Gt_i`` from the stacked
    ``[c; Gt; Th]`` in one product. :mod:`closecap.body.kernel` arranges these tables
    for its two memory layouts.
    ``shape_mat`` (K*nb, (J+1)*3) maps the world rotations [Grot_0..Grot_J-1 | R(Rh)]
    to the shape Jacobian (a bone's parent rotation is its parent joint's Grot, or R(Rh)
    for the root: both sums of the derivation share one product);
    ``pose_mat`` (J*3, K*np) maps Grot to the pose-corrective gradient, or None.
    """

    num_points: int
    num_joints: int
    num_betas: int
    pk: np.ndarray
    pj: np.ndarray
    pW: np.ndarray
    pM: np.ndarray
    pS: np.ndarray
    pP: np.ndarray | None
    ksum: np.ndarray
    ak: np.ndarray
    ai: np.ndarray
    dsum: np.ndarray
    aidx: np.ndarray
    th_rows: np.ndarray
    th_vals: np.ndarray
    shape_mat: np.ndarray
    pose_mat: np.ndarray | None

    @property
    def num_params(self) -> int:
        return self.num_joints * 3 + self.num_betas + 6


def _build(W, M, S, P, subtree, parents, bone_js, row_sum) -> FoldedPoints:
    nk, nj = W.shape
    nb = S.shape[-1]
    ncol = nj * 3 + nb + 6
    pk, pj = np.nonzero(W)
    pairs = len(pk)
    ksum = np.zeros((nk, pairs))
    ksum[pk, np.arange(pairs)] = 1.0
    reach = ((W != 0).astype(float) @ subtree) > 0  # (K, J): point k depends on joint i
    ak, ai = np.nonzero(reach)
    csum = ((ak[:, None] == pk[None]) & (subtree[pj][:, ai].T > 0)).astype(float)  # (A, P)
    wsub = W @ subtree
    aw = wsub[ak, ai]
    cols = ai * 3
    # Rh acts like one more joint above the root, turning every pair about Th: its blocks
    # join the pose blocks (virtual joint index J, Jacobian columns after the betas).
    ak = np.concatenate([ak, np.arange(nk)])
    ai = np.concatenate([ai, np.full(nk, nj)])
    csum = np.concatenate([csum, ksum])
    aw = np.concatenate([aw, np.asarray(row_sum, dtype=float)])
    cols = np.concatenate([cols, np.full(nk, nj * 3 + nb)])
    order = np.argsort(ai, kind="stable")  # group ancestor pairs by joint
    ak, ai, csum, aw, cols = ak[order], ai[order], csum[order], aw[order], cols[order]
    c = np.arange(3)[None, :, None]
    a = np.arange(3)[None, None, :]
    aidx = ((ak[:, None, None] * 3 + c) * ncol + cols[:, None, None] + a).reshape(-1)
    # Th: d x_k / d Th = row_sum_k I, entries of the flattened Jacobian and their values
    th_rows = (
        (np.arange(nk)[:, None] * 3 + np.arange(3)) * ncol + nj * 3 + nb + 3 + np.arange(3)
    ).reshape(-1)
    th_vals = np.repeat(np.asarray(row_sum, dtype=float), 3)[:, None]
    # shape Jacobian: columns (j, d) of Grot_j, then (m, d) of Grot_parent(m)
    s_dense = S.transpose(1, 2, 0, 3).reshape(nj * 3, nk * nb)
    g2 = np.einsum("km,mdn->mdkn", wsub, bone_js).reshape(nj, 3, nk * nb)
    # rotation source of each bone's parent rotation: the parent joint, R(Rh) (J) for the root
    parent = np.where(np.asarray(parents) >= 0, parents, nj)
    src = np.zeros((nj + 1, 3, nk * nb))
    src[:nj] = s_dense.reshape(nj, 3, nk * nb)
    np.add.at(src, parent, g2)
    pose_mat = None if P is None else P.transpose(1, 2, 0, 3).reshape(nj * 3, -1)
    lever = np.zeros((len(ak), nj + 1))
    lever[np.arange(len(ak)), ai] = -aw
    dsum = np.concatenate([csum, lever], axis=1)
    return FoldedPoints(
        num_points=nk,
        num_joints=nj,
        num_betas=nb,
        pk=pk,
        pj=pj,
        pW=W[pk, pj][:, None, None],
        pM=M[pk, pj][..., None],
        pS=S[pk, pj].reshape(pairs * 3, nb),
        pP=None if P is None else P[pk, pj].reshape(pairs * 3, -1),
        ksum=ksum,
        ak=ak,
        ai=ai,
        dsum=dsum,
        aidx=aidx,
        th_rows=th_rows,
        th_vals=th_vals,
        shape_mat=np.ascontiguousarray(src.reshape((nj + 1) * 3, nk * nb).T),
        pose_mat=pose_mat,
    )


def fold_points(
    regressor,
    weights: np.ndarray,
    v_template: np.ndarray,
    shapedirs: np.ndarray,
    posedirs: np.ndarray | None,
    j0: np.ndarray,
    js: np.ndarray,
    subtree: np.ndarray,
    parents: np.ndarray,
    bone_js: np.ndarray,
) -> FoldedPoints:
    """Fold a (K, V) regressor (dense or sparse) into per-joint terms.

    weights (V, J); v_template (V, 3); shapedirs (V, 3, nb); posedirs (V, 3, np) or None;
    j0 (J, 3) rest joints of the mean shape; js (J, 3, nb) their shape derivative;
    subtree (J, J) from :func:`closecap.body.lbs.subtree_matrix`; parents (J,), -1 at the
    root; bone_js (J, 3, nb)
    shape derivative of each bone offset.
    """
    reg = sp.csr_matrix(regressor)
    cols = np.unique(reg.indices)  # vertices the regressor touches
    reg_c = reg[:, cols].toarray()  # (K, Vc)
    kw = reg_c[:, :, None] * weights[cols][None]  # (K, Vc, J)
    W = kw.sum(1)
    M = np.einsum("kvj,vc->kjc", kw, v_template[cols]) - W[..., None] * j0[None]
    S = np.einsum("kvj,vcn->kjcn", kw, shapedirs[cols]) - W[..., None, None] * js[None]
    P = None if posedirs is None else np.einsum("kvj,vcn->kjcn", kw, posedirs[cols])
    return _build(W, M, S, P, subtree, parents, bone_js, np.asarray(reg.sum(1)).ravel())


def fold_joints(
    num_joints: int,
    num_betas: int,
    subtree: np.ndarray,
    parents: np.ndarray,
    bone_js: np.ndarray,
    pose_dim: int | None,
) -> FoldedPoints:
    """The posed joints as folded points: x_j = Gt_j."""
    nj = num_joints
    P = None if pose_dim is None else np.zeros((nj, nj, 3, pose_dim))
    return _build(
        np.eye(nj),
        np.zeros((nj, nj, 3)),
        np.zeros((nj, nj, 3, num_betas)),
        P,
        subtree,
        parents,
        bone_js,
        np.ones(nj),
    )


def level_order_tables(fp: FoldedPoints, inv_rh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``fp.dsum`` and ``fp.shape_mat`` with their joint columns in the tree's level order.

    inv_rh (J + 1,): level position of each joint, then J for Rh (the Th column of dsum,
    the R(Rh) block of shape_mat). Returns lever (A, P + J + 1) and shape_mat
    (K*nb, (J+1)*3), the kernels' joints being stored level by level.
    """
    npair = len(fp.pk)
    lever = np.zeros_like(fp.dsum)
    lever[:, :npair] = fp.dsum[:, :npair]
    lever[:, npair + inv_rh] = fp.dsum[:, npair:]
    rows = fp.shape_mat.shape[0]
    shape_mat = np.zeros((rows, fp.num_joints + 1, 3))
    shape_mat[:, inv_rh] = fp.shape_mat.reshape(rows, -1, 3)
    return lever, shape_mat.reshape(rows, -1)


def shape_entries(fp: FoldedPoints, points) -> np.ndarray:
    """Entries of the flattened (K, 3, ncol) Jacobian that hold ``d x_k / d beta`` for the
    given points, in (point, beta, component) order: the order of a shape product's rows
    ``(point, beta)`` by columns ``(component, ...)``."""
    kk, nn, cc = np.meshgrid(
        np.asarray(points), np.arange(fp.num_betas), np.arange(3), indexing="ij"
    )
    return ((kk * 3 + cc) * fp.num_params + fp.num_joints * 3 + nn).ravel()


def finish_result_index(fp: FoldedPoints, index: np.ndarray, start: int) -> tuple[np.ndarray, int]:
    """Complete a kernel's map from result entries to its table (-1: not yet set): the Th
    entries go to one table line per distinct constant from ``start`` on, every other unset
    entry to the zero line after them. Returns the constants (C,) and the table length."""
    consts, which = np.unique(fp.th_vals[:, 0], return_inverse=True)
    index[fp.th_rows] = start + which
    zero = start + len(consts)
    index[index < 0] = zero
    return consts, zero + 1


def corrective_jacobian(
    fp: FoldedPoints, world_rot: np.ndarray, drot: np.ndarray, pose_blocks: np.ndarray
) -> np.ndarray:
    """Pose-corrective part of d x_k / d poses: (B, K, 3, J*3).

    world_rot (B, J, 3, 3) world rotations in joint order; drot (B, J, 3, 3, 3) local
    rotation derivatives; pose_blocks (J,) each joint's 9-block in the pose feature (-1:
    none).
    """
    b, nj = world_rot.shape[:2]
    nk = fp.num_points
    lhs = world_rot.transpose(0, 2, 1, 3).reshape(b * 3, nj * 3)  # rows (b, c), cols (j, d)
    rp = (lhs @ fp.pose_mat).reshape(b, 3, nk, -1).transpose(0, 2, 1, 3)  # (B, K, 3, np)
    out = np.zeros((b, nk, 3, nj, 3))
    for i in np.flatnonzero(pose_blocks >= 0):
        blk = slice(pose_blocks[i] * 9, pose_blocks[i] * 9 + 9)
        out[:, :, :, i] = rp[..., blk] @ drot[:, None, i].reshape(b, 1, 9, 3)
    return out.reshape(b, nk, 3, nj * 3)
