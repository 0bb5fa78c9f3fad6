"""A shape space that keeps bodies human: heights, the shape prior's rows, --person-height."""

import numpy as np
import pytest
from test_fit_support import make_tracks, ring_cameras, smooth_motion, stick_body_model

from closecap.body import load_body_model
from closecap.body.height import HeightModel, shape_height
from closecap.body.shape_prior import GaussianShapePrior, adult_shape_prior
from closecap.commands.run import _person_heights
from closecap.errors import CloseCapError, InputError
from closecap.fit import FitConfig, fit_sequence
from closecap.fit.config import PriorConfig, Stage
from closecap.fit.energy import GaussianPosePrior, ShapePrior
from closecap.fit.problem import FitProblem, Unit

PRIOR = GaussianPosePrior(69, 0.5)


@pytest.fixture(scope="module")
def stick():
    return stick_body_model()


@pytest.fixture(scope="module")
def default():
    return load_body_model("default")


def test_height_of_the_default_model_and_its_gradient(default):
    """1.674 m at the mean shape (docs/body_models.md), beta 0 is mostly size; the
    gradient is the derivative of the rest mesh's extent."""
    hm = HeightModel.from_model(default)
    assert shape_height(default, np.zeros(10)) == pytest.approx(1.674, abs=0.002)
    assert shape_height(default, [-2.0]) == pytest.approx(1.945, abs=0.005)
    b = np.random.default_rng(0).normal(size=(3, 10))
    h, g = hm.height_and_gradient(b)
    for i in range(10):
        e = np.zeros(10)
        e[i] = 1e-6
        fd = (hm.height(b + e) - hm.height(b - e)) / 2e-6
        np.testing.assert_allclose(g[:, i], fd, atol=1e-6)


def _problem(model, config, targets=None, units=1, gaussian=None):
    us = [
        Unit(0, f, np.zeros((0, 23, 2)), np.zeros((0, 23)), np.zeros(0), np.zeros(4), shape_group=0)
        for f in range(units)
    ]
    prob = FitProblem(model, None, None, us, config, num_shape_groups=1, shape_heights=targets)
    if gaussian is not None:
        prob.term("shape_prior").gaussian = gaussian
    return prob


def _grad_check(prob, b):
    B = prob.num_units
    x = prob.pack(np.zeros((B, 69)), np.zeros((B, 3)), np.zeros((B, 3)), b[None])
    stage = Stage(0.0, 5.0, data_weight=0.0)
    cost, H, g = prob.evaluate(x, stage)
    fd = []
    for i in range(4):
        e = np.zeros_like(x)
        e[-4 + i] = 1e-6
        fd.append((prob.cost(x + e, stage) - prob.cost(x - e, stage)) / 2e-6)
    np.testing.assert_allclose(g[-4:], fd, rtol=1e-6, atol=1e-3)
    return cost


def test_shape_prior_rows_height_limit_and_given_height(stick):
    """Every row of the prior (|beta|^2, adult height, the sd limit, a given height) has
    the gradient of its cost; each adds to it where it should."""
    b = np.array([0.5, -3.4, 1.0, 0.2])
    plain = FitConfig().updated(height_sd_m=0.0, shape_limit_sd=0.0, shape_prior="standard")
    c0 = _grad_check(_problem(stick, plain), b)
    assert c0 == pytest.approx(0.5 * 5.0 * np.sum(b * b))
    c1 = _grad_check(_problem(stick, plain.updated(height_sd_m=0.1)), b)
    h = shape_height(stick, b)
    assert c1 - c0 == pytest.approx(0.5 * 5.0 * ((h - 1.64) / 0.1) ** 2)
    c2 = _grad_check(_problem(stick, plain.updated(shape_limit_sd=3.0)), b)
    assert c2 - c0 == pytest.approx(0.5 * 1e4 * 0.4**2)
    c3 = _grad_check(_problem(stick, plain, targets=[1.70]), b)
    assert c3 - c0 == pytest.approx(0.5 * 1e4 * ((h - 1.70) / 0.01) ** 2)
    # counted once per frame sharing the shape, as the data term is
    c4 = _grad_check(_problem(stick, plain, units=3), b)
    assert c4 == pytest.approx(3 * c0)
    # an adult Gaussian replaces |beta|^2
    gauss = GaussianShapePrior.from_moments(np.full(4, 0.5), np.diag([4.0, 1.0, 1.0, 0.25]))
    c5 = _grad_check(_problem(stick, plain, gaussian=gauss), b)
    assert c5 == pytest.approx(0.5 * 5.0 * float(gauss.mahalanobis(b)) ** 2)


def test_paper_mode_keeps_eq9(stick):
    """The paper mode's prior is lambda_beta |beta|^2 alone."""
    cfg = FitConfig.for_mode("paper")
    assert cfg.prior.shape == "standard" and not cfg.prior.shape_per_frame
    b = np.array([0.5, -3.4, 1.0, 0.2])
    prob = _problem(stick, cfg, units=2)
    x = prob.pack(np.zeros((2, 69)), np.zeros((2, 3)), np.zeros((2, 3)), b[None])
    cost, _, _ = prob.evaluate(x, Stage(0.0, 5.0, data_weight=0.0))
    assert cost == pytest.approx(0.5 * 5.0 * np.sum(b * b))


def test_a_given_height_is_kept(stick):
    """--person-height: the sequence shape stands at the given height (within 1 cm),
    here 6 cm above the true body, the other person is unconstrained."""
    rng = np.random.default_rng(7)
    cams = ring_cameras(4)
    people = {
        0: smooth_motion(rng, 6, [0.0] * 4, [0, 0, 0.3], [0.0, 0.0, 0.0], scale=0.1),
        1: smooth_motion(rng, 6, [0.0] * 4, [0, 0, 2.0], [1.5, 0.0, 0.0], scale=0.1),
    }
    frames, _ = make_tracks(model=stick, cams=cams, people=people, rng=rng, noise_px=1.0)
    cfg = FitConfig(shape_window=6).updated(person_heights=((0, 1.70),))
    out = list(fit_sequence(frames, cams, stick, cfg, prior=PRIOR))
    shapes = {b.id: b.shapes for b in out[-1].people}
    assert shape_height(stick, shapes[0]) == pytest.approx(1.70, abs=0.01)
    assert shape_height(stick, shapes[1]) == pytest.approx(1.64, abs=0.03)


def test_person_height_option():
    assert _person_heights("1.67,1.80") == ((0, 1.67), (1, 1.8))
    assert _person_heights("2:1.8, 0:1.6") == ((0, 1.6), (2, 1.8))
    for bad in ("tall", "1.6,x:2", "0:1.6,0:1.7", "0:17", "-1:1.6"):
        with pytest.raises(InputError):
            _person_heights(bad)
    with pytest.raises(CloseCapError):
        PriorConfig(person_heights=((0, 16.0),))
    assert PriorConfig(person_heights=((3, 1.6),)).person_height(3) == 1.6
    assert PriorConfig().person_height(3) is None


def test_adult_prior_of_the_default_model(default):
    """The shipped adult prior (tools/build_shape_prior.py): adult heights, and it is the
    one the default model's fits use; other models keep the standard prior."""
    prior = adult_shape_prior()
    if prior is None:
        pytest.skip("no adult shape prior asset")
    assert prior.num_betas == default.num_betas
    h = prior.meta["height_m"]
    assert 1.6 < h["model_mean"] < 1.8 and 0.05 < h["model_sd"] < 0.15
    assert 1.55 < shape_height(default, prior.mean) < 1.8
    from closecap.fit.energy import shape_gaussian

    assert shape_gaussian(default, PriorConfig()) is prior
    assert shape_gaussian(stick_body_model(), PriorConfig()) is None
    with pytest.raises(CloseCapError):
        shape_gaussian(stick_body_model(), PriorConfig(shape="adult"))


def test_shape_prior_term_protocol(stick):
    term = ShapePrior(_problem(stick, FitConfig()))
    assert term.name == "shape_prior" and term.weight(Stage(1.0, 7.0)) == 7.0
