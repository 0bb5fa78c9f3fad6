"""The adult shape prior of the default body model (a Gaussian over its betas).

``assets/shape_prior_adult.npz`` (written by ``tools/build_shape_prior.py`` from anny's
phenotype distribution of adults, 18-65 years) holds the mean (nb,) and covariance
(nb, nb) of the default model's betas over adults. The default model's betas are
unit-variance over a population that includes children and the elderly; adults occupy
a narrower, shifted part of it (e.g. a short adult is not a child's shape).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ASSET = Path(__file__).resolve().parent / "assets" / "shape_prior_adult.npz"


@dataclass(frozen=True)
class GaussianShapePrior:
    """``N(mean, cov)`` over betas: ``mean`` (nb,), ``root`` (nb, nb) with ``root.T @ root =
    inverse(cov)`` (rows ``root @ (beta - mean)`` have unit variance), ``meta`` provenance."""

    mean: np.ndarray
    root: np.ndarray
    meta: dict

    @property
    def num_betas(self) -> int:
        return len(self.mean)

    @classmethod
    def from_moments(cls, mean, cov, meta: dict | None = None) -> GaussianShapePrior:
        """The prior of a mean (nb,) and covariance (nb, nb) (symmetric positive definite)."""
        cov = np.asarray(cov, float)
        L = np.linalg.cholesky(np.linalg.inv(0.5 * (cov + cov.T)))  # inv(cov) = L L^T
        return cls(np.asarray(mean, float), np.ascontiguousarray(L.T), dict(meta or {}))

    def mahalanobis(self, betas) -> np.ndarray:
        """Mahalanobis distances (...,) of betas (..., nb) (standard deviations)."""
        r = (np.asarray(betas, float) - self.mean) @ self.root.T
        return np.sqrt(np.sum(r * r, axis=-1))


@functools.lru_cache(maxsize=2)
def adult_shape_prior(path: str | None = None) -> GaussianShapePrior | None:
    """The shipped adult prior of the default model (or the one at ``path``); None when
    the file is absent."""
    p = Path(path) if path else ASSET
    if not p.is_file():
        return None
    with np.load(p) as z:
        meta = json.loads(str(z["meta"])) if "meta" in z else {}
        return GaussianShapePrior.from_moments(z["mean"], z["cov"], meta)
