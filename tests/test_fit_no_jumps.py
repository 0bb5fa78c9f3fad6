"""No jumps, feet that stay (closecap.fit.motion): the speed limit, the foot contact, the floor."""

import numpy as np
import pytest
from test_fit_support import make_tracks, ring_cameras, stick_body_model

from closecap.fit import FitConfig, fit_sequence
from closecap.fit.config import Stage
from closecap.fit.energy import GaussianPosePrior, Layout, NormalEquations, Point
from closecap.fit.motion import FEET, Floor, FootContactTerm, SpeedLimitTerm, planted_points
from closecap.fit.sequence import SequenceFitter

PRIOR = GaussianPosePrior(69, 0.5)
STAGE = Stage(0.0, 0.0)


@pytest.fixture(scope="module")
def model():
    return stick_body_model()


def _fd_check(term, X0, rng):
    """Cost, J^T r and J^T J of a keypoint term through dX = identity-like columns vs
    finite differences of the cost in the keypoints."""
    B, K, _ = X0.shape
    P = K * 3
    dX = np.broadcast_to(np.eye(P).reshape(K, 3, P), (B, K, 3, P)).copy()
    lay = Layout(2, 1, np.zeros((B, 1)), [None] * B, 0)  # any layout: the term adds locally
    ne = NormalEquations(lay)
    at = Point(np.zeros(1), np.zeros((B, 9)), np.zeros((B, 3)), X0, dX)
    cost = term.add(at, term.w, ne)
    Hu, gu = ne.local()
    flat = X0.reshape(B, -1)
    fd = np.zeros_like(flat)
    for i in range(P):
        e = np.zeros_like(flat)
        e[:, i] = 1e-6
        cp = term.add(Point(None, None, None, (flat + e).reshape(X0.shape), None), term.w, None)
        cm = term.add(Point(None, None, None, (flat - e).reshape(X0.shape), None), term.w, None)
        fd[:, i] = (cp - cm) / 2e-6
    return cost, gu, Hu, fd


def test_speed_limit_rows_and_gradient():
    """Rows only past the limit; their J^T r is the gradient of the cost."""
    rng = np.random.default_rng(0)
    prev = rng.normal(size=(1, 5, 3))
    X = prev + rng.normal(0, 0.2, prev.shape)
    d = np.linalg.norm(X - prev, axis=2)
    limit = np.where(np.arange(5) < 3, 0.5 * d, 2.0 * d)  # three past it, two below
    term = SpeedLimitTerm(prev, limit, 1e4)
    cost, g, _, fd = _fd_check(term, X, rng)
    assert cost == pytest.approx(0.5 * 1e4 * np.sum((0.5 * d[0, :3]) ** 2))
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-4)
    assert not g[0, 9:].any()  # keypoints below the limit have no rows
    assert term.add(Point(None, None, None, prev, None), 1e4, None) == 0.0


def test_foot_contact_gradient_and_horizontal_only():
    """The planted points' J^T r is the gradient of their cost; vertical motion is free."""
    rng = np.random.default_rng(1)
    prev = rng.normal(size=(1, 23, 3))
    planted = np.zeros((1, 23), bool)
    planted[0, list(FEET[0])] = True
    X = prev + rng.normal(0, 0.02, prev.shape)
    term = FootContactTerm(prev, planted, np.array([0.0, 0.0, 1.0]), 0.01, 1e4)
    cost, g, _, fd = _fd_check(term, X, rng)
    assert cost > 0
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-5)
    up = prev.copy()
    up[..., 2] += 0.3
    assert term.add(Point(None, None, None, up, None), 1e4, None) == pytest.approx(0.0)


def test_floor_from_skeletons_and_planted_feet():
    """Up along ankles -> shoulders (snapped to +z), ankle level the low ankles."""
    rng = np.random.default_rng(2)
    skels = []
    for _ in range(10):
        s = np.zeros((23, 4))
        s[:, 3] = 1.0
        s[:, :2] = rng.normal(0, 0.1, (23, 2))
        s[:, 2] = 1.0
        s[[5, 6], 2] = 1.4
        s[[15, 16], 2] = 0.08 + rng.uniform(0, 0.01, 2)
        skels.append(s)
    floor = Floor.estimate(skels)
    np.testing.assert_allclose(floor.up, [0, 0, 1])
    assert floor.ankle_level == pytest.approx(0.08, abs=0.005)
    np.testing.assert_array_equal(Floor.from_array(floor.as_array()).as_array(), floor.as_array())
    prev = skels[0][:, :3].copy()
    prev[16, 2] = 0.4  # the right foot lifted
    on = planted_points(prev, floor, 0.05)
    assert on[list(FEET[0])].all() and not on[list(FEET[1])].any()
    assert Floor.estimate(skels[:2]) is None  # too few


def _jump_scene(model, rng, fps_frames=16):
    """A person whose left leg swings forward while its ankle is hidden for four frames
    (no 2D, no triangulation), reappearing 0.3-0.4 m away."""
    cams = ring_cameras(4)
    seq = []
    for f in range(fps_frames):
        pose = np.zeros(72)
        pose[3 * 1] = -1.0 if f >= 8 else 0.0  # left hip flexes (hidden from frame 8)
        seq.append((pose, np.zeros(4), np.zeros(3), np.array([0.0, 0.0, 0.0])))
    hidden = range(8, 12)

    def hide(pid, f, kp2d):
        if f in hidden:
            kp2d = kp2d.copy()
            kp2d[:, [13, 15, 17, 18, 19], 2] = 0.0  # left knee, ankle, foot points
        return kp2d

    frames, truth = make_tracks(model, cams, {0: seq}, rng, noise_px=0.5, corrupt=hide)
    out = []
    for fr in frames:
        p = fr.people[0]
        k3 = np.array(p.keypoints3d)
        if fr.frame in hidden:
            k3[[13, 15, 17, 18, 19], 3] = 0.0
        out.append(type(fr)(fr.frame, (type(p)(p.id, p.detection_index, p.keypoints2d, k3),)))
    return cams, out, truth


def _max_ankle_step(model, bodies):
    kps = [
        model.keypoints(b.poses[None], b.shapes[None], b.Rh[None], b.Th[None])[0]
        for fb in bodies
        for b in fb.people
    ]
    kps = np.stack(kps)
    return np.linalg.norm(np.diff(kps[:, 15], axis=0), axis=1).max()


def test_a_reappearing_ankle_joins_its_trajectory_without_a_jump(model):
    """Regression (issue 15, the demo's 19 m/s ankle): a joint back after four frames
    without a triangulation moved 0.3+ m in one frame; the speed limit spreads that over
    frames (at most the limit per frame, plus the solver's slack)."""
    rng = np.random.default_rng(3)
    cams, frames, truth = _jump_scene(model, rng)
    fps = 30.0
    base = FitConfig(shape_window=4).updated(foot_weight=0.0)
    off = base.updated(speed_limit_mps=0.0)
    out_off = list(fit_sequence(frames, cams, model, off, prior=PRIOR))
    fitter = SequenceFitter(cams, model, base, PRIOR, fps=fps)
    out_on = [b for fr in frames for b in fitter.push(fr)] + fitter.flush()
    jump_off, jump_on = _max_ankle_step(model, out_off), _max_ankle_step(model, out_on)
    assert jump_off > 0.25  # the jump this guards against
    assert jump_on < 1.15 * base.temporal.speed_limit_mps / fps
    # and the ankle still arrives where the images say
    last = out_on[-1].people[0]
    kp = model.keypoints(last.poses[None], last.shapes[None], last.Rh[None], last.Th[None])[0]
    assert np.linalg.norm(kp[15] - truth[0][-1][15]) < 0.05


def test_a_standing_foot_does_not_slide(model):
    """A person standing still with noisy detections: the planted feet drift less with
    the contact term than without, and the fitter's floor is found."""
    rng = np.random.default_rng(4)
    cams = ring_cameras(4)
    pose = np.zeros(72)
    seq = [(pose, np.zeros(4), np.zeros(3), np.zeros(3)) for _ in range(20)]
    frames, _ = make_tracks(model, cams, {0: seq}, rng, noise_px=4.0, skel_noise=0.03)

    def drift(cfg):
        fitter = SequenceFitter(cams, model, cfg, PRIOR, fps=30.0)
        out = [b for fr in frames for b in fitter.push(fr)] + fitter.flush()
        kps = np.stack(
            [
                model.keypoints(b.poses[None], b.shapes[None], b.Rh[None], b.Th[None])[0]
                for fb in out
                for b in fb.people
            ]
        )
        feet = kps[:, [15, 16], :2]  # horizontal (z is up)
        return np.linalg.norm(np.diff(feet, axis=0), axis=2).sum(), fitter.floor

    cfg = FitConfig(shape_window=4)
    with_term, floor = drift(cfg)
    without, _ = drift(cfg.updated(foot_weight=0.0))
    assert floor is not None and np.allclose(floor.up, [0, 0, 1])
    assert with_term < 0.6 * without


def test_state_holds_the_floor_and_skeletons(model):
    """The new per-person state (skeleton) and the floor go through state_arrays and
    restore_state (resumed runs stay byte-identical: tests/test_resume_identical.py)."""
    rng = np.random.default_rng(5)
    cams, frames, _ = _jump_scene(model, rng)
    fitter = SequenceFitter(cams, model, FitConfig(shape_window=4), PRIOR, fps=60.0)
    for fr in frames[:6]:
        fitter.push(fr)
    arrays = fitter.state_arrays(5)
    assert "floor" in arrays and "p0.skeleton" in arrays
    other = SequenceFitter(cams, model, FitConfig(shape_window=4), PRIOR, fps=60.0)
    assert other.restore_state(arrays) == 5
    np.testing.assert_array_equal(other.floor.as_array(), fitter.floor.as_array())
    np.testing.assert_array_equal(other.states[0].skeleton, fitter.states[0].skeleton)
