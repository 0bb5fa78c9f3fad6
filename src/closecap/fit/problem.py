"""One least-squares problem over several person-frames ("units").

A unit is one person in one frame with its own body pose, Rh and Th. Units
may share a shape vector (one beta per person over several frames, for the
sequence shape) and units of one frame may be coupled by the interpenetration
penalty. The unknown vector ``x`` is laid out as :class:`closecap.fit.energy.Layout`
says.

:meth:`FitProblem.evaluate` returns ``(cost, H, g)`` for the solvers in
:mod:`closecap.fit.solver`: cost = 0.5 * |r|^2 over the rows of the problem's
terms (:mod:`closecap.fit.energy`: data, 3D skeleton, pose prior, temporal
smoothness, the unseen feet's priors (:mod:`closecap.fit.feet`), joint limits, shape
prior, interpenetration), in that order; a stage's
weights switch them on and off.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from closecap.body import BodyModel
from closecap.body.height import height_model
from closecap.body.prior import JointLimitPrior
from closecap.cameras import Rig
from closecap.fit.conditioned import ConditionedSkeletonTerm, RaySkeletonTarget, ray_metric
from closecap.fit.config import FitConfig, Stage
from closecap.fit.energy import (
    DataTerm,
    EnergyTerm,
    GaussianPosePrior,
    JointLimitTerm,
    Layout,
    NormalEquations,
    Point,
    ShapePrior,
    SkeletonTerm,
    TemporalTerm,
    shape_gaussian,
)
from closecap.fit.feet import NeutralFootPrior
from closecap.fit.interpenetration import collision_term
from closecap.fit.robust import gm_irls_weight
from closecap.fit.sparse_prior import ViewSwitchedPosePrior
from closecap.fit.terms import project_points
from closecap.keypoints import NUM_KEYPOINTS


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
    num_views: views that see the person (0 = unknown); few views select the settings of
    ``FitConfig.sparse`` for this unit.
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
    view_weight: np.ndarray = field(default=None)  # type: ignore[arg-type]  # set in __post_init__
    num_views: int = 0

    def __post_init__(self):
        if self.view_weight is None:
            self.view_weight = np.ones(len(self.obs))


def sparse_scales(units: list[Unit], config: FitConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per unit (B,): the pose prior's and the temporal rows' weight factors of
    ``config.sparse`` (1 for units seen by more than ``max_views`` views)."""
    sp = config.sparse
    views = np.array([u.num_views for u in units], dtype=int)
    few = (views > 0) & (views <= sp.max_views)
    prior = np.where(few, sp.pose_prior_scale, 1.0)
    temporal = np.where(sp.single_view & (views == 1), sp.single_view_temporal_scale, 1.0)
    return prior, temporal


def few_view_units(units: list[Unit], config: FitConfig) -> np.ndarray:
    """(B,) bool: the units seen by 1 to ``sparse.skeleton_max_views`` views."""
    views = np.array([u.num_views for u in units], dtype=int)
    return (views > 0) & (views <= config.sparse.skeleton_max_views)


def conditioned_skeleton(
    rig: Rig, units: list[Unit], skeletons: np.ndarray, config: FitConfig, target: bool = False
) -> ConditionedSkeletonTerm | None:
    """The ray-weighted skeleton term (:mod:`closecap.fit.conditioned`) of the units seen
    by 1 to ``sparse.skeleton_max_views`` views; None when it is off or no unit has rows.
    skeletons: (B, K, 4) the units' skeletons (confidence 0 = missing); target: the pure 3D
    stage's target (:class:`RaySkeletonTarget`, ``sparse.skeleton_rays_init``) instead of
    the 2D stages' term (``sparse.skeleton_weight``)."""
    sp = config.sparse
    on = sp.skeleton_rays_init if target else sp.skeleton_weight > 0
    if not on or not len(units):
        return None
    few = few_view_units(units, config)
    sk = np.where(few[:, None, None], skeletons, 0.0)
    if not np.any(sk[..., 3] > 0):
        return None
    conf = np.stack([u.conf * u.view_weight[:, None] for u in units])  # (B, V, K)
    centers = np.array([c.center for c in rig])
    L = ray_metric(sk[..., :3], centers, conf[:, :, : sk.shape[1]], sp.skeleton_rel)
    if target:
        return RaySkeletonTarget(sk, L, config.robust.skeleton_sigma_m, 0.0)
    return ConditionedSkeletonTerm(sk, L, sp.skeleton_sigma_m, sp.skeleton_weight)


class FitProblem(Layout):
    """The terms of several units, the layout of their unknowns (:class:`Layout`) and
    the normal equations (see module docstring).

    model: BodyModel; rig: :class:`Rig`; prior: the pose prior term
    (:func:`closecap.fit.energy.pose_prior_term`), or None for none.
    pairs: (a, b) unit indices coupled by the interpenetration term.
    joint_limits: optional knee/elbow prior (:func:`closecap.fit.energy.joint_limit_prior`);
    radii: (S,) collision sphere radii.
    shape_heights: (G,) heights (metres) given for the free shape groups, NaN where none
    (the shape prior's height rows); extra_terms: more per-unit terms (e.g.
    :mod:`closecap.fit.motion`), evaluated after the joint limits.
    """

    def __init__(
        self,
        model: BodyModel,
        rig: Rig,
        prior: EnergyTerm | None,
        units: list[Unit],
        config: FitConfig,
        num_shape_groups: int = 0,
        pairs: list[tuple[int, int]] | None = None,
        joint_limits: JointLimitPrior | None = None,
        radii: np.ndarray | None = None,
        shape_heights=None,
        extra_terms=(),
    ):
        super().__init__(
            model.num_joints,
            model.num_betas,
            [u.betas for u in units],
            [u.shape_group for u in units],
            num_shape_groups,
        )
        self.model, self.units, self.config = model, units, config
        self.data = DataTerm(rig, units)
        terms: list[EnergyTerm | None] = [self.data]
        sk = np.zeros((len(units), NUM_KEYPOINTS, 4))
        for u, unit in enumerate(units):
            if unit.skeleton is not None:
                k = np.asarray(unit.skeleton, float)
                ok = np.isfinite(k).all(1) & (k[:, 3] > 0)
                sk[u, ok] = k[ok]
        rays = conditioned_skeleton(rig, units, sk, config, target=True)
        iso = sk
        if rays is not None:  # the few-view units' 3D target weighted by their rays
            iso = np.where(few_view_units(units, config)[:, None, None], 0.0, sk)
            terms.append(rays)
        if np.any(iso[..., 3] > 0):
            terms.append(SkeletonTerm(iso, config.robust.skeleton_sigma_m))
        prior_scale, temporal_scale = sparse_scales(units, config)
        terms.append(conditioned_skeleton(rig, units, sk, config))
        if isinstance(prior, ViewSwitchedPosePrior):
            prior = prior.for_units(np.array([u.num_views for u in units]), prior_scale)
        elif isinstance(prior, GaussianPosePrior) and (prior_scale != 1).any():
            prior = GaussianPosePrior(prior.dim, prior.sigma, scales=prior_scale)
        terms += [prior, TemporalTerm.from_units(units, self.D, config.temporal, temporal_scale)]
        if prior is not None and units:
            conf = np.stack([u.conf for u in units])
            sigma = config.prior.foot_pose_sigma
            terms.append(NeutralFootPrior.for_units(model.joint_names, conf, sigma, self.block))
        if joint_limits is not None and config.prior.joint_limit_weight > 0:
            terms.append(JointLimitTerm(joint_limits, config.prior.joint_limit_weight))
        terms += list(extra_terms)
        if num_shape_groups:
            counts = np.bincount(
                [u.shape_group for u in units if u.shape_group is not None],
                minlength=num_shape_groups,
            )
            heights, gauss = height_model(model), shape_gaussian(model, config.prior)
            terms.append(ShapePrior(self, heights, config.prior, counts, shape_heights, gauss))
        terms.append(collision_term(model, self, list(pairs or []), config.contact, radii))
        # in this order: the per-unit rows first (see NormalEquations)
        self.terms: list[EnergyTerm] = [t for t in terms if t is not None]
        self._cache: list[tuple[np.ndarray, np.ndarray]] = []  # last two (x, keypoints)

    def add_unit_term(self, term: EnergyTerm) -> None:
        """Add a term whose rows touch one unit each (e.g. the silhouette term), before
        the terms that assemble the whole system."""
        self.terms.insert(1, term)

    def term(self, name: str) -> EnergyTerm | None:
        """The problem's term called ``name`` (e.g. "collision"), or None."""
        return next((t for t in self.terms if t.name == name), None)

    def keypoints(self, x: np.ndarray, with_jacobian: bool = True):
        """Model keypoints (B, K, 3) at x and, optionally, d/d(local columns) (B, K, 3, P)."""
        if not with_jacobian:
            for cx, ck in self._cache:
                if np.array_equal(cx, x):
                    return ck, None
        pose_body, betas, Rh, Th = self.unpack(x)
        poses = np.concatenate([np.zeros((len(pose_body), 3)), pose_body], axis=1)
        if not with_jacobian:
            kps = np.asarray(self.model.keypoints(poses, betas, Rh, Th))
            self._cache = [(np.array(x, copy=True), kps)] + self._cache[:1]
            return kps, None
        # the local columns alone (the model skips the others): C-contiguous, which the
        # products of the terms read without copying
        kps, jac = self.model.keypoints_jacobian(poses, betas, Rh, Th, columns=self.cols)
        kps = np.asarray(kps)
        self._cache = [(np.array(x, copy=True), kps)] + self._cache[:1]
        return kps, np.ascontiguousarray(jac)

    # -- energy ------------------------------------------------------------------
    def _point(self, x: np.ndarray, with_jacobian: bool) -> Point:
        blk = self.unit_blocks(x)
        return Point(x, blk, blk[:, : self.D], *self.keypoints(x, with_jacobian))

    def evaluate(self, x: np.ndarray, stage: Stage):
        """cost = 0.5 |r|^2 of the terms the stage weighs (the paper mode: Eq. 8, the data
        term of Eq. 10 over the views plus the priors of Eq. 9), H = J^T J (N, N) and
        g = J^T r (N,) at x."""
        at = self._point(x, True)
        ne = NormalEquations(self)
        cost = 0.0
        for term in self.terms:
            w = term.weight(stage)
            if w > 0:
                cost += term.add(at, w, ne)
        H, g = ne.full()
        return cost, H, g

    def cost(self, x: np.ndarray, stage: Stage) -> float:
        """The cost 0.5 |r|^2 of :meth:`evaluate` at x without its normal equations (the
        model's keypoints without Jacobians): for a trial step that may end the solve."""
        at = self._point(x, False)
        cost = 0.0
        for term in self.terms:
            w = term.weight(stage)
            if w > 0:
                cost += term.add(at, w, None)
        return cost

    # -- robust views --------------------------------------------------------------
    def update_view_weights(self, x: np.ndarray | None, X: np.ndarray | None = None) -> None:
        """IRLS on per-view errors: a view far worse than the others gets a small weight.

        Errors are those of the model at x, or of given keypoints X (B, K, 3) (e.g. the
        previous frame's fit, which saves a model evaluation when warm-starting).
        """
        if X is None:
            assert x is not None, "update_view_weights needs x or X"
            X, _ = self.keypoints(x, with_jacobian=False)
        err = self._pixel_errors(X)  # (B, V, K)
        cfg = self.config.robust
        used = self.data.conf > 0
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
        used = self.data.conf > 0
        n = used.sum(axis=(1, 2))
        tot = np.where(used, err, 0.0).sum(axis=(1, 2))
        return np.where(n > 0, tot / np.maximum(n, 1), np.nan)

    def _pixel_errors(self, X: np.ndarray) -> np.ndarray:
        """Distances (B, V, K) in pixels between keypoints X (B, K, 3) projected and observed."""
        d = project_points(self.data.rig, X)[0] - self.data.obs
        return np.sqrt(np.einsum("...i,...i->...", d, d))
