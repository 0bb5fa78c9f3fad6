"""The ray-weighted skeleton term of sparse rigs (closecap.fit.conditioned)."""

import numpy as np
import pytest
from test_fit_no_jumps import _fd_check
from test_fit_support import make_tracks, ring_cameras, smooth_motion, stick_body_model

from closecap.cameras import Rig
from closecap.fit import FitConfig
from closecap.fit.conditioned import ConditionedSkeletonTerm, ray_metric
from closecap.fit.config import Stage
from closecap.fit.problem import Unit, conditioned_skeleton


def test_opposite_cameras_leave_the_baseline_free():
    # two cameras on the x axis: a point between them is seen along x by both rays
    centers = np.array([[4.0, 0.0, 1.0], [-4.0, 0.0, 1.0], [0.0, 4.0, 1.0]])
    points = np.array([[[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]])
    conf = np.ones((1, 3, 2))
    conf[:, 2] = 0.0  # the third camera sees neither point
    L = ray_metric(points, centers, conf, 0.3)
    np.testing.assert_allclose(L[0, 0], np.diag([0.0, 1.0, 1.0]), atol=1e-9)
    # 1 m above the baseline the rays meet at 28 degrees: x is weakly seen, not free
    W = L[0, 1] @ L[0, 1]
    assert 0.05 < W[0, 0] < 0.5 and W[1, 1] == pytest.approx(1.0)
    # a third view across the baseline: every direction seen
    L3 = ray_metric(points, centers, np.ones((1, 3, 2)), 0.3)
    np.testing.assert_allclose(L3[0, 0], np.eye(3), atol=1e-9)
    one = np.zeros((1, 3, 2))
    one[:, 0] = 1.0  # one view: its ray is free
    L1 = ray_metric(points, centers, one, 0.3)[0, 0]
    np.testing.assert_allclose(L1 @ np.array([1.0, 0, 0]), 0.0, atol=1e-9)


def test_term_gradient_matches_its_cost():
    rng = np.random.default_rng(4)
    sk = np.concatenate([rng.normal(0, 0.3, (1, 23, 3)), rng.uniform(0.2, 1, (1, 23, 1))], -1)
    A = rng.normal(size=(1, 23, 3, 3))
    L = A @ A.transpose(0, 1, 3, 2) / 3.0
    term = ConditionedSkeletonTerm(sk, L, 0.1, 1e3)
    X = sk[..., :3] + rng.normal(0, 0.05, (1, 23, 3))
    cost, g, _, fd = _fd_check(term, X, rng)
    assert cost > 0
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6)
    assert term.weight(Stage(1.0, 1.0, data_weight=0.0)) == 0.0  # pure 3D stages: off
    assert term.weight(Stage(1.0, 1.0)) == 1e3


def test_only_units_seen_by_few_views_get_rows():
    cams = ring_cameras(4)
    rig = Rig.from_cameras(cams)
    model = stick_body_model()
    rng = np.random.default_rng(0)
    seq = smooth_motion(rng, 1, [0.3, -0.2, 0.1, 0.0], [0, 0, 0.3], [0.2, 0.1, 0.0])
    frames, _ = make_tracks(model, cams, {0: seq}, rng)
    p = frames[0].people[0]
    sk = p.keypoints3d[None]

    def unit(n):
        return Unit(
            0,
            0,
            p.keypoints2d[:, :, :2],
            p.keypoints2d[:, :, 2],
            np.ones(4),
            np.zeros(10),
            skeleton=p.keypoints3d,
            num_views=n,
        )

    on = FitConfig.for_mode(sparse_skeleton_weight=1e4)
    assert conditioned_skeleton(rig, [unit(3)], sk, on) is None  # skeleton_max_views 2
    assert (
        conditioned_skeleton(rig, [unit(2)], sk, FitConfig.for_mode(sparse_skeleton_weight=0))
        is None
    )
    both = conditioned_skeleton(rig, [unit(2), unit(4)], np.concatenate([sk, sk]), on)
    assert both is not None and both.conf[0].any() and not both.conf[1].any()


def _two_view_start(shift_m: float):
    """A person between two opposite cameras (baseline along x) whose triangulated limbs
    are ``shift_m`` off along the baseline (alternating sign: longer bones), its
    observations and the true keypoints (K, 3)."""
    from closecap.fit.frame import prepare_person

    cams = ring_cameras(2)
    rig = Rig.from_cameras(cams)
    model = stick_body_model()
    rng = np.random.default_rng(3)
    seq = smooth_motion(rng, 1, np.zeros(4), [0.0, 0.0, 0.2], [0.0, 0.0, 0.0], scale=0.15)
    frames, _ = make_tracks(model, cams, {0: seq}, rng, noise_px=0.5, skel_noise=0.0)
    truth = model.keypoints(seq[0][0][None], seq[0][1][None], seq[0][2][None], seq[0][3][None])
    p = prepare_person(frames[0].people[0], 0, rig, FitConfig.for_mode())
    assert p is not None and p.num_views == 2
    sk = p.keypoints3d.copy()
    limbs = [7, 8, 9, 10, 13, 14, 15, 16]  # elbows, wrists, knees, ankles
    sk[limbs, 0] += shift_m * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    from dataclasses import replace

    return model, rig, replace(p, keypoints3d=sk), np.asarray(truth)[0], limbs


def test_a_two_view_fit_from_scratch_does_not_follow_the_skeletons_depth_error():
    from closecap.fit.config import DEFAULT_STAGES
    from closecap.fit.frame import fit_from_scratch

    model, rig, p, truth, limbs = _two_view_start(0.15)
    err = {}
    for rays in (False, True):
        cfg = FitConfig.for_mode(sparse_skeleton_rays_init=rays)
        betas, blocks, _, _ = fit_from_scratch(
            model, rig, None, [p], np.zeros(4), cfg, stages=DEFAULT_STAGES[:1]
        )
        b = blocks[0]
        D = len(b) - 6
        poses = np.concatenate([np.zeros(3), b[:D]])[None]
        X = np.asarray(model.keypoints(poses, betas[None], b[D : D + 3][None], b[D + 3 :][None]))
        err[rays] = np.abs(X[0, limbs, 0] - truth[limbs, 0]).mean()  # along the baseline
    # the isotropic target pulls the limbs onto half of the 15 cm error (their bones hold
    # them back); the ray-weighted one leaves the baseline to the pose prior, whose rest
    # pose is not the truth either (the true limbs point 3-8 cm along the baseline)
    assert err[False] > 0.07, err
    assert err[True] < 0.75 * err[False], err


def test_the_ray_target_replaces_the_isotropic_one_for_few_view_units_only():
    model, rig, p, _, _ = _two_view_start(0.0)

    def unit(n):
        return Unit(0, 0, p.obs, p.conf, p.sigma, np.zeros(4), skeleton=p.keypoints3d, num_views=n)

    from closecap.fit.problem import FitProblem

    prob = FitProblem(model, rig, None, [unit(2), unit(3)], FitConfig.for_mode())
    rays, iso = prob.term("skeleton_rays"), prob.term("skeleton")
    assert rays is not None and iso is not None
    assert rays.conf[0].any() and not rays.conf[1].any()
    assert not iso.conf[0].any() and iso.conf[1].any()
    assert rays.weight(Stage(1.0, 1.0, skeleton_weight=1e6, data_weight=0.0)) == 1e6
    off = FitProblem(
        model, rig, None, [unit(2)], FitConfig.for_mode(sparse_skeleton_rays_init=False)
    )
    assert off.term("skeleton_rays") is None and off.term("skeleton").conf[0].any()
    paper = FitConfig.for_mode("paper")
    assert not paper.sparse.skeleton_rays_init
