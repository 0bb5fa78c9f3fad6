"""One least-squares problem over several person-frames ("units").

A unit is one person in one frame with its own body pose, Rh and Th. Units
may share a shape vector (one beta per person over several frames, for the
sequence shape) and units of one frame may be coupled by the interpenetration
penalty. The unknown vector ``x`` holds, in order, every unit's block
``[pose_body (D), Rh (3), Th (3)]`` and then every free shape block ``(nb)``.

:meth:`FitProblem.evaluate` returns ``(cost, H, g)`` for the solvers in
:mod:`closecap.fit.solver`: cost = 0.5 * |r|^2 over the rows of every term
(data, pose prior, shape prior, temporal smoothness, collision).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from closecap.fit import collision, contact
from closecap.fit.config import FitConfig, Stage
from closecap.fit.robust import gm_energy, gm_irls_weight, gm_sqrt_residual
from closecap.fit.terms import (
    GaussianPosePrior,
    Rig,
    project_points,
    push_through,
    reduce_to_keypoints,
    reprojection_blocks,
    reprojection_energy,
)
from closecap.keypoints import NUM_KEYPOINTS

GATE_M = 0.25  # metres: the body surface lies within this of its keypoints' box
CONTACT_BAND_M = 0.05  # metres: surface points this far outside the other body are linearised
RELINEARISE_M = 0.05  # metres of relative keypoint motion after which contacts are refound
NEAR_M = 0.35  # metres: keypoint pairs farther apart than this may move more
# Linearisations per problem (then the nearest is reused). Salsa, 30 frames: 1 (at the warm
# start's prediction) gave interpenetration p95 0.5 cm for +1 ms CPU per warm person-frame;
# 3 gave 0.0 cm for +2.5 ms (warm-start steps move keypoints by 5-30 cm).
MAX_LINEARISATIONS = 1


@functools.lru_cache(maxsize=16)
def _local_columns(num_joints: int, num_betas: int, betas: bool) -> np.ndarray:
    """The model Jacobian columns [poses, betas, Rh, Th] a unit keeps, in its local order
    [pose_body (no root), Rh, Th] (+ betas): read-only (P,)."""
    j3, nb = num_joints * 3, num_betas
    parts = [np.arange(3, j3), np.arange(j3 + nb, j3 + nb + 6)]
    cols = np.concatenate(parts + ([np.arange(j3, j3 + nb)] if betas else []))
    cols.flags.writeable = False
    return cols


def _meeting_pairs(X: np.ndarray, pairs, pad: float) -> list[tuple[int, int]]:
    """The pairs (a, b) whose keypoint boxes (of X (B, K, 3)), each grown by ``pad``,
    overlap."""
    lo = (X.min(1) - pad).tolist()
    hi = (X.max(1) + pad).tolist()
    return [
        (a, b)
        for a, b in pairs
        if all(
            la <= hb and lb <= ha for la, ha, lb, hb in zip(lo[a], hi[a], lo[b], hi[b], strict=True)
        )
    ]


def _masked_median(a: np.ndarray, used: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median over the last axis of the entries of a where ``used`` (same shape), as
    np.median would give it, and whether a row had any: (...), (...) (0 where none)."""
    n = np.count_nonzero(used, axis=-1)
    srt = np.sort(np.where(used, a, np.inf), axis=-1)
    lo = np.take_along_axis(srt, np.maximum((n - 1) // 2, 0)[..., None], -1)[..., 0]
    hi = np.take_along_axis(srt, np.minimum(n // 2, srt.shape[-1] - 1)[..., None], -1)[..., 0]
    some = n > 0
    return np.where(some, 0.5 * (lo + hi), 0.0), some


@dataclass
class Unit:
    """One person in one frame.

    obs: (V, K, 2) observed keypoints, undistorted pixels. conf: (V, K) confidence (0 = unused).
    sigma: (V,) Geman-McClure sigma per view, pixels. view_weight: (V,) IRLS weights.
    shape_group: index of the shared shape block, or None when ``betas`` is fixed.
    prev_pose: (D,) and prev_Th (3,): previous frame's fit for temporal smoothness, or None.
    skeleton: (K, 4) triangulated keypoints (metres, confidence; NaN/0 = missing) or None.
    """

    person: int
    frame: int
    obs: np.ndarray
    conf: np.ndarray
    sigma: np.ndarray
    betas: np.ndarray
    shape_group: int | None = None
    prev_pose: np.ndarray | None = None
    prev_Th: np.ndarray | None = None
    skeleton: np.ndarray | None = None
    view_weight: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self):
        if self.view_weight is None:
            self.view_weight = np.ones(len(self.obs))


class FitProblem:
    """Assemble the normal equations of several units (see module docstring).

    model: BodyModel (``keypoints_jacobian``); rig: :class:`Rig`; prior: an object with
    ``residuals_and_jacobian(pose_body (B, D)) -> (B, R), (B, R, D)``.
    pairs: (a, b) unit indices coupled by the collision term.
    joint_limits: optional knee/elbow prior; radii: (S,) collision sphere radii.
    """

    def __init__(
        self,
        model,
        rig: Rig,
        prior,
        units: list[Unit],
        config: FitConfig,
        num_shape_groups: int = 0,
        pairs: list[tuple[int, int]] | None = None,
        joint_limits=None,
        radii: np.ndarray | None = None,
    ):
        self.model = model
        self.radii = radii
        self.joint_limits = joint_limits
        self.rig = rig
        self.prior = prior
        self.units = units
        self.config = config
        self.J = int(model.num_joints)
        self.nb = int(model.num_betas)
        self.D = (self.J - 1) * 3
        self.block = self.D + 6
        self.num_shape_groups = num_shape_groups
        self.pairs = list(pairs or [])
        B = len(units)
        self.size = B * self.block + num_shape_groups * self.nb
        D, nb = self.D, self.nb
        # local columns of a unit: [pose_body (D), Rh, Th (6), betas (nb)]; the first
        # D + 6 map to the unit's block, the betas to its shape group (or are fixed)
        self.beta_slices: list[slice | None] = []
        for unit in units:
            if unit.shape_group is None:
                self.beta_slices.append(None)
            else:
                s0 = B * self.block + unit.shape_group * nb
                self.beta_slices.append(slice(s0, s0 + nb))
        # model jacobian columns kept, in local order: drop the root (poses[0:3], kept zero),
        # and the betas when no unit has a free shape
        self.cols = _local_columns(self.J, nb, bool(num_shape_groups))
        self.P = len(self.cols)
        self._betas = np.stack([np.asarray(u.betas, float) for u in units])
        # temporal smoothness: weights (B, D + 6) on [pose_body, Rh, Th] and their targets
        tp, tt = config.temporal_pose_weight, config.temporal_trans_weight
        self._tw = np.zeros((B, self.block))
        self._target = np.zeros((B, self.block))
        for u, unit in enumerate(units):
            if unit.prev_pose is not None and tp > 0:
                self._tw[u, :D] = tp
                self._target[u, :D] = unit.prev_pose
            if unit.prev_Th is not None and tt > 0:
                self._tw[u, D + 3 :] = tt
                self._target[u, D + 3 :] = unit.prev_Th
        self._temporal = bool(self._tw.any())
        self.obs = np.stack([u.obs for u in units])
        self.conf = np.stack([u.conf for u in units])
        self.sigma = np.stack([u.sigma for u in units])
        sk = np.zeros((B, NUM_KEYPOINTS, 4))
        for u, unit in enumerate(units):
            if unit.skeleton is not None:
                k = np.asarray(unit.skeleton, float)
                ok = np.isfinite(k).all(1) & (k[:, 3] > 0)
                sk[u, ok] = k[ok]
        self.skeleton = sk
        self._cache: list[tuple[np.ndarray, np.ndarray]] = []  # last two (x, keypoints)
        self._prior_w = np.zeros(self.block)  # Gaussian prior weight per block column

    @property
    def blocks(self) -> list[np.ndarray]:
        """Partition of the unknowns: one block per unit and per shape group."""
        B = len(self.units)
        out = [u * self.block + np.arange(self.block) for u in range(B)]
        s0 = B * self.block
        out += [s0 + g * self.nb + np.arange(self.nb) for g in range(self.num_shape_groups)]
        return out

    # -- packing ---------------------------------------------------------------
    def pack(self, pose_body, Rh, Th, betas_groups=None) -> np.ndarray:
        """x from (B, D), (B, 3), (B, 3) and (G, nb) shape blocks."""
        x = np.zeros(self.size)
        B = len(self.units)
        blk = np.concatenate([pose_body, Rh, Th], axis=1)
        x[: B * self.block] = blk.reshape(-1)
        if self.num_shape_groups:
            x[B * self.block :] = np.asarray(betas_groups, float).reshape(-1)
        return x

    def unpack(self, x: np.ndarray):
        """x -> pose_body (B, D), betas (B, nb), Rh (B, 3), Th (B, 3)."""
        B = len(self.units)
        blk = x[: B * self.block].reshape(B, self.block)
        pose_body = blk[:, : self.D]
        Rh = blk[:, self.D : self.D + 3]
        Th = blk[:, self.D + 3 :]
        betas = self._betas.copy()
        if self.num_shape_groups:
            groups = x[B * self.block :].reshape(self.num_shape_groups, self.nb)
            for u, unit in enumerate(self.units):
                if unit.shape_group is not None:
                    betas[u] = groups[unit.shape_group]
        return pose_body, betas, Rh, Th

    def shape_groups(self, x: np.ndarray) -> np.ndarray:
        B = len(self.units)
        return x[B * self.block :].reshape(self.num_shape_groups, self.nb)

    def keypoints(self, x: np.ndarray, with_jacobian: bool = True):
        """Model keypoints (B, K, 3) at x and, optionally, d/d(local columns) (B, K, 3, P)."""
        if not with_jacobian:
            for cx, ck in self._cache:
                if np.array_equal(cx, x):
                    return ck, None
        pose_body, betas, Rh, Th = self.unpack(x)
        poses = np.concatenate([np.zeros((len(pose_body), 3)), pose_body], axis=1)
        if not with_jacobian and hasattr(self.model, "keypoints"):
            kps = np.asarray(self.model.keypoints(poses, betas, Rh, Th))
            self._cache = [(np.array(x, copy=True), kps)] + self._cache[:1]
            return kps, None
        kps, jac = self.model.keypoints_jacobian(poses, betas, Rh, Th)
        kps = np.asarray(kps)
        self._cache = [(np.array(x, copy=True), kps)] + self._cache[:1]
        # the model hands a batch-last view: one contiguous copy makes the column gather and
        # every later product run over contiguous memory (measured 3x faster for 2 people)
        return kps, (np.ascontiguousarray(jac)[..., self.cols] if with_jacobian else None)

    # -- energy ------------------------------------------------------------------
    def weights(self) -> np.ndarray:
        """Data weights (B, V, K): confidence times the units' view weights (read-only;
        recomputed when a unit's ``view_weight`` is replaced)."""
        vws = [u.view_weight for u in self.units]
        last = getattr(self, "_weights_of", None)  # the arrays themselves (ids stay unique)
        if last is None or any(a is not b for a, b in zip(last, vws, strict=True)):
            w = self.conf * np.stack(vws)[:, :, None]
            w.flags.writeable = False
            self._weights, self._weights_of = w, vws
        return self._weights

    def evaluate(self, x: np.ndarray, stage: Stage):
        """cost = 0.5 |r|^2, H = J^T J (N, N), g = J^T r (N,) at x."""
        D = self.D
        pose_body = self.unpack(x)[0]
        X, dX = self.keypoints(x)
        if stage.data_weight > 0:
            w = self.weights() * stage.data_weight
            r, A, _ = reprojection_blocks(self.rig, X, self.obs, w, self.sigma)
            C, c = reduce_to_keypoints(r, A)
            Hu, gu = push_through(C, c, dX)
            cost = 0.5 * float(np.sum(r * r))
        else:
            P = dX.shape[-1]
            Hu, gu, cost = np.zeros((len(X), P, P)), np.zeros((len(X), P)), 0.0

        if stage.skeleton_weight > 0 and np.any(self.skeleton[..., 3] > 0):
            e3 = X - self.skeleton[..., :3]
            r3, G3 = gm_sqrt_residual(e3, self.config.skeleton_sigma_m)
            w3 = np.sqrt(stage.skeleton_weight * self.skeleton[..., 3])
            r3 = r3 * w3[..., None]
            G3 = G3 * w3[..., None, None]
            C3 = np.matmul(G3.transpose(0, 1, 3, 2), G3)
            c3 = np.matmul(G3.transpose(0, 1, 3, 2), r3[..., None])[..., 0]
            H3, g3 = push_through(C3, c3, dX)
            Hu += H3
            gu += g3
            cost += 0.5 * float(np.sum(r3 * r3))

        B, k = len(self.units), self.block
        blk = x[: B * k].reshape(B, k)
        wd, gd, cost_d = self._diagonal_terms(blk, stage)
        if wd is not None:  # Gaussian prior and temporal terms: diagonal normal equations
            Hu = np.ascontiguousarray(Hu)  # (a no-op here) so that the diagonal is a view
            Hu.reshape(B, -1)[:, :: self.P + 1][:, :k] += wd
            gu[:, :k] += gd
            cost += cost_d
        lam = stage.pose_prior_weight
        if lam > 0 and not isinstance(self.prior, GaussianPosePrior):
            rp, Jp = self.prior.residuals_and_jacobian(pose_body)
            rp = np.asarray(rp)
            Jp = np.asarray(Jp)
            Hu[:, :D, :D] += lam * np.matmul(Jp.transpose(0, 2, 1), Jp)
            gu[:, :D] += lam * np.einsum("brd,br->bd", Jp, rp)
            cost += 0.5 * lam * float(np.sum(rp * rp))

        cfg = self.config
        if self.joint_limits is not None and cfg.joint_limit_weight > 0:
            cost += self._joint_limits(pose_body, Hu, gu, cfg.joint_limit_weight)

        H = np.zeros((self.size, self.size))
        g = np.zeros(self.size)
        if self.P == k and not self.num_shape_groups:  # block diagonal: copies
            for u in range(B):
                H[u * k : (u + 1) * k, u * k : (u + 1) * k] = Hu[u]
            g[:] = gu.reshape(-1)
        else:
            for u in range(B):
                self._scatter(H, g, u, u, Hu[u], gu[u])

        lb = stage.shape_prior_weight
        if self.num_shape_groups and lb > 0:
            B = len(self.units)
            s0 = B * self.block
            groups = self.shape_groups(x)
            idx = np.arange(s0, self.size)
            H[idx, idx] += lb
            g[s0:] += lb * groups.reshape(-1)
            cost += 0.5 * lb * float(np.sum(groups * groups))

        if self.pairs and cfg.collision_weight > 0:
            cost += self._collisions(X, dX, H, g, x)
        return cost, H, g

    def _diagonal_terms(self, blk: np.ndarray, stage: Stage, normal_equations: bool = True):
        """The terms with diagonal normal equations on the blocks blk (B, D + 6): the
        Gaussian pose prior (r = theta / sigma) and temporal smoothness (r = x - target).
        Returns their Hessian diagonal (B, D + 6), gradient (B, D + 6) (both None when
        there are none, or when ``normal_equations`` is False) and cost."""
        lam = stage.pose_prior_weight
        gauss = lam > 0 and isinstance(self.prior, GaussianPosePrior)
        if not gauss and not self._temporal:
            return None, None, 0.0
        pw = self._prior_w
        pw[: self.D] = lam / self.prior.sigma**2 if gauss else 0.0
        d = blk - self._target
        td = self._tw * d
        pg = pw * blk
        cost = 0.5 * (float(np.sum(pg * blk)) + float(np.sum(td * d)))
        if not normal_equations:
            return None, None, cost
        return pw + self._tw, pg + td, cost

    def cost(self, x: np.ndarray, stage: Stage) -> float:
        """The cost 0.5 |r|^2 of :meth:`evaluate` at x without its normal equations (the
        model's keypoints without Jacobians): for a trial step that may end the solve."""
        pose_body = self.unpack(x)[0]
        X, _ = self.keypoints(x, with_jacobian=False)
        cost = 0.0
        if stage.data_weight > 0:
            cost += 0.5 * reprojection_energy(
                self.rig, X, self.obs, self.weights() * stage.data_weight, self.sigma
            )
        if stage.skeleton_weight > 0 and np.any(self.skeleton[..., 3] > 0):
            e3 = gm_energy(X - self.skeleton[..., :3], self.config.skeleton_sigma_m)
            cost += 0.5 * stage.skeleton_weight * float(np.sum(self.skeleton[..., 3] * e3))
        B = len(self.units)
        cost += self._diagonal_terms(
            x[: B * self.block].reshape(B, self.block), stage, normal_equations=False
        )[2]
        lam = stage.pose_prior_weight
        if lam > 0 and not isinstance(self.prior, GaussianPosePrior):
            rp = np.asarray(self.prior.residuals_and_jacobian(pose_body)[0])
            cost += 0.5 * lam * float(np.sum(rp * rp))
        cfg = self.config
        if self.joint_limits is not None and cfg.joint_limit_weight > 0:
            poses = np.concatenate([np.zeros((len(pose_body), 3)), pose_body], axis=1)
            rows = self.joint_limits.active(poses)[2]
            cost += 0.5 * cfg.joint_limit_weight * float(rows @ rows)
        lb = stage.shape_prior_weight
        if self.num_shape_groups and lb > 0:
            groups = self.shape_groups(x)
            cost += 0.5 * lb * float(np.sum(groups * groups))
        if self.pairs and cfg.collision_weight > 0:
            cost += self._collisions(X, None, None, None, x)
        return cost

    def _joint_limits(self, pose_body, Hu, gu, weight: float) -> float:
        """Rows ``sqrt(weight) * r`` of closecap.body.prior's JointLimitPrior, added in
        place to the per-unit normal equations; returns the cost.

        A hinge row is nonzero only while its joint bends the wrong way, and then it
        touches that joint's 3 pose columns: only those rows and 3x3 blocks are added.
        """
        lim = self.joint_limits
        poses = np.concatenate([np.zeros((len(pose_body), 3)), pose_body], axis=1)
        units, limits, rows, grads = lim.active(poses)
        for u, li, r, a in zip(units, limits, rows, grads, strict=True):
            cols = slice(int(lim.joints[li]) * 3 - 3, int(lim.joints[li]) * 3)  # no root
            Hu[u, cols, cols] += weight * np.outer(a, a)
            gu[u, cols] += weight * r * a
        return 0.5 * weight * float(rows @ rows)

    def _collisions(self, X, dX, H, g, x=None) -> float:
        """Interpenetration rows of every coupled pair, added to H and g; returns the cost.

        The surface proxy (:mod:`closecap.fit.contact`) when the config selects it and the
        model has a mesh, else spheres on the keypoints (:mod:`closecap.fit.collision`).
        Pairs whose keypoint boxes, grown by ``GATE_M``, are disjoint cost nothing. With H
        (and g, dX) None only the cost is computed.
        """
        pairs = _meeting_pairs(X, self.pairs, GATE_M)
        if not pairs:
            return 0.0
        if x is not None and self._use_surface():
            return self._surface_collisions(pairs, x, X, H, g)
        cfg = self.config
        cost = 0.0
        if H is None:  # the cost only
            centres = collision.sphere_centres(X)
            for a, b in pairs:
                over = collision.overlap_pairs(
                    centres[a], centres[b], cfg.collision_margin, self.radii
                )[2]
                cost += 0.5 * cfg.collision_weight * float(over @ over)
            return cost
        centres, dcentres = collision.sphere_centres(X, dX)
        for a, b in pairs:
            r, Ja, Jb = collision.collision_rows(
                centres[a],
                dcentres[a],
                centres[b],
                dcentres[b],
                cfg.collision_weight,
                cfg.collision_margin,
                self.radii,
            )
            cost += self._pair_rows(H, g, a, b, r, Ja, Jb)
        return cost

    def _use_surface(self) -> bool:
        return self.config.collision_proxy == "surface" and contact.has_surface(self.model)

    def _surface_collisions(self, pairs, x, X, H, g) -> float:
        """Surface rows, linearised: the contacts (and points up to CONTACT_BAND_M outside
        the other body) and their Jacobians are found at a point x0 and reused as
        ``r = r0 + J (x - x0)`` with the hinge applied. With MAX_LINEARISATIONS > 1 they
        are found again once an offset between a keypoint of one person and one of the
        other changed by more than RELINEARISE_M (or, for keypoints farther apart than
        NEAR_M, by more than their distance minus NEAR_M); by default once per problem
        (one warm-start frame)."""
        # the last few linearisations: a rejected far trial step must not evict the one
        # the solver comes back to
        lins = [lin for lin in getattr(self, "_contact_lins", []) if lin[1] == pairs]
        if len(lins) == 1 and MAX_LINEARISATIONS == 1:
            return self._linear_rows(pairs, x, lins[0], H, g)  # the common case: no checks
        rel = self._relative_keypoints(X, pairs)
        moved = [
            np.max(np.linalg.norm(rel - lin[3], axis=-1) - lin[4], initial=0.0) for lin in lins
        ]
        k = int(np.argmin(moved)) if moved else -1
        if k < 0 or (moved[k] > 0 and len(lins) < MAX_LINEARISATIONS):
            slack = np.maximum(np.linalg.norm(rel, axis=-1) - NEAR_M, RELINEARISE_M)
            lins = [
                (np.array(x, copy=True), pairs, self._contact_rows(pairs, x), rel, slack)
            ] + lins
            self._contact_lins = lins
            k = 0
        return self._linear_rows(pairs, x, lins[k], H, g)

    def _linear_rows(self, pairs, x, lin, H, g) -> float:
        """Scatter the linearised rows of ``lin`` at x (hinge applied; H None: none);
        returns the cost."""
        x0, _, rows, _, _ = lin
        cost = 0.0
        k = self.block
        for (a, b), (r0, Ja, Jb, products) in zip(pairs, rows, strict=True):
            if r0.size == 0:
                continue
            if b == a + 1 and self.P == k:
                # adjacent blocks, no shape columns: one Jacobian over both (the common
                # case of two people), one product, one block of H
                cost += self._adjacent_rows(a, x, x0, r0, Ja, Jb, products, H, g)
                continue
            r = (
                r0
                + Ja @ (self._local(x, a) - self._local(x0, a))
                + Jb @ (self._local(x, b) - self._local(x0, b))
            )
            on = r > 0
            if not on.any():
                continue
            ro = r[on]
            cost += 0.5 * float(ro @ ro)
            if H is None:  # the cost only
                continue
            key = on.tobytes()
            if key not in products:  # J^T J of an active set: the same over most steps
                ja, jb = Ja[on], Jb[on]
                products[key] = (ja, jb, ja.T @ ja, jb.T @ jb, ja.T @ jb)
            ja, jb, Haa, Hbb, Hab = products[key]
            self._scatter(H, g, a, a, Haa, ja.T @ ro)
            self._scatter(H, g, b, b, Hbb, jb.T @ ro)
            self._scatter(H, None, a, b, Hab, None)
            self._scatter(H, None, b, a, Hab.T, None)
        return cost

    def _adjacent_rows(self, a, x, x0, r0, Ja, Jb, products, H, g) -> float:
        """:meth:`_linear_rows` of the pair (a, a + 1) when the local columns are the blocks:
        rows r = r0 + [Ja Jb] (x - x0) over the two blocks; returns the cost."""
        s = slice(a * self.block, (a + 2) * self.block)
        jab = products.get("jab")
        if jab is None:
            jab = products["jab"] = np.hstack([Ja, Jb])
        r = r0 + jab @ (x[s] - x0[s])
        on = r > 0
        if not on.any():
            return 0.0
        ro = r[on]
        if H is not None:
            key = on.tobytes()
            if key not in products:  # J^T J of an active set: the same over most steps
                j = jab[on]
                products[key] = (j, j.T @ j)
            j, jtj = products[key]
            H[s, s] += jtj
            g[s] += j.T @ ro
        return 0.5 * float(ro @ ro)

    @staticmethod
    def _relative_keypoints(X, pairs) -> np.ndarray:
        """Offsets (pairs, K, K, 3) between every keypoint of a and of b of each pair: the
        contacts depend on them, not on a motion the two people share."""
        return np.stack([X[a][:, None] - X[b][None] for a, b in pairs])

    def _contact_rows(self, pairs, x):
        """(r, Ja, Jb, {}) per pair at x in local columns, band rows included (r <= 0); the
        dict caches normal-equation products per active set."""
        cfg = self.config
        proxy = contact.surface_proxy(self.model, cfg.contact_samples)
        used = sorted({u for pair in pairs for u in pair})
        pose_body, betas, Rh, Th = self.unpack(x)
        poses = np.concatenate([np.zeros((len(used), 3)), pose_body[used]], axis=1)
        posed = contact.pose_surface(proxy, poses, betas[used], Rh[used], Th[used])
        slot = {u: k for k, u in enumerate(used)}
        out = []
        for a, b in pairs:
            r, Ja, Jb = contact.contact_rows(
                proxy,
                posed,
                slot[a],
                slot[b],
                cfg.collision_weight,
                cfg.collision_margin,
                cfg.contact_max_depth,
                betas_a=self.beta_slices[a] is not None,
                betas_b=self.beta_slices[b] is not None,
                band=CONTACT_BAND_M,
            )
            out.append((r, Ja[:, self.cols], Jb[:, self.cols], {}))
        return out

    def _local(self, x, u: int) -> np.ndarray:
        """Unit u's local unknowns [pose_body, Rh, Th] and, when the problem has free
        shapes, its betas (fixed betas: zeros)."""
        k = self.block
        if self.P == k:  # no beta columns
            return x[u * k : (u + 1) * k]
        sl = self.beta_slices[u]
        return np.concatenate(
            [x[u * k : (u + 1) * k], x[sl] if sl is not None else np.zeros(self.nb)]
        )

    def _pair_rows(self, H, g, a: int, b: int, r, Ja, Jb) -> float:
        """Scatter rows r (R,) with local Jacobians Ja, Jb (R, P) of units a and b."""
        if r.size == 0:
            return 0.0
        self._scatter(H, g, a, a, Ja.T @ Ja, Ja.T @ r)
        self._scatter(H, g, b, b, Jb.T @ Jb, Jb.T @ r)
        Hab = Ja.T @ Jb
        self._scatter(H, None, a, b, Hab, None)
        self._scatter(H, None, b, a, Hab.T, None)
        return 0.5 * float(r @ r)

    def _scatter(self, H, g, u: int, w: int, M: np.ndarray, m: np.ndarray | None) -> None:
        """Add a local (P, P) block coupling units u (rows) and w (columns) to H (and the
        local gradient m of unit u to g), dropping fixed betas."""
        k = self.block
        ou, ow = u * k, w * k
        H[ou : ou + k, ow : ow + k] += M[:k, :k]
        su, sw = self.beta_slices[u], self.beta_slices[w]
        if su is not None:
            H[su, ow : ow + k] += M[k:, :k]
        if sw is not None:
            H[ou : ou + k, sw] += M[:k, k:]
        if su is not None and sw is not None:
            H[su, sw] += M[k:, k:]
        if g is not None:
            g[ou : ou + k] += m[:k]
            if su is not None:
                g[su] += m[k:]

    # -- robust views --------------------------------------------------------------
    def update_view_weights(self, x: np.ndarray | None, X: np.ndarray | None = None) -> None:
        """IRLS on per-view errors: a view far worse than the others gets a small weight.

        Errors are those of the model at x, or of given keypoints X (B, K, 3) (e.g. the
        previous frame's fit, which saves a model evaluation when warm-starting).
        """
        if X is None:
            X, _ = self.keypoints(x, with_jacobian=False)
        err = self._pixel_errors(X)  # (B, V, K)
        cfg = self.config
        used = self.conf > 0
        ok = np.count_nonzero(used, axis=-1) >= 3  # views with 3 keypoints (B, V)
        ev = np.where(ok, _masked_median(err, used)[0], 0.0)  # median error per view
        ref, _ = _masked_median(ev, ok)  # (B,): the median view of each unit
        scale = cfg.view_sigma_rel * np.maximum(ref, 0.5 * cfg.sigma_min_px)
        robust = np.count_nonzero(ok, axis=1) >= 3
        w = np.where(ok & robust[:, None], gm_irls_weight(ev, scale[:, None]), 1.0)
        for u, unit in enumerate(self.units):
            unit.view_weight = w[u]

    def reprojection_error(self, x: np.ndarray) -> np.ndarray:
        """Mean pixel error per unit over the used keypoints (B,), NaN where none."""
        X, _ = self.keypoints(x, with_jacobian=False)
        err = self._pixel_errors(X)
        used = self.conf > 0
        n = used.sum(axis=(1, 2))
        tot = np.where(used, err, 0.0).sum(axis=(1, 2))
        return np.where(n > 0, tot / np.maximum(n, 1), np.nan)

    def _pixel_errors(self, X: np.ndarray) -> np.ndarray:
        """Distances (B, V, K) in pixels between keypoints X (B, K, 3) projected and observed."""
        d = project_points(self.rig, X)[0] - self.obs
        return np.sqrt(np.einsum("...i,...i->...", d, d))
