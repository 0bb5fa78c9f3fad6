"""Fitting the people of one frame: observations, stage schedules, warm starts.

``prepare_person`` turns a tracked person into fitting observations
(undistorted 2D keypoints, per-view Geman-McClure sigma, the 3D skeleton for
the initial placement). ``fit_from_scratch`` runs a stage schedule for one
person (or several frames of one person sharing a shape); ``fit_jointly``
runs one stage over all people of a frame, coupled by the interpenetration
penalty and pulled towards the previous frame.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np

from closecap.body import BodyModel
from closecap.body.prior import JointLimitPrior
from closecap.cameras import Camera, Rig
from closecap.fit.config import FitConfig, Stage
from closecap.fit.energy import EnergyTerm
from closecap.fit.init import TORSO, init_global
from closecap.fit.problem import FitProblem, Unit
from closecap.fit.silhouette import LIMB_JOINTS, RESELECT_PX, SilhouetteTerm
from closecap.fit.solver import solve

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PersonObs:
    """Fitting observations of one person in one frame.

    obs: (V, K, 2) undistorted pixels; conf: (V, K) (0 = unused); sigma: (V,) pixels;
    keypoints3d: (K, 4) tracker skeleton, metres + confidence; num_views: views with at
    least 4 confident keypoints. init3d: (K, 4) points for the initial placement: the
    skeleton, or (seen by one view only) its 2D keypoints back-projected to the depth
    at which an adult torso (0.5 m) has the observed pixel length.
    """

    id: int
    frame: int
    obs: np.ndarray
    conf: np.ndarray
    sigma: np.ndarray
    keypoints3d: np.ndarray
    num_views: int
    init3d: np.ndarray | None = None


@dataclass
class PersonState:
    """A person's latest fit: betas (nb,), pose_body (D,), Rh (3,), Th (3,), frame, and
    velocity (D+6,): the change of [pose_body, Rh, Th] over the last frame (or None)."""

    betas: np.ndarray | None
    pose_body: np.ndarray | None = None
    Rh: np.ndarray | None = None
    Th: np.ndarray | None = None
    frame: int = -1
    velocity: np.ndarray | None = None
    keypoints: np.ndarray | None = None  # (K, 3) of the latest fit
    skeleton: np.ndarray | None = None  # (K, 4) the tracker's skeleton of that frame

    @classmethod
    def from_block(
        cls,
        block: np.ndarray,
        betas,
        frame: int = -10,
        velocity=None,
        keypoints=None,
        skeleton=None,
    ) -> PersonState:
        """The state of a fitted block [pose_body, Rh, Th] (D+6,) (views of it)."""
        D = len(block) - 6
        b = block
        return cls(betas, b[:D], b[D : D + 3], b[D + 3 :], frame, velocity, keypoints, skeleton)

    def block(self) -> np.ndarray:
        return np.concatenate([self.pose_body, self.Rh, self.Th])

    def predict(self, frame: int, damping: float) -> np.ndarray:
        """[pose_body, Rh, Th] predicted for ``frame`` (constant velocity, damped)."""
        b = self.block()
        if self.velocity is not None and damping > 0 and self.frame == frame - 1:
            b = b + damping * self.velocity
        return b


def prepare_person(person, frame: int, rig: Rig, config: FitConfig) -> PersonObs | None:
    """Observations of a :class:`closecap.types.TrackedPerson`, or None if too few views
    (fewer than ``config.min_views``; one view is enough with ``config.sparse.single_view``,
    and the caller keeps such a person only where it can be warm-started)."""
    kp2d = np.asarray(person.keypoints2d, float)
    if kp2d.ndim != 3 or kp2d.shape[0] != len(rig):
        return None
    und = np.where(np.isfinite(kp2d), kp2d, 0.0)
    if rig.distorted.size:  # undistort the observed keypoints (confidence > 0) once
        v, k = np.nonzero(und[..., 2] > 0)
        und[v, k, :2] = rig.undistort(und[v, k, :2], v)
    conf = np.where(und[..., 2] >= config.min_conf, und[..., 2], 0.0)
    per_view = np.count_nonzero(conf > 0, axis=1)
    num_views = int(np.count_nonzero(per_view >= 4))
    if num_views < (min(config.min_views, 1) if config.sparse.single_view else config.min_views):
        return None
    rob = config.robust
    if rob.sigma_rel is None:
        sigma = np.full(len(rig), float(rob.sigma_px))
    else:
        sigma = np.full(len(rig), float(rob.sigma_min_px))
        for view in range(len(rig)):
            ok = conf[view] > 0
            if ok.sum() >= 2:
                xy = und[view, ok, :2]
                h = float(np.max(np.ptp(xy, axis=0)))
                sigma[view] = max(rob.sigma_min_px, rob.sigma_rel * h)
    kp3d = np.asarray(person.keypoints3d, float)
    if kp3d.shape != (und.shape[1], 4):
        kp3d = np.zeros((und.shape[1], 4))
    good = (kp3d[:, 3] > config.min_conf) & np.isfinite(kp3d).all(1)
    torso = np.count_nonzero(good[list(TORSO)]) >= 3
    init3d = kp3d if torso else _monocular_points(rig.cameras, und, conf)
    return PersonObs(int(person.id), frame, und[..., :2], conf, sigma, kp3d, num_views, init3d)


TORSO_LENGTH_M = 0.5  # shoulder midpoint to hip midpoint of an adult, metres
BODY_HEIGHT_M = 1.6


def _monocular_points(cams: Sequence[Camera], und: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """(K, 4) pseudo-3D keypoints from the view that sees the torso best (see PersonObs)."""
    torso = list(TORSO)
    score = conf[:, torso].sum(1) + 1e-3 * conf.sum(1)
    v = int(np.argmax(score))
    cam = cams[v]
    K = np.asarray(cam.K, float)
    R = np.asarray(cam.R, float)
    t = np.asarray(cam.t, float).reshape(3)
    ok = conf[v] > 0
    out = np.zeros((und.shape[1], 4))
    if ok.sum() < 2:
        return out
    xy = und[v, :, :2]
    f = 0.5 * (K[0, 0] + K[1, 1])
    ls, rs, lh, rh = torso
    if all(conf[v, i] > 0 for i in torso):
        length = np.linalg.norm(0.5 * (xy[ls] + xy[rs]) - 0.5 * (xy[lh] + xy[rh]))
        depth = f * TORSO_LENGTH_M / max(length, 1.0)
    else:
        height = float(np.ptp(xy[ok, 1]))
        depth = f * BODY_HEIGHT_M / max(height, 1.0)
    rays = np.linalg.solve(K, np.concatenate([xy, np.ones((len(xy), 1))], axis=1).T).T
    X = (depth * rays - t) @ R  # R^T (x_cam - t)
    out[ok, :3] = X[ok]
    out[ok, 3] = conf[v, ok]
    return out


def _unit(
    p: PersonObs,
    betas,
    shape_group=None,
    prev: PersonState | None = None,
    frame: int | None = None,
    target: np.ndarray | None = None,
) -> Unit:
    """The problem unit of p; when prev (a state) is of the frame before ``frame``, its
    prediction ``target`` [pose_body, Rh, Th] for it is the temporal target."""
    prev_pose: np.ndarray | None = None
    prev_Th: np.ndarray | None = None
    if (
        prev is not None
        and prev.pose_body is not None
        and frame is not None
        and prev.frame == frame - 1
    ):
        assert target is not None  # the prediction for ``frame`` comes with prev
        D = len(target) - 6
        prev_pose, prev_Th = target[:D], target[D + 3 :]
    return Unit(
        person=p.id,
        frame=p.frame,
        obs=p.obs,
        conf=p.conf,
        sigma=p.sigma,
        betas=np.asarray(betas, float),
        shape_group=shape_group,
        prev_pose=prev_pose,
        prev_Th=prev_Th,
        skeleton=p.keypoints3d,
        num_views=p.num_views,
    )


def _run(
    problem: FitProblem, x, stages, config: FitConfig, robust_first: bool, radius: float = 0.5
):
    iters = 0
    extra = {"radius": radius} if config.solver == "dogleg" else {}
    for k, stage in enumerate(stages):
        if config.robust.views and (robust_first or k > 0):
            problem.update_view_weights(x)
        res = solve(
            partial(problem.evaluate, stage=stage),
            x,
            method=config.solver,
            max_iterations=stage.iterations,
            step_tol=config.step_tol,
            cost_rtol=config.cost_rtol if stage.cost_rtol is None else stage.cost_rtol,
            blocks=problem.blocks,
            cost=partial(problem.cost, stage=stage),
            final_rtol=stage.final_rtol,
            **extra,
        )
        x = res.x
        iters += res.iterations
    return x, iters


def initial_block(model: BodyModel, p: PersonObs, betas: np.ndarray) -> np.ndarray:
    """[pose_body (D), Rh, Th] from the tracker skeleton (zero body pose)."""
    D = (int(model.num_joints) - 1) * 3
    glob = init_global(model, betas, p.keypoints3d if p.init3d is None else p.init3d)
    if glob is None:
        # no skeleton: stand the model at the origin facing +x (rarely good)
        glob = (np.zeros(3), np.zeros(3))
    return np.concatenate([np.zeros(D), glob[0], glob[1]])


def fit_from_scratch(
    model: BodyModel,
    rig: Rig,
    prior: EnergyTerm | None,
    observations: list[PersonObs],
    betas: np.ndarray | None,
    config: FitConfig,
    stages: tuple[Stage, ...] | None = None,
    joint_limits: JointLimitPrior | None = None,
    height: float | None = None,
):
    """Fit frames of ONE person from scratch, sharing one shape.

    betas: fixed shape (nb,), or None to estimate one shared shape from all observations;
    height: the person's standing height in metres, if known (a free shape keeps it).
    Returns (betas (nb,), blocks (S, D+6), reprojection px (S,), iterations).
    """
    nb = int(model.num_betas)
    free = betas is None
    b0 = np.zeros(nb) if free else np.asarray(betas, float)
    units = [_unit(p, b0, shape_group=0 if free else None) for p in observations]
    problem = FitProblem(
        model,
        rig,
        prior,
        units,
        config,
        num_shape_groups=1 if free else 0,
        joint_limits=joint_limits,
        shape_heights=[np.nan if height is None else float(height)] if free else None,
    )
    blocks = np.stack([initial_block(model, p, b0) for p in observations])
    x = np.concatenate([blocks.reshape(-1), b0 if free else np.zeros(0)])
    x, iters = _run(problem, x, stages or config.stages, config, robust_first=False)
    pose_body, betas_u, Rh, Th = problem.unpack(x)
    err = problem.reprojection_error(x)
    return betas_u[0], np.concatenate([pose_body, Rh, Th], axis=1), err, iters


def fit_jointly(
    model: BodyModel,
    rig: Rig,
    prior: EnergyTerm | None,
    observations: list[PersonObs],
    states: list[PersonState],
    config: FitConfig,
    frame: int,
    stage: Stage,
    collide: bool = True,
    joint_limits: JointLimitPrior | None = None,
    radii=None,
    terms=(),
    silhouettes=None,
    silhouette_weight: float = 0.0,
):
    """One stage over all people of a frame, warm-started from ``states`` (with blocks set).

    People without a fixed shape get their own free shape block; ``terms``: more per-unit
    terms (one unit per observation, in order); ``silhouettes``: per observation, per
    view a :class:`closecap.fit.silhouette.ViewTarget` or None: the limbs' silhouette
    rows (``LIMB_JOINTS``) at ``silhouette_weight`` (0: none). Returns per person
    (betas, block (D+6,), keypoints (K, 3)), reprojection px (P,), iterations.
    """
    nb = int(model.num_betas)
    units: list[Unit] = []
    g0: list[np.ndarray] = []
    start = [st.predict(frame, config.temporal.predict_damping) for st in states]
    for p, st, pred in zip(observations, states, start, strict=True):
        if st.betas is None:  # a shape of its own
            units.append(_unit(p, np.zeros(nb), len(g0), st, frame, pred))
            g0.append(np.zeros(nb))
        else:
            units.append(_unit(p, st.betas, None, st, frame, pred))
    pairs = [(a, b) for a in range(len(units)) for b in range(a + 1, len(units))] if collide else []
    problem = FitProblem(
        model,
        rig,
        prior,
        units,
        config,
        num_shape_groups=len(g0),
        pairs=pairs,
        joint_limits=joint_limits,
        radii=radii,
        extra_terms=terms,
    )
    if silhouettes is not None and silhouette_weight > 0:
        sil = SilhouetteTerm(
            model, rig, problem, silhouettes, silhouette_weight, LIMB_JOINTS, RESELECT_PX
        )
        problem.add_unit_term(sil)
    blocks = np.stack(start)
    x = np.concatenate([blocks.reshape(-1)] + g0) if g0 else blocks.reshape(-1)
    robust_first = True
    known = [st.keypoints for st in states if st.keypoints is not None]
    if config.robust.views and len(known) == len(states):
        problem.update_view_weights(None, X=np.stack(known))
        robust_first = False
    x, iters = _run(
        problem, x, (stage,), config, robust_first=robust_first, radius=config.warm_radius
    )
    pose_body, betas_u, Rh, Th = problem.unpack(x)
    err = problem.reprojection_error(x)
    X, _ = problem.keypoints(x, with_jacobian=False)
    out = [
        (betas_u[u], np.concatenate([pose_body[u], Rh[u], Th[u]]), X[u]) for u in range(len(units))
    ]
    return out, err, iters


class Timer:
    """Wall-clock and CPU (process) time since creation, in milliseconds."""

    def __init__(self):
        self.t0 = time.perf_counter()
        self.c0 = time.process_time()

    def ms(self) -> float:
        return (time.perf_counter() - self.t0) * 1e3

    def cpu_ms(self) -> float:
        return (time.process_time() - self.c0) * 1e3
