import numpy as np
import pytest
from scipy.optimize import least_squares
from test_fit_support import project, random_pose, ring_cameras, stick_body_model

from closecap.fit.config import FLAT_KEYS, ContactConfig, FitConfig, Stage, TemporalConfig
from closecap.fit.energy import (
    GaussianPosePrior,
    JointLimitTerm,
    NormalEquations,
    Point,
    ResidualPosePrior,
    joint_limit_prior,
)
from closecap.fit.frame import fit_from_scratch, prepare_person
from closecap.fit.problem import FitProblem, Unit
from closecap.fit.terms import (
    Rig,
    push_through,
    reduce_to_keypoints,
    reprojection_blocks,
)
from closecap.types import TrackedPerson


@pytest.fixture(scope="module")
def model():
    return stick_body_model()


def dense_reprojection(rig: Rig, X, dX, obs, weight, sigma) -> tuple[np.ndarray, np.ndarray]:
    """Stacked residuals (B, V*K*2) and Jacobian (B, V*K*2, P) of the data term's rows."""
    r, A, _ = reprojection_blocks(rig, X, obs, weight, sigma)
    J = np.einsum("bvkia,bkap->bvkip", A, dX, optimize=True)
    b = X.shape[0]
    return r.reshape(b, -1), J.reshape(b, -1, dX.shape[-1])


def _scene(model, rng, n_views=4, noise=1.0, betas=None):
    cams = ring_cameras(n_views)
    pose = random_pose(rng, 0.3)
    betas = np.array([0.4, -0.2, 0.3, 0.0]) if betas is None else betas
    Rh, Th = np.array([0.0, 0.0, 0.7]), np.array([0.2, -0.1, 0.0])
    kp = model.keypoints(pose[None], betas[None], Rh[None], Th[None])[0]
    px = project(cams, kp) + rng.normal(0, noise, (n_views, 23, 2))
    kp2d = np.concatenate([px, np.ones((n_views, 23, 1))], -1)
    kp3d = np.concatenate([kp + rng.normal(0, 0.01, kp.shape), np.ones((23, 1))], -1)
    person = TrackedPerson(0, np.zeros(n_views, int), kp2d, kp3d)
    return cams, person, kp, (pose, betas, Rh, Th)


def test_pinhole_projection_matches_cameras(model):
    rng = np.random.default_rng(0)
    cams = ring_cameras(3)
    X = rng.normal(0, 0.5, (1, 23, 3)) + [0, 0, 1]
    rig = Rig.from_cameras(cams)
    obs = project(cams, X[0])[None]
    r, A, err = reprojection_blocks(rig, X, obs, np.ones((1, 3, 23)), np.full((1, 3), 100.0))
    assert np.abs(err).max() < 1e-9 and np.abs(r).max() < 1e-9


def test_data_jacobian_and_normal_equations(model):
    rng = np.random.default_rng(1)
    cams = ring_cameras(5)
    rig = Rig.from_cameras(cams)
    X = rng.normal(0, 0.4, (2, 23, 3)) + [0, 0, 1]
    dX = rng.normal(0, 1, (2, 23, 3, 7))
    obs = np.stack([project(cams, x) for x in X]) + rng.normal(0, 30, (2, 5, 23, 2))
    w = rng.uniform(0, 1, (2, 5, 23))
    sigma = rng.uniform(20, 100, (2, 5))
    r, J = dense_reprojection(rig, X, dX, obs, w, sigma)
    # central differences along the 7 parameter directions
    h = 1e-6
    for p in range(7):
        rp, _ = dense_reprojection(rig, X + h * dX[..., p], dX, obs, w, sigma)
        rm, _ = dense_reprojection(rig, X - h * dX[..., p], dX, obs, w, sigma)
        np.testing.assert_allclose(J[:, :, p], (rp - rm) / (2 * h), atol=1e-5)
    rb, A, _ = reprojection_blocks(rig, X, obs, w, sigma)
    H, g = push_through(*reduce_to_keypoints(rb, A), dX)
    np.testing.assert_allclose(H, np.matmul(J.transpose(0, 2, 1), J), rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(g, np.einsum("brp,br->bp", J, r), rtol=1e-10, atol=1e-8)


def test_problem_gradient_is_cost_gradient(model):
    """g of the assembled problem (data, priors, temporal, shared shape, collision) = d cost."""
    rng = np.random.default_rng(2)
    cams, person, kp, (pose, betas, Rh, Th) = _scene(model, rng)
    cfg = FitConfig(
        temporal=TemporalConfig(pose_weight=30.0, trans_weight=500.0),
        contact=ContactConfig(weight=1e4),
    )
    p = prepare_person(person, 0, Rig.from_cameras(cams), cfg)
    skel = person.keypoints3d.copy()
    skel[3] = [np.nan, np.nan, np.nan, 0.0]  # a missing joint
    skel[9, :3] += 0.4  # a triangulation outlier (beyond the kernel's sigma)
    units = [
        Unit(
            0,
            0,
            p.obs,
            p.conf,
            p.sigma,
            np.zeros(4),
            shape_group=0,
            prev_pose=pose[3:] + 0.05,
            prev_Th=Th + 0.02,
            skeleton=skel,
        ),
        Unit(1, 0, p.obs, p.conf, p.sigma, np.zeros(4), shape_group=0),
    ]
    limits = joint_limit_prior(model, cfg.prior.joint_limit_weight)
    assert limits is not None
    prob = FitProblem(
        model,
        Rig.from_cameras(cams),
        GaussianPosePrior(69, 0.5),
        units,
        cfg,
        num_shape_groups=1,
        pairs=[(0, 1)],
        joint_limits=limits,
    )
    bent = pose[3:] + 0.1
    bent[limits.joints[0] * 3 - 3 : limits.joints[0] * 3] -= 2.0 * limits.axes[0]  # knee backwards
    x = prob.pack(
        np.stack([pose[3:], bent]),
        np.stack([Rh, Rh]),
        np.stack([Th, Th + [0.15, 0, 0]]),
        betas[None],
    )
    for stage in (
        Stage(4.78, 5.0, skeleton_weight=1e4),
        Stage(57.4, 100.0, skeleton_weight=1e6, data_weight=0.0),
    ):
        cost, H, g = prob.evaluate(x, stage)
        assert cost > 0
        np.testing.assert_allclose(H, H.T, atol=1e-9)
        assert np.linalg.eigvalsh(H).min() > -1e-6 * np.abs(H).max()
        h = 1e-6
        idx = rng.choice(len(x), 30, replace=False)
        fd = []
        for i in idx:
            e = np.zeros(len(x))
            e[i] = h
            fd.append((prob.evaluate(x + e, stage)[0] - prob.evaluate(x - e, stage)[0]) / (2 * h))
        np.testing.assert_allclose(
            g[idx], fd, rtol=1e-4, atol=1e-3 * max(1.0, np.abs(g).max() * 1e-6)
        )
        # the cost alone (a solver's trial steps) is the same number, here and elsewhere
        for z in (x, x + 0.05 * rng.normal(size=len(x))):
            assert prob.cost(z, stage) == pytest.approx(prob.evaluate(z, stage)[0], rel=1e-12)


def test_cost_alone_matches_evaluate_with_a_mixture_prior(model):
    """FitProblem.cost through a prior in residual form (not the Gaussian shortcut)."""
    rng = np.random.default_rng(4)
    cams, person, kp, (pose, betas, Rh, Th) = _scene(model, rng)
    cfg = FitConfig()
    p = prepare_person(person, 0, Rig.from_cameras(cams), cfg)

    class ResidualPrior:  # a Gaussian, but only through residuals_and_jacobian
        def __init__(self):
            self.inner = GaussianPosePrior(69, 0.3)

        def residuals_and_jacobian(self, pose_body):
            return self.inner.residuals_and_jacobian(pose_body)

    units = [Unit(0, 0, p.obs, p.conf, p.sigma, betas)]
    prior = ResidualPosePrior(ResidualPrior())
    prob = FitProblem(model, Rig.from_cameras(cams), prior, units, cfg)
    x = prob.pack(pose[None, 3:] + 0.2, Rh[None], Th[None])
    stage = Stage(57.4, 5.0)
    cost = prob.evaluate(x, stage)[0]
    assert prob.cost(x, stage) == pytest.approx(cost, rel=1e-12)
    prior_part = 0.5 * 57.4 * float(np.sum((x[:69] / 0.3) ** 2))
    data_only = FitProblem(model, Rig.from_cameras(cams), prior, units, cfg)
    assert data_only.cost(x, Stage(0.0, 5.0)) == pytest.approx(cost - prior_part, rel=1e-9)


def test_scratch_fit_matches_scipy_least_squares(model):
    """Our dogleg on the normal equations reaches scipy's optimum of the same energy."""
    rng = np.random.default_rng(3)
    cams, person, kp, _ = _scene(model, rng, n_views=4, noise=2.0)
    cfg = FitConfig.for_mode(
        "paper", stages=(Stage(4.78, 5.0, 60),), step_tol=1e-10, cost_rtol=1e-12
    )
    p = prepare_person(person, 0, Rig.from_cameras(cams), cfg)
    rig = Rig.from_cameras(cams)
    prior = GaussianPosePrior(69, 0.5)
    betas, blocks, _, _ = fit_from_scratch(model, rig, prior, [p], None, cfg)
    x_ours = np.concatenate([blocks[0], betas])
    stage = cfg.stages[0]

    lp, lb = np.sqrt(stage.pose_prior_weight), np.sqrt(stage.shape_prior_weight)

    def both(x):
        pb, Rh, Th, b = x[:69], x[69:72], x[72:75], x[75:]
        poses = np.concatenate([np.zeros(3), pb])[None]
        X, dX = model.keypoints_jacobian(poses, b[None], Rh[None], Th[None])
        dX = dX[..., np.r_[3:72, 76:82, 72:76]]  # -> [pose_body, Rh, Th, betas] like x
        r, J = dense_reprojection(rig, X, dX, p.obs[None], p.conf[None], p.sigma[None])
        Jp = np.zeros((69, 79))
        Jp[:, :69] = np.eye(69) * lp / 0.5
        Jb = np.zeros((4, 79))
        Jb[:, 75:] = np.eye(4) * lb
        return np.concatenate([r[0], lp * pb / 0.5, lb * b]), np.concatenate([J[0], Jp, Jb])

    def resid(x):
        return both(x)[0]

    ref = least_squares(
        resid,
        x_ours + rng.normal(0, 0.02, x_ours.shape),
        jac=lambda x: both(x)[1],
        method="lm",
        xtol=1e-12,
        ftol=1e-12,
    )
    c_ours = 0.5 * np.sum(resid(x_ours) ** 2)
    assert c_ours <= ref.cost * (1 + 1e-6) + 1e-9
    np.testing.assert_allclose(x_ours, ref.x, atol=2e-3)


def test_joint_limit_rows_match_the_body_prior(model):
    limits = joint_limit_prior(model, 1.0)
    rng = np.random.default_rng(4)
    pose_body = rng.normal(0, 0.8, (3, 69))
    prob = FitProblem(
        model,
        Rig.from_cameras(ring_cameras(2)),
        GaussianPosePrior(69),
        [
            Unit(u, 0, np.zeros((2, 23, 2)), np.zeros((2, 23)), np.ones(2), np.zeros(4))
            for u in range(3)
        ],
        FitConfig(),
        joint_limits=limits,
    )
    term = prob.term("joint_limits")
    assert isinstance(term, JointLimitTerm)
    ne = NormalEquations(prob)
    Hu, gu = ne.local()
    blocks = np.concatenate([pose_body, np.zeros((3, 6))], axis=1)
    cost = term.add(Point(blocks.reshape(-1), blocks, pose_body, None, None), 50.0, ne)
    poses = np.concatenate([np.zeros((3, 3)), pose_body], axis=1)
    r, J = limits.residuals_and_jacobian(poses)
    J = J[:, :, 3:]
    assert np.any(r < 0)
    assert np.isclose(cost, 0.5 * 50.0 * np.sum(r * r))
    np.testing.assert_allclose(
        Hu[:, :69, :69], 50.0 * np.matmul(J.transpose(0, 2, 1), J), atol=1e-12
    )
    np.testing.assert_allclose(gu[:, :69], 50.0 * np.einsum("brd,br->bd", J, r), atol=1e-12)


def test_shape_prior_rows(model):
    """Eq. 9's lambda_beta |beta|^2 (energy.ShapePrior, the one shape prior): rows
    sqrt(lambda_beta) beta on the free shape block, nothing on a fixed shape."""
    units = [
        Unit(0, 0, np.zeros((0, 23, 2)), np.zeros((0, 23)), np.zeros(0), np.zeros(4), shape_group=0)
    ]
    plain = FitConfig().updated(height_sd_m=0.0, shape_limit_sd=0.0)  # Eq. 9 alone
    prob = FitProblem(model, None, None, units, plain, num_shape_groups=1)
    b = np.array([1.0, -2.0, 0.5, 0.25])
    x = prob.pack(np.zeros((1, 69)), np.zeros((1, 3)), np.array([[0.0, 0.0, 3.0]]), b[None])
    stage = Stage(0.0, 5.0, data_weight=0.0)
    cost, H, g = prob.evaluate(x, stage)
    assert cost == pytest.approx(0.5 * 5.0 * np.sum(b * b), rel=1e-12)
    assert prob.cost(x, stage) == pytest.approx(cost, rel=1e-12)
    np.testing.assert_allclose(H[-4:, -4:], 5.0 * np.eye(4))
    np.testing.assert_allclose(g[-4:], 5.0 * b)
    assert not H[:-4].any() and not g[:-4].any()
    fixed_unit = Unit(0, 0, np.zeros((0, 23, 2)), np.zeros((0, 23)), np.zeros(0), b)
    fixed = FitProblem(model, None, None, [fixed_unit], FitConfig())
    assert fixed.term("shape_prior") is None


def test_data_weights_follow_replaced_view_weights(model):
    """FitProblem.weights() is remembered between evaluations but follows new view weights."""
    rng = np.random.default_rng(5)
    cams, person, kp, (pose, betas, Rh, Th) = _scene(model, rng)
    cfg = FitConfig()
    p = prepare_person(person, 0, Rig.from_cameras(cams), cfg)
    unit = Unit(0, 0, p.obs, p.conf, p.sigma, betas)
    prob = FitProblem(model, Rig.from_cameras(cams), GaussianPosePrior(69, 0.5), [unit], cfg)
    w0 = prob.data.weights()
    assert prob.data.weights() is w0
    np.testing.assert_array_equal(w0[0], p.conf)
    unit.view_weight = np.where(np.arange(len(cams)) == 1, 0.25, 1.0)
    w1 = prob.data.weights()
    np.testing.assert_allclose(w1[0, 1], 0.25 * p.conf[1])
    np.testing.assert_array_equal(w1[0, 0], p.conf[0])
    x = prob.pack(pose[None, 3:], Rh[None], Th[None])
    prob.update_view_weights(x + 0.1)  # new arrays: weights again
    assert prob.data.weights() is not w1


def test_config_groups_and_their_flat_names():
    """Every group field has one flat name; updated() and for_mode() take either form,
    flat() gives them back."""
    assert len({v for v in FLAT_KEYS.values()}) == len(FLAT_KEYS)
    cfg = FitConfig.for_mode("paper", collision_proxy="spheres", shape_window=3)
    assert cfg.contact.proxy == "spheres" and cfg.contact.weight == 0.0 and cfg.shape_window == 3
    assert cfg.robust.sigma_rel is None and cfg.prior.pose == "auto"
    flat = cfg.flat()
    assert flat["collision_proxy"] == "spheres" and "contact" not in flat
    back = FitConfig().updated(**{k: flat[k] for k in FLAT_KEYS}, mode="paper")
    assert back.robust == cfg.robust and back.contact == cfg.contact
    assert FitConfig().updated(contact=ContactConfig(weight=1.0)).contact.margin == 0.0
    with pytest.raises(TypeError):
        FitConfig().updated(collision=1.0)


def test_problem_terms_follow_the_config(model):
    """The paper mode's problem holds Eq. 8's terms only (data, E_theta, E_beta); the
    default mode adds skeleton, temporal, joint limits and interpenetration; a stage's
    weights switch them off without changing the list."""
    rng = np.random.default_rng(6)
    cams, person, kp, (pose, betas, Rh, Th) = _scene(model, rng)
    rig = Rig.from_cameras(cams)
    paper = FitConfig.for_mode("paper")
    p = prepare_person(person, 0, rig, paper)
    unit = Unit(0, 0, p.obs, p.conf, p.sigma, np.zeros(4), shape_group=0)
    limits = joint_limit_prior(model, paper.prior.joint_limit_weight)
    prob = FitProblem(model, rig, GaussianPosePrior(69), [unit], paper, 1, joint_limits=limits)
    assert [t.name for t in prob.terms] == ["data", "pose_prior", "shape_prior"]
    cfg = FitConfig()
    units = [
        Unit(u, 0, p.obs, p.conf, p.sigma, betas, prev_pose=pose[3:], prev_Th=Th, skeleton=kp3)
        for u, kp3 in enumerate([person.keypoints3d] * 2)
    ]
    limits = joint_limit_prior(model, cfg.prior.joint_limit_weight)
    prior = GaussianPosePrior(69)
    prob = FitProblem(model, rig, prior, units, cfg, pairs=[(0, 1)], joint_limits=limits)
    names = [t.name for t in prob.terms]
    assert names == ["data", "skeleton", "pose_prior", "temporal", "joint_limits", "collision"]
    x = prob.pack(np.stack([pose[3:]] * 2), np.stack([Rh] * 2), np.stack([Th, Th + 0.3]))
    data_only = Stage(0.0, 0.0, skeleton_weight=0.0)
    expected = sum(
        t.add(prob._point(x, False), t.weight(data_only), None)
        for t in prob.terms
        if t.name in ("data", "temporal", "joint_limits", "collision")
    )
    assert prob.cost(x, data_only) == pytest.approx(expected, rel=1e-12)


def test_prepare_person_undistorts_every_lens_once():
    """Observations are undistorted through the rig: the confident keypoints of each view
    as ``undistort_pixels``, others untouched; a fisheye lens with zero coefficients is
    still the equidistant model (it was once passed through as if it were a pinhole)."""
    from closecap.cameras import Camera, undistort_pixels

    base = ring_cameras(3)
    lenses = [("pinhole", [-0.2, 0.05, 0, 0]), ("fisheye", [0.0] * 4), ("pinhole", [])]
    cams = [
        Camera(c.name, c.K, d, c.R, c.t, c.width, c.height, model)
        for c, (model, d) in zip(base, lenses, strict=True)
    ]
    rng = np.random.default_rng(4)
    kp = np.concatenate([rng.uniform(200, 800, (3, 23, 2)), np.ones((3, 23, 1))], -1)
    kp[0, :3, 2] = 0.0  # unseen keypoints keep their (meaningless) coordinates
    person = TrackedPerson(0, np.zeros(3, dtype=int), kp, np.zeros((23, 4)))
    p = prepare_person(person, 0, Rig.from_cameras(cams), FitConfig(min_views=1))
    for v, cam in enumerate(cams):
        ok = kp[v, :, 2] > 0
        np.testing.assert_allclose(p.obs[v, ok], undistort_pixels(cam, kp[v, ok, :2]), atol=1e-9)
    np.testing.assert_array_equal(p.obs[0, :3], kp[0, :3, :2])
    assert np.abs(p.obs[1] - kp[1, :, :2]).max() > 1.0  # the fisheye view did change
