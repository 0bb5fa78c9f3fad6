"""One view's 2D people over time, for the synchronisation (:mod:`closecap.calib.sync`).

Each view's people are linked frame to frame into 2D tracklets (:func:`next_person`,
:func:`chains`) and sampled at fractional frames through a Gaussian window along them
(:func:`sample_view`), the same smoothing at whole and fractional frames; without a
calibration each view becomes a keypoint-speed signal (:func:`speeds`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from closecap.calib.correspond import MIN_CONF

__all__ = [
    "ViewMotion",
    "next_person",
    "chains",
    "sample_view",
    "motion",
    "speeds",
    "sample_rows",
    "MIN_KEYPOINTS",
    "SMOOTH_SIGMA",
    "RADIUS",
]

MIN_KEYPOINTS = 6  # keypoints two detections share to be compared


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
RADIUS = 3  # frames on each side of the window


def chains(nxt: np.ndarray, radius: int) -> np.ndarray:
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
    :func:`chains`); conf is that of the nearest frame where any weight is found, else 0.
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


def motion(xy: np.ndarray, conf: np.ndarray) -> float:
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


def speeds(view: ViewMotion, nxt: np.ndarray) -> np.ndarray:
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


def sample_rows(S: np.ndarray, t: np.ndarray, sigma: float = SMOOTH_SIGMA) -> np.ndarray:
    """Rows of S (F, C) at fractional indices t (M,): the Gaussian-weighted mean (``sigma``
    rows) of the finite values around them (as :func:`sample_view`); NaN outside or where
    none is finite."""
    F = S.shape[0]
    t = np.asarray(t, dtype=float)
    k0 = np.clip(np.floor(t + 0.5).astype(np.intp), 0, F - 1)  # no ties: rint alternates
    frames = k0[:, None] + np.arange(-RADIUS, RADIUS + 1)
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
