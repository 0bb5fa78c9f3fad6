import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from closecap.fit.robust import gm_energy, gm_irls_weight, gm_sqrt_residual


@settings(max_examples=40, deadline=None)
@given(st.floats(-500, 500), st.floats(-500, 500), st.floats(1.0, 200.0))
def test_sqrt_residual_squares_to_the_energy(x, y, sigma):
    e = np.array([x, y])
    r, _ = gm_sqrt_residual(e, sigma)
    assert np.isclose(r @ r, gm_energy(e, sigma), rtol=1e-10, atol=1e-12)
    # paper's rho (Eq. 11) times sigma^2
    sq = x * x + y * y
    assert np.isclose(gm_energy(e, sigma), sigma**2 * sq / (sigma**2 + sq))


def test_jacobian_matches_central_differences():
    rng = np.random.default_rng(0)
    e = rng.normal(0, 80, (20, 2))
    sigma = rng.uniform(5, 100, 20)
    _, J = gm_sqrt_residual(e, sigma)
    h = 1e-5
    for d in range(2):
        dp = e.copy()
        dm = e.copy()
        dp[:, d] += h
        dm[:, d] -= h
        fd = (gm_sqrt_residual(dp, sigma)[0] - gm_sqrt_residual(dm, sigma)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, :, d], fd, atol=1e-7)


def test_small_errors_are_quadratic_and_outliers_bounded():
    sigma = 100.0
    assert np.isclose(gm_energy(np.array([1.0, 0.0]), sigma), 1.0, rtol=1e-3)
    assert gm_energy(np.array([1e5, 0.0]), sigma) < sigma**2
    # the Jacobian never becomes singular, even far out
    _, J = gm_sqrt_residual(np.array([1e4, 3e3]), sigma)
    assert np.linalg.svd(J, compute_uv=False).min() > 0
    assert gm_irls_weight(0.0, sigma) == 1.0
    assert gm_irls_weight(10 * sigma, sigma) < 1e-3
