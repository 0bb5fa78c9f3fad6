"""Cost of a time offset between two views (:mod:`closecap.calib.sync`): the epipolar
distance of their people (a calibration given) or the correlation of their keypoint speeds,
over whole frames (the coarse curve) and sub-frame offsets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from closecap.calib.correspond import MIN_CONF
from closecap.calib.sync_signal import MIN_KEYPOINTS, sample_rows, sample_view

__all__ = [
    "PairCost",
    "Curve",
    "LocalMin",
    "epipolar_cost",
    "epipolar_pairs",
    "speed_cost",
    "quadratic_min",
    "FINE_STEP",
]

FINE_STEP = 0.1  # frames, the sub-frame search step
LOCAL_HALF = 2.0  # frames on each side of the sub-frame search
FIT_HALF = 1.0  # frames on each side of the best sample the quadratic is fitted to
_MAX_SAMPLES = 400  # frames of view i compared per pair offset (strided beyond)


def epipolar_pairs(Fm, xa, ca, xb, cb, tau) -> tuple[np.ndarray, np.ndarray]:
    """(M, Pa, Pb) confidence-weighted mean truncated symmetric epipolar distance (pixels)
    between every person of view i and every person of view j at M instants, and the
    number of confident keypoints each two share (``tau`` where fewer than
    :data:`MIN_KEYPOINTS`).

    Fm: (3, 3) fundamental matrix (x_j^T Fm x_i = 0) on undistorted pixels; xa (M, Pa, K, 2),
    ca (M, Pa, K): view i; xb, cb: view j at the same instants; tau: truncation (pixels).
    """
    ok_a = ca > MIN_CONF
    ok_b = cb > MIN_CONF
    ha = np.concatenate([xa, np.ones(xa.shape[:-1] + (1,))], -1)  # (M, Pa, K, 3)
    hb = np.concatenate([xb, np.ones(xb.shape[:-1] + (1,))], -1)  # (M, Pb, K, 3)
    la = ha @ Fm.T  # lines in j
    lb = hb @ Fm  # lines in i
    na = np.maximum(np.linalg.norm(la[..., :2], axis=-1), 1e-12)  # (M, Pa, K)
    nb = np.maximum(np.linalg.norm(lb[..., :2], axis=-1), 1e-12)  # (M, Pb, K)
    num = np.abs(np.einsum("mpkc,mqkc->mpqk", ha, lb))  # = |x_b^T F x_a|
    d = 0.5 * num * (1.0 / na[:, :, None] + 1.0 / nb[:, None])
    m = ok_a[:, :, None] & ok_b[:, None]
    cnt = m.sum(-1)
    wgt = np.where(m, ca[:, :, None] * cb[:, None], 0.0)  # confidence weights
    mean = (wgt * np.minimum(d, tau)).sum(-1) / np.maximum(wgt.sum(-1), 1e-12)
    return np.where(cnt >= MIN_KEYPOINTS, mean, tau), cnt


def epipolar_cost(Fm, xa, ca, xb, cb, tau) -> tuple[float, int]:
    """Mean over the people of view i (M frames, enough keypoints) of the truncated
    symmetric epipolar distance (pixels) to their best partner in view j, and the number
    of those person-frames.

    Fm: (3, 3) fundamental matrix (x_j^T Fm x_i = 0) on undistorted pixels; xa (M, Pa, K, 2),
    ca (M, Pa, K): view i; xb, cb: view j at the same instants; tau: truncation (pixels).
    """
    people = (ca > MIN_CONF).sum(-1) >= MIN_KEYPOINTS  # (M, Pa)
    # only instants where view j shows someone: frames without detections in j (the ends
    # of its video, missed frames) must not enter and leave the mean as the offset moves
    people &= ((cb > MIN_CONF).sum(-1) >= MIN_KEYPOINTS).any(-1)[:, None]
    if not people.any():
        return np.inf, 0
    pair, _ = epipolar_pairs(Fm, xa, ca, xb, cb, tau)  # (M, Pa, Pb)
    best = pair.min(-1) if pair.shape[-1] else np.full(people.shape, tau)
    return float(best[people].mean()), int(people.sum())


def speed_cost(Sa, Sb) -> tuple[float, int]:
    """1 - correlation of two (M, K) speed signals over the rows both have."""
    ok = np.isfinite(Sa) & np.isfinite(Sb)
    rows = int(ok.any(-1).sum())
    if ok.sum() < 20:
        return np.inf, rows
    a = np.where(ok, Sa, 0.0)
    b = np.where(ok, Sb, 0.0)
    cnt = np.maximum(ok.sum(0), 1)
    a = np.where(ok, a - a.sum(0) / cnt, 0.0)
    b = np.where(ok, b - b.sum(0) / cnt, 0.0)
    den = np.sqrt((a * a).sum() * (b * b).sum())
    if den <= 0:
        return np.inf, rows
    return float(1.0 - (a * b).sum() / den), rows


# ---- the search --------------------------------------------------------------------------------
@dataclass(frozen=True)
class LocalMin:
    """A pair's sub-frame minimum: offset (frames of j), curvature ``a`` of the quadratic
    ``c + a (d - offset)^2`` fitted around it (cost units per frame^2), ``c`` its least
    cost, and ``n`` the person-frames (epipolar) or rows (speed) compared."""

    offset: float
    a: float
    c: float
    n: int


def quadratic_min(x: np.ndarray, y: np.ndarray, half: float) -> tuple[float, float, float]:
    """(abscissa, curvature, value) of the minimum of the least-squares quadratic through the
    finite samples within ``half`` of the best one; curvature <= 0 when there is none."""
    fin = np.isfinite(y)
    if fin.sum() < 3:
        return float(x[np.argmin(np.where(fin, y, np.inf))]), 0.0, float(np.nanmin(y))
    k = int(np.argmin(np.where(fin, y, np.inf)))
    near = fin & (np.abs(x - x[k]) <= half + 1e-9)
    if near.sum() < 3:
        return float(x[k]), 0.0, float(y[k])
    u = x[near] - x[k]
    c2, c1, c0 = np.polyfit(u, y[near], 2)
    if c2 <= 0:
        return float(x[k]), 0.0, float(y[k])
    m = float(np.clip(-c1 / (2 * c2), u.min(), u.max()))
    return float(x[k] + m), float(c2), float(c0 + c1 * m + c2 * m * m)


class PairCost:
    """The cost of a pair offset ``d`` of views (i, j) (frames of j), for one method.

    views, data: all views and their prepared keypoints (``xy``, ``conf``, ``chains``,
    ``raw_xy``, ``raw_conf``, ``speed`` as :func:`closecap.calib.sync.synchronise` makes
    them); Fm: the fundamental matrix of (i, j) on undistorted pixels (epipolar method);
    tau: the truncation of the
    epipolar distance (pixels); min_overlap: frames the views must share at an offset.
    """

    def __init__(self, views, data, i, j, method, Fm, tau, min_overlap):
        self.vi, self.vj = views[i], views[j]
        self.di, self.dj = data[i], data[j]
        self.rho = self.vj.fps / self.vi.fps
        self.method, self.Fm, self.tau = method, Fm, tau
        self.min_overlap = min_overlap
        Fi = self.vi.num_frames
        step = max(1, int(np.ceil(Fi / _MAX_SAMPLES)))
        self.a = np.arange(0, Fi, step)
        if method == "epipolar":
            self.xa, self.ca = sample_view(
                self.di["xy"], self.di["conf"], self.di["chains"], self.a
            )
        else:
            self.sa = sample_rows(self.di["speed"], self.a.astype(float))

    def inside(self, lo: float, hi: float) -> np.ndarray:
        """Mask of the compared frames of view i that view j has at every offset in [lo, hi]."""
        b = self.a * self.rho
        return (b + lo >= 0) & (b + hi <= self.vj.num_frames - 1)

    def cost(
        self, d: float, smooth: bool = True, keep: np.ndarray | None = None
    ) -> tuple[float, int]:
        """The pair's cost at pair offset ``d`` and the person-frames (rows) compared.

        smooth False: both views' nearest frames, the detections as they are (``raw_xy``,
        ``raw_conf``: the whole-frame search, cheaper). keep: the frames of view i to compare
        (a mask from :meth:`inside`; default all that view j has at ``d``): a fixed set makes
        costs at nearby offsets comparable.
        """
        b = self.a * self.rho + d
        if keep is None:
            keep = (b >= 0) & (b <= self.vj.num_frames - 1)
        if keep.sum() < self.min_overlap:
            return np.inf, int(keep.sum())
        b = b[keep]
        if self.method == "epipolar":
            if smooth:
                xb, cb = sample_view(self.dj["xy"], self.dj["conf"], self.dj["chains"], b)
                xa, ca = self.xa[keep], self.ca[keep]
            else:
                k = np.floor(b + 0.5).astype(np.intp)
                xb, cb = self.dj["raw_xy"][k], self.dj["raw_conf"][k]
                a = self.a[keep]
                xa, ca = self.di["raw_xy"][a], self.di["raw_conf"][a]
            return epipolar_cost(self.Fm, xa, ca, xb, cb, self.tau)
        return speed_cost(self.sa[keep], sample_rows(self.dj["speed"], b))

    def curve(self, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Whole-frame pair offsets in [lo, hi] and their costs over the median cost
        (inf where the views overlap too little); None when fewer than 3 are finite."""
        grid = np.arange(np.ceil(lo), np.floor(hi) + 1)
        if grid.size < 3:
            return None
        costs = np.array([self.cost(d, smooth=False)[0] for d in grid])
        fin = np.isfinite(costs)
        if fin.sum() < 3:
            return None
        med = float(np.median(costs[fin]))
        return grid, costs / med if med > 0 else np.where(fin, 1.0, np.inf)

    def local(self, d: float, half: float = LOCAL_HALF, tries: int = 3) -> LocalMin | None:
        """The sub-frame minimum near ``d``: costs every :data:`FINE_STEP` within ``half``
        frames of the centre on one fixed set of frames (those view j has over the whole
        window), a quadratic fitted within :data:`FIT_HALF` of the best sample; the window
        re-centred on the best sample while that lies on its edge. None: too little overlap
        or no minimum inside."""
        centre = float(d)
        for _ in range(tries):
            keep = self.inside(centre - half, centre + half)
            if keep.sum() < self.min_overlap:
                return None
            grid = centre + np.arange(-half, half + 1e-9, FINE_STEP)
            out = [self.cost(x, keep=keep) for x in grid]
            fc = np.array([c for c, _ in out])
            if not np.isfinite(fc).any():
                return None
            k = int(np.argmin(np.where(np.isfinite(fc), fc, np.inf)))
            if 0 < k < len(grid) - 1:
                m, a, c = quadratic_min(grid, fc, FIT_HALF)
                if a <= 0:
                    return None
                return LocalMin(m, a, c, out[k][1])
            centre = float(grid[k])
        return None


@dataclass
class Curve:
    """A pair's whole-frame cost curve: offsets ``grid`` (frames of j) and costs over their
    median; frames: the person-frames compared at the best offset."""

    i: int
    j: int
    grid: np.ndarray
    cost: np.ndarray  # over the median
    frames: int

    @property
    def contrast(self) -> float:
        return float(1.0 - np.min(self.cost))

    def at(self, d: float) -> float:
        k = int(round(d - self.grid[0]))
        return float(self.cost[k]) if 0 <= k < len(self.cost) else np.inf
