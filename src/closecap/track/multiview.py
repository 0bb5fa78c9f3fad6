"""The geometric tracker: per-frame multi-view association + 3D track continuity.

One :meth:`GeometricTracker.step` per frame:

1. stack the detections and undistort them once;
2. seed one cluster per recently seen track with the detections its predicted
   skeleton explains in each view (per-view Hungarian on reprojection costs,
   where leaving a track without a detection has a price: a false positive
   next to a person whose own detection is missing is not taken);
3. cluster the remaining detections (greedy average linkage, one per view,
   cycle-consistent) and let them join seeded clusters that miss their view
   (epipolar costs are computed only for pairs involving these detections);
4. triangulate all clusters in one robust call, then re-assign every view's
   detections to the triangulated skeletons (per-view Hungarian on reprojection
   costs: the 3D consistency check that undoes wrong merges) and triangulate
   the final clusters; a cluster with most of its views left/right swapped is
   swapped back as a whole (the detector's labels outvote a mirrored reference), and a
   person seen by two views has the two views' left/right pairing and its facing checked
   over time (:mod:`closecap.track.sides`);
5. drop people seen by too few views or outside the capture volume, and give
   identities through :class:`~closecap.track.tracks3d.TrackSet`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from closecap.cameras import Rig
from closecap.keypoints import COCO23_FLIP
from closecap.track.appearance import box_histogram
from closecap.track.config import TrackConfig
from closecap.track.geometric import (
    FlatDetections,
    cluster_detections,
    epipolar_costs,
    flatten_detections,
    oriented,
    reprojection_costs,
    swap_pairs,
    view_blocks,
)
from closecap.track.hungarian import BIG
from closecap.track.sides import (
    EVIDENCE_GATE,
    FACING_GATE,
    LABEL_PRIOR,
    facing,
    log_ratio,
    pair_costs,
    update_evidence,
)
from closecap.track.skeleton import (
    gather_views,
    pelvis,
    plausible,
    triangulate_people,
)
from closecap.track.tracks3d import TrackSet
from closecap.types import FrameDetections, FrameTracks, TrackedPerson


def assign_per_view(cost: np.ndarray, det: FlatDetections, gate: float) -> list[list[int]]:
    """Per-view Hungarian between P people and the detections; (P, N) cost.

    The V independent problems are solved as one block-diagonal assignment
    (rows = (person, view) pairs; a row may only take a detection of its
    view), which is the same optimum in a single solver call. Only pairs with
    ``cost < gate`` may match, and leaving a row unmatched costs ``gate`` (see
    :func:`~closecap.track.hungarian.assign_min_cost`, ``unmatched``).
    Returns P lists of flat detection indices (at most one per view).
    """
    P = cost.shape[0]
    out: list[list[int]] = [[] for _ in range(P)]
    N = det.n
    if P == 0 or N == 0:
        return out
    # the views with detections (computed once per frame for FlatDetections)
    views, in_view = det.view_blocks if isinstance(det, FlatDetections) else view_blocks(det.view)
    R = P * len(views)
    ok = in_view & (np.isfinite(cost) & (cost < gate))[:, None]  # (P, Vn, N) admissible
    okr = ok.reshape(R, N)
    if okr.sum(1).max() <= 1 and okr.sum(0).max() <= 1:
        # no two admissible pairs share a row or a detection: taking every one of them
        # (each costs less than leaving its row unmatched) is the unique optimum
        rows, cols = np.nonzero(okr)
    else:
        # rows (person, view); columns: the detections, then one "unmatched" column per row
        c = np.full((R, N + R), BIG)
        np.copyto(c[:, :N].reshape(P, len(views), N), cost[:, None], where=ok)
        c.reshape(-1)[N + np.arange(R) * (N + R + 1)] = gate
        rows, cols = linear_sum_assignment(c)
        keep = (cols < N) & (c[rows, cols] < BIG)
        rows, cols = rows[keep], cols[keep]
    for r, col in zip((rows // len(views)).tolist(), cols.tolist(), strict=True):
        out[r].append(col)
    return out


def _flat(clusters: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """(M,) cluster index and (M,) detection of every member of ``clusters``."""
    owner = np.array([k for k, mem in enumerate(clusters) for _ in mem], dtype=int)
    return owner, np.array([m for mem in clusters for m in mem], dtype=int)


@dataclass(frozen=True)
class Sides:
    """What a track's two-view clusters said about its left and right, carried to the
    next frame (:mod:`closecap.track.sides`).

    views: the two views the evidence is about; evidence: the accumulated log cost ratio
    of the track's pairing of them over the swapped pairing (> ``EVIDENCE_GATE``: the
    pairing is the swapped one); facing: the accumulated :func:`~closecap.track.sides.facing`
    (< ``FACING_GATE``: the person is mirrored).
    """

    views: tuple[int, int]
    evidence: float
    facing: float


def in_volume(points3d: np.ndarray, volume) -> np.ndarray:
    """(P,) True where the pelvis lies inside ``volume`` (or no volume is set)."""
    if volume is None or len(points3d) == 0:
        return np.ones(len(points3d), dtype=bool)
    c = pelvis(points3d)
    lo, hi = np.asarray(volume[:3]), np.asarray(volume[3:])
    return np.isfinite(c).all(-1) & (c >= lo).all(-1) & (c <= hi).all(-1)


class GeometricTracker:
    """Stateful wrapper over the pure steps; ``temporal=False`` gives mode "none"."""

    def __init__(self, rig: Rig, config: TrackConfig, temporal: bool = True):
        self.rig = rig
        self.config = config
        self.temporal = temporal
        self.tracks = TrackSet(config)
        self.sides: dict[int, Sides | None] = {}  # track key -> its left/right evidence

    def associate(
        self,
        det: FlatDetections,
        pred: np.ndarray,
        sides: list[Sides | None] | None = None,
    ) -> tuple[list[list[int]], int, np.ndarray, FlatDetections, np.ndarray, list[Sides | None]]:
        """Clusters of flat detections for one frame.

        pred: (T, K, 4) predicted skeletons of the recent tracks (T may be 0); sides:
        their :class:`Sides` (None: nothing carried).
        Returns the clusters (the first ``T`` belong to the tracks, possibly
        empty), T, their triangulated skeletons (P, K, 4), the detections with
        left and right sides swapped where that agrees with them (:func:`oriented`),
        per cluster the number of views that fit its skeleton within
        ``epipolar_threshold`` (the tighter gate new people must pass), and per
        cluster its :class:`Sides` (None for clusters not of two views).
        """
        cfg = self.config
        flips = cfg.fix_left_right
        T = len(pred)
        seeds: list[list[int]] = []
        orient = np.zeros(det.n, dtype=bool)
        seeded_det = np.zeros(det.n, dtype=bool)
        if T:
            rep, rep_flip = reprojection_costs(
                pred, det, self.rig, cfg.epipolar_clip, cfg.min_shared_keypoints, flips
            )
            seeds = assign_per_view(rep, det, cfg.reprojection_threshold)
            owner, members = _flat(seeds)
            orient[members] = rep_flip[owner, members]
            seeded_det[members] = True
        # Epipolar costs are needed only for pairs involving detections no track
        # explains: seeded clusters never merge, and their members were checked against
        # the 3D prediction (and are checked again against the triangulation below).
        epi, epi_flip = epipolar_costs(
            det,
            self.rig,
            cfg.epipolar_clip,
            cfg.min_shared_keypoints,
            flips,
            rows=np.flatnonzero(~seeded_det),
        )
        nonempty = [i for i, s in enumerate(seeds) if s]
        clusters = cluster_detections(
            epi, det.view, cfg.epipolar_threshold, seeds=[seeds[i] for i in nonempty]
        )
        seeded = [clusters[k] for k in range(len(nonempty))]
        rest = [c for c in clusters[len(nonempty) :] if len(c) >= 2]
        full: list[list[int]] = [[] for _ in range(T)]
        for k, i in enumerate(nonempty):
            full[i] = seeded[k]
        full += rest
        multi = [c if len(c) >= 2 else [] for c in full]
        seeded_set = {m for mem in seeds for m in mem}
        # Orient each cluster's new members like a reference member: the seed's first
        # detection, or the member agreeing unswapped with the most others.
        for k, mem in enumerate(multi):
            if not mem:
                continue
            if k < T and seeds[k]:
                ref = seeds[k][0]
            else:
                sub = epi_flip[np.ix_(mem, mem)]
                ref = mem[int(np.argmin(sub.sum(1)))]
            new = [m for m in mem if m not in seeded_set]
            if new:
                orient[new] = orient[ref] ^ epi_flip[ref, new]
        det_o = oriented(det, orient)
        X = self.triangulate(det_o, multi)
        # 3D consistency: re-assign each view's detections to the skeletons.
        rep, rep_flip = reprojection_costs(
            X, det, self.rig, cfg.epipolar_clip, cfg.min_shared_keypoints, flips
        )
        final = assign_per_view(rep, det, cfg.reprojection_threshold)
        final = [sorted(c) if len(c) >= 2 else [] for c in final]
        new_orient = np.zeros(det.n, dtype=bool)
        owner, members = _flat(final)
        new_orient[members] = rep_flip[owner, members]
        # views that fit the skeleton tightly: the evidence a new person needs
        strong = np.bincount(
            owner, weights=rep[owner, members] < cfg.epipolar_threshold, minlength=len(final)
        ).astype(int)
        if not (final == [sorted(c) for c in multi] and (new_orient == orient).all()):
            det_o = oriented(det, new_orient)  # else nothing moved: the skeletons stand
            X = self.triangulate(det_o, final)
        wrong = np.zeros(len(final), dtype=bool)
        if flips and len(members):
            # Swapping every view of a person alike agrees as well as swapping none: a
            # cluster whose views are mostly swapped carries its reference's (a track's,
            # or a new person's first view's) mirrored labels; the detector's own labels,
            # right in most views, win (a person's first frame with one of two views
            # swapped is otherwise mirrored for good).
            sizes = np.bincount(owner, minlength=len(final))
            swapped = np.bincount(owner, weights=new_orient[members], minlength=len(final))
            wrong = 2 * swapped > sizes
            if wrong.any():
                new_orient[members] ^= wrong[owner]
                det_o = oriented(det, new_orient)
                perm = np.asarray(COCO23_FLIP[: X.shape[1]])
                X = np.where(wrong[:, None, None], X[:, perm], X)
        out_sides: list[Sides | None] = [None] * len(final)
        if flips:
            prior = (sides or []) + [None] * (len(final) - len(sides or []))
            X, new_orient, out_sides = self.settle_sides(det, final, X, new_orient, wrong, prior)
            det_o = oriented(det, new_orient)
        if flips and cfg.fix_limb_pairs:  # single left/right pairs (e.g. wrists) in one view
            det_s = swap_pairs(det_o, owner, members, X, self.rig)
            if det_s is not det_o:
                return final, T, self.triangulate(det_s, final), det_s, strong, out_sides
        return final, T, X, det_o, strong, out_sides

    def settle_sides(
        self,
        det: FlatDetections,
        clusters: list[list[int]],
        X: np.ndarray,
        orient: np.ndarray,
        mirrored: np.ndarray,
        prior: list[Sides | None],
    ) -> tuple[np.ndarray, np.ndarray, list[Sides | None]]:
        """Check the left/right pairing and the facing of the two-view clusters.

        det: the frame's detections as detected; clusters, X (P, K, 4): the clusters and
        their skeletons; orient: (N,) the detections swapped so far; mirrored: (P,) the
        clusters just swapped as a whole against their track's orientation; prior: per
        cluster the :class:`Sides` of the track it continues (None: none).
        A cluster whose accumulated pairing evidence passes ``EVIDENCE_GATE`` has one of
        its views swapped: the one that leaves fewer views swapped against the
        detector's labels, else the one that makes it face forward. Then a person whose
        accumulated facing (counted while the evidence is negative, the pairing right) is
        below ``FACING_GATE`` is swapped as a whole, and so is a new
        one (no history) facing backwards with one view swapped against the detector (a
        tie the detector's labels cannot break). Returns the
        skeletons, the orientation and the clusters' :class:`Sides` (None for other
        clusters).
        """
        out: list[Sides | None] = [None] * len(clusters)
        two = [k for k, mem in enumerate(clusters) if len(mem) == 2]
        if not two:
            return X, orient, out
        cfg = self.config
        a = np.array([clusters[k][0] for k in two])
        b = np.array([clusters[k][1] for k in two])
        views = [(int(det.view[i]), int(det.view[j])) for i, j in zip(a, b, strict=True)]
        ev0, fa0 = np.zeros(len(two)), np.zeros(len(two))
        fresh = np.ones(len(two), dtype=bool)
        for i, (k, vw) in enumerate(zip(two, views, strict=True)):
            old = prior[k]
            if old is not None and old.views == vw:  # evidence about the same two views
                ev0[i], fa0[i], fresh[i] = old.evidence, old.facing, False
        fa0 = np.where(mirrored[two], -fa0, fa0)
        costs = pair_costs(
            oriented(det, orient), self.rig, a, b, cfg.epipolar_clip, cfg.min_shared_keypoints
        )
        # the detector's labels are right more often than not: a pairing that swaps one
        # view against them is a little less likely than the detector's own
        alone = orient[a] != orient[b]
        evidence = update_evidence(ev0, log_ratio(costs) + np.where(alone, 1, -1) * LABEL_PRIOR)
        perm = np.asarray(COCO23_FLIP[: X.shape[1]])
        orient = orient.copy()
        X = X.copy()
        repaired = evidence > EVIDENCE_GATE
        if repaired.any():
            # re-pair by swapping a (or b); b instead gives the mirror image
            rows = np.flatnonzero(repaired)
            orient[a[rows]] ^= True
            ks = [two[r] for r in rows]
            X[ks] = self.triangulate(oriented(det, orient), [clusters[k] for k in ks])
            swaps_a = orient[a[rows]].astype(int) + orient[b[rows]]
            c = facing(X[ks])
            use_b = (swaps_a == 2) | ((swaps_a == 1) & (c < 0))
            for r, k, ub in zip(rows, ks, use_b, strict=True):
                if ub:
                    orient[a[r]] ^= True
                    orient[b[r]] ^= True
                    X[k] = X[k][perm]
            evidence[rows] = -evidence[rows]
            fa0[rows] = 0.0  # the facing of a partly mirrored skeleton says nothing
        # the facing of a skeleton whose pairing is in doubt (a partly mirrored one) says
        # nothing: it counts only while the evidence holds the pairing right
        now = np.where(evidence < 0, np.nan_to_num(facing(X[two])), 0.0)
        face = update_evidence(fa0, now)
        # without a history, one view of two against the detector is either view alike:
        # the facing alone chooses
        tie = fresh & (orient[a] != orient[b]) & (now < 0)
        for i in np.flatnonzero((face < FACING_GATE) | tie).tolist():
            orient[a[i]] ^= True
            orient[b[i]] ^= True
            X[two[i]] = X[two[i]][perm]
            face[i] = -face[i]
        for i, k in enumerate(two):
            out[k] = Sides(views[i], float(evidence[i]), float(face[i]))
        return X, orient, out

    def triangulate(
        self, det: FlatDetections, clusters: list[list[int]], iterations: int = 1
    ) -> np.ndarray:
        """(P, K, 4) robust skeletons of the clusters (see ``TrackConfig.triangulation``)."""
        V = len(self.rig)
        if self.config.triangulation == "ransac":
            people = gather_views(det.keypoints, det.view, clusters, V)
            return triangulate_people(self.rig, people, self.config.outlier_px)[0]
        P, K = len(clusters), det.keypoints.shape[1]
        # the (point, view) layout of trimmed triangulation, filled in one assignment
        xy = np.zeros((P, K, V, 2))
        w = np.zeros((P, K, V))
        owner, members = _flat(clusters)
        if len(members):
            views = det.view[members]
            xy[owner, :, views] = det.normalized[members]
            w[owner, :, views] = det.keypoints[members, :, 2]
        X, _ = self.rig.triangulate_normalized(
            xy.reshape(P * K, V, 2),
            w.reshape(P * K, V),
            "trimmed",
            self.config.outlier_px,
            iterations=iterations,
            layout="points",
        )
        # xyz and quality 0 where not triangulated (the quality is finite, in [0, 1])
        return np.where(X[:, 3:] > 0, X, 0.0).reshape(P, K, 4)

    def step(self, frame: FrameDetections, images=None) -> FrameTracks:
        cfg = self.config
        V = len(self.rig)
        det = flatten_detections(frame.views, self.rig, cfg.min_keypoint_conf)
        if self.temporal:
            track_ids, pred = self.tracks.predictions(frame.frame)
        else:
            track_ids, pred = [], np.zeros((0, 0, 4))
        carried = [self.sides.get(t) for t in track_ids]
        clusters, T, X, det, strong, sides = self.associate(det, pred, carried)
        # per-cluster flags as Python lists: a handful of clusters, cheaper than arrays
        inside = in_volume(X, cfg.volume).tolist()
        keep = [len(c) >= cfg.min_views and v for c, v in zip(clusters, inside, strict=True)]
        need = min(cfg.min_views_new, V)
        may_start = [k and s >= need for k, s in zip(keep, strong.tolist(), strict=True)]
        # the shape check matters only for would-be new people, not for the tracks' clusters
        first_new = T if self.temporal else 0
        check = [p for p, m in enumerate(may_start) if m and p >= first_new]
        if check:
            for p, good in zip(check, plausible(X[check]).tolist(), strict=True):
                may_start[p] = good
        if self.temporal:
            seed_ids = [track_ids[p] if p < T else -1 for p in range(len(clusters))]
            app = None
            if images is not None and cfg.use_appearance:
                app = [
                    _cluster_histogram(det, c, frame, images) if k else None
                    for c, k in zip(clusters, keep, strict=True)
                ]
            idx = [p for p in range(len(clusters)) if keep[p]]
            starts = np.array([may_start[p] for p in idx], dtype=bool)
            ids_kept = self.tracks.assign(
                X[idx],
                [seed_ids[p] for p in idx],
                starts,
                frame.frame,
                None if app is None else [app[p] for p in idx],
            )
            ids = [-1] * len(clusters)
            for p, key in zip(idx, ids_kept, strict=True):
                ids[p] = self.tracks.public_id(key) if key >= 0 else -1
                if key >= 0:
                    self.sides[key] = sides[p]
            if len(self.sides) > 2 * len(self.tracks.tracks) + 8:  # forget forgotten tracks
                self.sides = {k: v for k, v in self.sides.items() if k in self.tracks.tracks}
        else:
            order = sorted(
                (p for p in range(len(clusters)) if may_start[p]),
                key=lambda p: min(clusters[p]),
            )
            ids = [-1] * len(clusters)
            for rank, p in enumerate(order):
                ids[p] = rank
        people = []
        for p, tid in enumerate(ids):
            if tid < 0:
                continue
            people.append(make_person(tid, clusters[p], det, X[p], V))
        people.sort(key=lambda q: q.id)
        return FrameTracks(frame=frame.frame, people=tuple(people))


def make_person(tid: int, members: list[int], det: FlatDetections, X: np.ndarray, V: int):
    """Build the :class:`TrackedPerson` record of one cluster."""
    K = det.keypoints.shape[1]
    di = np.full(V, -1, dtype=int)
    k2 = np.zeros((V, K, 3))
    if members:
        rows = np.array(members)
        views = det.view[rows]
        di[views] = det.index[rows]
        k2[views] = det.keypoints[rows]
    return TrackedPerson(id=int(tid), detection_index=di, keypoints2d=k2, keypoints3d=X.copy())


def _cluster_histogram(det: FlatDetections, members, frame: FrameDetections, images):
    hs = [
        box_histogram(images[det.view[m]], frame.views[det.view[m]][det.index[m]])
        for m in members
        if images[det.view[m]] is not None  # a frame that failed to decode
    ]
    found = [h for h in hs if h is not None]
    if not found:
        return None
    h = np.mean(found, axis=0)
    return h / max(h.sum(), 1e-12)
