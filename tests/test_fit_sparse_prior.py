"""The pose prior chosen per person-frame by its view count (closecap.fit.sparse_prior)."""

import numpy as np
import pytest
from test_fit_support import ring_cameras, stick_body_model

from closecap.body.prior import GMMPosePrior
from closecap.cameras import Rig
from closecap.fit import FitConfig
from closecap.fit.energy import GaussianPosePrior, Layout, NormalEquations, Point, ResidualPosePrior
from closecap.fit.problem import FitProblem, Unit
from closecap.fit.sparse_prior import ViewSwitchedPosePrior, sparse_pose_prior


def _gmm(rng, D, K=3):
    A = rng.normal(size=(K, D, D))
    cov = 0.05 * (A @ A.transpose(0, 2, 1) / D + np.eye(D))
    return GMMPosePrior.from_covariances(np.full(K, 1.0 / K), rng.normal(0, 0.3, (K, D)), cov)


def _system(term, blocks, weight):
    """cost, H (B, P, P) and g (B, P) of a unit-local term at ``blocks`` (B, D + 6)."""
    B, n = blocks.shape
    lay = Layout(n // 3 - 1, 1, np.zeros((B, 1)), [None] * B, 0)
    ne = NormalEquations(lay)
    at = Point(blocks.reshape(-1), blocks, blocks[:, : n - 6], np.zeros((B, 23, 3)), None)
    cost = term.add(at, weight, ne)
    H = np.zeros((B, n, n)) if ne.Hu is None else ne.Hu.copy()
    g = np.zeros((B, n)) if ne.gu is None else ne.gu.copy()
    if ne.diag is not None:
        H[:, np.arange(n), np.arange(n)] += ne.diag
        g += ne.gdiag
    return cost, H, g


def test_units_seen_by_few_views_take_the_gmm_rows_and_the_others_the_gaussian():
    rng = np.random.default_rng(3)
    D = 9
    gmm = ResidualPosePrior(_gmm(rng, D))
    gauss = GaussianPosePrior(D, 0.5)
    blocks = rng.normal(0, 0.4, (4, D + 6))
    views = np.array([2, 4, 1, 0])  # 0 = unknown: the Gaussian
    scales = np.array([2.8, 1.0, 2.8, 1.0])
    term = ViewSwitchedPosePrior(gauss, gmm, 2).for_units(views, scales)
    cost, H, g = _system(term, blocks, 4.78)
    few = np.array([True, False, True, False])
    c1, H1, g1 = _system(gmm, blocks[few], 4.78)
    c2, H2, g2 = _system(GaussianPosePrior(D, 0.5, scales[~few]), blocks[~few], 4.78)
    assert cost == pytest.approx(c1 + c2)
    np.testing.assert_allclose(H[few], H1)
    np.testing.assert_allclose(g[few], g1)
    np.testing.assert_allclose(H[~few], H2)
    np.testing.assert_allclose(g[~few], g2)
    # J^T r is the gradient of the cost (central differences on one GMM unit's pose)
    e = 1e-6
    for i in (0, 4, 8):
        up, dn = blocks.copy(), blocks.copy()
        up[0, i] += e
        dn[0, i] -= e
        fd = (_system(term, up, 4.78)[0] - _system(term, dn, 4.78)[0]) / (2 * e)
        assert g[0, i] == pytest.approx(fd, rel=1e-5, abs=1e-7)


def test_the_switch_is_on_only_for_the_default_modes_gaussian():
    gauss = GaussianPosePrior(GMMPosePrior.load("default").dim, 0.5)
    term = sparse_pose_prior(FitConfig.for_mode(), gauss)
    assert isinstance(term, ViewSwitchedPosePrior) and term.max_views == 3
    assert sparse_pose_prior(FitConfig.for_mode(sparse_gmm_max_views=0), gauss) is gauss
    assert sparse_pose_prior(FitConfig.for_mode("paper"), gauss) is gauss
    other = GaussianPosePrior(12, 0.5)  # a model the shipped GMM does not fit
    assert sparse_pose_prior(FitConfig.for_mode(), other) is other
    gmm = ResidualPosePrior(GMMPosePrior.load("default"))  # the GMM everywhere already
    assert sparse_pose_prior(FitConfig.for_mode(), gmm) is gmm


def test_a_problem_binds_the_switch_to_its_units_view_counts():
    model = stick_body_model()
    D = (int(model.num_joints) - 1) * 3
    rng = np.random.default_rng(0)
    switch = ViewSwitchedPosePrior(GaussianPosePrior(D, 0.5), ResidualPosePrior(_gmm(rng, D)), 2)
    units = [
        Unit(0, 0, np.zeros((3, 23, 2)), np.ones((3, 23)), np.ones(3), np.zeros(10), num_views=n)
        for n in (3, 2)
    ]
    problem = FitProblem(model, Rig.from_cameras(ring_cameras(3)), switch, units, FitConfig())
    bound = problem.term("pose_prior")
    assert isinstance(bound, ViewSwitchedPosePrior)
    np.testing.assert_array_equal(bound.few, [False, True])
    np.testing.assert_allclose(bound.scales, [FitConfig().sparse.pose_prior_scale] * 2)
