import numpy as np
import pytest
from scipy.optimize import least_squares

from closecap.fit.solver import levenberg_marquardt, powell_dogleg, solve


def _problem(seed=0):
    """A small nonlinear least squares: fit y = a exp(b t) + c sin(d t) with outliers-free data."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 3, 40)
    p_true = np.array([1.5, -0.7, 0.4, 2.0])

    def resid(p):
        return p[0] * np.exp(p[1] * t) + p[2] * np.sin(p[3] * t) - y

    def jac(p):
        return np.stack(
            [
                np.exp(p[1] * t),
                p[0] * t * np.exp(p[1] * t),
                np.sin(p[3] * t),
                p[2] * t * np.cos(p[3] * t),
            ],
            axis=1,
        )

    y = p_true[0] * np.exp(p_true[1] * t) + p_true[2] * np.sin(p_true[3] * t)
    y = y + rng.normal(0, 0.01, t.shape)

    def evaluate(p):
        r = resid(p)
        J = jac(p)
        return 0.5 * float(r @ r), J.T @ J, J.T @ r

    return resid, jac, evaluate, np.array([1.0, -0.5, 0.3, 1.8])


@pytest.mark.parametrize("method", ["lm", "dogleg"])
def test_solvers_agree_with_scipy(method):
    resid, jac, evaluate, x0 = _problem()
    ref = least_squares(resid, x0, jac=jac, method="lm", xtol=1e-12, ftol=1e-12)
    res = solve(evaluate, x0, method=method, max_iterations=100, step_tol=1e-10, cost_rtol=1e-14)
    assert res.converged
    np.testing.assert_allclose(res.x, ref.x, atol=1e-6)
    assert abs(res.cost - ref.cost) < 1e-9


def test_rosenbrock_from_far_away():
    def evaluate(p):
        r = np.array([10 * (p[1] - p[0] ** 2), 1 - p[0]])
        J = np.array([[-20 * p[0], 10.0], [-1.0, 0.0]])
        return 0.5 * float(r @ r), J.T @ J, J.T @ r

    for fn in (levenberg_marquardt, powell_dogleg):
        res = fn(
            evaluate, np.array([-1.2, 1.0]), max_iterations=200, step_tol=1e-12, cost_rtol=1e-16
        )
        np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-6)


def test_cost_never_increases():
    resid, jac, evaluate, x0 = _problem(1)
    costs = []

    def spy(p):
        out = evaluate(p)
        costs.append(out[0])
        return out

    res = powell_dogleg(spy, x0 + 0.5, max_iterations=30)
    assert res.cost <= costs[0]
    assert res.cost == pytest.approx(min(costs))


def test_singular_normal_equations_do_not_crash():
    # one unknown is not observed at all: H is singular
    def evaluate(p):
        r = np.array([p[0] - 1.0])
        J = np.array([[1.0, 0.0]])
        return 0.5 * float(r @ r), J.T @ J, J.T @ r

    for method in ("lm", "dogleg"):
        res = solve(evaluate, np.zeros(2), method=method)
        assert np.all(np.isfinite(res.x))
        assert res.x[0] == pytest.approx(1.0, abs=1e-6)


def test_block_solvers_match_dense_solve():
    from closecap.fit.solver import _block_cholesky_solve, _block_pcg, _dense_solve

    rng = np.random.default_rng(3)
    # 6 unit blocks of 40 unknowns sharing a 5-unknown block (arrowhead) + weak coupling
    n_u, s, nb = 40, 6, 5
    n = n_u * s + nb
    J = np.zeros((600, n))
    for u in range(s):
        rows = slice(u * 100, (u + 1) * 100)
        J[rows, u * n_u : (u + 1) * n_u] = rng.normal(size=(100, n_u))
        J[rows, n - nb :] = rng.normal(size=(100, nb))
    J[:5, : 2 * n_u] += rng.normal(size=(5, 2 * n_u))  # collision-like coupling of units 0, 1
    H = J.T @ J
    b = rng.normal(size=n)
    blocks = [np.arange(u * n_u, (u + 1) * n_u) for u in range(s)] + [np.arange(n - nb, n)]
    ref = _dense_solve(H, b)
    np.testing.assert_allclose(_block_pcg(H, b, blocks), ref, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(_block_cholesky_solve(H, b, blocks), ref, rtol=1e-9, atol=1e-11)
    # shared block first (dense fill-in) works too
    perm = np.r_[n - nb : n, 0 : n - nb]
    blocks2 = [np.arange(nb)] + [nb + np.arange(u * n_u, (u + 1) * n_u) for u in range(s)]
    x2 = _block_cholesky_solve(H[np.ix_(perm, perm)], b[perm], blocks2)
    np.testing.assert_allclose(x2, ref[perm], rtol=1e-9, atol=1e-11)
    assert _block_cholesky_solve(-H, b, blocks) is None


@pytest.mark.parametrize("method", ["lm", "dogleg"])
def test_final_rtol_ends_on_a_cost_only_evaluation(method):
    """final_rtol: a small, well-predicted last step is checked with the cost alone (no
    normal equations at the end point), ends the solve there, and the result is still
    the optimum (to the accuracy the rule allows)."""
    resid, jac, evaluate, x0 = _problem(2)
    ref = least_squares(resid, x0, jac=jac, method="lm", xtol=1e-12, ftol=1e-12)
    calls = []

    def full(p):
        calls.append(("full", np.array(p)))
        return evaluate(p)

    def cost(p):
        calls.append(("cost", np.array(p)))
        return evaluate(p)[0]

    base = solve(full, x0, method=method, max_iterations=50, cost_rtol=1e-10)
    n_full = len(calls)
    assert all(kind == "full" for kind, _ in calls)  # no final_rtol: cost never called
    calls.clear()
    res = solve(
        full, x0, method=method, max_iterations=50, cost_rtol=1e-10, cost=cost, final_rtol=1e-2
    )
    kinds = [kind for kind, _ in calls]
    assert kinds[-1] == "cost" and kinds.count("full") < n_full
    np.testing.assert_array_equal(res.x, calls[-1][1])  # it ended where only the cost was seen
    assert res.cost == pytest.approx(evaluate(res.x)[0], rel=1e-12)
    assert res.cost <= min(evaluate(p)[0] for _, p in calls)
    # the last accepted step lowered the cost by < 1 %: within 1 % of the optimum's cost
    assert res.cost <= 1.01 * ref.cost + 1e-12 and base.cost == pytest.approx(ref.cost)
    np.testing.assert_allclose(res.x, ref.x, atol=1e-2)
