"""Fitting configuration: :class:`FitConfig`, its groups and the paper's stage schedule.

Energy scale (one convention for every term): each term is a stack of
residual rows ``r`` and the solver minimises ``0.5 * sum(r**2)``. A weight
``lambda`` on a term ``E = ||r||^2`` scales its rows by ``sqrt(lambda)``.

The data term is in pixels of the *undistorted* image (the observed 2D
keypoints are undistorted once per frame and compared with a pinhole
projection of the model; for pixels near the image centre this equals the
distorted-image error to first order). Geman-McClure is scaled by sigma^2, as
in SMPLify's reference code, so that for small errors a keypoint contributes
``c * e^2`` (squared pixels) and at most ``c * sigma^2``.

Settings of one kind sit in a frozen group (:class:`RobustConfig`,
:class:`TemporalConfig`, :class:`ContactConfig`, :class:`PriorConfig`); each of their
fields also has a flat name (:data:`FLAT_KEYS`, the keys of the ``[fit]`` section of a
``closecap run`` TOML file), accepted by :meth:`FitConfig.updated` and
:meth:`FitConfig.for_mode`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from closecap.errors import CloseCapError


@dataclass(frozen=True)
class Stage:
    """One optimisation stage: prior weights and an iteration budget.

    pose_prior_weight: lambda_theta of Eq. 9 (multiplies E_theta = ||r_prior||^2).
    shape_prior_weight: lambda_beta of Eq. 9 (multiplies E_beta = ||beta||^2).
    iterations: at most this many solver iterations.
    skeleton_weight: weight (per squared metre) pulling the model keypoints to the
        tracker's triangulated skeleton (Geman-McClure, sigma ``skeleton_sigma_m``);
        0 = off (the paper uses the skeleton only for Rh and Th).
    data_weight: multiplies the 2D reprojection energy (0 = a pure 3D stage).
    cost_rtol: this stage's relative-decrease stopping rule (None: the config's).
    final_rtol: an accepted step lowering the cost by less than this fraction ends the
        stage, and a step predicted to do so is first evaluated for its cost alone (no
        Jacobian at the point the stage ends on); None = off (see closecap.fit.solver).
    """

    pose_prior_weight: float
    shape_prior_weight: float
    iterations: int = 10
    skeleton_weight: float = 0.0
    data_weight: float = 1.0
    cost_rtol: float | None = None
    final_rtol: float | None = None


# Paper, section 3.3: lambda_theta = {404, 404, 57.4, 4.78}, lambda_beta = {100, 50, 10, 5}.
PAPER_STAGES: tuple[Stage, ...] = (
    Stage(404.0, 100.0, 10),
    Stage(404.0, 50.0, 10),
    Stage(57.4, 10.0, 10),
    Stage(4.78, 5.0, 10),
)

# Default mode from scratch: first a pure 3D fit of the body to the triangulated skeleton
# (it gets bent legs and raised arms right, where a robust 2D fit from the zero pose treats
# them as outliers; docs/fitting.md), then the 2D stages with the paper's weights and fewer
# iterations per stage.
DEFAULT_STAGES: tuple[Stage, ...] = (
    Stage(57.4, 100.0, 6, skeleton_weight=1e6, data_weight=0.0, cost_rtol=1e-2),
    Stage(57.4, 10.0, 4),
    Stage(4.78, 5.0, 8),
)

MODES = ("default", "paper")


@dataclass(frozen=True)
class RobustConfig:
    """Robust kernels of the data and skeleton terms and the per-view weights.

    sigma_px: Geman-McClure sigma of Eq. 11 in (undistorted) pixels; the paper uses 100.
    sigma_rel: when set, sigma per view and person = max(sigma_min_px, sigma_rel * 2D box
        height); None keeps ``sigma_px`` for everyone (paper).
    sigma_min_px: the smallest sigma, pixels.
    views: down-weight views whose residual disagrees with the others (IRLS).
    view_sigma_rel: the per-view robust kernel's scale, relative to the median view error.
    skeleton_sigma_m: Geman-McClure sigma (metres) of the skeleton term of a stage.
    """

    sigma_px: float = 100.0
    sigma_rel: float | None = 0.15
    sigma_min_px: float = 8.0
    views: bool = True
    view_sigma_rel: float = 2.5
    skeleton_sigma_m: float = 1.0

    def __post_init__(self):
        if self.sigma_px <= 0:
            raise CloseCapError("sigma_px must be positive")


@dataclass(frozen=True)
class TemporalConfig:
    """Smoothness towards the previous frame (default mode), in the data term's units of
    squared pixels.

    pose_weight: per squared radian, pulling the body pose to the previous frame's
        (predicted) one; 0 turns it off.
    trans_weight: the same for Th, per squared metre.
    predict_damping: warm start (and temporal target) = previous fit + this times its
        last change (constant-velocity prediction); 0 = the previous fit itself.
    speed_limit_mps: a fitted keypoint moving faster than this (metres per second) from
        the person's latest fit, and faster than its triangulated point, pays
        ``speed_weight`` per squared metre past the limit (:mod:`closecap.fit.motion`);
        0 = off.
    foot_weight: per squared metre of horizontal slip of a planted foot's points
        (Geman-McClure, sigma ``foot_sigma_m``); 0 = off.
    foot_contact_height: a foot is planted while its ankle stood at most this many metres
        above the ankle level of the floor in the previous frame.
    foot_flat_weight: per squared metre of a planted foot's toe height above its heel
        (against the rest body's), where no view detects its toes and heel
        (:mod:`closecap.fit.feet`): the sole stays parallel to the floor; 0 = off.
    """

    pose_weight: float = 200.0
    trans_weight: float = 2.0e4
    predict_damping: float = 0.5
    speed_limit_mps: float = 6.0
    speed_weight: float = 1.0e6
    foot_weight: float = 2.0e6
    foot_sigma_m: float = 0.005
    foot_contact_height: float = 0.05
    foot_flat_weight: float = 2.0e5


@dataclass(frozen=True)
class ContactConfig:
    """The interpenetration penalty between the people of a frame.

    weight: per squared metre of penetration depth, per surface point or sphere pair;
        0 = off. Higher keeps the bodies further apart at the price of the keypoint fit.
    margin: metres. Surface proxy: points count as penetrating this far outside the
        other body (a safety gap); spheres: they are shrunk by this.
    proxy: "surface" (:mod:`closecap.fit.contact`: sample points on the skin,
        point-to-plane; models without a mesh of at least 200 vertices fall back to
        spheres) or "spheres" (:mod:`closecap.fit.collision`: spheres on the keypoint
        skeleton, inscribed in the body).
    samples: surface points per body of the surface proxy.
    max_depth: metres; a surface point deeper than this below the other body's nearest
        point is not counted (it is on the far side of a thin part).
    """

    weight: float = 5.0e5
    margin: float = 0.0
    proxy: str = "surface"
    samples: int = 1000
    max_depth: float = 0.08

    def __post_init__(self):
        if self.proxy not in ("surface", "spheres"):
            raise CloseCapError(
                f"unknown collision proxy {self.proxy!r}", fix="use surface|spheres"
            )


@dataclass(frozen=True)
class PriorConfig:
    """Pose and shape priors.

    pose: "auto" (the GMM prior for the default model, else Gaussian), "gmm", "gaussian",
        or the path of a GMM file (e.g. SMPLify's gmm_08.pkl for SMPL). The paper mode uses
        "auto" (its E_theta is a GMM); the default mode "gaussian": keypoints do not see
        limb twist and the zero-mean prior keeps it at rest (docs/fitting.md).
    gaussian_sigma: radians, per joint-angle component, for the Gaussian prior.
    joint_limit_weight: weight (per squared radian) of the knee/elbow hinge prior; 0 = off.
    foot_pose_sigma: radians: where no view detects a foot's toes and heel, its ankle and
        toe joint rotations get a Gaussian of this sigma on top of the pose prior
        (:mod:`closecap.fit.feet`: the foot keeps its rest angle to the shin); 0 = off.
    foot_plane_weight: such a foot points along the plane of its hip, knee and ankle: a row
        ``sqrt(w) (thigh x shin) . foot`` over the three lengths (the sine of the knee's bend
        times that of the foot's angle to the plane); 0 = off.
    shape: the Gaussian shape prior: "auto" (the adult prior where it fits the model,
        i.e. the default model; else "standard"), "adult" (``N(mean, cov)`` of the
        default model's betas over adults, :mod:`closecap.body.shape_prior`; its
        Mahalanobis rows replace ``beta`` and the adult height row) or "standard"
        (``|beta|^2`` of Eq. 9 and the height row).
    shape_per_frame: the Gaussian shape prior (|beta|^2 and the height row) counts once per
        frame sharing the shape, as the data term does (False: once per shape, the paper).
    height_mean_m, height_sd_m: the adult standing height distribution (metres) of the
        shape prior's height row ``(h(beta) - mean) / sd``; mean None: the model's
        mean-shape height (1.674 m for the default model); sd 0 = no height row.
    shape_limit_sd: betas beyond this many standard deviations pay ``shape_limit_weight``
        per squared standard deviation past it (a hinge); 0 = off.
    person_heights: ((person id, metres), ...): heights given by the user; such a person's
        shape keeps its height within ``height_given_sd_m`` (a Gaussian row of weight
        ``shape_limit_weight``).
    """

    pose: str = "gaussian"
    gaussian_sigma: float = 0.5
    joint_limit_weight: float = 1000.0
    foot_pose_sigma: float = 0.15
    foot_plane_weight: float = 1.0e4
    shape: str = "auto"
    shape_per_frame: bool = True
    height_mean_m: float | None = None
    height_sd_m: float = 0.10
    shape_limit_sd: float = 3.0
    shape_limit_weight: float = 1.0e4
    person_heights: tuple[tuple[int, float], ...] = ()
    height_given_sd_m: float = 0.01

    def __post_init__(self):
        if self.shape not in ("auto", "adult", "standard"):
            raise CloseCapError(
                f"unknown shape prior {self.shape!r}", fix="use auto|adult|standard"
            )
        for pid, h in self.person_heights:
            if not 0.5 <= float(h) <= 2.6:
                raise CloseCapError(
                    f"person {pid}: height {h} m is not a person's height",
                    fix="give heights in metres, e.g. --person-height 0:1.67",
                )
        if self.height_sd_m < 0 or self.height_given_sd_m <= 0:
            raise CloseCapError("height standard deviations must be positive")

    def person_height(self, pid: int) -> float | None:
        """The height (metres) given for person ``pid``, or None."""
        for i, h in self.person_heights:
            if int(i) == int(pid):
                return float(h)
        return None


@dataclass(frozen=True)
class SparseConfig:
    """Settings for the person-frames seen by few views (default mode), chosen per person
    and frame by the number of views that see the person, not for the whole rig.

    max_views: a person-frame seen by at most this many views (with 4+ confident
        keypoints) gets the settings below; 0 = off.
    pose_prior_scale: multiplies the Gaussian pose prior's weight of those person-frames
        (with two views a joint off the epipolar plane is free along it); higher keeps
        the free joints nearer rest at the price of the observed bends. The GMM prior is
        not scaled.
    single_view: a person seen by one view only is still fitted when it was fitted in the
        last frames (``MAX_WARM_GAP``) and has its sequence shape: warm-started, its depth
        held by the temporal prior (False: dropped, as with ``min_views`` 2).
    single_view_temporal_scale: multiplies the temporal weights of a single-view
        person-frame (the one view does not see the depth).
    skeleton_weight: per squared metre, the tracker's triangulated skeleton as a target in
        the 2D stages of the person-frames seen by at most ``skeleton_max_views`` views,
        each joint weighted by the geometry of its rays (:mod:`closecap.fit.conditioned`);
        0 = off.
    skeleton_max_views: the most views a person-frame with that target is seen by.
    skeleton_sigma_m: its Geman-McClure sigma, metres.
    skeleton_rel: a direction with at least this fraction of a joint's largest ray
        information has the full weight; less, in proportion.
    gmm_max_views: where the pose prior is the Gaussian, the person-frames seen by at most
        this many views take the shipped GMM's rows instead (:mod:`closecap.fit.sparse_prior`:
        the depth the views leave open is set by how people bend); 0 = off.
    skeleton_rays_init: the pure 3D stage (a fit from scratch, the sequence shape's
        samples) pulls the person-frames seen by 1 to ``skeleton_max_views`` views onto
        their skeleton weighted by its rays like ``skeleton_weight`` (the triangulation's
        depth error is not fitted), instead of isotropically.
    """

    max_views: int = 3
    pose_prior_scale: float = 2.8
    single_view: bool = True
    single_view_temporal_scale: float = 4.0
    skeleton_weight: float = 3.0e4
    skeleton_max_views: int = 2
    skeleton_sigma_m: float = 1.0
    skeleton_rel: float = 0.3
    gmm_max_views: int = 3
    skeleton_rays_init: bool = True


GROUPS = {
    "robust": RobustConfig,
    "temporal": TemporalConfig,
    "contact": ContactConfig,
    "prior": PriorConfig,
    "sparse": SparseConfig,
}

# The flat name of every field of a group: flat name -> (group, field).
FLAT_KEYS: dict[str, tuple[str, str]] = {
    "sigma_px": ("robust", "sigma_px"),
    "sigma_rel": ("robust", "sigma_rel"),
    "sigma_min_px": ("robust", "sigma_min_px"),
    "view_robust": ("robust", "views"),
    "view_sigma_rel": ("robust", "view_sigma_rel"),
    "skeleton_sigma_m": ("robust", "skeleton_sigma_m"),
    "temporal_pose_weight": ("temporal", "pose_weight"),
    "temporal_trans_weight": ("temporal", "trans_weight"),
    "predict_damping": ("temporal", "predict_damping"),
    "speed_limit_mps": ("temporal", "speed_limit_mps"),
    "speed_weight": ("temporal", "speed_weight"),
    "foot_weight": ("temporal", "foot_weight"),
    "foot_sigma_m": ("temporal", "foot_sigma_m"),
    "foot_contact_height": ("temporal", "foot_contact_height"),
    "foot_flat_weight": ("temporal", "foot_flat_weight"),
    "collision_weight": ("contact", "weight"),
    "collision_margin": ("contact", "margin"),
    "collision_proxy": ("contact", "proxy"),
    "contact_samples": ("contact", "samples"),
    "contact_max_depth": ("contact", "max_depth"),
    "pose_prior": ("prior", "pose"),
    "gaussian_prior_sigma": ("prior", "gaussian_sigma"),
    "joint_limit_weight": ("prior", "joint_limit_weight"),
    "foot_pose_sigma": ("prior", "foot_pose_sigma"),
    "foot_plane_weight": ("prior", "foot_plane_weight"),
    "shape_prior": ("prior", "shape"),
    "shape_prior_per_frame": ("prior", "shape_per_frame"),
    "height_mean_m": ("prior", "height_mean_m"),
    "height_sd_m": ("prior", "height_sd_m"),
    "shape_limit_sd": ("prior", "shape_limit_sd"),
    "shape_limit_weight": ("prior", "shape_limit_weight"),
    "person_heights": ("prior", "person_heights"),
    "height_given_sd_m": ("prior", "height_given_sd_m"),
    "sparse_max_views": ("sparse", "max_views"),
    "sparse_pose_prior_scale": ("sparse", "pose_prior_scale"),
    "single_view": ("sparse", "single_view"),
    "single_view_temporal_scale": ("sparse", "single_view_temporal_scale"),
    "sparse_skeleton_weight": ("sparse", "skeleton_weight"),
    "sparse_skeleton_max_views": ("sparse", "skeleton_max_views"),
    "sparse_skeleton_sigma_m": ("sparse", "skeleton_sigma_m"),
    "sparse_skeleton_rel": ("sparse", "skeleton_rel"),
    "sparse_gmm_max_views": ("sparse", "gmm_max_views"),
    "sparse_skeleton_rays_init": ("sparse", "skeleton_rays_init"),
}


@dataclass(frozen=True)
class FitConfig:
    """Everything the fitter can be told. Build one with :meth:`for_mode`.

    mode: "default" (beyond the paper) or "paper" (Eq. 8-11, per frame from scratch).
    stages: schedule used when a person is fitted from scratch.
    warm_stage: single stage used when warm-starting from the previous frame (default
        mode): it stops at a 1e-3 relative decrease and, through ``final_rtol``, after a
        well-predicted Gauss-Newton step that gained less than 2 %.
    solver: "dogleg" (Powell's dogleg, as the paper) or "lm" (Levenberg-Marquardt).
    step_tol: stop when the step's max-norm falls below this (radians / metres).
    cost_rtol: stop when an accepted step lowers the cost by less than this fraction.
    warm_radius: initial dogleg trust radius (radians / metres) of the warm stage.
    recover_factor: a warm-started person whose reprojection error exceeds this times its
        recent median is refitted from scratch (the better fit is kept); 0 = off.
    shape: "sequence" (one beta per person, estimated from buffered frames) or "frame".
    shape_window: frames buffered at the start (and when a new person appears) for the shape.
    shape_samples: at most this many frames of the window enter the joint shape fit.
    min_views: a person needs at least this many views with confident keypoints.
    min_conf: keypoints below this confidence are ignored.
    robust, temporal, contact, prior, sparse: the groups (:class:`RobustConfig`,
        :class:`TemporalConfig`, :class:`ContactConfig`, :class:`PriorConfig`,
        :class:`SparseConfig`).
    """

    mode: str = "default"
    stages: tuple[Stage, ...] = DEFAULT_STAGES
    warm_stage: Stage = field(
        default_factory=lambda: Stage(4.78, 5.0, 6, cost_rtol=1e-3, final_rtol=2e-2)
    )
    solver: str = "dogleg"
    step_tol: float = 1e-4
    cost_rtol: float = 1e-4
    warm_radius: float = 0.5
    recover_factor: float = 2.0
    shape: str = "sequence"
    shape_window: int = 30
    shape_samples: int = 6
    min_views: int = 2
    min_conf: float = 0.05
    robust: RobustConfig = field(default_factory=RobustConfig)
    temporal: TemporalConfig = field(default_factory=TemporalConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    sparse: SparseConfig = field(default_factory=SparseConfig)

    def __post_init__(self):
        if self.mode not in MODES:
            raise CloseCapError(
                f"unknown fitting mode {self.mode!r}", fix=f"use one of {', '.join(MODES)}"
            )
        if self.solver not in ("dogleg", "lm"):
            raise CloseCapError(f"unknown solver {self.solver!r}", fix="use 'dogleg' or 'lm'")
        if self.shape not in ("sequence", "frame"):
            raise CloseCapError(f"unknown shape mode {self.shape!r}", fix="use sequence|frame")
        if not self.stages:
            raise CloseCapError("a fit needs at least one stage")
        for name, cls in GROUPS.items():
            if not isinstance(getattr(self, name), cls):
                raise CloseCapError(f"FitConfig.{name} must be a {cls.__name__}")

    @property
    def warm_start(self) -> bool:
        return self.mode == "default"

    def updated(self, **values) -> FitConfig:
        """A copy with ``values`` set: fields of FitConfig (a group replaces the whole
        group) or the flat names of :data:`FLAT_KEYS` (one field of a group, e.g.
        ``collision_weight=0`` sets ``contact.weight``). Unknown names: TypeError."""
        top: dict[str, Any] = {}
        groups: dict[str, dict[str, Any]] = {}
        for k, v in values.items():
            if k in FLAT_KEYS:
                group, name = FLAT_KEYS[k]
                groups.setdefault(group, {})[name] = v
            else:
                top[k] = v
        for group, vals in groups.items():
            top[group] = replace(top.get(group, getattr(self, group)), **vals)
        return replace(self, **top)

    def flat(self) -> dict:
        """``dataclasses.asdict`` with every group field under its flat name instead
        (:data:`FLAT_KEYS`): the settings as one flat record."""
        out = asdict(self)
        out.update({k: out[g][n] for k, (g, n) in FLAT_KEYS.items()})
        return {k: v for k, v in out.items() if k not in GROUPS}

    @staticmethod
    def keys() -> list[str]:
        """Every name :meth:`updated` accepts, sorted."""
        return sorted({f.name for f in fields(FitConfig)} | set(FLAT_KEYS))

    @classmethod
    def for_mode(cls, mode: str = "default", **overrides) -> FitConfig:
        """The configuration of a mode, with overrides as in :meth:`updated`.

        ``paper``: Geman-McClure sigma 100 px, the four stages of section 3.3, Powell's
        dogleg, every person and frame from scratch with its own shape, no temporal,
        speed-limit, foot, collision, joint-limit or per-view terms, the GMM pose prior where
        it fits and the plain |beta|^2 shape prior.
        """
        if mode == "paper":
            base = cls(
                mode="paper",
                stages=PAPER_STAGES,
                solver="dogleg",
                shape="frame",
                robust=RobustConfig(sigma_px=100.0, sigma_rel=None, views=False),
                temporal=TemporalConfig(
                    pose_weight=0.0,
                    trans_weight=0.0,
                    speed_limit_mps=0.0,
                    foot_weight=0.0,
                    foot_flat_weight=0.0,
                ),
                contact=ContactConfig(weight=0.0),
                prior=PriorConfig(
                    pose="auto",
                    joint_limit_weight=0.0,
                    foot_pose_sigma=0.0,
                    foot_plane_weight=0.0,
                    shape="standard",
                    shape_per_frame=False,
                    height_sd_m=0.0,
                    shape_limit_sd=0.0,
                ),
                sparse=SparseConfig(
                    max_views=0,
                    single_view=False,
                    skeleton_weight=0.0,
                    gmm_max_views=0,
                    skeleton_rays_init=False,
                ),
            )
        elif mode == "default":
            base = cls()
        else:
            raise CloseCapError(
                f"unknown fitting mode {mode!r}", fix=f"use one of {', '.join(MODES)}"
            )
        return base.updated(**overrides) if overrides else base
