"""One view's 2D people over time, for the synchronisation (:mod:`closecap.calib.sync`).

Each view's people are linked frame to frame into 2D tracklets (:func:`link_people`,
:func:`tracks`, :func:`chains`), the detector's short left-right swaps undone
(:func:`unmirror`) and single missed detections filled in (:func:`fill_gaps`) along them,
then sampled at fractional frames through a Gaussian window along them
(:func:`sample_view`), the same smoothing at whole and fractional frames; without a
calibration each view becomes a keypoint-speed signal (:func:`speeds`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from closecap.calib.correspond import MIN_CONF
from closecap.keypoints import COCO23_FLIP

__all__ = [
    "ViewMotion",
    "next_person",
    "link_people",
    "Links",
    "unmirror",
    "fill_gaps",
    "chains",
    "tracks",
    "sample_view",
    "local_linear",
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
    """(F, P) index of the same person in the next frame, -1 where none (see
    :func:`link_people`)."""
    return link_people(view).nxt


@dataclass(frozen=True)
class Links:
    """A view's people linked over time (:func:`link_people`), all (F, P): nxt, the index
    of the same person in the next frame (-1: none); flip, True where it is seen mirrored
    there; nxt2, flip2: the same two frames on, for a person missing in the next frame."""

    nxt: np.ndarray
    flip: np.ndarray
    nxt2: np.ndarray
    flip2: np.ndarray


def link_people(view: ViewMotion) -> Links:
    """People of consecutive frames paired one-to-one (Hungarian) by the median distance of
    their shared confident keypoints, a pair kept when that is below a fifth of the
    person's size; a person is also compared with the next frame's people mirrored (left
    and right keypoints exchanged, the detector's left-right swap).

    A person the next frame lacks (a missed detection) is linked to an unlinked one two
    frames on, below two fifths of its size.
    """
    xy, conf = view.xy, view.conf
    F, P, K = conf.shape
    mirror = np.asarray(COCO23_FLIP[:K]) if K in (17, len(COCO23_FLIP)) else None
    ok = conf > MIN_CONF
    valid = ok.sum(-1) >= MIN_KEYPOINTS
    nxt = np.full((F, P), -1, dtype=np.intp)
    flip = np.zeros((F, P), dtype=bool)
    big = 1e9

    def distance(xa, oa, xb, ob):
        m = oa[:, None] & ob[None]  # (A, B, K)
        d = np.where(m, np.linalg.norm(xa[:, None] - xb[None], axis=-1), np.nan)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows
            enough = m.sum(-1, keepdims=True) >= MIN_KEYPOINTS
            return np.nanmedian(np.where(enough, d, np.inf), -1)

    has_prev = np.zeros((F, P), dtype=bool)
    nxt2 = np.full((F, P), -1, dtype=np.intp)
    flip2 = np.zeros((F, P), dtype=bool)
    for step, out, out_flip in ((1, nxt, flip), (2, nxt2, flip2)):
        for f in range(F - step):
            a = np.flatnonzero(valid[f] & (nxt[f] < 0) if step == 2 else valid[f])
            b = np.flatnonzero(valid[f + step] & ~has_prev[f + step])
            if not len(a) or not len(b):
                continue
            D = distance(xy[f, a], ok[f, a], xy[f + step, b], ok[f + step, b])
            Dm = np.full_like(D, np.inf)
            if mirror is not None:
                xm, om = xy[f + step, b][:, mirror], ok[f + step, b][:, mirror]
                Dm = distance(xy[f, a], ok[f, a], xm, om)
            size = np.array([np.ptp(xy[f, p][ok[f, p]], axis=0).max() for p in a])
            # mirrored: a jump of a tenth of the person's size that mirroring undoes
            mirrored = (Dm < 0.5 * D) & (D > 0.1 * size[:, None])
            D = np.where(mirrored, Dm, D)
            D = np.where(np.isfinite(D) & (D < 0.2 * step * size[:, None]), D, big)
            rows, cols = linear_sum_assignment(D)
            for r, c in zip(rows, cols, strict=True):
                if D[r, c] < big:
                    out[f, a[r]] = b[c]
                    out_flip[f, a[r]] = mirrored[r, c]
                    has_prev[f + step, b[c]] = True
    return Links(nxt, flip, nxt2, flip2)


SWAP_FRAMES = 5  # the longest left-right swap undone (frames)


def unmirror(view: ViewMotion, links: Links) -> ViewMotion:
    """The view with the detector's left-right swaps undone: along each 2D tracklet, a run
    of at most :data:`SWAP_FRAMES` frames entered and left by a mirrored link
    (:func:`link_people`) has its left and right keypoints exchanged. A single mirrored
    link (a person turning, or a swap at the tracklet's end) changes nothing."""
    F, P, K = view.conf.shape
    if not (links.flip.any() or links.flip2.any()):
        return view
    mirror = np.asarray(COCO23_FLIP[:K])
    xy, conf = view.xy.copy(), view.conf.copy()
    seen = np.zeros((F, P), dtype=bool)
    for f0 in range(F):
        for p0 in range(P):
            if seen[f0, p0]:
                continue
            path, flips, f, p = [], [], f0, p0  # the tracklet from (f0, p0) on
            while p >= 0 and f < F and not seen[f, p]:
                seen[f, p] = True
                path.append((f, p))
                if links.nxt[f, p] >= 0:
                    flips.append(bool(links.flip[f, p]))
                    f, p = f + 1, int(links.nxt[f, p])
                elif links.nxt2[f, p] >= 0:
                    flips.append(bool(links.flip2[f, p]))
                    f, p = f + 2, int(links.nxt2[f, p])
                else:
                    break
            at = [n + 1 for n, fl in enumerate(flips) if fl]  # a run starts or ends here
            k = 0
            while k + 1 < len(at):
                start, end = at[k], at[k + 1]
                if path[end][0] - path[start][0] > SWAP_FRAMES:  # not a swap: next link on
                    k += 1
                    continue
                for ff, pp in path[start:end]:
                    xy[ff, pp] = xy[ff, pp][mirror]
                    conf[ff, pp] = conf[ff, pp][mirror]
                k += 2
    return ViewMotion(view.name, xy, conf, view.fps)


def fill_gaps(view: ViewMotion, links: Links) -> tuple[ViewMotion, np.ndarray]:
    """The view with each missed detection bridged by :func:`link_people` (a person linked
    two frames on) filled in with the mean of its two neighbours (the keypoints both have;
    confidence the lower), and the next-frame links (F, P') with it (P' >= P: a slot is
    added where the frame has none free)."""
    xy, conf = view.xy, view.conf
    nxt = links.nxt.copy()
    gaps = np.argwhere(links.nxt2 >= 0)
    if not len(gaps):
        return view, nxt
    F, P, K = conf.shape
    used = (conf > 0).any(-1)
    for f in range(F - 1):
        used[f + 1, nxt[f][nxt[f] >= 0]] = True
    need = np.bincount(gaps[:, 0] + 1, minlength=F)  # people to fill in per frame
    extra = max(int((need - (~used).sum(1)).max()), 0)
    if extra:
        xy = np.concatenate([xy, np.zeros((F, extra, K, 2))], 1)
        conf = np.concatenate([conf, np.zeros((F, extra, K))], 1)
        nxt = np.concatenate([nxt, np.full((F, extra), -1, dtype=np.intp)], 1)
        used = np.concatenate([used, np.zeros((F, extra), dtype=bool)], 1)
    else:
        xy, conf = xy.copy(), conf.copy()
    for f, p in gaps:
        q = links.nxt2[f, p]
        slot = int(np.flatnonzero(~used[f + 1])[0])
        both = (conf[f, p] > MIN_CONF) & (conf[f + 2, q] > MIN_CONF)
        xy[f + 1, slot] = np.where(both[:, None], 0.5 * (xy[f, p] + xy[f + 2, q]), 0.0)
        conf[f + 1, slot] = np.where(both, np.minimum(conf[f, p], conf[f + 2, q]), 0.0)
        used[f + 1, slot] = True
        nxt[f, p] = slot
        nxt[f + 1, slot] = q
    return ViewMotion(view.name, xy, conf, view.fps), nxt


SMOOTH_SIGMA = 1.0  # frames: the Gaussian window every view is sampled through
RADIUS = 3  # frames on each side of the window


def tracks(nxt: np.ndarray, nxt2: np.ndarray | None = None) -> np.ndarray:
    """(F, P) id of the 2D tracklet of each person slot: slots linked by ``nxt`` (and
    ``nxt2``, two frames on; :class:`Links`) share an id; ids 0.. in order of first frame."""
    F, P = nxt.shape
    out = np.full((F, P), -1, dtype=np.intp)
    n = 0
    for f in range(F):
        new = out[f] < 0
        out[f, new] = n + np.arange(int(new.sum()))
        n += int(new.sum())
        for step, link in ((1, nxt), (2, nxt2)):
            if link is not None and f + step < F:
                ok = link[f] >= 0
                out[f + step, link[f, ok]] = out[f, ok]
    return out


def chains(nxt: np.ndarray, radius: int, nxt2: np.ndarray | None = None) -> np.ndarray:
    """(F, P, 2 radius + 1) index of the same person (2D tracklet, :func:`tracks`) in
    frames ``f - radius .. f + radius``, -1 where the tracklet does not reach (or misses
    that frame)."""
    F, P = nxt.shape
    tid = tracks(nxt, nxt2)
    out = np.full((F, P, 2 * radius + 1), -1, dtype=np.intp)
    for r in range(-radius, radius + 1):
        lo, hi = max(0, -r), min(F, F - r)  # frames f with f + r inside
        if lo >= hi:
            continue
        same = tid[lo:hi, :, None] == tid[lo + r : hi + r, None, :]  # (n, P, P)
        idx = np.where(same.any(-1), same.argmax(-1), -1)
        out[lo:hi, :, radius + r] = idx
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
    out, sw = local_linear(w, tau, X, 1e-6)
    c0 = conf[k0]
    c = np.where((sw > 0) & inside[:, None, None], c0, 0.0)
    return out, c


def local_linear(
    w: np.ndarray, tau: np.ndarray, X: np.ndarray, rel_det: float
) -> tuple[np.ndarray, np.ndarray]:
    """The weighted local linear fit in time of positions ``X`` (..., W, K, 2) at
    ``tau`` = 0 (unbiased for steady motion, whichever frames are there): ``w`` (..., W, K)
    the weights and ``tau`` (broadcast to ``w``) each sample's time from the instant in
    frames, over axis 2. Where the fit is degenerate (its determinant under ``rel_det``
    times the squared weight sum) the weighted mean; 0 where no weight. Returns the
    positions (..., K, 2) and the weight sums (..., K)."""
    s0, s1, s2 = w.sum(2), (w * tau).sum(2), (w * tau * tau).sum(2)
    wx, wtx = (w[..., None] * X).sum(2), (w[..., None] * tau[..., None] * X).sum(2)
    det = s0 * s2 - s1 * s1
    lin = det > rel_det * np.maximum(s0 * s0, 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        fit = (s2[..., None] * wx - s1[..., None] * wtx) / det[..., None]
        mean = wx / s0[..., None]
    return np.nan_to_num(np.where(lin[..., None], fit, mean)), s0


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
