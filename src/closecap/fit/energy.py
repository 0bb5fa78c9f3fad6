"""The energy of the fit: a list of terms behind one interface.

Eq. 8 of the paper, ``E(beta, theta) = E_p(beta, theta) + sum_v E_j(beta, theta; K_v,
J_est^v)``, is the data term ``E_j`` (Eq. 10, :class:`DataTerm`, with the Geman-McClure
penalty of Eq. 11) summed over the views, plus the prior term ``E_p = lambda_theta
E_theta + lambda_beta E_beta`` (Eq. 9: :class:`GaussianPosePrior` or
:class:`ResidualPosePrior` for ``E_theta``, :class:`ShapePrior` for ``E_beta``). The
default mode adds the 3D skeleton (:class:`SkeletonTerm`), temporal smoothness
(:class:`TemporalTerm`), joint limits (:class:`JointLimitTerm`) and interpenetration
(:mod:`closecap.fit.interpenetration`).

Every term is a stack of residual rows ``r`` costing ``0.5 |r|^2`` (the weights as in
:mod:`closecap.fit.config`). An :class:`EnergyTerm` gives ``weight(stage)``, the weight
a stage gives it (0: off in that stage), and ``add(at, weight, ne)``: the cost of its
rows at a point and, unless ``ne`` is None (a trial step's cost alone), their ``J^T J``
and ``J^T r`` added to the :class:`NormalEquations`.

Unknowns (:class:`Layout`): every unit's (person-frame's) block ``[pose_body (D), Rh (3),
Th (3)]`` in order, then every free shape block ``(nb)``. Most rows touch one unit only:
their normal equations are gathered per unit in its P local columns first.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from closecap.body import BodyModel
from closecap.body.prior import GMMPosePrior, JointLimitPrior
from closecap.body.shape_prior import adult_shape_prior
from closecap.errors import CloseCapError, InputError
from closecap.fit.config import PriorConfig, Stage, TemporalConfig
from closecap.fit.robust import gm_energy, gm_sqrt_residual
from closecap.fit.terms import (
    Rig,
    push_through,
    reduce_to_keypoints,
    reprojection_blocks,
    reprojection_energy,
)

log = logging.getLogger(__name__)


@functools.lru_cache(maxsize=16)
def _local_columns(num_joints: int, num_betas: int, betas: bool) -> np.ndarray:
    """The model Jacobian columns [poses, betas, Rh, Th] a unit keeps, in its local order
    [pose_body (no root), Rh, Th] (+ betas): read-only (P,)."""
    j3, nb = num_joints * 3, num_betas
    parts = [np.arange(3, j3), np.arange(j3 + nb, j3 + nb + 6)]
    cols = np.concatenate(parts + ([np.arange(j3, j3 + nb)] if betas else []))
    cols.flags.writeable = False
    return cols


class Layout:
    """Where the unknowns sit in x (module docstring).

    betas: (B, nb) the units' shapes (used where a unit has no shape group);
    shape_groups: per unit its shared shape block, or None (fixed shape).
    Local columns of a unit: [pose_body, Rh, Th] and, when the problem has free shapes,
    the betas (P in all); ``cols`` (P,) are they among the body model's Jacobian
    columns [poses, betas, Rh, Th] (the root rotation poses[0:3] stays zero).
    """

    def __init__(self, num_joints: int, num_betas: int, betas, shape_groups, num_shape_groups: int):
        self.num_units = B = len(betas)
        self.D = (int(num_joints) - 1) * 3
        self.nb = nb = int(num_betas)
        self.block = k = self.D + 6
        self.num_shape_groups = num_shape_groups
        self.size = B * k + num_shape_groups * nb
        self.betas = np.asarray(betas, float)
        self.shape_groups = list(shape_groups)
        self.beta_slices = [
            None if s is None else slice(B * k + s * nb, B * k + (s + 1) * nb)
            for s in self.shape_groups
        ]
        self.cols = _local_columns(int(num_joints), nb, bool(num_shape_groups))
        self.P = len(self.cols)

    @property
    def blocks(self) -> list[np.ndarray]:
        """Partition of the unknowns: one block per unit and per shape group."""
        B, k, nb = self.num_units, self.block, self.nb
        out = [u * k + np.arange(k) for u in range(B)]
        return out + [B * k + g * nb + np.arange(nb) for g in range(self.num_shape_groups)]

    def pack(self, pose_body, Rh, Th, betas_groups=None) -> np.ndarray:
        """x from (B, D), (B, 3), (B, 3) and (G, nb) shape blocks."""
        x = np.zeros(self.size)
        n = self.num_units * self.block
        x[:n] = np.concatenate([pose_body, Rh, Th], axis=1).reshape(-1)
        if self.num_shape_groups:
            x[n:] = np.asarray(betas_groups, float).reshape(-1)
        return x

    def unit_blocks(self, x: np.ndarray) -> np.ndarray:
        """The unit blocks (B, D + 6) of x (a view)."""
        return x[: self.num_units * self.block].reshape(self.num_units, self.block)

    def shape_blocks(self, x: np.ndarray) -> np.ndarray:
        """The free shape blocks (G, nb) of x (a view)."""
        return x[self.num_units * self.block :].reshape(self.num_shape_groups, self.nb)

    def unpack(self, x: np.ndarray):
        """x -> pose_body (B, D), betas (B, nb), Rh (B, 3), Th (B, 3)."""
        blk, D = self.unit_blocks(x), self.D
        betas = self.betas.copy()
        if self.num_shape_groups:
            groups = self.shape_blocks(x)
            for u, s in enumerate(self.shape_groups):
                if s is not None:
                    betas[u] = groups[s]
        return blk[:, :D], betas, blk[:, D : D + 3], blk[:, D + 3 :]

    def local(self, x: np.ndarray, u: int) -> np.ndarray:
        """Unit u's local unknowns [pose_body, Rh, Th] and, when the problem has free
        shapes, its betas (fixed betas: zeros)."""
        k = self.block
        if self.P == k:  # no beta columns
            return x[u * k : (u + 1) * k]
        sl = self.beta_slices[u]
        return np.concatenate(
            [x[u * k : (u + 1) * k], x[sl] if sl is not None else np.zeros(self.nb)]
        )


@dataclass(frozen=True, eq=False)
class Point:
    """Where the terms are evaluated: x (N,), its unit blocks (B, D + 6) and their
    pose_body (B, D) (views of x), the model keypoints X (B, K, 3) (world, metres) and
    their derivatives dX (B, K, 3, P) in the units' local columns (None: cost only)."""

    x: np.ndarray
    blocks: np.ndarray
    pose_body: np.ndarray
    X: np.ndarray
    dX: np.ndarray | None

    def poses(self) -> np.ndarray:
        """(B, J*3) body poses with a zero root rotation."""
        return np.concatenate([np.zeros((len(self.pose_body), 3)), self.pose_body], axis=1)


class NormalEquations:
    """``J^T J`` and ``J^T r`` of the rows added so far: per unit in local columns (Hu
    (B, P, P), gu (B, P), and a diagonal on the unit blocks) until :meth:`full` assembles
    the whole system H (N, N), g (N,) once; rows coupling units or touching the shape
    blocks go there. Rows on the model keypoints (:meth:`add_keypoints`) are summed per
    keypoint first and pushed through the keypoints' Jacobian once."""

    def __init__(self, layout: Layout):
        self.layout = layout
        self.Hu: np.ndarray | None = None
        self.gu: np.ndarray | None = None
        self.kC: np.ndarray | None = None  # per keypoint (B, K, 3, 3), (B, K, 3), not yet
        self.kc: np.ndarray | None = None  # pushed through kdX (B, K, 3, P)
        self.kdX: np.ndarray | None = None
        self.kcols: np.ndarray | None = None  # the keypoints they touch (None: all)
        self.diag: np.ndarray | None = None
        self.gdiag: np.ndarray | None = None
        self.H: np.ndarray | None = None
        self.g: np.ndarray | None = None

    def add_local(self, H: np.ndarray, g: np.ndarray) -> None:
        """Add per-unit blocks H (B, P, P), g (B, P) (the first ones are kept, not copied)."""
        assert self.H is None, "per-unit rows after the full system was assembled"
        if self.Hu is None:
            self.Hu, self.gu = H, g
        else:
            self.Hu += H
            self.gu += g

    def add_keypoints(
        self, C: np.ndarray, c: np.ndarray, dX: np.ndarray, cols: np.ndarray | None = None
    ) -> None:
        """Add rows on model keypoints: per keypoint ``J^T J`` C (B, k, 3, 3) and ``J^T r``
        c (B, k, 3) in world coordinates, for the keypoints ``cols`` (k,) (distinct; None:
        all K); dX (B, K, 3, P): the keypoints' derivatives in local columns (the same
        array for every call). The rows are summed per keypoint and pushed through dX
        together (one product instead of one per term) when the per-unit blocks are read
        (:meth:`local`, :meth:`full`); the first full-K arrays are kept, not copied."""
        assert self.H is None, "per-unit rows after the full system was assembled"
        if self.kC is None:
            self.kdX, self.kcols = dX, cols
            if cols is None:
                self.kC, self.kc = C, c
                return
            B, K = dX.shape[:2]
            self.kC, self.kc = np.zeros((B, K, 3, 3)), np.zeros((B, K, 3))
        else:
            assert dX is self.kdX, "keypoint rows of another point"
            if cols is None or self.kcols is None:
                self.kcols = None
            else:
                self.kcols = np.union1d(self.kcols, cols)
        assert self.kc is not None
        if cols is None:
            self.kC += C
            self.kc += c
        else:
            self.kC[:, cols] += C
            self.kc[:, cols] += c

    def _push_keypoints(self) -> None:
        """The pending keypoint rows (:meth:`add_keypoints`) into the per-unit blocks
        (through the derivatives of the keypoints they touch only)."""
        if self.kC is not None:
            C, c, dX, cols = self.kC, self.kc, self.kdX, self.kcols
            assert c is not None and dX is not None
            self.kC = self.kc = self.kdX = self.kcols = None
            if cols is not None:
                C, c, dX = C[:, cols], c[:, cols], dX[:, cols]
            self.add_local(*push_through(C, c, dX))

    def local(self) -> tuple[np.ndarray, np.ndarray]:
        """The per-unit blocks Hu (B, P, P), gu (B, P), to add to in place."""
        assert self.H is None, "per-unit rows after the full system was assembled"
        self._push_keypoints()
        if self.Hu is None:
            L = self.layout
            self.Hu, self.gu = np.zeros((L.num_units, L.P, L.P)), np.zeros((L.num_units, L.P))
        assert self.gu is not None
        return self.Hu, self.gu

    def add_diagonal(self, h: np.ndarray, g: np.ndarray) -> None:
        """Add rows with a diagonal ``J^T J`` on the unit blocks: h, g (B, D + 6)."""
        assert self.H is None, "per-unit rows after the full system was assembled"
        if self.diag is None:
            shape = (self.layout.num_units, self.layout.block)
            self.diag, self.gdiag = np.broadcast_to(h, shape).copy(), np.array(g, float)
        else:
            self.diag += h
            self.gdiag += g

    def full(self) -> tuple[np.ndarray, np.ndarray]:
        """The whole system H (N, N), g (N,) (assembled from the per-unit parts once)."""
        if self.H is None:
            L = self.layout
            B, k, P = L.num_units, L.block, L.P
            Hu, gu = self.local()
            if self.diag is not None:
                Hu = np.ascontiguousarray(Hu)  # (a no-op) so that the diagonal is a view
                Hu.reshape(B, -1)[:, :: P + 1][:, :k] += self.diag
                gu[:, :k] += self.gdiag
            self.H, self.g = np.zeros((L.size, L.size)), np.zeros(L.size)
            if P == k and not L.num_shape_groups:  # block diagonal: copies
                for u in range(B):
                    self.H[u * k : (u + 1) * k, u * k : (u + 1) * k] = Hu[u]
                self.g[:] = gu.reshape(-1)
            else:
                for u in range(B):
                    self.scatter(u, u, Hu[u], gu[u])
        assert self.g is not None
        return self.H, self.g

    def scatter(self, u: int, w: int, M: np.ndarray, m: np.ndarray | None) -> None:
        """Add a local (P, P) block coupling units u (rows) and w (columns) to H (and the
        local gradient m of unit u to g), dropping fixed betas."""
        H, g = self.full()
        k = self.layout.block
        ou, ow = u * k, w * k
        H[ou : ou + k, ow : ow + k] += M[:k, :k]
        su, sw = self.layout.beta_slices[u], self.layout.beta_slices[w]
        if su is not None:
            H[su, ow : ow + k] += M[k:, :k]
        if sw is not None:
            H[ou : ou + k, sw] += M[:k, k:]
        if su is not None and sw is not None:
            H[su, sw] += M[k:, k:]
        if m is not None:
            g[ou : ou + k] += m[:k]
            if su is not None:
                g[su] += m[k:]

    def add_pair(self, a: int, b: int, r: np.ndarray, Ja: np.ndarray, Jb: np.ndarray) -> float:
        """Add rows r (R,) with local Jacobians Ja, Jb (R, P) of units a and b; their cost."""
        if r.size == 0:
            return 0.0
        self.scatter(a, a, Ja.T @ Ja, Ja.T @ r)
        self.scatter(b, b, Jb.T @ Jb, Jb.T @ r)
        Hab = Ja.T @ Jb
        self.scatter(a, b, Hab, None)
        self.scatter(b, a, Hab.T, None)
        return 0.5 * float(r @ r)


class EnergyTerm(Protocol):
    """One term of the energy (module docstring)."""

    name: str

    def weight(self, stage: Stage) -> float:
        """The weight of the term in ``stage`` (0: off)."""
        ...

    def add(self, at: Point, weight: float, ne: NormalEquations | None) -> float:
        """0.5 |r|^2 of the term's rows at ``at``; with ``ne`` their ``J^T J`` and
        ``J^T r`` are added to it (ne None: the cost alone, ``at.dX`` may be None)."""
        ...


class DataTerm:
    """Eq. 10 summed over the views (with Eq. 11): per view v and keypoint i, the
    Geman-McClure square-root residual of the pinhole projection of the model keypoint
    minus the observed one, undistorted pixels, weighted by ``sqrt(c_i * view weight *
    stage weight)`` (:func:`closecap.fit.terms.reprojection_blocks`).

    units: the problem's units (obs (V, K, 2), conf (V, K), sigma (V,), view_weight (V,)).
    """

    name = "data"

    def __init__(self, rig: Rig, units):
        self.rig, self.units = rig, units
        self.obs = np.stack([u.obs for u in units])
        self.conf = np.stack([u.conf for u in units])
        self.sigma = np.stack([u.sigma for u in units])
        self._weights: np.ndarray | None = None
        self._weights_of: list[np.ndarray] | None = None

    def weights(self) -> np.ndarray:
        """(B, V, K) confidence times the units' view weights (read-only; recomputed when
        a unit's ``view_weight`` is replaced)."""
        vws = [u.view_weight for u in self.units]
        last = self._weights_of  # the arrays themselves (ids stay unique)
        if last is None or any(a is not b for a, b in zip(last, vws, strict=True)):
            w = self.conf * np.stack(vws)[:, :, None]
            w.flags.writeable = False
            self._weights, self._weights_of = w, vws
        assert self._weights is not None
        return self._weights

    def weight(self, stage: Stage) -> float:
        return stage.data_weight

    def add(self, at: Point, weight: float, ne: NormalEquations | None) -> float:
        w = self.weights() * weight
        if ne is None:  # sum |r|^2 without the residuals themselves
            return 0.5 * reprojection_energy(self.rig, at.X, self.obs, w, self.sigma)
        r, A, _ = reprojection_blocks(self.rig, at.X, self.obs, w, self.sigma)
        assert at.dX is not None  # ne given: the derivatives were computed
        ne.add_keypoints(*reduce_to_keypoints(r, A), at.dX)
        return 0.5 * float(np.sum(r * r))


class SkeletonTerm:
    """Model keypoints pulled onto the tracker's triangulated skeleton (beyond the
    paper): rows ``sqrt(w c_k)`` times the Geman-McClure square-root residual of
    ``X_k - S_k`` (metres, sigma ``sigma_m``); skeleton (B, K, 4), confidence 0 = missing."""

    name = "skeleton"

    def __init__(self, skeleton: np.ndarray, sigma_m: float):
        self.points, self.conf, self.sigma_m = skeleton[..., :3], skeleton[..., 3], sigma_m

    def weight(self, stage: Stage) -> float:
        return stage.skeleton_weight

    def add(self, at: Point, weight: float, ne: NormalEquations | None) -> float:
        if ne is None:
            e3 = gm_energy(at.X - self.points, self.sigma_m)
            return 0.5 * weight * float(np.sum(self.conf * e3))
        r3, G3 = gm_sqrt_residual(at.X - self.points, self.sigma_m)
        w3 = np.sqrt(weight * self.conf)
        r3 = r3 * w3[..., None]
        G3 = G3 * w3[..., None, None]
        C3 = np.matmul(G3.transpose(0, 1, 3, 2), G3)
        c3 = np.matmul(G3.transpose(0, 1, 3, 2), r3[..., None])[..., 0]
        assert at.dX is not None  # ne given: the derivatives were computed
        ne.add_keypoints(C3, c3, at.dX)
        return 0.5 * float(np.sum(r3 * r3))


class GaussianPosePrior:
    """``E_theta`` of Eq. 9 as a zero-mean isotropic Gaussian on the body pose: rows
    ``sqrt(lambda_theta) theta / sigma`` (sigma radians), a diagonal ``J^T J``.

    The default mode's prior, and the fallback where no GMM prior fits the model.
    scales: (B,) per-unit factors of the weight (units seen by few views,
    ``FitConfig.sparse``), or None for 1.
    """

    name = "pose_prior"

    def __init__(self, dim: int, sigma: float = 0.5, scales: np.ndarray | None = None):
        self.dim, self.sigma = int(dim), float(sigma)
        self.scales = None if scales is None else np.asarray(scales, float)

    def residuals_and_jacobian(self, pose_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rows at unit weight: r (B, D) = theta / sigma and dr/dtheta (B, D, D)."""
        pose_body = np.atleast_2d(pose_body)
        b = pose_body.shape[0]
        jac = np.broadcast_to(np.eye(self.dim) / self.sigma, (b, self.dim, self.dim))
        return pose_body / self.sigma, jac

    def weight(self, stage: Stage) -> float:
        return stage.pose_prior_weight

    def add(self, at: Point, weight: float, ne: NormalEquations | None) -> float:
        pw = np.zeros(at.blocks.shape[1])  # J^T J's diagonal on a unit block
        pw[: self.dim] = weight / self.sigma**2
        if self.scales is not None:
            pw = pw * self.scales[:, None]
        pg = pw * at.blocks
        if ne is not None:
            ne.add_diagonal(pw, pg)
        return 0.5 * float(np.sum(pg * at.blocks))


class ResidualPosePrior:
    """``E_theta`` of Eq. 9 through a prior's residual rows: ``prior`` has
    ``residuals_and_jacobian(pose_body (B, D)) -> r (B, R), dr/dtheta (B, R, D)``, e.g.
    the max-mixture rows of :class:`closecap.body.prior.GMMPosePrior` (the paper's GMM);
    rows ``sqrt(lambda_theta) r``. units: the indices (distinct) of the units that get the
    rows, or None for all."""

    name = "pose_prior"

    def __init__(self, prior, units: np.ndarray | None = None):
        self.prior = prior
        self.units = None if units is None else np.asarray(units, int)

    def weight(self, stage: Stage) -> float:
        return stage.pose_prior_weight

    def add(self, at: Point, weight: float, ne: NormalEquations | None) -> float:
        idx = slice(None) if self.units is None else self.units
        rp, Jp = (np.asarray(a) for a in self.prior.residuals_and_jacobian(at.pose_body[idx]))
        if ne is not None:
            Hu, gu = ne.local()
            D = at.pose_body.shape[1]
            Hu[idx, :D, :D] += weight * np.matmul(Jp.transpose(0, 2, 1), Jp)
            gu[idx, :D] += weight * np.einsum("brd,br->bd", Jp, rp)
        return 0.5 * weight * float(np.sum(rp * rp))


class TemporalTerm:
    """Smoothness towards the previous frame (beyond the paper): rows ``sqrt(w) (x -
    target)`` on the unit blocks; w (B, D + 6) per column (per squared radian on
    pose_body, per squared metre on Th, 0 elsewhere), target (B, D + 6)."""

    name = "temporal"

    def __init__(self, w: np.ndarray, target: np.ndarray):
        self.w, self.target = w, target

    @classmethod
    def from_units(
        cls, units, D: int, config: TemporalConfig, scales: np.ndarray | None = None
    ) -> TemporalTerm | None:
        """The term of units with ``prev_pose`` / ``prev_Th`` targets; None if none.
        scales: (B,) per-unit factors of the weights (None: 1)."""
        tp, tt = config.pose_weight, config.trans_weight
        w, target = np.zeros((len(units), D + 6)), np.zeros((len(units), D + 6))
        for u, unit in enumerate(units):
            if unit.prev_pose is not None and tp > 0:
                w[u, :D], target[u, :D] = tp, unit.prev_pose
            if unit.prev_Th is not None and tt > 0:
                w[u, D + 3 :], target[u, D + 3 :] = tt, unit.prev_Th
        if scales is not None:
            w *= np.asarray(scales, float)[:, None]
        return cls(w, target) if w.any() else None

    def weight(self, stage: Stage) -> float:
        return 1.0  # the rows carry their weights

    def add(self, at: Point, weight: float, ne: NormalEquations | None) -> float:
        d = at.blocks - self.target
        td = self.w * d
        if ne is not None:
            ne.add_diagonal(self.w, td)
        return 0.5 * float(np.sum(td * d))


class JointLimitTerm:
    """Knees and elbows bend one way: the hinge rows ``sqrt(w) r`` of
    :class:`closecap.body.prior.JointLimitPrior` (w per squared radian; beyond the paper).

    A hinge row is nonzero only while its joint bends the wrong way, and then it touches
    that joint's 3 pose columns: only those rows and 3x3 blocks are added.
    """

    name = "joint_limits"

    def __init__(self, limits: JointLimitPrior, weight: float):
        self.limits, self.w = limits, float(weight)

    def weight(self, stage: Stage) -> float:
        return self.w

    def add(self, at: Point, weight: float, ne: NormalEquations | None) -> float:
        lim = self.limits
        units, limits, rows, grads = lim.active(at.poses())
        if ne is not None and len(rows):  # (reading the blocks pushes the keypoint rows)
            Hu, gu = ne.local()
            for u, li, r, a in zip(units, limits, rows, grads, strict=True):
                cols = slice(int(lim.joints[li]) * 3 - 3, int(lim.joints[li]) * 3)  # no root
                Hu[u, cols, cols] += weight * np.outer(a, a)
                gu[u, cols] += weight * r * a
        return 0.5 * weight * float(rows @ rows)


class ShapePrior:
    """``E_beta = |beta|^2`` of Eq. 9 on the free shape blocks (the betas are
    unit-variance PCA coefficients, as for SMPL): rows ``sqrt(lambda_beta) beta``,
    and (beyond the paper; :class:`closecap.fit.config.PriorConfig`) rows that keep the
    shape human:

    - ``sqrt(lambda_beta) (h(beta) - mean) / sd``: the standing height h (metres,
      :class:`closecap.body.height.HeightModel`) against the adult distribution;
    - with ``shape_per_frame`` both of these count once per frame sharing the shape
      (rows times ``sqrt(n)``), as the data term does, so that more frames do not
      weaken the prior;
    - ``sqrt(w_limit) (|beta_i| - limit)`` for each coefficient past ``shape_limit_sd``;
    - ``sqrt(w_limit) (h(beta) - h_given) / height_given_sd_m`` where the person's height
      is given (``targets``).

    With an adult prior (``gaussian``, a :class:`closecap.body.shape_prior.GaussianShapePrior`)
    its rows ``sqrt(lambda_beta) root (beta - mean)`` replace ``beta`` and the height row.

    Fixed shapes have no rows. heights: the model's HeightModel, or None (no height rows);
    counts (G,): frames per shape group; targets (G,): given heights, NaN where none.
    """

    name = "shape_prior"

    def __init__(
        self,
        layout: Layout,
        heights=None,
        config: PriorConfig | None = None,
        counts=None,
        targets=None,
        gaussian=None,
    ):
        self.layout = layout
        G = layout.num_shape_groups
        self.config = (
            config
            if config is not None
            else PriorConfig(
                shape="standard", shape_per_frame=False, height_sd_m=0.0, shape_limit_sd=0.0
            )
        )
        self.heights, self.gaussian = heights, gaussian
        n = np.ones(G) if counts is None or not self.config.shape_per_frame else counts
        self.counts = np.asarray(n, float)
        self.targets = np.full(G, np.nan) if targets is None else np.asarray(targets, float)

    def weight(self, stage: Stage) -> float:
        return stage.shape_prior_weight

    def _rows(self, groups: np.ndarray, weight: float):
        """Rows (G, R) and their Jacobians (G, R, nb) at the shape blocks (G, nb)."""
        cfg, nb = self.config, groups.shape[1]
        sq = np.sqrt(weight * self.counts)[:, None]
        gauss = self.gaussian
        if gauss is None:
            rows, jacs = [groups * sq], [np.eye(nb)[None] * sq[..., None]]
        else:
            rows = [sq * ((groups - gauss.mean) @ gauss.root.T)]
            jacs = [gauss.root[None] * sq[..., None]]
        height_row = cfg.height_sd_m > 0 and gauss is None
        if self.heights is not None and (height_row or np.isfinite(self.targets).any()):
            h, dh = self.heights.height_and_gradient(groups)
            if height_row:
                mean = cfg.height_mean_m
                if mean is None:
                    mean = float(self.heights.height(np.zeros(nb)))
                rows.append(sq * ((h - mean) / cfg.height_sd_m)[:, None])
                jacs.append((sq / cfg.height_sd_m)[..., None] * dh[:, None, :])
            given = np.isfinite(self.targets)
            if given.any():
                s = np.where(given, np.sqrt(cfg.shape_limit_weight) / cfg.height_given_sd_m, 0.0)
                rows.append((s * np.where(given, h - self.targets, 0.0))[:, None])
                jacs.append(s[:, None, None] * dh[:, None, :])
        if cfg.shape_limit_sd > 0:
            excess = np.abs(groups) - cfg.shape_limit_sd
            on = excess > 0
            sw = np.sqrt(cfg.shape_limit_weight)
            rows.append(np.where(on, sw * excess, 0.0))
            jacs.append(np.eye(nb)[None] * np.where(on, sw * np.sign(groups), 0.0)[:, None, :])
        return np.concatenate(rows, axis=1), np.concatenate(jacs, axis=1)

    def add(self, at: Point, weight: float, ne: NormalEquations | None) -> float:
        groups = self.layout.shape_blocks(at.x)
        r, J = self._rows(groups, weight)
        if ne is not None:
            H, g = ne.full()
            nb = groups.shape[1]
            s0 = self.layout.size - groups.size
            for k in range(groups.shape[0]):
                sl = slice(s0 + k * nb, s0 + (k + 1) * nb)
                H[sl, sl] += J[k].T @ J[k]
                g[sl] += J[k].T @ r[k]
        return 0.5 * float(np.sum(r * r))


def shape_gaussian(model, config: PriorConfig):
    """The adult :class:`closecap.body.shape_prior.GaussianShapePrior` of ``model`` when
    ``config.shape`` asks for it and it fits (the default model, same number of betas), or
    None (the standard prior). "adult" for a model it does not fit: an error."""
    if config.shape == "standard":
        return None
    prior = adult_shape_prior() if getattr(model, "name", "") == "default" else None
    if prior is not None and prior.num_betas != int(model.num_betas):
        prior = None
    if prior is None and config.shape == "adult":
        raise CloseCapError(
            "the adult shape prior fits the default body model only",
            fix="use shape_prior = 'standard' (or 'auto') with this model",
        )
    return prior


def pose_prior_term(model: BodyModel, config: PriorConfig) -> GaussianPosePrior | ResidualPosePrior:
    """The pose prior term for ``model`` (``config.pose``: see :class:`PriorConfig`).

    "auto": the shipped GMM for the default model, whose joints it was trained on, a
    Gaussian for other models; "gmm": the shipped GMM, an error if it does not fit;
    "gaussian"; or a path to a GMM file (``.npz`` or SMPLify's ``gmm_08.pkl``).
    """
    choice = config.pose
    dim = (int(model.num_joints) - 1) * 3
    if choice not in ("auto", "gmm", "gaussian"):
        prior = GMMPosePrior.load(choice)
        if prior.dim != dim:
            raise InputError(
                f"pose prior is {prior.dim}-D but the model needs {dim}",
                path=choice,
                fix="use a prior trained for this body model",
            )
        return ResidualPosePrior(prior)
    if choice == "gmm" or (choice == "auto" and model.name == "default"):
        try:
            prior = GMMPosePrior.load("default")
            if prior.dim == dim:
                return ResidualPosePrior(prior)
            if choice == "gmm":
                raise CloseCapError(
                    f"the default pose prior has {prior.dim} dimensions but the model needs {dim}",
                    fix="use --prior gaussian or a prior trained for this model",
                )
        except CloseCapError as err:
            if choice == "gmm":
                raise
            log.info("pose prior: GMM unavailable (%s); using a Gaussian prior", err)
    return GaussianPosePrior(dim, config.gaussian_sigma)


def joint_limit_prior(model: BodyModel, weight: float) -> JointLimitPrior | None:
    """The knee/elbow joint-limit prior of :mod:`closecap.body.prior` at unit weight, or
    None when the weight is 0 or the model lacks the SMPL joint names it needs."""
    if weight <= 0:
        return None
    try:
        return JointLimitPrior.from_model(model, weight=1.0)
    except ValueError as err:
        log.info("no joint-limit prior for this model (%s)", err)
        return None
