"""Cross-view correspondence of people without a calibration.

Input is :class:`Observations`: per view, frame and detected person, 2D keypoints in
distorted pixels with confidences (``xy (V, F, P, K, 2)``, ``conf (V, F, P, K)``; P is
the most people any view has in a frame, padded with confidence 0).

- :func:`tracklets`: people followed frame to frame in one view (2D, unambiguous links).
- :func:`match_pair`: for two views, a RANSAC over pairings of people: each hypothesis
  pairs one or two tracklets of one view with tracklets of the other (or two random person
  pairs of two frames) and gives essential matrices (5-point, ``cv2.findEssentialMat`` on
  undistorted normalised points, known intrinsics); a hypothesis scores the *distinct*
  keypoint correspondences over all frames within the threshold of their epipolar lines
  (Sampson distance) in a one-to-one pairing of people per frame (a person standing still
  thus counts once, not once per frame: the epipole on a bystander explains anything). The
  best hypothesis is refitted on its matches while its score grows.
- :func:`link_people`: the pairwise matches merged into multi-view people per frame
  (strongest pairs first, never two detections of one view in a person).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from closecap.cameras import Camera, undistort_pixels

__all__ = ["Observations", "PairMatch", "normalized", "tracklets", "match_pair", "link_people"]

MIN_CONF = 0.3  # keypoints below this confidence are not used
MIN_PAIR_POINTS = 60  # matched keypoints for a usable view pair


@dataclass(frozen=True)
class Observations:
    """2D keypoints of V views over F frames: xy (V, F, P, K, 2) distorted pixels,
    conf (V, F, P, K) in [0, 1] (0: no keypoint or no person)."""

    names: tuple[str, ...]
    xy: np.ndarray
    conf: np.ndarray

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return self.conf.shape  # type: ignore[return-value]


@dataclass(frozen=True)
class PairMatch:
    """Result of :func:`match_pair` for views (i, j).

    E: (3, 3) essential matrix, normalised coordinates (x_j^T E x_i = 0).
    R, t: pose of view j relative to view i (unit |t|).
    matches: (M, 3) int rows (frame, person in i, person in j), one-to-one per frame.
    inliers: keypoints within the threshold over all matches.
    """

    i: int
    j: int
    E: np.ndarray
    R: np.ndarray
    t: np.ndarray
    matches: np.ndarray
    inliers: int


def normalized(cams: Sequence[Camera], obs: Observations) -> np.ndarray:
    """Undistorted normalised coordinates (V, F, P, K, 2) of the observations."""
    out = np.zeros_like(obs.xy)
    for v, c in enumerate(cams):
        ideal = undistort_pixels(c, obs.xy[v].reshape(-1, 2))
        n = (ideal - c.K[:2, 2]) @ np.linalg.inv(c.K[:2, :2]).T
        out[v] = n.reshape(obs.xy[v].shape)
    return out


def _sampson(E: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sampson distance (...) of normalised points a (..., 2) in view i, b in view j."""
    ah = np.concatenate([a, np.ones(a.shape[:-1] + (1,))], -1)
    bh = np.concatenate([b, np.ones(b.shape[:-1] + (1,))], -1)
    Ea = ah @ E.T
    Etb = bh @ E
    num = np.sum(bh * Ea, -1)
    den = Ea[..., 0] ** 2 + Ea[..., 1] ** 2 + Etb[..., 0] ** 2 + Etb[..., 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-30))


def _candidates(ni, ci, nj, cj, min_common: int = 8):
    """All (frame, a, b) person pairs with at least ``min_common`` keypoints in both."""
    F, P, K = ci.shape
    ok = (ci[:, :, None] > MIN_CONF) & (cj[:, None] > MIN_CONF)  # (F, P, P, K)
    f, a, b = np.nonzero(ok.sum(-1) >= min_common)
    return f, a, b, ni[f, a], nj[f, b], ok[f, a, b]


def _pick(f, a, b, cnt, good, P) -> np.ndarray:
    """Indices of candidates kept one-to-one per frame: for each person of view i its
    partner with most inliers, then for each person of view j its best such partner."""
    idx = np.flatnonzero(good)
    if idx.size == 0:
        return idx
    for side in (a, b):
        key = f[idx] * P + side[idx]
        order = np.lexsort((-cnt[idx], key))
        first = np.r_[True, key[order][1:] != key[order][:-1]]
        idx = idx[order[first]]
    return np.sort(idx)


def _score(E, f, a, b, xa, xb, m, thr, P, cell):
    """(score, inlier mask (N, K), kept candidates) of an essential matrix: the number
    of distinct inlier correspondences (both points quantised to ``cell``, normalised
    units) over the one-to-one pairing, so that a person standing still counts once
    rather than once per frame."""
    inl = (_sampson(E, xa, xb) < thr) & m
    cnt = inl.sum(-1)
    good = cnt >= 0.5 * m.sum(-1)
    keep = _pick(f, a, b, cnt, good, P)
    if keep.size == 0:
        return 0, inl, keep
    sel = inl[keep]
    q = np.concatenate([xa[keep][sel], xb[keep][sel]], 1) / cell
    return len(np.unique(np.floor(q).astype(np.int64), axis=0)), inl, keep


def tracklets(xy: np.ndarray, conf: np.ndarray, ratio: float = 0.5) -> np.ndarray:
    """2D tracklets of one view: (F, P) int labels (-1: no person).

    xy (F, P, K, 2) pixels, conf (F, P, K). A person continues the tracklet of the
    person of the previous frame closest to it (median keypoint distance below a
    fifth of its size) when that choice is unambiguous (the second best is at least
    1 / ratio times farther, both ways); otherwise a new tracklet starts.
    """
    F, P, K = conf.shape
    ok = conf > MIN_CONF
    valid = ok.sum(-1) >= 5
    labels = np.full((F, P), -1, dtype=np.intp)
    nxt = 0
    for f in range(F):
        for p in np.flatnonzero(valid[f]):
            labels[f, p] = -2  # to be assigned
        if f > 0:
            prev = np.flatnonzero(valid[f - 1])
            cur = np.flatnonzero(valid[f])
            if len(prev) and len(cur):
                D = np.full((len(cur), len(prev)), np.inf)
                for a, q in enumerate(cur):
                    for b, r in enumerate(prev):
                        m = ok[f, q] & ok[f - 1, r]
                        if m.sum() >= 5:
                            D[a, b] = np.median(
                                np.linalg.norm(xy[f, q][m] - xy[f - 1, r][m], axis=1)
                            )
                for a, q in enumerate(cur):
                    b = int(np.argmin(D[a]))
                    pts = xy[f, q][ok[f, q]]
                    size = np.ptp(pts, axis=0).max() if len(pts) else 0.0
                    if not np.isfinite(D[a, b]) or D[a, b] > 0.2 * size:
                        continue
                    others_a = np.delete(D[a], b)
                    others_b = np.delete(D[:, b], a)
                    if (others_a.size and others_a.min() * ratio < D[a, b]) or (
                        others_b.size and others_b.min() * ratio < D[a, b]
                    ):
                        continue
                    labels[f, q] = labels[f - 1, prev[b]]
        for p in np.flatnonzero(labels[f] == -2):
            labels[f, p] = nxt
            nxt += 1
    return labels


def _essential(pa, pb, thr, iters=300, rng=None, most=400) -> list[np.ndarray]:
    """5-point RANSAC essential matrices of normalised correspondences; at most ``most``
    of them (a random subset) are used, which keeps a hypothesis cheap."""
    if len(pa) < 10:
        return []
    if len(pa) > most:
        pick = (rng or np.random.default_rng(0)).choice(len(pa), most, replace=False)
        pa, pb = pa[pick], pb[pick]
    E, _ = cv2.findEssentialMat(pa, pb, np.eye(3), cv2.RANSAC, 0.999, thr, maxIters=iters)
    return [] if E is None else list(E.reshape(-1, 3, 3))


def match_pair(
    n: np.ndarray,
    conf: np.ndarray,
    i: int,
    j: int,
    thr: float,
    rng: np.random.Generator,
    xy: np.ndarray,
    random_hypotheses: int = 40,
    max_tracklets: int = 5,
) -> PairMatch | None:
    """Correspondence of people between views i and j (see the module docstring).

    n: (V, F, P, K, 2) normalised points; conf: (V, F, P, K); thr: Sampson threshold in
    normalised units (pixels / focal); xy: (V, F, P, K, 2) pixels (for 2D tracklets).
    Hypotheses: every pairing of one or two of the longest 2D tracklets of each view
    (a person followed over many frames gives many well-spread correspondences), then
    random person pairs of two frames. None when no hypothesis explains enough keypoints.
    """
    _, F, P, _ = conf.shape
    f, a, b, xa, xb, m = _candidates(n[i], conf[i], n[j], conf[j])
    if len(f) < 2:
        return None
    cell = thr
    hyps: list[np.ndarray] = []
    la = tracklets(xy[i], conf[i])[f, a]
    lb = tracklets(xy[j], conf[j])[f, b]

    def longest(labels):
        ids, cnt = np.unique(labels, return_counts=True)
        return [t for t, c in sorted(zip(ids, cnt, strict=True), key=lambda x: -x[1]) if c >= 5][
            :max_tracklets
        ]

    ta, tb = longest(la), longest(lb)
    singles = [(x, y) for x in ta for y in tb]
    top = [(x, y) for x in ta[:3] for y in tb[:3]]  # pairs of pairs: the 3 longest each
    groups = [[s] for s in singles] + [
        [s1, s2]
        for k, s1 in enumerate(top)
        for s2 in top[k + 1 :]
        if s1[0] != s2[0] and s1[1] != s2[1]
    ]
    for g in groups:
        sel = np.zeros(len(f), dtype=bool)
        for x, y in g:
            sel |= (la == x) & (lb == y)
        if sel.sum() >= 3:
            hyps += _essential(xa[sel][m[sel]], xb[sel][m[sel]], thr, 100, rng)
    frames = np.unique(f)
    # Random person pairs of two frames when the views have few long tracklets (people
    # crossing often, or detections that come and go).
    long_enough = min(
        sum((la == x).sum() >= 20 for x in ta), sum((lb == y).sum() >= 20 for y in tb)
    )
    n_random = random_hypotheses if long_enough < 2 else random_hypotheses // 4
    for _ in range(n_random if len(frames) >= 2 else 0):
        f1, f2 = rng.choice(frames, 2, replace=False)
        ks = [rng.choice(np.flatnonzero(f == f1)), rng.choice(np.flatnonzero(f == f2))]
        hyps += _essential(
            np.concatenate([xa[k][m[k]] for k in ks]),
            np.concatenate([xb[k][m[k]] for k in ks]),
            thr,
            60,
        )
    if not hyps:
        return None
    scores = [_score(e, f, a, b, xa, xb, m, thr, P, cell)[0] for e in hyps]
    E = hyps[int(np.argmax(scores))]
    best = max(scores)
    for _ in range(3):  # local optimisation: refit on the kept correspondences
        _, inl, keep = _score(E, f, a, b, xa, xb, m, thr, P, cell)
        refit = [
            e
            for e in _essential(xa[keep][m[keep]], xb[keep][m[keep]], thr, 1000, rng, 2000)
            if _score(e, f, a, b, xa, xb, m, thr, P, cell)[0] > best
        ]
        if not refit:
            break
        E = refit[0]
        best = _score(E, f, a, b, xa, xb, m, thr, P, cell)[0]
    _, inl, keep = _score(E, f, a, b, xa, xb, m, thr, P, cell)
    pa, pb = xa[keep][inl[keep]], xb[keep][inl[keep]]
    if len(pa) < MIN_PAIR_POINTS:
        return None
    _, R, t, _ = cv2.recoverPose(E, pa, pb, np.eye(3))
    rows = np.stack([f[keep], a[keep], b[keep]], 1)
    return PairMatch(i, j, E, R, t.ravel(), rows, int(best))


def link_people(pairs: Sequence[PairMatch], V: int, F: int, P: int) -> np.ndarray:
    """Multi-view people per frame from pairwise matches.

    Returns (F, Q, V) int: index of the person in each view (-1 absent) for the Q linked
    people of each frame (padded with -1 rows). Pairs are merged strongest first; a merge
    that would put two people of one view together is skipped.
    """
    parent = np.arange(V * F * P)

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    members: dict[int, dict[int, int]] = {}

    def of(root: int) -> dict[int, int]:
        return members.get(root) or {root // (F * P): root % P}

    for pm in sorted(pairs, key=lambda p: -p.inliers):
        for fr, pa, pb in pm.matches:
            u = find((pm.i * F + fr) * P + pa)
            w = find((pm.j * F + fr) * P + pb)
            if u == w or set(of(u)) & set(of(w)):
                continue
            merged = {**of(u), **of(w)}
            parent[w] = u
            members[u] = merged
            members.pop(w, None)
    people: dict[int, list[dict[int, int]]] = {}
    for root, group in members.items():
        if len(group) >= 2:
            people.setdefault((root // P) % F, []).append(group)
    Q = max((len(v) for v in people.values()), default=0)
    out = np.full((F, Q, V), -1, dtype=np.intp)
    for fr, plist in people.items():
        for q, group in enumerate(plist):
            for v, p in group.items():
                out[fr, q, v] = p
    return out
