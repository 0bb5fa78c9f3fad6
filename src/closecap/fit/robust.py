"""Geman-McClure robust kernel in square-root (Triggs) residual form.

The paper's penalty (Eq. 11) is ``rho(e) = e^2 / (sigma^2 + e^2)`` on the norm
``e = |x|`` of a 2D reprojection error ``x``. We scale it by ``sigma^2`` (as in
SMPLify's code) so that small errors cost ``e^2`` in squared pixels:

    E(x) = sigma^2 * |x|^2 / (sigma^2 + |x|^2)

A least-squares solver wants rows ``r`` with ``|r|^2 = E``. The square-root
residual

    r(x) = sigma * x / sqrt(sigma^2 + |x|^2)

does that exactly, and its exact Jacobian

    dr/dx = sigma / s * (I - x x^T / s^2),    s = sqrt(sigma^2 + |x|^2)

is never singular (its eigenvalues are ``sigma/s`` across ``x`` and
``sigma^3/s^3`` along it), so Gauss-Newton on ``r`` is well posed even for
outliers: their gradient fades like ``1/|x|^2`` instead of following them.
"""

from __future__ import annotations

import numpy as np


def gm_energy(x: np.ndarray, sigma: np.ndarray | float) -> np.ndarray:
    """sigma^2-scaled Geman-McClure energy of vectors ``x (..., 2)`` -> ``(...)``."""
    sq = np.sum(np.square(x), axis=-1)
    s2 = np.square(sigma)
    return s2 * sq / (s2 + sq)


def gm_sqrt_residual(x: np.ndarray, sigma: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Square-root residual and its Jacobian.

    x: (..., D) raw errors (pixels); sigma: scalar or (...) broadcastable to x's batch.
    Returns r (..., D) with |r|^2 = gm_energy(x) and dr/dx (..., D, D).
    """
    x = np.asarray(x, dtype=float)
    sigma = np.asarray(sigma, dtype=float)
    sq = np.sum(np.square(x), axis=-1)
    s2 = np.square(sigma) + sq
    inv_s = 1.0 / np.sqrt(s2)
    scale = sigma * inv_s  # (...)
    r = x * scale[..., None]
    d = x.shape[-1]
    eye = np.eye(d)
    outer = x[..., :, None] * x[..., None, :] / s2[..., None, None]
    jac = scale[..., None, None] * (eye - outer)
    return r, jac


def gm_irls_weight(e: np.ndarray, sigma: np.ndarray | float) -> np.ndarray:
    """IRLS weight ``w(e) = rho'(e) / e`` normalised to 1 at e = 0: (sigma^2/(sigma^2+e^2))^2."""
    s2 = np.square(np.asarray(sigma, dtype=float))
    return np.square(s2 / (s2 + np.square(e)))
