"""Camera poses from the people in the scene (no board): cross-view correspondence of
people without a calibration, initial poses, then :mod:`closecap.calib.bundle`.

Input is :class:`Observations`: per view, frame and detected person, 2D keypoints in
distorted pixels with confidences (``xy (V, F, P, K, 2)``, ``conf (V, F, P, K)``; P is
the most people any view has in a frame, padded with confidence 0).

1. :func:`match_pair`: for two views, RANSAC over pairings of people: a hypothesis is
   the essential matrix (5-point, ``cv2.findEssentialMat`` on undistorted normalised
   points) of two random person pairs from two frames; it scores the keypoints over
   all frames that lie within ``thr_px`` of their epipolar lines (Sampson distance),
   counting for every person of the first view its best partner. The best hypothesis
   is refitted on all its matches; the pairing per frame is then one-to-one.
2. :func:`link_people`: the pairwise matches are merged into multi-view people per frame
   (strongest pairs first, never two detections of one view in a person).
3. :func:`initial_poses`: the best-connected pair gives two poses (``recoverPose``); the
   other views are registered by PnP (RANSAC) on the triangulated keypoints, best
   connected first; then the global bundle adjustment.

The result is in the frame of the first camera of the best pair, with an arbitrary
scale; :mod:`closecap.calib.worldframe` places it on the floor in metres.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from closecap.calib.bundle import BundleResult, bundle_adjust, reprojection_errors
from closecap.cameras import Camera, project, triangulate, undistort_pixels
from closecap.errors import InputError

log = logging.getLogger(__name__)

__all__ = [
    "Observations",
    "PairMatch",
    "SelfCalibration",
    "match_pair",
    "link_people",
    "self_calibrate",
    "refine_calibration",
]

MIN_CONF = 0.3  # keypoints below this confidence are not used
MIN_FRAMES = 10  # frames with people in at least two views
MIN_PAIR_POINTS = 60  # matched keypoints for a usable view pair
MIN_PNP_POINTS = 30  # 3D-2D keypoints to register a view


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
    groups = [[s] for s in singles] + [
        [s1, s2]
        for k, s1 in enumerate(singles)
        for s2 in singles[k + 1 :]
        if s1[0] != s2[0] and s1[1] != s2[1]
    ]
    for g in groups:
        sel = np.zeros(len(f), dtype=bool)
        for x, y in g:
            sel |= (la == x) & (lb == y)
        if sel.sum() >= 3:
            hyps += _essential(xa[sel][m[sel]], xb[sel][m[sel]], thr, rng=rng)
    frames = np.unique(f)
    for _ in range(random_hypotheses if len(frames) >= 2 else 0):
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


@dataclass(frozen=True)
class SelfCalibration:
    """cameras: the adjusted cameras (arbitrary world frame and scale).
    points: (F, Q, K, 3) triangulated keypoints of the linked people (NaN: none).
    people: (F, Q, V) person index per view (-1 absent), as :func:`link_people`.
    pairs: the view pairs that were matched. bundle: the final adjustment.
    """

    cameras: tuple[Camera, ...]
    points: np.ndarray
    people: np.ndarray
    pairs: tuple[PairMatch, ...]
    bundle: BundleResult


def _gather(people, obs: Observations, views: Sequence[int]):
    """(V, N, 3) pixel+conf observations of keypoints (N = F*Q*K) restricted to views."""
    F, Q, V = people.shape
    K = obs.conf.shape[-1]
    pts = np.zeros((V, F * Q * K, 3))
    for v in views:
        idx = people[:, :, v]
        ok = idx >= 0
        xy = np.zeros((F, Q, K, 2))
        c = np.zeros((F, Q, K))
        fr = np.broadcast_to(np.arange(F)[:, None], idx.shape)
        xy[ok] = obs.xy[v][fr[ok], idx[ok]]
        c[ok] = obs.conf[v][fr[ok], idx[ok]]
        c[c < MIN_CONF] = 0
        pts[v, :, :2] = xy.reshape(-1, 2)
        pts[v, :, 2] = c.reshape(-1)
    return pts


def _triangulate(cams, pts, views, thr_px):
    X = np.full((pts.shape[1], 3), np.nan)
    sub = [cams[v] for v in views]
    p2 = pts[list(views)].copy()
    ok = (p2[..., 2] > 0).sum(0) >= 2
    if ok.any():
        q = triangulate(sub, p2[:, ok])
        Xo = q[:, :3]
        good = q[:, 3] > 0
        err = np.stack(
            [np.linalg.norm(project(c, Xo) - p2[k, ok, :2], axis=1) for k, c in enumerate(sub)]
        )
        err[p2[:, ok, 2] <= 0] = 0
        good &= np.nan_to_num(err, nan=1e9).max(0) < 4 * thr_px
        Xo[~good] = np.nan
        X[ok] = Xo
    return X


def _pose(c: Camera, R, t) -> Camera:
    return Camera(c.name, c.K, c.dist, R, np.asarray(t).ravel(), c.width, c.height, c.model)


def self_calibrate(
    cams: Sequence[Camera],
    obs: Observations,
    thr_px: float | None = None,
    f_scale: float = 4.0,
    refine_intrinsics: bool = False,
    seed: int = 0,
    drop_unmatched: bool = False,
) -> SelfCalibration:
    """Poses of ``cams`` (intrinsics used as given) from the people in ``obs``.

    thr_px: epipolar / reprojection inlier threshold, pixels (default 1.2 % of the
    image diagonal, which admits the few-percent biases of 2D detectors). f_scale: the robust
    loss's scale in pixels. drop_unmatched: leave out (with a warning) a camera that
    shares no people with the others instead of raising InputError.
    Raises InputError for too few frames, a camera that never sees anyone together
    with another camera, or degenerate motion.
    """
    V, F, P, K = obs.conf.shape
    names = obs.names
    if thr_px is None:
        thr_px = 0.012 * float(np.mean([np.hypot(c.width, c.height) for c in cams]))
    seen = (obs.conf > MIN_CONF).sum(-1) >= 8  # (V, F, P)
    for v in range(V):
        if not seen[v].any():
            raise InputError(
                f"camera '{names[v]}' sees no person in any frame",
                fix="check its keypoints, or leave the camera out",
            )
    both = (seen.any(-1).sum(0) >= 2).sum()
    if both < MIN_FRAMES:
        raise InputError(
            f"only {both} frames have people in two or more views; extrinsics need at "
            f"least {MIN_FRAMES} (better 100 or more, people moving across the space)",
            fix="give more frames (--frames) with people seen by several cameras",
        )
    rng = np.random.default_rng(seed)
    n = normalized(cams, obs)
    focal = np.mean([np.sqrt(c.K[0, 0] * c.K[1, 1]) for c in cams])
    thr = thr_px / focal
    pairs = []
    for i in range(V):
        for j in range(i + 1, V):
            pm = match_pair(n, obs.conf, i, j, thr, rng, obs.xy)
            if pm is not None:
                pairs.append(pm)
                log.info(
                    "pair %s-%s: %d keypoints in %d person pairs",
                    names[i],
                    names[j],
                    pm.inliers,
                    len(pm.matches),
                )
    connected = {v for p in pairs for v in (p.i, p.j)}
    lonely = [v for v in range(V) if v not in connected]
    if not pairs:
        raise InputError(
            "no two cameras see the same people consistently",
            fix="check that the videos are synchronised and show the same people",
        )
    if lonely and not drop_unmatched:
        raise InputError(
            f"camera(s) {', '.join(names[v] for v in lonely)} never see anyone together "
            "with another camera",
            fix="check that camera's video and synchronisation, or leave it out (--drop-unmatched)",
        )
    for v in lonely:
        log.warning("camera %s shares no people with the others: left out", names[v])
    people = link_people(pairs, V, F, P)
    pts = _gather(people, obs, range(V))
    best = max(pairs, key=lambda p: p.inliers)
    work = list(cams)
    work[best.i] = _pose(cams[best.i], np.eye(3), np.zeros(3))
    work[best.j] = _pose(cams[best.j], best.R, best.t)
    registered = [best.i, best.j]
    X = _triangulate(work, pts, registered, thr_px)
    _check_spread(X)
    while True:
        left = [v for v in range(V) if v not in registered and v not in lonely]
        if not left:
            break
        counts = {v: int((np.isfinite(X[:, 0]) & (pts[v, :, 2] > 0)).sum()) for v in left}
        v = max(counts, key=counts.get)
        sel = np.isfinite(X[:, 0]) & (pts[v, :, 2] > 0)
        if counts[v] < MIN_PNP_POINTS:
            msg = f"camera '{names[v]}' shares only {counts[v]} keypoints with the others"
            if not drop_unmatched:
                raise InputError(
                    msg, fix=f"{MIN_PNP_POINTS} are needed; check the camera, or --drop-unmatched"
                )
            log.warning("%s: left out", msg)
            lonely.append(v)
            continue
        c = cams[v]
        ideal = undistort_pixels(c, pts[v, sel, :2])
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X[sel],
            ideal,
            c.K,
            None,
            reprojectionError=thr_px,
            iterationsCount=500,
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inl is None or len(inl) < MIN_PNP_POINTS:
            raise InputError(
                f"camera '{names[v]}' could not be placed from the people it sees",
                fix="check its intrinsics and that its video is synchronised",
            )
        idx = inl.ravel()
        _, rvec, tvec = cv2.solvePnP(X[sel][idx], ideal[idx], c.K, None, rvec, tvec, True)
        work[v] = _pose(c, cv2.Rodrigues(rvec)[0], tvec)
        registered.append(v)
        X = _triangulate(work, pts, registered, thr_px)
    views = sorted(registered)
    ba = _adjust(work, pts, X, views, best.i, f_scale, refine_intrinsics, thr_px)
    final = list(cams)
    for k, v in enumerate(views):
        final[v] = ba.cameras[k]
    Xf = _triangulate(final, pts, views, thr_px)
    F_, Q, _ = people.shape
    return SelfCalibration(
        tuple(final[v] for v in views),
        Xf.reshape(F_, Q, K, 3),
        people[:, :, views],
        tuple(pairs),
        ba,
    )


def _check_spread(X: np.ndarray) -> None:
    Xf = X[np.isfinite(X[:, 0])]
    if len(Xf) < MIN_PAIR_POINTS:
        raise InputError(
            f"only {len(Xf)} keypoints could be triangulated; at least {MIN_PAIR_POINTS} needed",
            fix="give more frames with people seen by several cameras",
        )
    s = np.linalg.svd(Xf - Xf.mean(0), compute_uv=False)
    if s[1] < 0.05 * s[0] or s[2] < 0.02 * s[0]:
        raise InputError(
            "degenerate motion: the keypoints lie near one "
            + ("line" if s[1] < 0.05 * s[0] else "plane"),
            fix="film people moving through the whole space, standing upright",
        )


def _adjust(work, pts, X, views, ref, f_scale, refine, thr_px, free_all=False) -> BundleResult:
    """Global adjustment of the registered views' poses and the finite points; two
    rounds, the second without observations beyond 3x the threshold."""
    finite = np.flatnonzero(np.isfinite(X[:, 0]))
    remap = -np.ones(len(X), dtype=np.intp)
    remap[finite] = np.arange(len(finite))
    vv, pp = [], []
    for k, v in enumerate(views):
        sel = finite[pts[v, finite, 2] > 0]
        vv.append(np.full(len(sel), k))
        pp.append(sel)
    view = np.concatenate(vv)
    pidx = np.concatenate(pp)
    xy = pts[np.asarray(views)[view], pidx, :2]
    w = pts[np.asarray(views)[view], pidx, 2]
    cams = [work[v] for v in views]
    fixed = () if free_all else (views.index(ref),)
    res = bundle_adjust(cams, view, remap[pidx], xy, X[finite], w, fixed, False, "soft_l1", f_scale)
    keep = res.errors_after < 3 * thr_px
    res2 = bundle_adjust(
        list(res.cameras),
        view[keep],
        remap[pidx][keep],
        xy[keep],
        res.points,
        w[keep],
        fixed,
        refine,
        "soft_l1",
        f_scale,
        max_nfev=100,
    )
    after = reprojection_errors(res2.cameras, view, remap[pidx], xy, res2.points)
    return BundleResult(res2.cameras, res2.points, res.errors_before, after, view)


def refine_calibration(
    cams: Sequence[Camera],
    obs: Observations,
    thr_px: float = 25.0,
    f_scale: float = 4.0,
    refine_intrinsics: bool = False,
) -> SelfCalibration:
    """Bundle adjustment of an existing calibration to the people in ``obs``.

    People are paired across views with the calibration's own epipolar geometry, then
    linked, triangulated and adjusted with every camera free; the result is brought back
    onto the input's world frame by the similarity that best maps the adjusted camera
    centres onto the input ones (with fewer than three cameras the first camera is held).
    """
    V = len(cams)
    n = normalized(cams, obs)
    _, F, P, _ = obs.conf.shape
    focal = np.mean([np.sqrt(c.K[0, 0] * c.K[1, 1]) for c in cams])
    thr = thr_px / focal
    pairs = []
    for i in range(V):
        for j in range(i + 1, V):
            R = cams[j].R @ cams[i].R.T
            t = cams[j].t - R @ cams[i].t
            E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
            f, a, b, xa, xb, m = _candidates(n[i], obs.conf[i], n[j], obs.conf[j])
            if len(f) == 0:
                continue
            sc, _, keep = _score(E, f, a, b, xa, xb, m, thr, P, thr)
            if keep.size:
                rows = np.stack([f[keep], a[keep], b[keep]], 1)
                pairs.append(PairMatch(i, j, E, R, t, rows, int(sc)))
    if not pairs:
        raise InputError(
            "no person is seen consistently by two cameras with this calibration",
            fix="check that the calibration belongs to these cameras and that the videos "
            "are synchronised",
        )
    people = link_people(pairs, V, F, P)
    pts = _gather(people, obs, range(V))
    views = list(range(V))
    X = _triangulate(list(cams), pts, views, thr_px)
    ba = _adjust(list(cams), pts, X, views, 0, f_scale, refine_intrinsics, thr_px, free_all=V >= 3)
    adjusted = list(ba.cameras)
    if V >= 3:
        adjusted = _align_to(adjusted, cams)
    Xf = _triangulate(adjusted, pts, views, thr_px)
    return SelfCalibration(
        tuple(adjusted), Xf.reshape(F, -1, obs.conf.shape[-1], 3), people, tuple(pairs), ba
    )


def _align_to(cams: Sequence[Camera], ref: Sequence[Camera]) -> list[Camera]:
    """cams moved by the similarity taking their centres closest to ref's centres."""
    A = np.array([c.center for c in cams])
    B = np.array([c.center for c in ref])
    ma, mb = A.mean(0), B.mean(0)
    U, S, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    Rs = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / np.sum((A - ma) ** 2))
    tr = mb - s * Rs @ ma
    out = []
    for c in cams:
        # X_new = s Rs X + tr  =>  x_cam ~ R Rs^T (X_new - tr) / s
        R = c.R @ Rs.T
        t = s * c.t - R @ tr
        out.append(Camera(c.name, c.K, c.dist, R, t, c.width, c.height, c.model))
    return out
