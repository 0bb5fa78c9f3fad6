"""Time offsets between views from the people's 2D motion.

Convention (the one of ``offsets.json``): view ``v`` has offset ``o_v`` in its own frames;
its frame ``k`` shows the instant ``(k - o_v) / fps_v`` seconds after frame 0 of the
reference view, i.e. the reference view's frame ``(k - o_v) * fps_ref / fps_v``. With one
frame rate everywhere: frame ``k`` of view ``v`` shows frame ``k - o_v`` of the reference,
and the reference has ``o = 0``.

For every pair of views ``(i, j)`` the pair offset ``d`` (frame ``a`` of view ``i`` is seen
at frame ``a * fps_j / fps_i + d`` of view ``j``) has a cost (:mod:`closecap.calib.sync_cost`):

- ``method="epipolar"`` (a calibration given): the mean truncated symmetric epipolar
  distance (undistorted pixels) between each person of ``i`` and its best partner in ``j``
  over the overlapping frames; people seen in one view only add a constant.
- ``method="speed"`` (no calibration): cross-correlation of the views' keypoint speeds,
  per keypoint type the sum over people of the displacement between consecutive frames
  divided by the person's size (robust-standardised per view and clipped, so bystanders
  standing still, missing detections and identity swaps weigh little).

For the sub-frame step, each view's people are linked into 2D tracklets, the detector's
short left-right swaps along them undone and single missed detections filled in
(:mod:`closecap.calib.sync_signal`): a swapped or missing person at the nearest frame made
a pair's sub-frame cost jump as the offset crossed half frames. The whole-frame step
compares the detections as they are.

Three steps. (1) Whole frames: every pair's cost over all offsets leaving enough common
frames (nearest frames as they are); the pairs' best offsets give view offsets by least
squares, pairs disagreeing by more than half a frame dropped while every view stays
connected to the reference, then coordinate descent on the sum of all pairs' normalised
costs. ``subframe=False`` stops here. (2) Sub-frame, per pair: the cost every tenth of a
frame within two frames of the pair offset of (1), on one fixed set of frames (those both
views have over that whole window, so nearby offsets compare the same instants), view
``j``'s keypoints sampled between its frames along its 2D tracklets
(:func:`closecap.calib.sync_signal.sample_view`); a quadratic fitted within a frame of the
least cost gives the pair's offset and its curvature. (3) All views at once: the offsets
that best agree with every pair offset (``o_j - o_i fps_j/fps_i = d``), weighted by the
pair's person-frames times its curvature relative to its least cost (a short overlap or a
flat cost counts less; a pair's cost is a mean, so the length of an overlap alone does not
favour it), with a Cauchy loss (iteratively reweighted) so that one biased pair cannot pull
the others. A view with no pair whose cost has
a clear minimum raises :class:`SyncError` (too little motion).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from closecap.calib.sync_cost import Curve, LocalMin, PairCost
from closecap.calib.sync_joint import JointCost, person_groups, refine_continuous, refine_integer
from closecap.calib.sync_signal import (
    RADIUS,
    ViewMotion,
    chains,
    fill_gaps,
    link_people,
    motion,
    next_person,
    sample_view,
    speeds,
    tracks,
    unmirror,
)
from closecap.cameras import Camera, undistort_pixels
from closecap.cameras.epipolar import fundamental_matrix
from closecap.errors import CloseCapError

log = logging.getLogger(__name__)

__all__ = [
    "ViewMotion",
    "PairOffset",
    "SyncResult",
    "SyncError",
    "synchronise",
    "sample_view",
    "next_person",
]

MIN_CONTRAST = 0.08  # a pair's (median - best) / median cost below this: no clear minimum
MIN_MOTION = 0.002  # person sizes per frame (90th percentile): less is standing still
DROP_RESIDUAL = 0.5  # frames: a pair disagreeing more with the solution is dropped
TAU_DIAG = 0.025  # the epipolar distance is truncated at this fraction of the image diagonal
ROBUST_SCALE = 0.25  # frames: the Cauchy loss scale of the joint sub-frame solution


class SyncError(CloseCapError):
    """The views cannot be synchronised (too little motion, too few frames)."""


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


# ---- view offsets from pair offsets ----------------------------------------------------------
def _joint_integer(V, ref, curves: list[Curve], rhos, start: np.ndarray) -> np.ndarray:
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


def _solve(
    V: int,
    ref: int,
    pairs: Sequence[PairOffset],
    rhos: np.ndarray,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """View offsets from pair offsets (o_j - rho_ij o_i = d, o_ref = 0): least squares
    weighted by ``weights`` (default the pairs' contrast)."""
    free = [v for v in range(V) if v != ref]
    col = {v: c for c, v in enumerate(free)}
    if weights is None:
        weights = np.array([max(p.contrast, 1e-6) for p in pairs])
    A = np.zeros((len(pairs), len(free)))
    y = np.zeros(len(pairs))
    for r, p in enumerate(pairs):
        w = np.sqrt(weights[r])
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


def _residuals(pairs: Sequence[PairOffset], offsets: np.ndarray, rhos: np.ndarray) -> np.ndarray:
    """Each pair offset minus the one the view offsets give (frames of j)."""
    return np.array([p.offset - (offsets[p.j] - rhos[p.i, p.j] * offsets[p.i]) for p in pairs])


def _joint_subframe(
    V: int, ref: int, pairs: Sequence[PairOffset], rhos: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """View offsets from sub-frame pair offsets: least squares with the pairs' ``weights``
    and a Cauchy loss of scale :data:`ROBUST_SCALE` frames (iteratively reweighted)."""
    offsets = _solve(V, ref, pairs, rhos, weights)
    for _ in range(30):
        r = _residuals(pairs, offsets, rhos)
        new = _solve(V, ref, pairs, rhos, weights / (1.0 + (r / ROBUST_SCALE) ** 2))
        if np.abs(new - offsets).max() < 1e-4:
            return new
        offsets = new
    return offsets


def _pair_weight(m: LocalMin) -> float:
    """A pair offset's weight in the joint solution: its person-frames times the curvature
    of its cost relative to the least cost (per frame^2)."""
    return m.n * m.a / max(m.c, 1e-9)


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
    joint: bool = False,
) -> SyncResult:
    """Per-view time offsets (frames of each view; see the module docstring).

    views: the keypoints of each view over its own frames. cams: the camera of each view
    (same order) for the epipolar method; None: keypoint speeds. reference: index of the
    view with offset 0. max_offset: largest |offset| searched, in frames of the reference
    (default: anything leaving ``min_overlap`` common frames). subframe: refine to a
    fraction of a frame (else whole frames). min_overlap: frames two views must share at
    an offset (default a third of the shorter view, at least 10). joint: with cameras and
    three or more views, refine by the joint triangulation cost over all views instead
    (:mod:`closecap.calib.sync_joint`; measured less accurate than the pairwise cost on
    real detections, BENCHMARKS.md).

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
        # the detector's left-right swaps undone and missed detections filled in along
        # each view's 2D tracklets before anything is sampled from them
        # (the whole-frame search compares the detections as they are)
        links = link_people(vm)
        vm, nxt = fill_gaps(unmirror(vm, links), links)
        entry = {"xy": vm.xy, "conf": vm.conf, "chains": chains(nxt, RADIUS), "tid": tracks(nxt)}
        entry |= {"raw_xy": xy, "raw_conf": conf}
        if method == "speed":
            entry["speed"] = speeds(vm, nxt)
        data.append(entry)
    still = [views[v].name for v in range(V) if motion(data[v]["xy"], data[v]["conf"]) < MIN_MOTION]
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
    curves: list[Curve] = []
    work: dict[tuple[int, int], PairCost] = {}
    for i in range(V):
        for j in range(i + 1, V):
            Fm = fundamental_matrix(cams[i], cams[j]) if cams is not None else None
            Fi, Fj = views[i].num_frames, views[j].num_frames
            ov = min_overlap or max(10, min(Fi, Fj) // 3)
            pr = PairCost(views, data, i, j, method, Fm, tau, ov)
            lo, hi = -(Fi - 1) * pr.rho + ov - 1, Fj - ov
            if max_offset is not None:
                lim = 2 * max_offset * views[j].fps / views[reference].fps
                lo, hi = max(lo, -lim), min(hi, lim)
            found = pr.curve(lo, hi)
            if found is None:
                continue
            grid, cost = found
            k = int(np.argmin(cost))
            c = Curve(i, j, grid, cost, pr.cost(grid[k], smooth=False)[1])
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
    jc = None
    if joint and cams is not None and V >= 3:
        groups = person_groups(data, cams, whole, rhos, tau)
        if groups.count:
            jc = JointCost(views, data, cams, groups, reference)
            whole = refine_integer(jc, whole)
    used = [
        PairOffset(c.i, c.j, whole[c.j] - rhos[c.i, c.j] * whole[c.i], c.contrast, c.frames)
        for c in curves
    ]
    offsets = whole
    if subframe and jc is not None:
        offsets = refine_continuous(jc, whole)
    elif subframe:  # each pair's minimum near the whole-frame solution, then all views at once
        mins = [(c, work[c.i, c.j].local(p.offset)) for c, p in zip(curves, used, strict=True)]
        sub = [PairOffset(c.i, c.j, m.offset, c.contrast, m.n) for c, m in mins if m is not None]
        if len(_connected(V, reference, sub)) == V:
            weights = np.array([_pair_weight(m) for _, m in mins if m is not None])
            offsets = _joint_subframe(V, reference, sub, rhos, weights)
            used = sub
        else:  # a view whose pairs have no sub-frame minimum: whole frames
            log.warning("sync: no sub-frame minimum for some view pairs; whole frames kept")
    residual = np.zeros(V)
    for p, r in zip(used, np.abs(_residuals(used, offsets, rhos)), strict=True):
        residual[p.i] = max(residual[p.i], r)
        residual[p.j] = max(residual[p.j], r)
    offsets = np.asarray(offsets, dtype=float).copy()
    offsets[reference] = 0.0
    return SyncResult(
        tuple(v.name for v in views), reference, offsets + 0.0, method, tuple(used), residual
    )
