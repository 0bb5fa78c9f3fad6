"""Trust-region least squares on normal equations (NumPy, dense).

The problems are small (tens to a few hundred unknowns) and their residuals
are block structured, so each term hands over ``J^T J`` and ``J^T r`` instead
of the stacked Jacobian. Both methods solve their linear systems with a
Cholesky factorisation.

``evaluate(x) -> (cost, H, g)`` with ``cost = 0.5 * |r|^2``, ``H = J^T J``,
``g = J^T r``. A step ``d`` predicts the reduction
``-(g . d + 0.5 d^T H d)``; the ratio of actual to predicted reduction drives
the trust region (dogleg radius) or the damping (Levenberg-Marquardt, with
Nielsen's update).

Optionally (``cost`` and ``final_rtol``) an accepted step that lowers the cost by less
than ``final_rtol`` of it ends the solve: the next Gauss-Newton step would then gain
little (they shrink fast near a minimum). A step predicted to be such a last one is
first evaluated with ``cost(x) -> float`` alone, so the Jacobian at the point the solve
ends on, which nothing would use, is not built.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs, dtrtrs

log = logging.getLogger(__name__)

Evaluate = Callable[[np.ndarray], tuple[float, np.ndarray, np.ndarray]]
Cost = Callable[[np.ndarray], float]


@dataclass(frozen=True)
class SolveResult:
    x: np.ndarray
    cost: float
    iterations: int  # accepted + rejected steps
    evaluations: int
    converged: bool


# Above this size a dense factorisation goes to multi-threaded LAPACK, which is slow
# when the CPU is shared (docs/fitting.md); larger systems are factorised block by block
# (blocks of at most ~100 unknowns: one person-frame, or one shape vector).
DENSE_MAX = 100


def _chol_solve(h: np.ndarray, b: np.ndarray, blocks=None) -> np.ndarray:
    """Solve h x = b for symmetric positive (semi-)definite h.

    blocks: optional partition of the unknowns into contiguous index ranges (list of
    index arrays, in order); systems larger than ``DENSE_MAX`` are then solved by a
    blocked Cholesky factorisation that skips zero blocks (frames sharing one shape
    give an arrowhead matrix: no fill-in between frames).
    """
    if blocks is not None and len(h) > DENSE_MAX and len(blocks) > 1:
        x = _block_cholesky_solve(h, b, blocks)
        if x is not None:
            return x
        return _block_pcg(h, b, blocks)
    return _dense_solve(h, b)


def _chol(a: np.ndarray, overwrite: bool = False) -> np.ndarray | None:
    """Lower Cholesky factor of a symmetric positive definite matrix, or None.

    LAPACK directly (the scipy.linalg wrappers cost more than the factorisation at
    the fitter's block size, ~80 unknowns); ``a.T`` is the same symmetric matrix in
    Fortran order. overwrite: a (C-contiguous) is scratch and may hold the factor.
    """
    c, info = dpotrf(a.T, lower=1, clean=1, overwrite_a=int(overwrite))
    return c if info == 0 else None


def _block_cholesky_solve(h: np.ndarray, b: np.ndarray, blocks) -> np.ndarray | None:
    """Blocked Cholesky ``h = L L^T`` over contiguous blocks; None if not positive."""
    sl = [slice(int(ix[0]), int(ix[-1]) + 1) for ix in blocks]
    n = len(sl)
    L: dict[tuple[int, int], np.ndarray] = {}
    scale = max(float(np.max(np.abs(np.diag(h)))), 1e-12)
    if not any(h[sl[i], sl[j]].any() for i in range(n) for j in range(i)):
        # block diagonal (people without a shared shape or contact): each block alone
        x = np.empty_like(b)
        for s in sl:
            a = h[s, s].copy()
            a.flat[:: len(a) + 1] += scale * 1e-12
            c = _chol(a, overwrite=True)
            if c is None:
                return None
            x[s] = dpotrs(c, b[s], lower=1)[0]
        return x
    for j in range(n):
        a = h[sl[j], sl[j]].copy()
        for k in range(j):
            if (j, k) in L:
                a -= L[j, k] @ L[j, k].T
        a.flat[:: len(a) + 1] += scale * 1e-12
        c = _chol(a)
        if c is None:
            return None
        L[j, j] = c
        for i in range(j + 1, n):
            blk = h[sl[i], sl[j]]
            nz = bool(blk.any())
            c = blk.copy() if nz else None
            for k in range(j):
                if (i, k) in L and (j, k) in L:
                    lk = L[i, k] @ L[j, k].T
                    c = -lk if c is None else c - lk
                    nz = True
            if c is not None:  # (nz)
                L[i, j] = dtrtrs(L[j, j], c.T, lower=1)[0].T
    # forward: L y = b ; backward: L^T x = y
    y = np.empty_like(b)
    for i in range(n):
        r = b[sl[i]].copy()
        for k in range(i):
            if (i, k) in L:
                r -= L[i, k] @ y[sl[k]]
        y[sl[i]] = dtrtrs(L[i, i], r, lower=1)[0]
    x = np.empty_like(b)
    for i in reversed(range(n)):
        r = y[sl[i]].copy()
        for k in range(i + 1, n):
            if (k, i) in L:
                r -= L[k, i].T @ x[sl[k]]
        x[sl[i]] = dtrtrs(L[i, i], r, lower=1, trans=1)[0]
    return x


def _jittered_chol(h: np.ndarray) -> np.ndarray | None:
    """Lower Cholesky factor of h, adding a growing multiple of I (from 1e-10 of the
    largest diagonal entry, x100 per try, 8 tries) until it is positive; None if never."""
    jitter = 0.0
    scale = max(float(np.max(np.abs(np.diag(h)))), 1e-12)
    for _ in range(8):
        c = _chol(h if jitter == 0.0 else h + jitter * np.eye(len(h)))
        if c is not None:
            return c
        jitter = scale * 1e-10 if jitter == 0.0 else jitter * 100.0
    return None


def _dense_solve(h: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = _jittered_chol(h)
    if c is not None:
        return dpotrs(c, b, lower=1)[0]
    return np.linalg.lstsq(h, b, rcond=None)[0]


def _block_pcg(
    h: np.ndarray, b: np.ndarray, blocks, rtol: float = 1e-10, max_iter: int | None = None
) -> np.ndarray:
    inv = [(idx, _jittered_chol(h[np.ix_(idx, idx)])) for idx in blocks]

    def precond(r):
        z = np.empty_like(r)
        for idx, f in inv:
            z[idx] = r[idx] if f is None else dpotrs(f, r[idx], lower=1)[0]
        return z

    x = np.zeros_like(b)
    r = b.copy()
    z = precond(r)
    p = z.copy()
    rz = float(r @ z)
    bnorm = max(float(np.linalg.norm(b)), 1e-300)
    for _ in range(max_iter or 4 * len(blocks) + 60):
        hp = h @ p
        php = float(p @ hp)
        if php <= 0:
            break
        alpha = rz / php
        x += alpha * p
        r -= alpha * hp
        if float(np.linalg.norm(r)) < rtol * bnorm:
            break
        z = precond(r)
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x


def _predicted(h: np.ndarray, g: np.ndarray, d: np.ndarray) -> float:
    return float(-(g @ d + 0.5 * d @ (h @ d)))


def levenberg_marquardt(
    evaluate: Evaluate,
    x0: np.ndarray,
    max_iterations: int = 20,
    step_tol: float = 1e-6,
    cost_rtol: float = 1e-7,
    damping: float = 1e-3,
    state: tuple[float, np.ndarray, np.ndarray] | None = None,
    blocks=None,
    cost: Cost | None = None,
    final_rtol: float | None = None,
) -> SolveResult:
    """Levenberg-Marquardt with Marquardt scaling ``(H + mu diag(H)) d = -g``.

    state: (cost, H, g) already evaluated at x0 (saves one evaluation). cost, final_rtol:
    see the module docstring.
    """
    trial = _Trial(evaluate, cost, final_rtol)
    x = np.array(x0, dtype=float)
    f, h, g = state if state is not None else evaluate(x)
    evals = 0 if state is not None else 1
    mu, nu = damping, 2.0
    it = 0
    converged = False
    while it < max_iterations:
        it += 1
        diag = np.maximum(np.diag(h), 1e-9 * max(1.0, float(np.max(np.diag(h)))))
        d = _chol_solve(h + mu * np.diag(diag), -g, blocks)
        pred = _predicted(h, g, d)
        if pred <= 0 or not np.all(np.isfinite(d)):
            mu *= nu
            nu *= 2.0
            continue
        x_new = x + d
        f_new, h_new, g_new = trial.first(x_new, f, pred)
        evals += 1
        rho = (f - f_new) / pred
        if np.isfinite(f_new) and rho > 0:
            small = float(np.max(np.abs(d))) < step_tol
            flat = f - f_new < cost_rtol * max(f, 1e-12)
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if small or flat or trial.last(f, f_new, rho):
                x, f = x_new, f_new
                converged = True
                break
            if h_new is None:
                f_new, h_new, g_new = evaluate(x_new)
                evals += 1
            x, f, h, g = x_new, f_new, h_new, g_new
        else:
            mu *= nu
            nu *= 2.0
            if mu > 1e12:
                converged = True
                break
    return SolveResult(x, float(f), it, evals, converged)


def powell_dogleg(
    evaluate: Evaluate,
    x0: np.ndarray,
    max_iterations: int = 20,
    step_tol: float = 1e-6,
    cost_rtol: float = 1e-7,
    radius: float = 0.5,
    state: tuple[float, np.ndarray, np.ndarray] | None = None,
    blocks=None,
    cost: Cost | None = None,
    final_rtol: float | None = None,
) -> SolveResult:
    """Powell's dogleg trust-region method (Nocedal & Wright, Alg. 4.1 + section 4.1).

    radius: initial trust-region radius in the units of x (radians / metres). cost,
    final_rtol: see the module docstring.
    """
    trial = _Trial(evaluate, cost, final_rtol)
    x = np.array(x0, dtype=float)
    f, h, g = state if state is not None else evaluate(x)
    evals = 0 if state is not None else 1
    delta = radius
    it = 0
    converged = False
    gn = None
    while it < max_iterations:
        it += 1
        if gn is None:
            gn = _chol_solve(h, -g, blocks)
        gn_norm = float(np.sqrt(gn @ gn))
        pred = None
        if gn_norm <= delta:
            d = gn
            # the full Gauss-Newton step is the model's best: when even it predicts less
            # than the relative-decrease tolerance, another evaluation cannot pass the test
            pred = _predicted(h, g, d)
            if pred < cost_rtol * max(f, 1e-12):
                converged = True
                break
        else:
            ghg = float(g @ (h @ g))
            gg = float(g @ g)
            sd = -(gg / ghg) * g if ghg > 0 else -g * (delta / max(np.sqrt(gg), 1e-300))
            sd_norm = float(np.linalg.norm(sd))
            if sd_norm >= delta:
                d = sd * (delta / sd_norm)
            else:
                # point on the segment sd -> gn at distance delta
                diff = gn - sd
                a = float(diff @ diff)
                b = 2.0 * float(sd @ diff)
                c = sd_norm**2 - delta**2
                tau = (-b + np.sqrt(max(b * b - 4 * a * c, 0.0))) / (2 * a)
                d = sd + tau * diff
        if pred is None:
            pred = _predicted(h, g, d)
        if pred <= 0 or not np.isfinite(d).all():
            converged = True
            break
        x_new = x + d
        full = d is gn  # a full Gauss-Newton step: only such a step may end the solve
        f_new, h_new, g_new = trial.first(x_new, f, pred, full)
        evals += 1
        rho = (f - f_new) / pred if np.isfinite(f_new) else -1.0
        d_norm = gn_norm if full else float(np.sqrt(d @ d))
        if rho < 0.25:
            delta = 0.25 * d_norm
        elif rho > 0.75 and d_norm >= 0.99 * delta:
            delta = min(2.0 * delta, 1e3)
        if rho > 1e-4:
            small = float(np.max(np.abs(d))) < step_tol
            flat = f - f_new < cost_rtol * max(f, 1e-12)
            if small or flat or (full and trial.last(f, f_new, rho)):
                x, f = x_new, f_new
                converged = True
                break
            if h_new is None:
                f_new, h_new, g_new = evaluate(x_new)
                evals += 1
            x, f, h, g = x_new, f_new, h_new, g_new
            gn = None
        elif delta < step_tol:
            converged = True
            break
    return SolveResult(x, float(f), it, evals, converged)


class _Trial:
    """Evaluation of trial steps: in full, or (when ``cost`` is given and the step is
    predicted to lower the cost by less than ``final_rtol`` of it) for the cost alone."""

    def __init__(self, evaluate: Evaluate, cost: Cost | None, final_rtol: float | None):
        self.evaluate = evaluate
        self.cost = cost if final_rtol is not None else None
        self.rtol = final_rtol

    def first(self, x: np.ndarray, f: float, pred: float, may_end: bool = True):
        """(cost, H, g) at x, H and g None when only the cost was computed (a step that
        may end the solve and is predicted to lower the cost by less than final_rtol)."""
        rtol = self.rtol
        if may_end and self.cost is not None and rtol is not None and pred < rtol * max(f, 1e-12):
            return float(self.cost(x)), None, None
        return self.evaluate(x)

    def last(self, f: float, f_new: float, rho: float) -> bool:
        """Whether an accepted step from cost f to f_new, with actual / predicted decrease
        rho, ends the solve: it lowered the cost by less than final_rtol and the quadratic
        model predicted it well (0.75 < rho < 1.25), so the next step gains even less."""
        return (
            self.rtol is not None
            and f - f_new < self.rtol * max(f, 1e-12)
            and abs(rho - 1.0) < 0.25
        )


def solve(evaluate: Evaluate, x0: np.ndarray, method: str = "lm", **kwargs) -> SolveResult:
    """Dispatch to :func:`levenberg_marquardt` ("lm") or :func:`powell_dogleg` ("dogleg")."""
    if method == "lm":
        return levenberg_marquardt(evaluate, x0, **kwargs)
    if method == "dogleg":
        return powell_dogleg(evaluate, x0, **kwargs)
    raise ValueError(f"unknown method {method!r}")
