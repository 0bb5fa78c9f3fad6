"""Fitting configuration: :class:`FitConfig` and the paper's stage schedule.

Energy scale (one convention for every term): each term is a stack of
residual rows ``r`` and the solver minimises ``0.5 * sum(r**2)``. A weight
``lambda`` on a term ``E = ||r||^2`` scales its rows by ``sqrt(lambda)``.

The data term is in pixels of the *undistorted* image (the observed 2D
keypoints are undistorted once per frame and compared with a pinhole
projection of the model; for pixels near the image centre this equals the
distorted-image error to first order). Geman-McClure is scaled by sigma^2, as
in SMPLify's reference code, so that for small errors a keypoint contributes
``c * e^2`` (squared pixels) and at most ``c * sigma^2``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from closecap.errors import CloseCapError


@dataclass(frozen=True)
class Stage:
    """One optimisation stage: prior weights and an iteration budget.

    pose_prior_weight: lambda_theta (multiplies E_theta = ||r_gmm||^2).
    shape_prior_weight: lambda_beta (multiplies E_beta = ||beta||^2).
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
# (it gets bent legs and raised arms right, where a robust 2D fit from the zero pose
# treats them as outliers and stays in a local minimum: on CMU Panoptic band1 frames
# fitted from scratch, 37 mm -> 10 mm MPJPE), then the 2D stages with the paper's
# weights and fewer iterations per stage.
DEFAULT_STAGES: tuple[Stage, ...] = (
    Stage(57.4, 100.0, 6, skeleton_weight=1e6, data_weight=0.0, cost_rtol=1e-2),
    Stage(57.4, 10.0, 4),
    Stage(4.78, 5.0, 8),
)

MODES = ("default", "paper")


@dataclass(frozen=True)
class FitConfig:
    """Everything the fitter can be told. Build one with :meth:`for_mode`.

    mode: "default" (beyond the paper) or "paper" (Eq. 8-11, per frame from scratch).
    sigma_px: Geman-McClure sigma in (undistorted) pixels; the paper uses 100.
    sigma_rel: when set, sigma per view and person = max(sigma_min_px, sigma_rel * 2D box
        height); None keeps ``sigma_px`` for everyone (paper).
    stages: schedule used when a person is fitted from scratch.
    warm_stage: single stage used when warm-starting from the previous frame (default mode).
        It stops at a 1e-3 relative decrease (CMU salsa, 8 views: same MPJPE/PVE as 1e-4
        to 0.1 mm, two evaluations fewer per frame), and after a well-predicted Gauss-Newton
        step that gained less than 2e-2 (``final_rtol``; salsa, 8 views: the same MPJPE/PVE
        to 0.01 mm, a model Jacobian fewer in about half the frames; over 4 noise seeds at
        4 views 18.07/33.75 mm against 18.06/33.72 without; 3e-2 gave 34.40 mm PVE there).
    solver: "dogleg" (Powell's dogleg, as the paper) or "lm" (Levenberg-Marquardt).
    step_tol: stop when the step's max-norm falls below this (radians / metres).
    cost_rtol: stop when an accepted step lowers the cost by less than this fraction.
    warm_radius: initial dogleg trust radius (radians / metres) of the warm stage.
    predict_damping: warm start (and temporal target) = previous fit + this times its
        last change (constant-velocity prediction); 0 = the previous fit itself.
    recover_factor: a warm-started person whose reprojection error exceeds this times its
        recent median is refitted from scratch (the better fit is kept); 0 = off.
    shape: "sequence" (one beta per person, estimated from buffered frames) or "frame".
    shape_window: frames buffered at the start (and when a new person appears) for the shape.
    shape_samples: at most this many frames of the window enter the joint shape fit.
    temporal_pose_weight: weight (per squared radian) pulling the body pose to the previous
        frame's; 0 turns it off. Units: the data term's squared pixels.
    temporal_trans_weight: same for Th, per squared metre.
    collision_weight: weight of the interpenetration penalty (per squared metre of
        penetration depth, per surface point or sphere pair); 0 = off. Salsa, 30 frames:
        5e5 kept the interpenetration p95 at 0.0 cm (8 views) and cost 18.5 / 33.7 mm
        MPJPE / PVE at 4 views where 2e6 cost 24.0 / 40.3 (no term: 18.4 / 29.8).
    collision_margin: metres. Surface proxy: points count as penetrating this far outside
        the other body (a safety gap); spheres: they are shrunk by this.
    collision_proxy: "surface" (:mod:`closecap.fit.contact`: sample points on the skin,
        point-to-plane; models without a mesh of at least 200 vertices fall back to
        spheres) or "spheres" (:mod:`closecap.fit.collision`: about 50 spheres on the
        keypoint skeleton, inscribed in the body).
    contact_samples: surface points per body of the surface proxy.
    contact_max_depth: metres; a surface point deeper than this below the other body's
        nearest point is not counted (it is on the far side of a thin part).
    view_robust: down-weight views whose residual disagrees with the others (IRLS).
    view_sigma_rel: the per-view robust kernel's scale, relative to the median view error.
    min_views: a person needs at least this many views with confident keypoints.
    min_conf: keypoints below this confidence are ignored.
    skeleton_sigma_m: Geman-McClure sigma (metres) of the skeleton term of a stage.
    pose_prior: "auto" (the GMM prior for the default model, else Gaussian), "gmm",
        "gaussian", or the path of a GMM file (e.g. SMPLify's gmm_08.pkl for SMPL).
        The paper mode uses "auto" (its E_theta is a GMM); the default mode "gaussian",
        which measured better surfaces (CMU salsa, 30 frames, 8 views: PVE 24 mm against
        41 mm with the shipped GMM at equal MPJPE, 13 mm): keypoints do not see limb
        twist and the zero-mean prior keeps it at rest.
    gaussian_prior_sigma: radians, per joint-angle component, for the Gaussian prior.
    joint_limit_weight: weight (per squared radian) of the knee/elbow hinge prior; 0 = off.
    """

    mode: str = "default"
    sigma_px: float = 100.0
    sigma_rel: float | None = 0.15
    sigma_min_px: float = 8.0
    stages: tuple[Stage, ...] = DEFAULT_STAGES
    warm_stage: Stage = field(
        default_factory=lambda: Stage(4.78, 5.0, 6, cost_rtol=1e-3, final_rtol=2e-2)
    )
    solver: str = "dogleg"
    step_tol: float = 1e-4
    cost_rtol: float = 1e-4
    warm_radius: float = 0.5
    predict_damping: float = 0.5
    recover_factor: float = 2.0
    shape: str = "sequence"
    shape_window: int = 30
    shape_samples: int = 6
    temporal_pose_weight: float = 200.0
    temporal_trans_weight: float = 2.0e4
    collision_weight: float = 5.0e5
    collision_margin: float = 0.0
    collision_proxy: str = "surface"
    contact_samples: int = 1000
    contact_max_depth: float = 0.08
    view_robust: bool = True
    view_sigma_rel: float = 2.5
    min_views: int = 2
    min_conf: float = 0.05
    skeleton_sigma_m: float = 1.0
    pose_prior: str = "gaussian"
    gaussian_prior_sigma: float = 0.5
    joint_limit_weight: float = 1000.0

    def __post_init__(self):
        if self.mode not in MODES:
            raise CloseCapError(
                f"unknown fitting mode {self.mode!r}", fix=f"use one of {', '.join(MODES)}"
            )
        if self.solver not in ("dogleg", "lm"):
            raise CloseCapError(f"unknown solver {self.solver!r}", fix="use 'dogleg' or 'lm'")
        if self.collision_proxy not in ("surface", "spheres"):
            raise CloseCapError(
                f"unknown collision proxy {self.collision_proxy!r}", fix="use surface|spheres"
            )
        if self.shape not in ("sequence", "frame"):
            raise CloseCapError(f"unknown shape mode {self.shape!r}", fix="use sequence|frame")
        if not self.stages:
            raise CloseCapError("a fit needs at least one stage")
        if self.sigma_px <= 0:
            raise CloseCapError("sigma_px must be positive")

    @property
    def warm_start(self) -> bool:
        return self.mode == "default"

    @classmethod
    def for_mode(cls, mode: str = "default", **overrides) -> FitConfig:
        """The configuration of a mode, with keyword overrides.

        ``paper``: Geman-McClure sigma 100 px, the four stages of section 3.3, Powell's
        dogleg, every person and frame from scratch with its own shape, no temporal,
        collision or per-view terms.
        """
        if mode == "paper":
            base = cls(
                mode="paper",
                sigma_px=100.0,
                sigma_rel=None,
                stages=PAPER_STAGES,
                solver="dogleg",
                shape="frame",
                temporal_pose_weight=0.0,
                temporal_trans_weight=0.0,
                collision_weight=0.0,
                view_robust=False,
                joint_limit_weight=0.0,
                pose_prior="auto",
            )
        elif mode == "default":
            base = cls()
        else:
            raise CloseCapError(
                f"unknown fitting mode {mode!r}", fix=f"use one of {', '.join(MODES)}"
            )
        return replace(base, **overrides) if overrides else base
