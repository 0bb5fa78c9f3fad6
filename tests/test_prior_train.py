"""tools/train_pose_prior.py: the NumPy EM and the unseen-rotation floor."""

import numpy as np
from toolmodules import load_tool as _load


def load_tool():
    return _load("train_pose_prior")


def test_em_recovers_a_known_mixture():
    tool = load_tool()
    rng = np.random.default_rng(0)
    means = np.array([[2.0, 0.0, 0.0], [-2.0, 1.0, 0.0]])
    covs = np.array([np.diag([0.1, 0.2, 0.05]), [[0.3, 0.1, 0], [0.1, 0.2, 0], [0, 0, 0.1]]])
    n = np.array([3000, 1000])
    X = np.concatenate(
        [rng.multivariate_normal(m, c, size=k) for m, c, k in zip(means, covs, n, strict=True)]
    )
    w, mu, cov, ll = tool.fit_gmm(X, 2, seed=1, reg=1e-6, inits=1)
    order = np.argsort(-mu[:, 0])
    assert np.allclose(w[order], [0.75, 0.25], atol=0.02)
    assert np.allclose(mu[order], means, atol=0.05)
    assert np.allclose(cov[order], covs, atol=0.03)
    assert np.isfinite(ll)


def test_unseen_dimensions_get_the_floor():
    tool = load_tool()
    rng = np.random.default_rng(1)
    X = rng.normal(size=(500, 4))
    X[:, 2] = 1e-4 * rng.normal(size=500)  # a rotation the data never moves
    w, mu, cov, _ = tool.fit_gmm(X, 2, inits=1)
    mu2, cov2, unseen = tool.floor_unseen(mu, cov, X, unseen_std=0.02, floor=0.3)
    assert list(np.flatnonzero(unseen)) == [2]
    assert np.allclose(cov2[:, 2, 2], 0.09) and np.allclose(cov2[:, 2, [0, 1, 3]], 0)
    assert np.allclose(cov2[:, [0, 1, 3]][:, :, [0, 1, 3]], cov[:, [0, 1, 3]][:, :, [0, 1, 3]])
