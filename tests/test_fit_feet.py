"""Feet the detector does not see (closecap.fit.feet): the ankle kept neutral, the sole flat."""

import numpy as np
import pytest
from test_fit_no_jumps import _fd_check
from test_fit_support import make_tracks, ring_cameras, stick_body_model

from closecap.body.model import SMPL_JOINT_NAMES
from closecap.fit import FitConfig
from closecap.fit.config import Stage
from closecap.fit.energy import Layout, NormalEquations, Point
from closecap.fit.feet import (
    FOOT_POINTS,
    FlatFootTerm,
    LegPlaneTerm,
    NeutralFootPrior,
    foot_pose_columns,
    rest_sole,
    unseen_feet,
)
from closecap.fit.sequence import SequenceFitter


@pytest.fixture(scope="module")
def model():
    return stick_body_model()


def test_unseen_feet_and_their_columns():
    """A foot is unseen when no view detects any of its toes or heel."""
    conf = np.ones((3, 4, 23))
    conf[:, :, 17:23] = 0.0
    conf[1, 2, 18] = 0.4  # one view sees unit 1's left small toe
    np.testing.assert_array_equal(unseen_feet(conf), [[True, True], [False, True], [True, True]])
    cols = foot_pose_columns(SMPL_JOINT_NAMES)
    # left_ankle is joint 7, left_foot joint 10: pose_body leaves out the root
    np.testing.assert_array_equal(cols[0], [18, 19, 20, 27, 28, 29])
    assert foot_pose_columns(("pelvis", "left_hip")) is None


def test_neutral_foot_prior_rows_only_on_unseen_feet():
    """Rows theta / sigma at the pose prior's stage weight on the unseen feet's columns."""
    D, B = 69, 2
    conf = np.ones((B, 4, 23))
    conf[0, :, 17:20] = 0.0  # unit 0: left foot unseen
    term = NeutralFootPrior.for_units(SMPL_JOINT_NAMES, conf, 0.2, D + 6)
    assert term is not None and term.weight(Stage(4.0, 0.0)) == 4.0
    rng = np.random.default_rng(0)
    blocks = rng.normal(size=(B, D + 6))
    lay = Layout(24, 1, np.zeros((B, 1)), [None] * B, 0)
    ne = NormalEquations(lay)
    cost = term.add(Point(None, blocks, blocks[:, :D], None, None), 4.0, ne)
    cols = foot_pose_columns(SMPL_JOINT_NAMES)[0]
    assert cost == pytest.approx(0.5 * 4.0 / 0.04 * np.sum(blocks[0, cols] ** 2))
    on = np.zeros((B, D + 6), bool)
    on[0, cols] = True
    assert np.all(ne.diag[on] == pytest.approx(100.0)) and not ne.diag[~on].any()
    assert NeutralFootPrior.for_units(SMPL_JOINT_NAMES, np.ones((1, 4, 23)), 0.2, D + 6) is None


def test_flat_foot_gradient_and_rest_sole():
    """The flat-foot rows' J^T r is the gradient of their cost; the rest body costs 0."""
    rng = np.random.default_rng(1)
    rest = np.array([[-0.02, -0.021], [-0.019, -0.02]])
    for feet in ([[True, False]], [[True, True]], [[False, True]]):
        X = rng.normal(size=(1, 23, 3))
        term = FlatFootTerm(np.array(feet), np.array([0.0, 0.0, 1.0]), rest, 1e3)
        cost, g, H, fd = _fd_check(term, X, rng)  # (_fd_check moves all units at once: B = 1)
        assert cost > 0
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6)
        off = [
            3 * k + i
            for f, pts in enumerate(FOOT_POINTS)
            if not feet[0][f]
            for k in pts
            for i in range(3)
        ]
        assert not g[0, off].any()
    X = rng.normal(size=(2, 23, 3))
    term = FlatFootTerm(np.ones((2, 2), bool), np.array([0.0, 0.0, 1.0]), rest, 1e3)
    # a flat sole at the rest heights: no cost
    for f, pts in enumerate(FOOT_POINTS):
        for i, t in enumerate(pts[:-1]):
            X[:, t, 2] = X[:, pts[-1], 2] + rest[f, i]
    assert term.add(Point(None, None, None, X, None), 1e3, None) == pytest.approx(0.0)


def test_rest_sole_of_the_stick_model(model):
    """Per foot two toe heights relative to the heel, finite (metres)."""
    r = rest_sole(model)
    assert r.shape == (2, 2) and np.isfinite(r).all()


def _ankle_angles(model, cfg, frames, cams):
    fitter = SequenceFitter(cams, model, cfg, fps=30.0)
    out = [b for fr in frames for b in fitter.push(fr)] + fitter.flush()
    ank = [7, 8, 10, 11]
    return np.array(
        [[np.linalg.norm(b.poses[3 * j : 3 * j + 3]) for j in ank] for fb in out for b in fb.people]
    )


def test_unseen_feet_stay_near_their_rest_angle(model):
    """COCO-17-like detections (no toes or heels) of a moving person: with the foot prior
    the ankle and toe joints stay nearer their true (rest) rotation than without."""
    rng = np.random.default_rng(3)
    cams = ring_cameras(4)
    seq = []
    pose = np.zeros(72)
    for _ in range(12):
        pose = pose.copy()
        pose[3:] += rng.normal(0, 0.03, 69)
        pose[[21, 22, 23, 24, 25, 26, 30, 31, 32, 33, 34, 35]] = 0.0  # true ankles and toes at rest
        seq.append((pose, np.zeros(4), np.zeros(3), np.zeros(3)))

    def no_feet(pid, f, kp2d):
        kp2d[:, 17:23, 2] = 0.0
        return kp2d

    frames, _ = make_tracks(model, cams, {0: seq}, rng, noise_px=3.0, corrupt=no_feet)
    cfg = FitConfig(shape_window=4)
    with_prior = _ankle_angles(model, cfg, frames, cams)
    without = _ankle_angles(
        model, cfg.updated(foot_pose_sigma=0.0, foot_flat_weight=0.0), frames, cams
    )
    assert with_prior.mean() < 0.7 * without.mean()


def test_leg_plane_rows_move_only_the_foot_joints():
    """The leg-plane row's gradient is that of its cost through the foot joints' columns
    alone (finite differences of the keypoints moved along those columns), and a foot in
    its leg's plane costs nothing."""
    rng = np.random.default_rng(5)
    P = 75
    conf = np.ones((1, 4, 23))
    conf[:, :, 17:23] = 0.0
    term = LegPlaneTerm.for_units(SMPL_JOINT_NAMES, conf, 1e3)
    assert term is not None
    X0 = rng.normal(size=(1, 23, 3))
    dX = rng.normal(size=(1, 23, 3, P))
    left, right = foot_pose_columns(SMPL_JOINT_NAMES)
    cols = np.concatenate([left, right])
    # as in the body: a foot's joints move its own toes and heel only
    dX[:, :17][..., cols] = 0.0
    dX[:, 17:20][..., right] = 0.0
    dX[:, 20:23][..., left] = 0.0
    lay = Layout(24, 1, np.zeros((1, 1)), [None], 0)
    ne = NormalEquations(lay)
    term.add(Point(np.zeros(1), np.zeros((1, P)), np.zeros((1, 69)), X0, dX), 1e3, ne)
    _, g = ne.local()
    assert not np.delete(g[0], cols).any()
    for c in cols:  # moving along column c moves X by dX[..., c]

        def cost(e, c=c):
            X = X0 + e * dX[..., c]
            return term.add(Point(None, None, None, X, None), 1e3, None)

        fd = (cost(1e-6) - cost(-1e-6)) / 2e-6
        assert g[0, c] == pytest.approx(fd, rel=1e-4, abs=1e-6)
    flat = X0.copy()  # hip, knee, ankle, toes and heel of each foot in the plane z = 0
    flat[..., 2] = 0.0
    assert term.add(Point(None, None, None, flat, None), 1e3, None) == pytest.approx(0.0)
    assert LegPlaneTerm.for_units(SMPL_JOINT_NAMES, np.ones((1, 4, 23)), 1e3) is None


def test_flat_foot_rows_can_be_limited_to_the_foot_joints():
    """With the foot joints' columns given, the flat-foot rows move nothing else (the
    sole turns flat at the ankle; the leg does not tilt to it)."""
    rng = np.random.default_rng(6)
    X = rng.normal(size=(1, 23, 3))
    dX = rng.normal(size=(1, 23, 3, 75))
    cols = foot_pose_columns(SMPL_JOINT_NAMES)
    term = FlatFootTerm(
        np.ones((1, 2), bool), np.array([0.0, 0.0, 1.0]), np.zeros((2, 2)), 1e3, cols
    )
    lay = Layout(24, 1, np.zeros((1, 1)), [None], 0)
    ne = NormalEquations(lay)
    term.add(Point(np.zeros(1), np.zeros((1, 75)), np.zeros((1, 69)), X, dX), 1e3, ne)
    H, g = ne.local()
    both = np.concatenate(cols)
    assert g[0, both].any() and not np.delete(g[0], both).any()
    assert not np.delete(np.delete(H[0], both, 0), both, 1).any()
