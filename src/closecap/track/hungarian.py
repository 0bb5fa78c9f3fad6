"""Gated assignment helpers around SciPy's Hungarian solver."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

# stands in for forbidden and gated pairs: the solver never trades a good pair for one
BIG = 1e6


def assign_min_cost(
    cost: np.ndarray, gate: float, unmatched: float | None = None
) -> list[tuple[int, int]]:
    """Minimum-cost one-to-one assignment keeping only pairs with ``cost < gate``.

    cost: (R, C); entries may be +inf (forbidden). Returns (row, col) pairs.
    Forbidden and gated pairs are replaced by a large finite value so that the
    solver never trades a good pair for a forbidden one.
    unmatched: if given, leaving a row unassigned costs this much (a dummy column
    per row), so the solver does not take two mediocre pairs where one good
    pair and one unassigned row cost less (e.g. a false positive near a person
    whose own detection is missing).
    """
    cost = np.asarray(cost, dtype=float)
    if cost.size == 0:
        return []
    big = BIG
    R, C = cost.shape
    ok = np.isfinite(cost) & (cost < gate)
    if unmatched is None:
        c = np.where(ok, cost, big)
    else:  # [cost | dummy], the dummy block big except unmatched on its diagonal
        c = np.full((R, C + R), big)
        np.copyto(c[:, :C], cost, where=ok)
        c.reshape(-1)[C + np.arange(R) * (C + R + 1)] = unmatched
    rows, cols = linear_sum_assignment(c)
    keep = (cols < C) & (c[rows, cols] < big)
    return list(zip(rows[keep].tolist(), cols[keep].tolist(), strict=True))


def assign_max_score(score: np.ndarray, floor: float = -np.inf) -> list[tuple[int, int]]:
    """Maximum-score one-to-one assignment keeping pairs with ``score > floor``."""
    score = np.asarray(score, dtype=float)
    if score.size == 0:
        return []
    rows, cols = linear_sum_assignment(-np.nan_to_num(score, nan=-1e6, neginf=-1e6))
    return [(int(r), int(k)) for r, k in zip(rows, cols, strict=True) if score[r, k] > floor]


def greedy_max_score(score: np.ndarray, floor: float = -np.inf) -> list[tuple[int, int]]:
    """Greedy one-by-one assignment: repeatedly take the best remaining pair.

    This is the paper's Eq. 7 procedure ("we find the most accurate label with
    the highest score ... we repeat"), unlike the optimal Hungarian solution.
    """
    s = np.array(score, dtype=float)
    out: list[tuple[int, int]] = []
    while s.size and np.isfinite(s).any():
        r, k = np.unravel_index(np.nanargmax(np.where(np.isfinite(s), s, -np.inf)), s.shape)
        if not s[r, k] > floor:
            break
        out.append((int(r), int(k)))
        s[r, :] = -np.inf
        s[:, k] = -np.inf
    return out
