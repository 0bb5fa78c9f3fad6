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
