"""Keypoints and joints without the mesh, with analytic Jacobians.

A keypoint regressor ``Kreg`` (K, V) over posed vertices is folded into the
skinning: with ``w`` (V, J) the skinning weights,

    W[k, j]  = sum_v Kreg[k, v] w[v, j]                       (K, J)
    M[k, j]  = sum_v Kreg[k, v] w[v, j] v_template[v] - W[k, j] J0[j]     (K, J, 3)
    S[k, j]  = sum_v Kreg[k, v] w[v, j] shapedirs[v] - W[k, j] JS[j]      (K, J, 3, nb)
    P[k, j]  = sum_v Kreg[k, v] w[v, j] posedirs[v]                       (K, J, 3, np)

so that a keypoint is ``x_k = sum_j c_kj`` with
``c_kj = Grot_j (M_kj + S_kj beta + P_kj p) + W_kj Gt_j``, where ``(Grot, Gt)``
are the joints' world transforms (global rotation ``Rh`` and translation ``Th``
included) and ``p`` the pose-corrective feature. This equals the regressor
applied to the skinned mesh exactly (weights rows are normalised to sum to 1).

Derivatives (all in the world frame). Turning joint ``i``'s rotation vector by
``dr`` turns everything below ``i`` by the world angular velocity
``Omega_i dr`` with ``Omega_i = Grot_parent(i) @ Jl(r_i)`` (``Jl`` the SO(3)
left Jacobian; the root's parent rotation is ``R(Rh)``) about ``Gt_i``:

    d x_k / d r_i = Omega_i[:, a] x (C_ki - Wsub_ki Gt_i)   for column a,
    C_ki = sum_{j in subtree(i)} c_kj,   Wsub_ki = sum_{j in subtree(i)} W_kj.

Shape: ``d x_k / d beta = sum_j Grot_j S_kj + sum_m Wsub_km E_m`` with
``E_m = Grot_parent(m) (JS_m - JS_parent(m))`` (the bone offset's shape
derivative). Global: ``d x / d Rh = Jl(Rh)[:, a] x (x - s_k Th)``, ``d x / d Th = s_k I``
where ``s_k`` is the regressor's row sum (1 for a weighted average).
Posed joints are ``Gt_j``: the same rules with a single point per joint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class FoldedPoints:
    """A point regressor folded into skinning (see the module docstring); float64."""

    W: np.ndarray  # (K, J)
    M: np.ndarray  # (K, J, 3)
    S: np.ndarray  # (K, J, 3, nb)
    P: np.ndarray | None  # (K, J, 3, np) or None without pose correctives
    Wsub: np.ndarray  # (K, J)
    row_sum: np.ndarray  # (K,)

    @property
    def num_points(self) -> int:
        return self.W.shape[0]


def fold_points(
    regressor, weights: np.ndarray, v_template: np.ndarray, shapedirs: np.ndarray,
    posedirs: np.ndarray | None, j0: np.ndarray, js: np.ndarray, subtree: np.ndarray,
) -> FoldedPoints:
    """Fold a (K, V) regressor (dense or sparse) into per-joint terms.

    weights (V, J); v_template (V, 3); shapedirs (V, 3, nb); posedirs (V, 3, np) or None;
    j0 (J, 3) rest joints of the mean shape; js (J, 3, nb) their shape derivative;
    subtree (J, J) from :func:`closecap.body.lbs.subtree_matrix`.
    """
    reg = sp.csr_matrix(regressor)
    cols = np.unique(reg.indices)  # vertices the regressor touches
    reg_c = reg[:, cols].toarray()  # (K, Vc)
    w_c = weights[cols]  # (Vc, J)
    nk, nj = reg.shape[0], weights.shape[1]
    nb = shapedirs.shape[2]
    kw = reg_c[:, :, None] * w_c[None]  # (K, Vc, J)
    W = kw.sum(1)
    M = np.einsum("kvj,vc->kjc", kw, v_template[cols]) - W[..., None] * j0[None]
    S = np.einsum("kvj,vcn->kjcn", kw, shapedirs[cols]) - W[..., None, None] * js[None]
    P = None
    if posedirs is not None:
        P = np.einsum("kvj,vcn->kjcn", kw, posedirs[cols])
    assert S.shape == (nk, nj, 3, nb)
    return FoldedPoints(W=W, M=M, S=S, P=P, Wsub=W @ subtree,
                        row_sum=np.asarray(reg.sum(1)).ravel())


def points_forward(
    fp: FoldedPoints, g_rot: np.ndarray, g_t: np.ndarray, betas: np.ndarray,
    pfeat: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Folded points and their per-joint parts.

    g_rot (B, J, 3, 3), g_t (B, J, 3) world transforms; betas (B, nb); pfeat (B, np) or None.
    Returns points (B, K, 3) and parts c (B, K, J, 3).
    """
    q = fp.M[None] + np.einsum("kjcn,bn->bkjc", fp.S, betas, optimize=True)
    if fp.P is not None and pfeat is not None:
        q = q + np.einsum("kjcn,bn->bkjc", fp.P, pfeat, optimize=True)
    c = np.einsum("bjcd,bkjd->bkjc", g_rot, q, optimize=True)
    c += fp.W[None, :, :, None] * g_t[:, None]
    return c.sum(2), c


def parent_rotations(g_rot: np.ndarray, parents: np.ndarray, root_rot: np.ndarray) -> np.ndarray:
    """Global rotation of each joint's parent (B, J, 3, 3); roots get ``root_rot`` (B, 3, 3)."""
    pr = g_rot[:, np.maximum(parents, 0)].copy()
    roots = np.flatnonzero(parents < 0)
    pr[:, roots] = root_rot[:, None]
    return pr


def _cross_columns(omega: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``out[..., :, a] = cross(omega[..., :, a], d[...])``; omega (..., 3, 3), d (..., 3)."""
    ox, oy, oz = omega[..., 0, :], omega[..., 1, :], omega[..., 2, :]
    dx, dy, dz = d[..., 0, None], d[..., 1, None], d[..., 2, None]
    return np.stack([oy * dz - oz * dy, oz * dx - ox * dz, ox * dy - oy * dx], axis=-2)


def points_jacobian(
    fp: FoldedPoints, c: np.ndarray, x: np.ndarray, g_rot: np.ndarray, g_t: np.ndarray,
    omega: np.ndarray, e_shape: np.ndarray, subtree: np.ndarray, jl_h: np.ndarray,
    th: np.ndarray, drot: np.ndarray | None, pose_blocks: np.ndarray | None,
) -> np.ndarray:
    """d points / d [poses, betas, Rh, Th]: (B, K, 3, J*3 + nb + 6).

    c (B, K, J, 3) and x (B, K, 3) from :func:`points_forward`; omega (B, J, 3, 3) world
    angular-velocity Jacobians; e_shape (B, J, 3, nb) bone-offset shape derivatives;
    jl_h (B, 3, 3) left Jacobian of Rh times nothing (the root's world frame);
    th (B, 3); drot (B, J, 3, 3, 3) local rotation derivatives and pose_blocks (J,)
    corrective block of each joint (-1 for none), only when ``fp.P`` is set.
    """
    b, nk, nj, _ = c.shape
    nb = fp.S.shape[-1]
    out = np.zeros((b, nk, 3, nj * 3 + nb + 6))
    csub = np.matmul(np.swapaxes(c, 2, 3), subtree)  # (B, K, 3, J)
    dvec = np.swapaxes(csub, 2, 3) - fp.Wsub[None, :, :, None] * g_t[:, None]  # (B, K, J, 3)
    jp = _cross_columns(omega[:, None], dvec)  # (B, K, J, 3, 3)
    if fp.P is not None and drot is not None:
        jp = jp + _corrective_jacobian(fp, g_rot, drot, pose_blocks)
    out[..., : nj * 3] = np.swapaxes(jp, 2, 3).reshape(b, nk, 3, nj * 3)
    # shape: sum_j Grot_j S_kj  +  sum_m Wsub_km E_m
    rs = np.einsum("bjcd,kjdn->bkcn", g_rot, fp.S, optimize=True)
    rs += np.einsum("km,bmcn->bkcn", fp.Wsub, e_shape, optimize=True)
    out[..., nj * 3: nj * 3 + nb] = rs
    rel = x - fp.row_sum[None, :, None] * th[:, None]
    out[..., nj * 3 + nb: nj * 3 + nb + 3] = _cross_columns(jl_h[:, None], rel)
    out[..., nj * 3 + nb + 3:] = fp.row_sum[None, :, None, None] * np.eye(3)
    return out


def _corrective_jacobian(fp, g_rot, drot, pose_blocks) -> np.ndarray:
    """Pose-corrective part of d x_k / d r_i: (B, K, J, 3, 3)."""
    b, nj = g_rot.shape[:2]
    nk = fp.W.shape[0]
    rp = np.einsum("bjcd,kjdn->bkcn", g_rot, fp.P, optimize=True)  # (B, K, 3, np)
    out = np.zeros((b, nk, nj, 3, 3))
    for i in np.flatnonzero(pose_blocks >= 0):
        blk = slice(pose_blocks[i] * 9, pose_blocks[i] * 9 + 9)
        out[:, :, i] = rp[..., blk] @ drot[:, None, i].reshape(b, 1, 9, 3)
    return out


def joints_jacobian(
    g_t: np.ndarray, omega: np.ndarray, e_shape: np.ndarray, subtree: np.ndarray,
    jl_h: np.ndarray, th: np.ndarray,
) -> np.ndarray:
    """d joints / d [poses, betas, Rh, Th]: (B, J, 3, J*3 + nb + 6); joints are g_t (B, J, 3)."""
    b, nj, _ = g_t.shape
    nb = e_shape.shape[-1]
    out = np.zeros((b, nj, 3, nj * 3 + nb + 6))
    strict = subtree - np.eye(nj)  # strict[j, i] = 1 when i is a proper ancestor of j
    rel = g_t[:, :, None] - g_t[:, None]  # (B, J[j], J[i], 3) = Gt_j - Gt_i
    jp = _cross_columns(omega[:, None], rel) * strict[None, :, :, None, None]
    out[..., : nj * 3] = np.swapaxes(jp, 2, 3).reshape(b, nj, 3, nj * 3)
    out[..., nj * 3: nj * 3 + nb] = np.einsum("jm,bmcn->bjcn", subtree, e_shape, optimize=True)
    out[..., nj * 3 + nb: nj * 3 + nb + 3] = _cross_columns(jl_h[:, None], g_t - th[:, None])
    out[..., nj * 3 + nb + 3:] = np.eye(3)
    return out
