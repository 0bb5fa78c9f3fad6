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
    (A,), ``aidx`` (A*9,) rows of the batch-last Jacobian ``(K*3*ncol, B)`` that block
    entries (a, row, column) go to (``aidx_ra``: the same in (row, column, a) order, for
    small batches); the last K ancestor pairs are ``Rh`` (virtual joint J).
    ``th_rows``/``th_vals``: the constant ``Th`` entries.
    ``dsum`` (A, P + J + 1) = ``[subtree sums over pairs | -Wsub at column P + joint]``
    gives the pose Jacobian's lever arms ``C_ki - Wsub_ki Gt_i`` from the stacked
    ``[c; Gt; Th]`` in one product. ``ksum``/``dsum`` come dense (small batches) and as
    CSR (large ones).
    ``shape_mat`` (K*nb, (J+1)*3) maps the world rotations [Grot_0..Grot_J-1 | R(Rh)]
    to the shape Jacobian (a bone's parent rotation is its parent joint's Grot, or R(Rh)
    for the root: both sums of the derivation share one product); ``root`` its joint;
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
    ksum_sparse: sp.csr_matrix
    ak: np.ndarray
    ai: np.ndarray
    dsum: np.ndarray
    dsum_sparse: sp.csr_matrix
    aidx: np.ndarray
    aidx_ra: np.ndarray
    th_rows: np.ndarray
    th_vals: np.ndarray
    shape_mat: np.ndarray
    root: int
    pose_mat: np.ndarray | None
    row_sum: np.ndarray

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
    # Th: d x_k / d Th = row_sum_k I, rows of the batch-last Jacobian and their values
    th_rows = ((np.arange(nk)[:, None] * 3 + np.arange(3)) * ncol + nj * 3 + nb + 3
               + np.arange(3)).reshape(-1)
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
        num_points=nk, num_joints=nj, num_betas=nb, pk=pk, pj=pj,
        pW=W[pk, pj][:, None, None], pM=M[pk, pj][..., None],
        pS=S[pk, pj].reshape(pairs * 3, nb),
        pP=None if P is None else P[pk, pj].reshape(pairs * 3, -1),
        ksum=ksum, ksum_sparse=sp.csr_matrix(ksum), ak=ak, ai=ai,
        dsum=dsum, dsum_sparse=sp.csr_matrix(dsum),
        aidx=aidx, aidx_ra=aidx.reshape(-1, 3, 3).transpose(1, 2, 0).reshape(-1),
        th_rows=th_rows, th_vals=th_vals,
        shape_mat=np.ascontiguousarray(src.reshape((nj + 1) * 3, nk * nb).T),
        root=int(np.flatnonzero(parent == nj)[0]),
        pose_mat=pose_mat, row_sum=np.asarray(row_sum, dtype=float))


def fold_points(
    regressor, weights: np.ndarray, v_template: np.ndarray, shapedirs: np.ndarray,
    posedirs: np.ndarray | None, j0: np.ndarray, js: np.ndarray, subtree: np.ndarray,
    parents: np.ndarray, bone_js: np.ndarray,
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


def fold_joints(num_joints: int, num_betas: int, subtree: np.ndarray, parents: np.ndarray,
                bone_js: np.ndarray, pose_dim: int | None) -> FoldedPoints:
    """The posed joints as folded points: x_j = Gt_j."""
    nj = num_joints
    P = None if pose_dim is None else np.zeros((nj, nj, 3, pose_dim))
    return _build(np.eye(nj), np.zeros((nj, nj, 3)), np.zeros((nj, nj, 3, num_betas)), P,
                  subtree, parents, bone_js, np.ones(nj))


_SPARSE_FROM_BATCH = 16  # batch size from which the pair sums use sparse products
_BATCH_FIRST_BELOW = 8  # smaller batches build the Jacobian batch-first, pairs innermost


@dataclass(frozen=True)
class Transforms:
    """World transforms in batch-last layout, shared by the point kernels.

    rot (J, 3, 3, B) world rotations; t (J + 1, 3, B) world joint positions then Th;
    parent_rot (J + 1, 3, 3, B) world rotation of each joint's parent (R(Rh) for the
    root) then I; omega (J + 1, 3, 3, B) = parent_rot @ Jl(r_j), the last being Jl(Rh).
    The extra entry is ``Rh``, handled as a joint above the root turning about Th.
    """

    rot: np.ndarray
    t: np.ndarray
    parent_rot: np.ndarray | None = None
    omega: np.ndarray | None = None


def _sum_pairs(dense: np.ndarray, sparse, values: np.ndarray) -> np.ndarray:
    """(R, P) @ values (P, ...) using the sparse form for large batches."""
    p = values.shape[0]
    flat = values.reshape(p, -1)
    out = sparse @ flat if flat.shape[1] >= 3 * _SPARSE_FROM_BATCH else dense @ flat
    return np.asarray(out).reshape((-1,) + values.shape[1:])


def points_forward(
    fp: FoldedPoints, tr: Transforms, betas_t: np.ndarray, pfeat_t: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Folded points (K, 3, B) and the pair parts c (P, 3, B), batch last.

    betas_t (nb, B); pfeat_t (np, B) or None. With the batch last every elementwise step
    runs over contiguous memory, and sums over pairs are (sparse) matrix products.
    """
    b = betas_t.shape[1]
    npair = len(fp.pk)
    q = (fp.pS @ betas_t).reshape(npair, 3, b) + fp.pM  # (P, 3[d], B)
    if fp.pP is not None and pfeat_t is not None:
        q += (fp.pP @ pfeat_t).reshape(npair, 3, b)
    r = tr.rot[fp.pj]  # (P, 3[c], 3[d], B)
    c = r[:, :, 0] * q[:, None, 0]
    c += r[:, :, 1] * q[:, None, 1]
    c += r[:, :, 2] * q[:, None, 2]
    c += fp.pW * tr.t[fp.pj]
    return _sum_pairs(fp.ksum, fp.ksum_sparse, c), c


def _cross_rows(omega: np.ndarray, d: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out[n, :, a] = cross(omega[n, :, a], d[n])`` with the batch last.

    omega (N, 3, 3, B), d (N, 3, B), out (N, 3, 3, B); the axes N and B may be any pair
    (the small-batch path passes (B, ..., A)).
    """
    tmp = np.empty(out.shape[:1] + out.shape[2:])
    dx, dy, dz = d[:, None, 0], d[:, None, 1], d[:, None, 2]
    for row, (i, j, di, dj) in enumerate(((1, 2, dz, dy), (2, 0, dx, dz), (0, 1, dy, dx))):
        np.multiply(omega[:, i], di, out=out[:, row])
        np.multiply(omega[:, j], dj, out=tmp)
        out[:, row] -= tmp
    return out


def points_jacobian(
    fp: FoldedPoints, c: np.ndarray, x: np.ndarray, tr: Transforms,
    drot: np.ndarray | None = None, pose_blocks: np.ndarray | None = None,
) -> np.ndarray:
    """d points / d [poses, betas, Rh, Th]: (B, K, 3, J*3 + nb + 6).

    c (P, 3, B), x (K, 3, B) from :func:`points_forward`; tr with all fields set;
    drot (B, J, 3, 3, 3) local rotation derivatives and pose_blocks (J,) corrective
    block of each joint (-1 for none), needed only with pose correctives. The result is
    built batch-last and returned as a (possibly non-contiguous) ``(B, ...)`` view.
    """
    b = c.shape[-1]
    nk, nj, nb = fp.num_points, fp.num_joints, fp.num_betas
    ncol = fp.num_params
    # pose: lever arms (subtree sums over pairs minus Wsub * Gt_i: one product), then one
    # cross product per (point, ancestor) block against the gathered Omega_i
    stacked = np.concatenate([c, tr.t])  # (P + J + 1, 3, B)
    dvec = _sum_pairs(fp.dsum, fp.dsum_sparse, stacked)  # (A, 3, B)
    # shape: shape_mat (K*nb, (J+1)*3) @ [Grot | R(Rh)] as ((j, d), (c, b))
    rhs = np.concatenate([tr.rot, tr.parent_rot[fp.root][None]]).transpose(0, 2, 1, 3)
    rhs = rhs.reshape((nj + 1) * 3, 3 * b)
    rs = (fp.shape_mat @ rhs).reshape(nk, nb, 3, b)
    if b < _BATCH_FIRST_BELOW:
        # few bodies: with the batch last every pass would loop over B values only, so
        # the blocks are built (B, row, column, A) with the pairs innermost
        og = tr.omega[fp.ai].transpose(3, 1, 2, 0)  # (B, 3, 3, A)
        blocks = np.empty((b, 3, 3, len(fp.ak)))
        _cross_rows(og, dvec.transpose(2, 1, 0), blocks)  # any leading/trailing axes
        out = np.zeros((b, nk * 3 * ncol))
        out[:, fp.aidx_ra] = blocks.reshape(b, -1)
        out[:, fp.th_rows] = fp.th_vals[:, 0]
        out = out.reshape(b, nk, 3, ncol)
        out[..., nj * 3: nj * 3 + nb] = rs.transpose(3, 0, 2, 1)
    else:
        out_t = np.zeros((nk * 3 * ncol, b))
        blocks = np.empty((len(fp.ak), 3, 3, b))
        _cross_rows(tr.omega[fp.ai], dvec, blocks)
        out_t[fp.aidx] = blocks.reshape(-1, b)
        out_t[fp.th_rows] = fp.th_vals
        out_t.reshape(nk, 3, ncol, b)[:, :, nj * 3: nj * 3 + nb] = rs.transpose(0, 2, 1, 3)
        out = out_t.T.reshape(b, nk, 3, ncol)
    if fp.pose_mat is not None and drot is not None:
        out[..., : nj * 3] += _corrective_jacobian(fp, tr.rot, drot, pose_blocks)
    return out


def _corrective_jacobian(fp: FoldedPoints, rot_t, drot, pose_blocks) -> np.ndarray:
    """Pose-corrective part of d x_k / d poses: (B, K, 3, J*3); rot_t (J, 3, 3, B)."""
    nj, b = rot_t.shape[0], rot_t.shape[-1]
    nk = fp.num_points
    lhs = rot_t.transpose(3, 1, 0, 2).reshape(b * 3, nj * 3)  # rows (b, c), cols (j, d)
    rp = (lhs @ fp.pose_mat).reshape(b, 3, nk, -1).transpose(0, 2, 1, 3)  # (B, K, 3, np)
    out = np.zeros((b, nk, 3, nj, 3))
    for i in np.flatnonzero(pose_blocks >= 0):
        blk = slice(pose_blocks[i] * 9, pose_blocks[i] * 9 + 9)
        out[:, :, :, i] = rp[..., blk] @ drot[:, None, i].reshape(b, 1, 9, 3)
    return out.reshape(b, nk, 3, nj * 3)
