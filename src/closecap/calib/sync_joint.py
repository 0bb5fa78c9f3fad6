"""The joint synchronisation cost over all views at once (a calibration given), for
:mod:`closecap.calib.sync`.

The pairwise epipolar cost of :mod:`closecap.calib.sync_cost` cannot see a person's motion
along the epipolar line of two views. Here every cross-view person is triangulated from all
views that see it at an instant and scored by its reprojection error in each of them, so a
third view pins the instant down along the other two views' epipolar lines.

- Cross-view people (:func:`person_groups`): each view's 2D tracklets
  (:func:`closecap.calib.sync_signal.tracks`) are paired between views by their mean epipolar
  distance over their common frames at a first (whole-frame) solution and joined into groups,
  at most one tracklet of a view at a time. A group is one person for the whole sequence, so
  the cost needs no per-instant matching and changes smoothly with the offsets.
- The cost (:class:`JointCost`) of offsets ``o`` (V,) in each view's own frames: at every
  instant ``t`` of the reference view (its frames) each view ``v`` is sampled at its frame
  ``t fps_v / fps_ref + o_v`` along its tracklets (:func:`closecap.calib.sync_signal.
  sample_view`); each keypoint of a group seen by two or more views is triangulated
  (confidence-weighted linear DLT on undistorted pixels), and the confidence-weighted mean of
  a Cauchy loss of the reprojection errors (pixels) over all observations is the cost (a mean:
  a short overlap does not win by having fewer terms). The instants a view enters are fixed
  over the offsets compared (those it has over the whole window searched), so that nearby
  offsets compare the same observations.
- :func:`refine_integer`: coordinate descent over whole frames, each view within
  :data:`INTEGER_HALF` frames of its start; :func:`refine_continuous`: all offsets at once,
  ``scipy.optimize.least_squares`` on the reprojection residuals (Cauchy loss) within
  :data:`CONTINUOUS_HALF` frames of the whole-frame solution.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from closecap.calib.correspond import MIN_CONF
from closecap.calib.sync_cost import epipolar_pairs
from closecap.calib.sync_signal import MIN_KEYPOINTS, SMOOTH_SIGMA, local_linear
from closecap.cameras import Camera
from closecap.cameras.epipolar import fundamental_matrix

__all__ = [
    "Groups",
    "person_groups",
    "JointCost",
    "refine_integer",
    "refine_continuous",
    "INTEGER_HALF",
    "CONTINUOUS_HALF",
    "SCALE_PX",
]

INTEGER_HALF = 3  # frames: the whole-frame search of each view around its start
CONTINUOUS_HALF = 1.0  # frames: the sub-frame bounds around the whole-frame solution
SCALE_PX = 8.0  # pixels: the Cauchy scale of the reprojection errors
ROBUST_ROUNDS = 2  # re-triangulations with Cauchy weights (an outlying keypoint weighs less)
TRI_SCALE = 2.0  # the Cauchy scale of those weights, in SCALE_PX
LINK_FRAMES = 5  # frames two tracklets share to be paired
LINK_FRACTION = 0.8  # a mutual closest pair below this fraction of tau (mean distance): linked


@dataclass(frozen=True)
class Groups:
    """Cross-view people: ``gid[v]`` (F_v, P_v) the group of each person slot of view v
    (-1: none); ``count`` groups, each seen by two or more views."""

    gid: tuple[np.ndarray, ...]
    count: int


def _spans(tid: np.ndarray, valid: np.ndarray) -> dict[int, tuple[int, int]]:
    """First and last frame of each tracklet id over its valid slots."""
    out: dict[int, tuple[int, int]] = {}
    for f, p in zip(*np.nonzero(valid), strict=True):
        t = int(tid[f, p])
        lo, hi = out.get(t, (f, f))
        out[t] = (min(lo, int(f)), max(hi, int(f)))
    return out


def person_groups(
    data: Sequence[dict],
    cams: Sequence[Camera],
    offsets: np.ndarray,
    rhos: np.ndarray,
    tau: float,
) -> Groups:
    """The cross-view people at (whole-frame) ``offsets`` (see the module docstring).

    data: per view ``xy`` (F, P, K, 2) undistorted pixels, ``conf`` (F, P, K) and ``tid``
    (F, P) tracklet ids; rhos: (V, V) frame-rate ratios ``fps_j / fps_i``; tau: the epipolar
    truncation (pixels). Tracklet pairs are joined greedily, the closest first; a join that
    would put two tracklets of one view overlapping in time into a group is skipped.
    """
    V = len(data)
    valid = [(d["conf"] > MIN_CONF).sum(-1) >= MIN_KEYPOINTS for d in data]
    spans = [_spans(d["tid"], ok) for d, ok in zip(data, valid, strict=True)]
    links: list[tuple[float, tuple[int, int], tuple[int, int]]] = []
    for i in range(V):
        for j in range(i + 1, V):
            Fm = fundamental_matrix(cams[i], cams[j])
            d = offsets[j] - rhos[i, j] * offsets[i]
            a = np.arange(data[i]["conf"].shape[0])
            b = np.floor(a * rhos[i, j] + d + 0.5).astype(np.intp)
            ok = (b >= 0) & (b < data[j]["conf"].shape[0])
            a, b = a[ok], b[ok]
            if not len(a):
                continue
            D, cnt = epipolar_pairs(
                Fm, data[i]["xy"][a], data[i]["conf"][a], data[j]["xy"][b], data[j]["conf"][b], tau
            )
            use = valid[i][a][:, :, None] & valid[j][b][:, None] & (cnt >= MIN_KEYPOINTS)
            ta = np.broadcast_to(data[i]["tid"][a][:, :, None], D.shape)[use]
            tb = np.broadcast_to(data[j]["tid"][b][:, None, :], D.shape)[use]
            nb = int(data[j]["tid"].max()) + 1
            key = ta * nb + tb
            s = np.bincount(key, weights=D[use])
            n = np.bincount(key)
            mean = np.full(len(n), np.inf)
            enough = n >= LINK_FRAMES
            mean[enough] = s[enough] / n[enough]
            # each tracklet's closest partner in the other view, mutual and close enough
            best_a: dict[int, tuple[float, int]] = {}
            best_b: dict[int, tuple[float, int]] = {}
            for k in np.flatnonzero(enough):
                x, y = int(k // nb), int(k % nb)
                best_a[x] = min(best_a.get(x, (np.inf, -1)), (float(mean[k]), y))
                best_b[y] = min(best_b.get(y, (np.inf, -1)), (float(mean[k]), x))
            for x, (m, y) in best_a.items():
                if m < LINK_FRACTION * tau and best_b[y][1] == x:
                    links.append((m, (i, x), (j, y)))
    links.sort()
    root: dict[tuple[int, int], tuple[int, int]] = {}
    members: dict[tuple[int, int], list[tuple[int, int]]] = {}

    def find(x):
        while root.setdefault(x, x) != x:
            x = root[x]
        return x

    def clash(ga, gb) -> bool:
        for va, ta in members.get(ga, [ga]):
            for vb, tb in members.get(gb, [gb]):
                if va == vb:
                    (lo_a, hi_a), (lo_b, hi_b) = spans[va][ta], spans[vb][tb]
                    if lo_a <= hi_b and lo_b <= hi_a:
                        return True
        return False

    for _, x, y in links:
        rx, ry = find(x), find(y)
        if rx == ry or clash(rx, ry):
            continue
        root[ry] = rx
        members[rx] = members.pop(rx, [rx]) + members.pop(ry, [ry])
    gid = [np.full(d["tid"].shape, -1, dtype=np.intp) for d in data]
    count = 0
    for group in members.values():
        if len({v for v, _ in group}) < 2:
            continue
        for v, t in group:
            gid[v][(data[v]["tid"] == t) & valid[v]] = count
        count += 1
    return Groups(tuple(gid), count)


def _triangulate(P: np.ndarray, x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Confidence-weighted linear triangulation: X (N, 3) from projection matrices P (V, 3, 4)
    (undistorted pixels), x (N, V, 2) and weights w (N, V) (0: unused); NaN where fewer
    than two views."""
    rows = np.concatenate(
        [x[..., 0:1] * P[None, :, 2] - P[None, :, 0], x[..., 1:2] * P[None, :, 2] - P[None, :, 1]],
        axis=1,
    )  # (N, 2 V, 4)
    ww = np.concatenate([w, w], axis=1)[..., None]
    # rows scaled to unit length so that each view weighs by its confidence alone
    rows = ww * rows / np.maximum(np.linalg.norm(rows[..., :3], axis=-1, keepdims=True), 1e-12)
    A = np.einsum("nri,nrj->nij", rows, rows)
    M, m = A[:, :3, :3], A[:, :3, 3]
    ok = (w > 0).sum(1) >= 2
    X = np.full((len(x), 3), np.nan)
    if ok.any():
        Mo = M[ok] + 1e-12 * np.eye(3)
        X[ok] = -np.linalg.solve(Mo, m[ok][..., None])[..., 0]
    return X


class JointCost:
    """The joint reprojection cost of per-view offsets (see the module docstring).

    views: the views (for their frame counts and rates); data: per view ``xy``, ``conf``
    (undistorted pixels) as :func:`closecap.calib.sync.synchronise` prepares them; cams:
    the cameras; groups: :func:`person_groups`; ref: the reference view; scale: the Cauchy
    scale (pixels).

    Each group's keypoints in each view are gathered into one track over the view's frames;
    a track is sampled at fractional frames by a local linear fit in a Gaussian window
    (``sigma`` frames) centred on the instant itself, its confidence the window's mean
    confidence (0 where missing): both change smoothly with the offset, and the noise left
    is the same at whole and half frames (an interpolation would average it away at half
    frames and favour them).
    """

    def __init__(
        self,
        views,
        data,
        cams,
        groups: Groups,
        ref: int,
        scale: float = SCALE_PX,
        sigma: float = SMOOTH_SIGMA,
    ):
        self.views, self.groups, self.ref = views, groups, ref
        self.V = len(views)
        self.scale, self.sigma = scale, sigma
        self.P = np.stack([c.K @ np.hstack([c.R, c.t[:, None]]) for c in cams])
        self.rho = np.array([v.fps / views[ref].fps for v in views])
        self.K = data[0]["xy"].shape[2]
        G = groups.count
        self.tracks: list[tuple[np.ndarray, np.ndarray]] = []
        for v, d in enumerate(data):
            F = d["conf"].shape[0]
            X = np.zeros((G, F, self.K, 2))
            C = np.zeros((G, F, self.K))
            f, p = np.nonzero(groups.gid[v] >= 0)
            g = groups.gid[v][f, p]
            X[g, f] = d["xy"][f, p]
            C[g, f] = np.where(d["conf"][f, p] > MIN_CONF, d["conf"][f, p], 0.0)
            self.tracks.append((X, C))

    def instants(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """The reference instants (frames) and, per view, the mask of those it has at every
        offset in ``[lo[v], hi[v]]``."""
        F = np.array([v.num_frames for v in self.views])
        first = np.floor(np.min(-hi / self.rho))
        last = np.ceil(np.max((F - 1 - lo) / self.rho))
        t = np.arange(first, last + 1)
        masks = [
            (t * self.rho[v] + lo[v] >= 0) & (t * self.rho[v] + hi[v] <= F[v] - 1)
            for v in range(self.V)
        ]
        return t, masks

    def sample(self, v: int, tt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every group's keypoints in view ``v`` at its fractional frames ``tt`` (M,):
        x (G, M, K, 2) undistorted pixels, w (G, M, K) confidences (0: none)."""
        X, C = self.tracks[v]
        F = C.shape[1]
        sigma = self.sigma * self.rho[v]  # the same window in time in every view
        R = int(np.ceil(4 * sigma))
        frames = np.floor(tt)[:, None].astype(np.intp) + np.arange(-R + 1, R + 1)  # (M, W)
        inside = (frames >= 0) & (frames < F)
        fr = np.clip(frames, 0, F - 1)
        tau = frames - tt[:, None]  # (M, W)
        g = np.exp(-0.5 * (tau / sigma) ** 2) * inside  # (M, W)
        Cw = C[:, fr]  # (G, M, W, K)
        w = g[None, :, :, None] * (Cw > 0)
        x, s0 = local_linear(w, tau[None, :, :, None], X[:, fr], 1e-3)  # X[:, fr]: (G, M, W, K, 2)
        conf = (g[None, :, :, None] * Cw).sum(2) / np.maximum(g.sum(1), 1e-12)[None, :, None]
        return x, np.where((s0 > 0) & (conf > 0.5 * MIN_CONF), conf, 0.0)

    def observations(
        self, offsets: np.ndarray, t: np.ndarray, masks: Sequence[np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """x (G, T, V, K, 2) undistorted pixels and w (G, T, V, K) confidences (0: none)
        of every group at the instants ``t`` where each view's mask allows."""
        G, T, V, K = self.groups.count, len(t), self.V, self.K
        x = np.zeros((G, T, V, K, 2))
        w = np.zeros((G, T, V, K))
        for v in range(V):
            sel = np.flatnonzero(masks[v])
            if len(sel):
                x[:, sel, v], w[:, sel, v] = self.sample(v, t[sel] * self.rho[v] + offsets[v])
        return x, w

    def residuals(
        self, offsets: np.ndarray, t: np.ndarray, masks: Sequence[np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reprojection errors r (N, V, 2) (pixels) and weights (N, V) (0: unused, then r is
        0) of every keypoint of every group and instant (N = G T K), in a fixed order."""
        x, w = self.observations(offsets, t, masks)
        x = x.transpose(0, 1, 3, 2, 4).reshape(-1, self.V, 2)
        w = w.transpose(0, 1, 3, 2).reshape(-1, self.V)
        w = np.where(((w > 0).sum(1) >= 2)[:, None], w, 0.0)  # seen by one view: unused
        wt = w
        for _ in range(1 + ROBUST_ROUNDS):
            X = _triangulate(self.P, x, wt)
            h = np.einsum("vij,nj->nvi", self.P[:, :, :3], X) + self.P[None, :, :, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                proj = h[..., :2] / h[..., 2:3]
            # an outlying keypoint down-weighted in the next triangulation (Cauchy weights)
            e2 = np.nan_to_num(((proj - x) ** 2).sum(-1), nan=0.0)
            wt = w / (1.0 + e2 / (TRI_SCALE * self.scale) ** 2)
        ok = (w > 0) & (h[..., 2] > 0) & np.isfinite(proj).all(-1)
        return np.where(ok[..., None], proj - x, 0.0), np.where(ok, w, 0.0)

    def cost(self, offsets: np.ndarray, t: np.ndarray, masks: Sequence[np.ndarray]) -> float:
        """The confidence-weighted mean Cauchy loss of the reprojection errors (pixels^2)."""
        r, w = self.residuals(offsets, t, masks)
        if w.sum() <= 0:
            return np.inf
        e2 = (r * r).sum(-1)
        s2 = self.scale**2
        return float((w * s2 * np.log1p(e2 / s2)).sum() / w.sum())


def refine_integer(jc: JointCost, start: np.ndarray, sweeps: int = 4) -> np.ndarray:
    """Whole-frame offsets by coordinate descent on the joint cost, each view within
    :data:`INTEGER_HALF` frames of ``start`` (the reference fixed); each view's candidates
    compared on the same instants."""
    o = np.round(np.asarray(start, dtype=float))
    base = o.copy()
    for _ in range(sweeps):
        changed = False
        for v in range(jc.V):
            if v == jc.ref:
                continue
            lo, hi = o.copy(), o.copy()
            lo[v], hi[v] = base[v] - INTEGER_HALF, base[v] + INTEGER_HALF
            t, masks = jc.instants(lo, hi)
            cands = base[v] + np.arange(-INTEGER_HALF, INTEGER_HALF + 1)
            costs = []
            for c in cands:
                oo = o.copy()
                oo[v] = c
                costs.append(jc.cost(oo, t, masks))
            best = float(cands[int(np.argmin(costs))])
            if best != o[v] and min(costs) < costs[int(np.flatnonzero(cands == o[v])[0])]:
                o[v] = best
                changed = True
        if not changed:
            break
    return o


def refine_continuous(jc: JointCost, start: np.ndarray) -> np.ndarray:
    """Sub-frame offsets: least squares (Cauchy loss of scale ``jc.scale`` pixels) of the
    joint reprojection residuals over all offsets but the reference's, within
    :data:`CONTINUOUS_HALF` frames of ``start``, on the instants every view has over the
    whole range."""
    start = np.asarray(start, dtype=float)
    free = [v for v in range(jc.V) if v != jc.ref]
    t, masks = jc.instants(start - CONTINUOUS_HALF, start + CONTINUOUS_HALF)

    def offsets_of(delta):
        o = start.copy()
        o[free] += delta
        return o

    def fun(delta):
        r, w = jc.residuals(offsets_of(delta), t, masks)
        return (np.sqrt(w)[..., None] * r).ravel()

    sol = least_squares(
        fun,
        np.zeros(len(free)),
        bounds=(-CONTINUOUS_HALF, CONTINUOUS_HALF),
        loss="cauchy",
        f_scale=jc.scale,
        diff_step=0.02,
        x_scale=1.0,
        ftol=1e-12,
        xtol=1e-6,
        gtol=1e-12,
    )
    return offsets_of(sol.x)
