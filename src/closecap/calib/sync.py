"""Time offsets between views from the people's 2D motion.

Convention (the one of ``offsets.json``): view ``v`` has offset ``o_v`` in its own frames;
its frame ``k`` shows the instant ``(k - o_v) / fps_v`` seconds after frame 0 of the
reference view, i.e. the reference view's frame ``(k - o_v) * fps_ref / fps_v``. With one
frame rate everywhere: frame ``k`` of view ``v`` shows frame ``k - o_v`` of the reference,
and the reference has ``o = 0``.

For every pair of views ``(i, j)`` the pair offset ``d`` (frame ``a`` of view ``i`` is seen
at frame ``a * fps_j / fps_i + d`` of view ``j``) is searched over whole frames, then to a
tenth of a frame around the best one (keypoints of ``j`` linearly interpolated in time
between the frames of its 2D tracklets) and a parabola through the three best samples:

- ``method="epipolar"`` (a calibration given): the mean truncated symmetric epipolar
  distance (undistorted pixels) between each person of ``i`` and its best partner in ``j``
  over the overlapping frames; people seen in one view only add a constant.
- ``method="speed"`` (no calibration): cross-correlation of the views' keypoint speeds,
  per keypoint type the sum over people of the displacement between consecutive frames
  divided by the person's size (robust-standardised per view and clipped, so bystanders
  standing still, missing detections and identity swaps weigh little).

The pair offsets give the view offsets by weighted least squares (``o_j - o_i fps_j/fps_i
= d``, weight the pair's contrast), pairs that disagree with the others by more than half a
frame dropped while every view stays connected to the reference. A view with no pair whose
cost has a clear minimum raises :class:`SyncError` (too little motion).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from closecap.calib.correspond import MIN_CONF
from closecap.cameras import Camera, undistort_pixels
from closecap.cameras.epipolar import fundamental_matrix
from closecap.errors import CloseCapError

log = logging.getLogger(__name__)

__all__ = ["ViewMotion", "SyncResult", "SyncError", "synchronise", "sample_view", "next_person"]

MIN_KEYPOINTS = 6  # keypoints two detections share to be compared
MIN_CONTRAST = 0.08  # a pair's (median - best) / median cost below this: no clear minimum
FINE_STEP = 0.1  # frames, the sub-frame search step
MIN_MOTION = 0.002  # person sizes per frame (90th percentile): less is standing still
DROP_RESIDUAL = 0.5  # frames: a pair disagreeing more with the solution is dropped
TAU_DIAG = 0.025  # the epipolar distance is truncated at this fraction of the image diagonal
_MAX_SAMPLES = 400  # frames of view i compared per pair offset (strided beyond)


class SyncError(CloseCapError):
    """The views cannot be synchronised (too little motion, too few frames)."""


@dataclass(frozen=True)
class ViewMotion:
    """2D keypoints of one view over its own frames.

    xy: (F, P, K, 2) distorted pixels; conf: (F, P, K) in [0, 1] (0: no keypoint or no
    person; P is the most people of any frame, padded); fps: the view's frame rate.
    """

    name: str
    xy: np.ndarray
    conf: np.ndarray
    fps: float

    @property
    def num_frames(self) -> int:
        return int(self.conf.shape[0])


@dataclass(frozen=True)
class PairOffset:
    """The best pair offset of views (i, j) in frames of j, its cost-curve contrast
    (0: flat, no information) and the number of overlapping frames compared."""

    i: int
    j: int
    offset: float
    contrast: float
    frames: int


@dataclass(frozen=True)
class SyncResult:
    """offsets: per view, in its own frames (the reference has 0); method: "epipolar" or
    "speed"; pairs: the pair offsets used; residual: per view, the largest disagreement
    (frames) of its pairs with the solution."""

    names: tuple[str, ...]
    reference: int
    offsets: np.ndarray
    method: str
    pairs: tuple[PairOffset, ...]
    residual: np.ndarray

    def as_json(self) -> dict:
        """``{"reference": VIEW, "offsets": {VIEW: FRAMES, ...}}`` (offsets rounded to 1e-3)."""
        return {
            "reference": self.names[self.reference],
            "offsets": {
                n: round(float(o), 3) + 0.0 for n, o in zip(self.names, self.offsets, strict=True)
            },
        }


# ---- one view in time --------------------------------------------------------------------------
def next_person(view: ViewMotion) -> np.ndarray:
    """(F, P) index of the same person in the next frame, -1 where none: people of
    consecutive frames paired one-to-one (Hungarian) by the median distance of their shared
    confident keypoints, a pair kept when that is below a fifth of the person's size."""
    xy, conf = view.xy, view.conf
    F, P, _ = conf.shape
    ok = conf > MIN_CONF
    valid = ok.sum(-1) >= MIN_KEYPOINTS
    nxt = np.full((F, P), -1, dtype=np.intp)
    big = 1e9
    for f in range(F - 1):
        a, b = np.flatnonzero(valid[f]), np.flatnonzero(valid[f + 1])
        if not len(a) or not len(b):
            continue
        m = ok[f, a][:, None] & ok[f + 1, b][None]  # (A, B, K)
        d = np.linalg.norm(xy[f, a][:, None] - xy[f + 1, b][None], axis=-1)
        d = np.where(m, d, np.nan)
        with np.errstate(all="ignore"):
            enough = m.sum(-1, keepdims=True) >= MIN_KEYPOINTS
            D = np.nanmedian(np.where(enough, d, np.inf), -1)
        size = np.array([np.ptp(xy[f, p][ok[f, p]], axis=0).max() for p in a])
        D = np.where(np.isfinite(D) & (D < 0.2 * size[:, None]), D, big)
        rows, cols = linear_sum_assignment(D)
        for r, c in zip(rows, cols, strict=True):
            if D[r, c] < big:
                nxt[f, a[r]] = b[c]
    return nxt


SMOOTH_SIGMA = 1.0  # frames: the Gaussian window every view is sampled through
_RADIUS = 3  # frames on each side of the window


def _chains(nxt: np.ndarray, radius: int) -> np.ndarray:
    """(F, P, 2 radius + 1) index of the same person (2D tracklet) in frames
    ``f - radius .. f + radius``, -1 where the tracklet does not reach."""
    F, P = nxt.shape
    prv = np.full((F, P), -1, dtype=np.intp)
    for f in range(F - 1):
        for p in np.flatnonzero(nxt[f] >= 0):
            prv[f + 1, nxt[f, p]] = p
    out = np.full((F, P, 2 * radius + 1), -1, dtype=np.intp)
    out[:, :, radius] = np.arange(P)
    for step, link in ((1, nxt), (-1, prv)):
        cur = np.tile(np.arange(P), (F, 1))
        for r in range(1, radius + 1):
            src = np.arange(F) + (r - 1) * step
            ok = ((src >= 0) & (src < F))[:, None] & (cur >= 0)
            nxt_cur = np.full((F, P), -1, dtype=np.intp)
            f, p = np.nonzero(ok)
            nxt_cur[f, p] = link[src[f], cur[f, p]]
            cur = nxt_cur
            out[:, :, radius + r * step] = cur
    return out


def sample_view(
    xy: np.ndarray,
    conf: np.ndarray,
    chains: np.ndarray,
    t: np.ndarray,
    sigma: float = SMOOTH_SIGMA,
) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints at fractional frames ``t`` (M,): xy (M, P, K, 2), conf (M, P, K).

    The people of the nearest frame, each keypoint the Gaussian-weighted mean (``sigma``
    frames) of its confident positions along the person's 2D tracklet (``chains`` from
    :func:`_chains`); conf is that of the nearest frame where any weight is found, else 0.
    Whole and fractional ``t`` are smoothed alike, so the comparison of two views does
    not favour half-frame offsets (a plain interpolation averages away half the noise
    there). ``t`` outside ``[0, F - 1]`` gives confidence 0.
    """
    F = conf.shape[0]
    R = (chains.shape[2] - 1) // 2
    t = np.asarray(t, dtype=float)
    inside = (t >= -0.5) & (t <= F - 0.5)
    k0 = np.clip(np.floor(t + 0.5).astype(np.intp), 0, F - 1)  # no ties: rint alternates
    idx = chains[k0]  # (M, P, W)
    frames = k0[:, None] + np.arange(-R, R + 1)  # (M, W)
    fr = np.clip(frames, 0, F - 1)
    ok_idx = (idx >= 0) & ((frames >= 0) & (frames < F))[:, None, :]
    ii = np.where(ok_idx, idx, 0)
    X = xy[fr[:, None, :], ii]  # (M, P, W, K, 2)
    C = conf[fr[:, None, :], ii]  # (M, P, W, K)
    tau = (frames - t[:, None])[:, None, :, None]  # (M, 1, W, 1) frames from t
    w = np.exp(-0.5 * (tau / sigma) ** 2) * (ok_idx[..., None] & (C > MIN_CONF))
    # local linear fit in time at t (unbiased for steady motion, whichever frames are there)
    s0, s1, s2 = w.sum(2), (w * tau).sum(2), (w * tau * tau).sum(2)  # (M, P, K)
    wx, wtx = (w[..., None] * X).sum(2), (w[..., None] * tau[..., None] * X).sum(2)
    det = s0 * s2 - s1 * s1
    lin = det > 1e-6 * np.maximum(s0 * s0, 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        fit = (s2[..., None] * wx - s1[..., None] * wtx) / det[..., None]
        mean = wx / s0[..., None]
    out = np.where(lin[..., None], fit, mean)
    out = np.nan_to_num(out)
    sw = s0
    c0 = conf[k0]
    c = np.where((sw > 0) & inside[:, None, None], c0, 0.0)
    return out, c


def _motion(xy: np.ndarray, conf: np.ndarray) -> float:
    """The 90th percentile over frames of the median keypoint displacement between
    consecutive frames, in person sizes (same person slot; 0 without any)."""
    ok = (conf[1:] > MIN_CONF) & (conf[:-1] > MIN_CONF)
    d = np.linalg.norm(xy[1:] - xy[:-1], axis=-1)
    size = np.ptp(np.where(conf[..., None] > MIN_CONF, xy, np.nan), axis=2)
    size = np.nan_to_num(size, nan=0.0).max(-1)[:-1]  # (F - 1, P)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: no shared keypoint
        step = np.nanmedian(np.where(ok, d, np.nan), -1) / np.maximum(size, 1.0)
    step = step[np.isfinite(step) & (ok.sum(-1) >= MIN_KEYPOINTS)]
    return float(np.percentile(step, 90)) if step.size else 0.0


def _speeds(view: ViewMotion, nxt: np.ndarray) -> np.ndarray:
    """(F, K) robust-standardised keypoint speeds (person sizes per second), NaN where no
    person continues; row ``k`` is the motion between frames ``k`` and ``k + 1``."""
    xy, conf = view.xy, view.conf
    F, P, K = conf.shape
    S = np.zeros((F, K))
    n = np.zeros((F, K))
    ok = conf > MIN_CONF
    for f in range(F - 1):
        for p in np.flatnonzero(nxt[f] >= 0):
            q = nxt[f, p]
            m = ok[f, p] & ok[f + 1, q]
            if m.sum() < MIN_KEYPOINTS:
                continue
            size = float(np.ptp(xy[f, p][ok[f, p]], axis=0).max())
            if size <= 1.0:
                continue
            d = np.linalg.norm(xy[f + 1, q] - xy[f, p], axis=-1) / size
            S[f, m] += np.minimum(d[m], 0.25) * view.fps  # a jump (identity swap) is capped
            n[f, m] += 1
    rows = n.sum(-1) > 0
    S[~rows] = np.nan
    if not rows.any():
        return S
    med = np.nanmedian(S, axis=0)
    mad = np.nanmedian(np.abs(S - med), axis=0)
    z = (S - med) / np.maximum(1.4826 * np.nan_to_num(mad), 1e-6)
    return np.clip(z, -4.0, 4.0)


def _sample_rows(S: np.ndarray, t: np.ndarray, sigma: float = SMOOTH_SIGMA) -> np.ndarray:
    """Rows of S (F, C) at fractional indices t (M,): the Gaussian-weighted mean (``sigma``
    rows) of the finite values around them (as :func:`sample_view`); NaN outside or where
    none is finite."""
    F = S.shape[0]
    t = np.asarray(t, dtype=float)
    k0 = np.clip(np.floor(t + 0.5).astype(np.intp), 0, F - 1)  # no ties: rint alternates
    frames = k0[:, None] + np.arange(-_RADIUS, _RADIUS + 1)
    fr = np.clip(frames, 0, F - 1)
    X = S[fr]  # (M, W, C)
    g = np.exp(-0.5 * ((frames - t[:, None]) / sigma) ** 2) * ((frames >= 0) & (frames < F))
    w = g[..., None] * np.isfinite(X)
    sw = w.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (w * np.nan_to_num(X)).sum(1) / sw
    out[sw <= 0] = np.nan
    out[(t < -0.5) | (t > F - 0.5)] = np.nan
    return out


# ---- pair costs --------------------------------------------------------------------------------
def _epipolar_cost(Fm, xa, ca, xb, cb, tau) -> tuple[float, int]:
    """Mean over the people of view i (M frames, enough keypoints) of the truncated
    symmetric epipolar distance (pixels) to their best partner in view j."""
    ok_a = ca > MIN_CONF
    ok_b = cb > MIN_CONF
    people = ok_a.sum(-1) >= MIN_KEYPOINTS  # (M, Pa)
    if not people.any():
        return np.inf, 0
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
    pair = np.where(cnt >= MIN_KEYPOINTS, mean, tau)  # (M, Pa, Pb)
    best = pair.min(-1) if pair.shape[-1] else np.full(people.shape, tau)
    return float(best[people].mean()), int(people.any(-1).sum())


def _speed_cost(Sa, Sb) -> tuple[float, int]:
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
def _parabola_min(x: np.ndarray, y: np.ndarray) -> float:
    """The abscissa of the minimum of the parabola through the best sample and its neighbours."""
    k = int(np.argmin(y))
    if k == 0 or k == len(y) - 1 or not np.isfinite(y[k - 1 : k + 2]).all():
        return float(x[k])
    y0, y1, y2 = y[k - 1], y[k], y[k + 1]
    den = y0 - 2 * y1 + y2
    if den <= 0:
        return float(x[k])
    h = x[k + 1] - x[k]
    return float(x[k] + 0.5 * h * (y0 - y2) / den)


class _Pair:
    """The cost of a pair offset ``d`` of views (i, j) (frames of j), for one method."""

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
            self.sa = _sample_rows(self.di["speed"], self.a.astype(float))

    def cost(self, d: float, smooth: bool = True) -> tuple[float, int]:
        """The pair's cost at pair offset ``d``; ``smooth`` False: both views' nearest
        frames as they are (the whole-frame search, cheaper)."""
        b = self.a * self.rho + d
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
                xb, cb = self.dj["xy"][k], self.dj["conf"][k]
                xa, ca = self.di["xy"][self.a[keep]], self.di["conf"][self.a[keep]]
            return _epipolar_cost(self.Fm, xa, ca, xb, cb, self.tau)
        return _speed_cost(self.sa[keep], _sample_rows(self.dj["speed"], b))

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

    def refine(self, d: float) -> float:
        """The sub-frame pair offset within one frame of ``d``."""
        fine = d + np.arange(-1.0, 1.0 + 1e-9, FINE_STEP)
        fc = np.array([self.cost(x)[0] for x in fine])
        if not np.isfinite(fc).any():
            return d
        return _parabola_min(fine, np.where(np.isfinite(fc), fc, np.inf))


@dataclass
class _Curve:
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


def _joint_integer(V, ref, curves: list[_Curve], rhos, start: np.ndarray) -> np.ndarray:
    """Whole-frame offsets minimising the sum of the pairs' normalised costs, by
    coordinate descent from ``start`` (each view within 5 frames of its current value)."""
    o = np.round(start)
    for _ in range(10):
        changed = False
        for v in range(V):
            if v == ref:
                continue
            mine = [c for c in curves if v in (c.i, c.j)]

            def total(x, v=v, mine=mine):
                oo = o.copy()
                oo[v] = x
                vals = [c.at(oo[c.j] - rhos[c.i, c.j] * oo[c.i]) for c in mine]
                return sum(min(val, 1.0) for val in vals)

            cands = o[v] + np.arange(-5, 6)
            tot = [total(x) for x in cands]
            best = float(cands[int(np.argmin(tot))])
            if best != o[v] and min(tot) < total(o[v]) - 1e-12:
                o[v] = best
                changed = True
        if not changed:
            break
    return o


def _solve(V: int, ref: int, pairs: list[PairOffset], rhos: np.ndarray) -> np.ndarray:
    """View offsets from pair offsets (o_j - rho_ij o_i = d, o_ref = 0): least squares
    weighted by the pairs' contrast."""
    free = [v for v in range(V) if v != ref]
    col = {v: c for c, v in enumerate(free)}
    A = np.zeros((len(pairs), len(free)))
    y = np.zeros(len(pairs))
    for r, p in enumerate(pairs):
        w = np.sqrt(max(p.contrast, 1e-6))
        if p.j != ref:
            A[r, col[p.j]] += w
        if p.i != ref:
            A[r, col[p.i]] -= w * rhos[p.i, p.j]
        y[r] = w * p.offset
    sol = np.zeros(len(free))
    if free:
        sol = np.linalg.lstsq(A, y, rcond=None)[0]
    out = np.zeros(V)
    for v, c in col.items():
        out[v] = sol[c]
    return out


def _connected(V: int, ref: int, pairs: Sequence[PairOffset]) -> set[int]:
    seen, todo = {ref}, [ref]
    while todo:
        v = todo.pop()
        for p in pairs:
            for a, b in ((p.i, p.j), (p.j, p.i)):
                if a == v and b not in seen:
                    seen.add(b)
                    todo.append(b)
    return seen


def synchronise(
    views: Sequence[ViewMotion],
    cams: Sequence[Camera] | None = None,
    reference: int = 0,
    max_offset: float | None = None,
    subframe: bool = True,
    min_overlap: int | None = None,
) -> SyncResult:
    """Per-view time offsets (frames of each view; see the module docstring).

    views: the keypoints of each view over its own frames. cams: the camera of each view
    (same order) for the epipolar method; None: keypoint speeds. reference: index of the
    view with offset 0. max_offset: largest |offset| searched, in frames of the reference
    (default: anything leaving ``min_overlap`` common frames). subframe: refine to a
    fraction of a frame (else whole frames). min_overlap: frames two views must share at
    an offset (default a third of the shorter view, at least 10).

    Raises SyncError when a view has too few frames or too little motion.
    """
    V = len(views)
    if V < 2:
        raise SyncError("synchronising needs at least two views", fix="give two or more views")
    if not 0 <= reference < V:
        raise ValueError(f"reference {reference} out of range for {V} views")
    for v in views:
        if v.num_frames < 12:
            raise SyncError(
                f"view {v.name} has {v.num_frames} frames; synchronising needs at least 12",
                fix="give longer videos or keypoint sequences",
            )
    method = "epipolar" if cams is not None else "speed"
    K = min(min(v.conf.shape[2] for v in views), 17)
    data = []
    for v, view in enumerate(views):
        conf = np.clip(np.nan_to_num(view.conf[:, :, :K]), 0, 1)
        xy = np.nan_to_num(view.xy[:, :, :K])
        if cams is not None:
            xy = undistort_pixels(cams[v], xy.reshape(-1, 2)).reshape(xy.shape)
        vm = ViewMotion(view.name, xy, conf, view.fps)
        nxt = next_person(vm)
        entry = {"xy": xy, "conf": conf, "chains": _chains(nxt, _RADIUS)}
        if method == "speed":
            entry["speed"] = _speeds(vm, nxt)
        data.append(entry)
    still = [
        views[v].name for v in range(V) if _motion(data[v]["xy"], data[v]["conf"]) < MIN_MOTION
    ]
    if still:
        raise SyncError(
            f"too little motion to synchronise view(s) {', '.join(still)}: the people hardly move",
            fix="film the people moving (walking, waving) in view of several cameras, "
            "or give more frames",
        )
    rhos = np.array([[views[j].fps / views[i].fps for j in range(V)] for i in range(V)])
    tau = 0.0
    if cams is not None:
        tau = TAU_DIAG * float(np.mean([np.hypot(c.width, c.height) for c in cams]))
    curves: list[_Curve] = []
    work: dict[tuple[int, int], _Pair] = {}
    for i in range(V):
        for j in range(i + 1, V):
            Fm = fundamental_matrix(cams[i], cams[j]) if cams is not None else None
            Fi, Fj = views[i].num_frames, views[j].num_frames
            ov = min_overlap or max(10, min(Fi, Fj) // 3)
            pr = _Pair(views, data, i, j, method, Fm, tau, ov)
            lo, hi = -(Fi - 1) * pr.rho + ov - 1, Fj - ov
            if max_offset is not None:
                lim = 2 * max_offset * views[j].fps / views[reference].fps
                lo, hi = max(lo, -lim), min(hi, lim)
            found = pr.curve(lo, hi)
            if found is None:
                continue
            grid, cost = found
            k = int(np.argmin(cost))
            c = _Curve(i, j, grid, cost, pr.cost(grid[k], smooth=False)[1])
            log.debug(
                "sync %s-%s: best %+d frames (contrast %.2f, %d frames)",
                views[i].name,
                views[j].name,
                int(grid[k]),
                c.contrast,
                c.frames,
            )
            curves.append(c)
            work[i, j] = pr
    curves = [c for c in curves if c.contrast >= MIN_CONTRAST]
    best = [
        PairOffset(c.i, c.j, float(c.grid[np.argmin(c.cost)]), c.contrast, c.frames) for c in curves
    ]
    reach = _connected(V, reference, best)
    lost = [views[v].name for v in range(V) if v not in reach]
    if lost:
        raise SyncError(
            f"too little motion to synchronise view(s) {', '.join(lost)}: the "
            f"{'epipolar error' if method == 'epipolar' else 'keypoint speeds'} over time "
            "offsets show no clear best offset",
            fix="film the people moving (walking, waving) in view of several cameras, "
            "or give more frames",
        )
    # the pairs' best offsets, those disagreeing with the others by more than half a frame
    # dropped (while every view stays connected), then all pair curves together
    used = list(best)
    offsets = _solve(V, reference, used, rhos)
    while True:
        res = np.array([p.offset - (offsets[p.j] - rhos[p.i, p.j] * offsets[p.i]) for p in used])
        dropped = False
        for k in np.argsort(-np.abs(res)):
            if abs(res[k]) <= DROP_RESIDUAL:
                break
            trial = [p for n, p in enumerate(used) if n != k]
            if len(_connected(V, reference, trial)) == V:
                used, dropped = trial, True
                break
        if not dropped:
            break
        offsets = _solve(V, reference, used, rhos)
    whole = _joint_integer(V, reference, curves, rhos, offsets)
    used = [
        PairOffset(c.i, c.j, whole[c.j] - rhos[c.i, c.j] * whole[c.i], c.contrast, c.frames)
        for c in curves
    ]
    offsets = whole
    if subframe:
        used = [
            PairOffset(p.i, p.j, work[p.i, p.j].refine(p.offset), p.contrast, p.frames)
            for p in used
        ]
        offsets = _solve(V, reference, used, rhos)
    residual = np.zeros(V)
    for p in used:
        r = abs(p.offset - (offsets[p.j] - rhos[p.i, p.j] * offsets[p.i]))
        residual[p.i] = max(residual[p.i], r)
        residual[p.j] = max(residual[p.j], r)
    offsets[reference] = 0.0
    return SyncResult(
        tuple(v.name for v in views), reference, offsets, method, tuple(used), residual
    )
