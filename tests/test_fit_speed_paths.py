"""The warm-started fit's shortcuts give the results of the plain computation: keypoint
rows summed before one push through the body Jacobian, the foot-contact rows in closed
form, the joint limits without rows, one relabel check per person and frame."""

import numpy as np
import pytest
from test_fit_support import make_tracks, ring_cameras, stick_body_model

from closecap.fit import FitConfig
from closecap.fit import sequence as sequence_module
from closecap.fit.energy import GaussianPosePrior, Layout, NormalEquations, Point
from closecap.fit.motion import FEET, FootContactTerm, SpeedLimitTerm, _median_distance
from closecap.fit.robust import gm_sqrt_residual
from closecap.fit.sequence import SequenceFitter
from closecap.fit.terms import push_through

B, K, P = 2, 23, 12


class EagerNormalEquations(NormalEquations):
    """Each term's keypoint rows pushed through the Jacobian at once (the plain way)."""

    def add_keypoints(self, C, c, dX, cols=None):
        self.add_local(*push_through(C, c, dX if cols is None else dX[:, cols]))


def _psd(rng, shape):
    a = rng.normal(size=shape + (3, 3))
    return a @ np.swapaxes(a, -1, -2)


@pytest.mark.parametrize("read_between", [False, True])
def test_keypoint_rows_summed_then_pushed_equal_each_pushed(read_between):
    """All K, some columns, all K again, more columns; with the per-unit blocks read in
    between (as the joint-limit term does) or not: the same H and g."""
    rng = np.random.default_rng(0)
    layout = Layout(3, 0, np.zeros((B, 0)), [None] * B, 0)  # D + 6 = P local columns
    assert layout.P == P
    dX = rng.normal(size=(B, K, 3, P))
    adds = [
        (_psd(rng, (B, K)), rng.normal(size=(B, K, 3)), None),
        (_psd(rng, (B, 2)), rng.normal(size=(B, 2, 3)), np.array([15, 19])),
        (_psd(rng, (B, K)), rng.normal(size=(B, K, 3)), None),
        (_psd(rng, (B, 3)), rng.normal(size=(B, 3, 3)), np.array([3, 15, 20])),
    ]
    fused, eager = NormalEquations(layout), EagerNormalEquations(layout)
    for i, (C, c, cols) in enumerate(adds):
        for ne in (fused, eager):
            ne.add_keypoints(C.copy(), c.copy(), dX, cols)
            if read_between and i == 1:
                Hu, gu = ne.local()
                Hu[:, :3, :3] += np.eye(3)  # a term adding in place
                gu[:, :3] += 1.0
    H, g = fused.full()
    H0, g0 = eager.full()
    np.testing.assert_allclose(H, H0, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(g, g0, rtol=1e-12, atol=1e-9)


def test_keypoint_rows_of_some_columns_only():
    """Rows on a few keypoints alone (no full-K term first) push through those only."""
    rng = np.random.default_rng(1)
    layout = Layout(3, 0, np.zeros((B, 0)), [None] * B, 0)
    dX = rng.normal(size=(B, K, 3, P))
    C, c, cols = _psd(rng, (B, 2)), rng.normal(size=(B, 2, 3)), np.array([4, 9])
    ne = NormalEquations(layout)
    ne.add_keypoints(C, c, dX, cols)
    Hu, gu = ne.local()
    H0, g0 = push_through(C, c, dX[:, cols])
    np.testing.assert_allclose(Hu, H0, rtol=1e-13)
    np.testing.assert_allclose(gu, g0, rtol=1e-13)


def test_foot_contact_closed_form_equals_its_gauss_newton_rows():
    """The term's J^T J and J^T r equal G^T G and G^T r of the Geman-McClure rows
    r = sqrt(w m) gm(h), G = dr/dX, h the horizontal displacement; the cost 0.5 |r|^2."""
    rng = np.random.default_rng(2)
    prev = rng.normal(size=(B, K, 3))
    planted = np.zeros((B, K), bool)
    planted[0, list(FEET[0])] = True
    planted[1, list(FEET[0]) + list(FEET[1])] = True
    up = np.array([0.3, -0.2, 0.9])
    up /= np.linalg.norm(up)
    X = prev + rng.normal(0, 0.01, prev.shape)
    w, sigma = 2e6, 0.005
    term = FootContactTerm(prev, planted, up, sigma, w)
    Pm = np.eye(3) - np.outer(up, up)
    dX = rng.normal(size=(B, K, 3, P))
    ne = NormalEquations(Layout(3, 0, np.zeros((B, 0)), [None] * B, 0))
    cost = term.add(Point(None, None, None, X, dX), w, ne)
    Hu, gu = ne.local()
    h = (X - prev) @ Pm
    r, G = gm_sqrt_residual(h, sigma)
    s = np.sqrt(w * planted)
    r, G = r * s[..., None], (G @ Pm) * s[..., None, None]
    C = np.swapaxes(G, -1, -2) @ G
    c = (np.swapaxes(G, -1, -2) @ r[..., None])[..., 0]
    H0, g0 = push_through(C, c, dX)
    assert cost == pytest.approx(0.5 * float(np.sum(r * r)), rel=1e-12)
    assert term.add(Point(None, None, None, X, None), w, None) == pytest.approx(cost, rel=1e-12)
    np.testing.assert_allclose(Hu, H0, rtol=1e-9, atol=1e-6 * np.abs(H0).max())
    np.testing.assert_allclose(gu, g0, rtol=1e-9, atol=1e-9 * np.abs(g0).max())


def test_speed_limit_rows_pushed_with_the_others():
    """The speed-limit rows through the fused normal equations equal their own push."""
    rng = np.random.default_rng(3)
    prev = rng.normal(size=(B, K, 3))
    X = prev + rng.normal(0, 0.2, prev.shape)
    limit = np.where(rng.uniform(size=(B, K)) < 0.3, 0.01, np.inf)
    term = SpeedLimitTerm(prev, limit, 1e6)
    dX = rng.normal(size=(B, K, 3, P))
    layout = Layout(3, 0, np.zeros((B, 0)), [None] * B, 0)
    fused, eager = NormalEquations(layout), EagerNormalEquations(layout)
    at = Point(None, None, None, X, dX)
    assert term.add(at, 1e6, fused) == term.add(at, 1e6, eager) > 0
    np.testing.assert_allclose(fused.local()[0], eager.local()[0], rtol=1e-13)


def test_median_distance_is_numpys():
    rng = np.random.default_rng(4)
    for n in range(1, 24):
        p, q = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        assert _median_distance(p, q) == float(np.median(np.linalg.norm(p - q, axis=1)))


@pytest.fixture(scope="module")
def model():
    return stick_body_model()


def _two_people(model, frames=8):
    rng = np.random.default_rng(5)
    cams = ring_cameras(4)
    seq = {
        pid: [
            (np.zeros(72), np.zeros(4), np.zeros(3), np.array([0.6 * pid, 0.0, 0.0]))
            for _ in range(frames)
        ]
        for pid in (0, 1)
    }
    tracks, _ = make_tracks(model, cams, seq, rng, noise_px=1.0)
    return cams, tracks


def test_relabel_check_once_per_person_and_frame(model, monkeypatch):
    """The fit of a frame asks whether a person's left and right were swapped once (the
    warm start and the motion terms share the answer)."""
    cams, tracks = _two_people(model)
    seen: list[tuple[int, int]] = []
    real = sequence_module.relabelled

    def counted(prev, cur, *args, **kwargs):
        seen.append((current[0], len(seen)))
        return real(prev, cur, *args, **kwargs)

    monkeypatch.setattr(sequence_module, "relabelled", counted)
    fitter = SequenceFitter(cams, model, FitConfig(shape_window=3), GaussianPosePrior(69))
    current = [0]
    checks = []
    for fr in tracks:
        current[0] = fr.frame
        before = len(seen)
        fitter.push(fr)
        checks.append(len(seen) - before)
    fitter.flush()
    # frames after the shape window: both people have a previous skeleton
    assert checks[4:] == [2] * (len(tracks) - 4)


@pytest.mark.parametrize("batch", [1, 2, 5, 12])
@pytest.mark.parametrize("betas_too", [False, True])
def test_model_jacobian_columns_equal_the_full_jacobians(batch, betas_too):
    """BodyModel.keypoints_jacobian(columns=) (the fitter's local columns; the shape
    products skipped without beta columns) equals those columns of the full Jacobian, in
    both kernel layouts and for the joints too."""
    from closecap.body import load_body_model
    from closecap.fit.energy import _local_columns

    m = load_body_model("default")
    rng = np.random.default_rng(6)
    args = (
        0.3 * rng.standard_normal((batch, m.num_joints * 3)),
        rng.standard_normal((batch, m.num_betas)),
        rng.standard_normal((batch, 3)),
        rng.standard_normal((batch, 3)),
    )
    cols = _local_columns(m.num_joints, m.num_betas, betas_too)
    full = m.jacobian(*args, joints=True)
    part = m.jacobian(*args, joints=True, columns=cols)
    np.testing.assert_array_equal(part.keypoints, full.keypoints)
    np.testing.assert_array_equal(part.d_keypoints, full.d_keypoints[..., cols])
    np.testing.assert_array_equal(part.d_joints, full.d_joints[..., cols])
    kp, d = m.keypoints_jacobian(*args, columns=cols)
    np.testing.assert_array_equal(d, full.d_keypoints[..., cols])
