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

    Pairs p (index last, "structure of arrays"): ``pk``/``pj`` (P,) point and joint,
    ``pW`` (P,), ``pM`` (3, P), ``pS`` (nb, 3*P), ``pP`` (np, 3*P) or None; ``ksum_t``
    (P, K) sums pairs into points. Ancestor pairs a (the pose Jacobian's nonzero
    blocks): ``ak``/``ai`` (A,), ``aW`` (A,) = Wsub, ``csum_t`` (P, A) subtree sums,
    ``aidx`` (9*A,) flat positions in the Jacobian, in (row, column, a) order.
    ``shape_mat`` (J*6, K*nb) maps [Grot | Grot_parent] to the shape Jacobian.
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
    ksum_t: np.ndarray
    ak: np.ndarray
    ai: np.ndarray
    aW: np.ndarray
    csum_t: np.ndarray
    aidx: np.ndarray
    shape_mat: np.ndarray
    pose_mat: np.ndarray | None
    row_sum: np.ndarray

    @property
    def num_params(self) -> int:
        return self.num_joints * 3 + self.num_betas + 6


def _build(W, M, S, P, subtree, bone_js, row_sum) -> FoldedPoints:
    nk, nj = W.shape
    nb = S.shape[-1]
    ncol = nj * 3 + nb + 6
    pk, pj = np.nonzero(W)
    pairs = len(pk)
    pS = S[pk, pj].transpose(2, 1, 0).reshape(nb, 3 * pairs)  # (nb, 3[d] * P)
    pP = None if P is None else P[pk, pj].transpose(2, 1, 0).reshape(P.shape[-1], 3 * pairs)
    ksum = np.zeros((nk, pairs))
    ksum[pk, np.arange(pairs)] = 1.0
    reach = ((W != 0).astype(float) @ subtree) > 0  # (K, J): point k depends on joint i
    ak, ai = np.nonzero(reach)
    csum = ((ak[:, None] == pk[None]) & (subtree[pj][:, ai].T > 0)).astype(float)  # (A, P)
    wsub = W @ subtree
    # flat Jacobian position of block entry (c, a) of ancestor pair n, in (c, a, n) order
    c = np.arange(3)[:, None, None]
    a = np.arange(3)[None, :, None]
    aidx = ((ak[None, None] * 3 + c) * ncol + ai[None, None] * 3 + a).reshape(-1)
    # shape Jacobian: rows (j, d) of Grot_j, then rows (m, d) of Grot_parent(m)
    s_dense = S.transpose(1, 2, 0, 3).reshape(nj * 3, nk * nb)
    g2 = np.einsum("km,mdn->mdkn", wsub, bone_js).reshape(nj * 3, nk * nb)
    pose_mat = None
    if P is not None:
        pose_mat = P.transpose(1, 2, 0, 3).reshape(nj * 3, -1)
    return FoldedPoints(
        num_points=nk, num_joints=nj, num_betas=nb, pk=pk, pj=pj, pW=W[pk, pj],
        pM=np.ascontiguousarray(M[pk, pj].T), pS=pS, pP=pP, ksum_t=ksum.T.copy(), ak=ak,
        ai=ai, aW=wsub[ak, ai], csum_t=csum.T.copy(),
        aidx=aidx, shape_mat=np.concatenate([s_dense, g2]), pose_mat=pose_mat,
        row_sum=np.asarray(row_sum, dtype=float))


def fold_points(
    regressor, weights: np.ndarray, v_template: np.ndarray, shapedirs: np.ndarray,
    posedirs: np.ndarray | None, j0: np.ndarray, js: np.ndarray, subtree: np.ndarray,
    bone_js: np.ndarray,
) -> FoldedPoints:
    """Fold a (K, V) regressor (dense or sparse) into per-joint terms.

    weights (V, J); v_template (V, 3); shapedirs (V, 3, nb); posedirs (V, 3, np) or None;
    j0 (J, 3) rest joints of the mean shape; js (J, 3, nb) their shape derivative;
    subtree (J, J) from :func:`closecap.body.lbs.subtree_matrix`; bone_js (J, 3, nb)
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
    return _build(W, M, S, P, subtree, bone_js, np.asarray(reg.sum(1)).ravel())


def fold_joints(num_joints: int, num_betas: int, subtree: np.ndarray, bone_js: np.ndarray,
                pose_dim: int | None) -> FoldedPoints:
    """The posed joints as folded points: x_j = Gt_j."""
    nj = num_joints
    P = None if pose_dim is None else np.zeros((nj, nj, 3, pose_dim))
    return _build(np.eye(nj), np.zeros((nj, nj, 3)), np.zeros((nj, nj, 3, num_betas)), P,
                  subtree, bone_js, np.ones(nj))


def points_forward(
    fp: FoldedPoints, g_rot: np.ndarray, g_t: np.ndarray, betas: np.ndarray,
    pfeat: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Folded points (B, K, 3) and the pair parts c (B, 3, P).

    g_rot (B, J, 3, 3), g_t (B, J, 3) world transforms; betas (B, nb); pfeat (B, np) or None.
    Pair arrays keep the pair index last ("structure of arrays"), so every elementwise
    step runs over contiguous memory; reductions over pairs are matrix products.
    """
    b = betas.shape[0]
    npair = len(fp.pk)
    q = (betas @ fp.pS).reshape(b, 3, npair) + fp.pM  # (B, 3[d], P)
    if fp.pP is not None and pfeat is not None:
        q += (pfeat @ fp.pP).reshape(b, 3, npair)
    r = g_rot.transpose(0, 2, 3, 1)[..., fp.pj]  # (B, 3[c], 3[d], P)
    c = r[:, :, 0] * q[:, None, 0]
    c += r[:, :, 1] * q[:, None, 1]
    c += r[:, :, 2] * q[:, None, 2]
    c += fp.pW * g_t.transpose(0, 2, 1)[..., fp.pj]
    x = (c.reshape(b * 3, npair) @ fp.ksum_t).reshape(b, 3, -1)
    return x.transpose(0, 2, 1), c


def _cross_columns(omega: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``out[..., :, a] = cross(omega[..., :, a], d[...])``; omega (..., 3, 3), d (..., 3)."""
    ox, oy, oz = omega[..., 0, :], omega[..., 1, :], omega[..., 2, :]
    dx, dy, dz = d[..., 0, None], d[..., 1, None], d[..., 2, None]
    return np.stack([oy * dz - oz * dy, oz * dx - ox * dz, ox * dy - oy * dx], axis=-2)


def points_jacobian(
    fp: FoldedPoints, c: np.ndarray, x: np.ndarray, g_rot: np.ndarray, g_t: np.ndarray,
    parent_rot: np.ndarray, omega_t: np.ndarray, jl_h: np.ndarray, th: np.ndarray,
    drot: np.ndarray | None = None, pose_blocks: np.ndarray | None = None,
) -> np.ndarray:
    """d points / d [poses, betas, Rh, Th]: (B, K, 3, J*3 + nb + 6).

    c (B, 3, P), x (B, K, 3) from :func:`points_forward`; g_rot/g_t world transforms;
    parent_rot (B, J, 3, 3) world rotation of each joint's parent (R(Rh) for the root);
    omega_t (B, 3, 3, J): ``omega[b, :, :, j] = parent_rot[b, j] @ Jl(r_j)`` (joint
    last); jl_h (B, 3, 3) = Jl(Rh); th (B, 3); drot (B, J, 3, 3, 3) local rotation
    derivatives and pose_blocks (J,) corrective block of each joint (-1 for none),
    needed only with pose correctives.
    """
    b = c.shape[0]
    nk, nj, nb = fp.num_points, fp.num_joints, fp.num_betas
    ncol = fp.num_params
    npair = len(fp.pk)
    out = np.zeros((b, nk * 3 * ncol))
    # pose: subtree sums over pairs (a matrix product), then one cross product per
    # (point, ancestor) block, all with the block index last.
    dvec = (c.reshape(b * 3, npair) @ fp.csum_t).reshape(b, 3, -1)
    dvec -= fp.aW * g_t.transpose(0, 2, 1)[..., fp.ai]  # (B, 3, A)
    om = omega_t[..., fp.ai]  # (B, 3[x], 3[a], A)
    blocks = np.empty((b, 3, 3, len(fp.ak)))
    dx, dy, dz = dvec[:, None, 0], dvec[:, None, 1], dvec[:, None, 2]
    np.multiply(om[:, 1], dz, out=blocks[:, 0])
    blocks[:, 0] -= om[:, 2] * dy
    np.multiply(om[:, 2], dx, out=blocks[:, 1])
    blocks[:, 1] -= om[:, 0] * dz
    np.multiply(om[:, 0], dy, out=blocks[:, 2])
    blocks[:, 2] -= om[:, 1] * dx
    out[:, fp.aidx] = blocks.reshape(b, -1)
    out = out.reshape(b, nk, 3, ncol)
    # shape: [Grot | Grot_parent] (B*3, J*6) @ shape_mat (J*6, K*nb)
    lhs = np.concatenate([g_rot.transpose(0, 2, 1, 3).reshape(b, 3, nj * 3),
                          parent_rot.transpose(0, 2, 1, 3).reshape(b, 3, nj * 3)], axis=2)
    rs = (lhs.reshape(b * 3, nj * 6) @ fp.shape_mat).reshape(b, 3, nk, nb)
    out[..., nj * 3: nj * 3 + nb] = rs.transpose(0, 2, 1, 3)
    rel = x - fp.row_sum[None, :, None] * th[:, None]
    out[..., nj * 3 + nb: nj * 3 + nb + 3] = _cross_columns(jl_h[:, None], rel)
    out[..., nj * 3 + nb + 3:] = fp.row_sum[None, :, None, None] * np.eye(3)
    if fp.pose_mat is not None and drot is not None:
        out[..., : nj * 3] += _corrective_jacobian(fp, g_rot, drot, pose_blocks)
    return out


def _corrective_jacobian(fp: FoldedPoints, g_rot, drot, pose_blocks) -> np.ndarray:
    """Pose-corrective part of d x_k / d poses: (B, K, 3, J*3)."""
    b, nj = g_rot.shape[:2]
    nk = fp.num_points
    lhs = g_rot.transpose(0, 2, 1, 3).reshape(b * 3, nj * 3)
    rp = (lhs @ fp.pose_mat).reshape(b, 3, nk, -1).transpose(0, 2, 1, 3)  # (B, K, 3, np)
    out = np.zeros((b, nk, 3, nj, 3))
    for i in np.flatnonzero(pose_blocks >= 0):
        blk = slice(pose_blocks[i] * 9, pose_blocks[i] * 9 + 9)
        out[:, :, :, i] = rp[..., blk] @ drot[:, None, i].reshape(b, 1, 9, 3)
    return out.reshape(b, nk, 3, nj * 3)
