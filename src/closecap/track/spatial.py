"""The paper's spatio-temporal tracker (mode "paper") and its temporal-only ablation.

Start frame: the reference view (the first with ``N_p`` detections) labels
its people ``0..N_p-1`` left to right; every other view is labelled by the
Hungarian maximum of the cross-view box similarity Eq. 5 summed over the
views labelled so far (the cross-view evidence of :mod:`closecap.track.matching`
standing in for DeepMatching). With no images (mode "temporal" only), the start
frame is labelled by the geometric epipolar costs instead.

Later frames: per-view temporal tracking (:mod:`closecap.track.temporal`,
Eq. 1-4); then, in mode "paper", spatial tracking: every label of every view
is verified with Eq. 6 (``K_s``: mean over the other views of the share of
the box's evidence matched into the same label's box there, >= epsilon), and
a view with a failing label, or with a detection left unlabelled that passes
Eq. 6 for a label better than the label's own pose there, is relabelled one
label at a time by the greedy maximum of Eq. 7 (``H_s``) over all its detections.
"""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np

from closecap.cameras import Rig
from closecap.keypoints import COCO23_FLIP
from closecap.track import matching, orb
from closecap.track.config import TrackConfig
from closecap.track.geometric import epipolar_costs, flatten_detections
from closecap.track.hungarian import assign_max_score, assign_min_cost, greedy_max_score
from closecap.track.skeleton import triangulate_people
from closecap.track.temporal import Slot, temporal_scores, temporal_step
from closecap.types import FrameDetections, FrameTracks, TrackedPerson

log = logging.getLogger(__name__)


def _boxes(people) -> np.ndarray:
    return np.array([p.bbox() for p in people], dtype=float).reshape(-1, 4)


def _kps(people, K: int) -> np.ndarray:
    return np.array([np.asarray(p.keypoints, float)[:K] for p in people]).reshape(-1, K, 3)


class SpatioTemporalTracker:
    """Stateful per-view slots; ``spatial=False`` is mode "temporal"."""

    def __init__(self, rig: Rig, config: TrackConfig, spatial: bool, num_keypoints: int = 23):
        self.rig = rig
        self.config = config
        self.spatial = spatial
        self.K = num_keypoints
        self.slots: list[list[Slot]] | None = None
        self.prev_feats: list[orb.Features | None] = [None] * len(rig)
        self.relabels = 0  # views relabelled by Eq. 7 (diagnostics)
        self.checks = 0
        self.F = rig.F  # F[a, b]: x_b^T F x_a = 0 for ideal pixels

    # ------------------------------------------------------------------ frames
    def step(self, fd: FrameDetections, images=None) -> FrameTracks:
        cfg = self.config
        V = len(self.rig)
        kps = [_kps(people, self.K) for people in fd.views]
        for k in kps:
            k[..., 2] = np.where(k[..., 2] >= cfg.min_keypoint_conf, k[..., 2], 0.0)
        boxes = [_boxes(people) for people in fd.views]
        feats: list[orb.Features | None] = [None] * V
        if images is not None:
            feats = [
                orb.detect_features(
                    images[v],
                    np.concatenate([boxes[v], self._slot_boxes(v)]),
                    "orb",
                    cfg.orb_features,
                    cfg.image_scale,
                )
                for v in range(V)
            ]
        cross = None
        if images is not None and (self.slots is None or self.spatial):
            cross = self._cross_view(images, kps, boxes)
        if self.slots is None:
            self.slots = self._start(fd, kps, boxes, cross)
        else:
            for v in range(V):
                sc = temporal_scores(
                    self.slots[v],
                    kps[v],
                    boxes[v],
                    cfg.keypoint_box_frac,
                    self.prev_feats[v],
                    feats[v],
                )
                self.slots[v] = temporal_step(self.slots[v], kps[v], boxes[v], sc, cfg.carry_frames)
            if self.spatial and cross is not None:
                self._spatial(kps, boxes, cross)
        self.prev_feats = feats
        return self._output(fd.frame)

    def _slot_boxes(self, v: int) -> np.ndarray:
        if self.slots is None:
            return np.zeros((0, 4))
        b = [s.box for s in self.slots[v] if s.box is not None]
        return np.array(b, dtype=float).reshape(-1, 4)

    # ------------------------------------------------------------- start frame
    def _num_people(self, fd: FrameDetections) -> int:
        if self.config.num_people is not None:
            return self.config.num_people
        counts = Counter(len(p) for p in fd.views)
        best = max(counts.values())
        return min(n for n, c in counts.items() if c == best)

    def _start(self, fd, kps, boxes, cross: matching.CrossViewEvidence | None) -> list[list[Slot]]:
        V = len(self.rig)
        Np = self._num_people(fd)
        counts = [len(b) for b in boxes]
        ref = next((v for v in range(V) if counts[v] == Np), int(np.argmax(counts)))
        slots = [[Slot() for _ in range(Np)] for _ in range(V)]
        order = np.argsort(boxes[ref][:, 0] + boxes[ref][:, 2])[:Np]
        for lab, d in enumerate(order):
            slots[ref][lab] = Slot(kps[ref][d], boxes[ref][d], int(d), 0)
        labelled = [ref]
        epi = None
        if cross is None:
            det = flatten_detections(fd.views, self.rig, self.config.min_keypoint_conf)
            epi, _ = epipolar_costs(
                det,
                self.rig,
                self.config.epipolar_clip,
                self.config.min_shared_keypoints,
                self.config.fix_left_right,
            )
            flat = {
                (int(v), int(i)): n
                for n, (v, i) in enumerate(zip(det.view, det.index, strict=True))
            }
        for v in sorted(range(V), key=lambda u: -counts[u]):
            if v == ref or counts[v] == 0:
                continue
            if cross is not None:
                score = np.zeros((counts[v], Np))
                for k in labelled:
                    for lab in range(Np):
                        s = slots[k][lab]
                        if s.detection >= 0:
                            score[:, lab] += np.nan_to_num(
                                cross.ratio(v, k, per="b")[:, s.detection]
                            )
                pairs = assign_max_score(score)
            else:
                assert epi is not None  # computed above when there are no cross-view features
                cost = np.zeros((counts[v], Np))
                n = np.zeros((counts[v], Np))
                for k in labelled:
                    for lab in range(Np):
                        s = slots[k][lab]
                        if s.detection >= 0:
                            col = epi[
                                [flat[(v, d)] for d in range(counts[v])], flat[(k, s.detection)]
                            ]
                            ok = np.isfinite(col)
                            cost[ok, lab] += col[ok]
                            n[ok, lab] += 1
                cost = np.where(n > 0, cost / np.maximum(n, 1), np.inf)
                pairs = assign_min_cost(cost, 3 * self.config.epipolar_threshold)
            for d, lab in pairs:
                slots[v][lab] = Slot(kps[v][d], boxes[v][d], int(d), 0)
            labelled.append(v)
        return slots

    # ---------------------------------------------------------------- spatial
    def _cross_view(self, images, kps, boxes) -> matching.CrossViewEvidence:
        cfg = self.config
        return matching.frame_evidence(
            cfg.spatial_matcher,
            images,
            kps,
            boxes,
            self.rig.cameras if cfg.match_epipolar is not None else None,
            self.F,
            cfg.match_epipolar,
            colour_threshold=cfg.part_colour_threshold,
            radius_frac=cfg.part_radius,
            scale=cfg.image_scale,
            nfeatures=cfg.orb_features,
            ratio_test=cfg.ratio_test,
            min_conf=max(cfg.part_min_conf, cfg.min_keypoint_conf),
        )

    def _spatial(self, kps, boxes, cross: matching.CrossViewEvidence) -> None:
        """Eq. 6 verification and Eq. 7 relabelling, view by view.

        A view is relabelled when one of its labels fails Eq. 6, or when a detection the
        temporal step left without a label passes Eq. 6 for a label better than that
        label's pose in the view does (the label's person missed by the temporal step:
        its pose carried by Eq. 4 or taken by a false positive, e.g. when a person comes
        back from behind the other). Eq. 7 then labels the view's poses one at a time,
        all its detections competing; a detection that held no label takes one only
        where it passes Eq. 6 (mean ratio >= epsilon).
        """
        assert self.slots is not None  # after the start frame
        eps = self.config.epsilon
        V = len(self.rig)
        for v in range(V):
            D = len(kps[v])
            if D == 0:
                continue
            score = self._label_scores(v, D, cross)
            Np = len(self.slots[v])
            held = [s.detection for s in self.slots[v]]
            live = [lab for lab in range(Np) if held[lab] >= 0]
            ok_all = True
            for lab in live:  # Eq. 6 on the labels the temporal step gave
                self.checks += 1
                if score[held[lab], lab] < eps:  # K_s = 0 (NaN: no evidence, abstains)
                    ok_all = False
            free = [d for d in range(D) if d not in held]
            current = np.array(
                [score[held[lab], lab] if held[lab] >= 0 else -np.inf for lab in range(Np)]
            )
            current = np.where(np.isnan(current), -np.inf, current)
            for d in free:
                better = (score[d] >= eps) & (score[d] > current)
                if better.any():
                    ok_all = False
            if ok_all:
                continue
            self.relabels += 1
            cand = np.where(np.isnan(score), 0.0, score)
            if free:  # a new detection needs Eq. 6's evidence to take a label
                cand[free] = np.where(score[free] >= eps, score[free], -np.inf)
            old = self.slots[v]
            new: list[Slot | None] = [None] * Np
            for d, lab in greedy_max_score(cand):  # H_s, one label at a time
                new[lab] = Slot(kps[v][d], boxes[v][d], d, 0)
            taken = {s.detection for s in new if s is not None}
            for lab in live:  # a detection left without a label keeps its old one
                d = held[lab]
                if d not in taken and new[lab] is None:
                    new[lab] = Slot(kps[v][d], boxes[v][d], d, 0)
                    taken.add(d)
            self.slots[v] = [
                s if s is not None else (old[lab] if old[lab].detection < 0 else Slot())
                for lab, s in enumerate(new)
            ]

    def _label_scores(self, v: int, D: int, cross: matching.CrossViewEvidence) -> np.ndarray:
        """(D, N_p) the Eq. 6-7 similarity of view v's detections to every label: the mean
        over the other views where the label has a detection (and the pair evidence) of
        the ratio of matched samples; NaN where no view gives evidence."""
        assert self.slots is not None
        Np = len(self.slots[v])
        total = np.zeros((D, Np))
        n = np.zeros((D, Np))
        for k in range(len(self.rig)):
            if k == v:
                continue
            R = None
            for lab in range(Np):
                d = self.slots[k][lab].detection
                if d >= 0:
                    R = cross.ratio(v, k) if R is None else R
                    col = R[:, d]
                    ok = np.isfinite(col)
                    total[ok, lab] += col[ok]
                    n[ok, lab] += 1
        out = np.full((D, Np), np.nan)
        np.divide(total, n, out=out, where=n > 0)
        return out

    # ----------------------------------------------------------------- output
    def _output(self, frame: int) -> FrameTracks:
        V, K = len(self.rig), self.K
        assert self.slots is not None  # after the start frame
        Np = len(self.slots[0]) if self.slots else 0
        k2 = np.zeros((Np, V, K, 3))
        di = np.full((Np, V), -1, dtype=int)
        for v in range(V):
            for p, s in enumerate(self.slots[v]):
                if s.keypoints is not None:
                    k2[p, v] = s.keypoints
                    di[p, v] = s.detection
        if self.config.fix_left_right:  # a person seen from behind is often mirrored
            flip = list(COCO23_FLIP[:K])
            for p in range(Np):
                for vf in np.flatnonzero(
                    matching.left_right_flips(
                        self.rig.cameras,
                        self.F,
                        k2[p],
                        self.config.epipolar_clip,
                        self.config.min_keypoint_conf,
                    )
                ):
                    k2[p, vf] = k2[p, vf][flip]
        X, _ = triangulate_people(self.rig, k2, self.config.outlier_px, "trimmed")
        people = []
        for p in range(Np):
            if ((k2[p, :, :, 2] > 0).any(-1)).sum() >= 2:
                people.append(TrackedPerson(p, di[p], k2[p], X[p]))
        return FrameTracks(frame=frame, people=tuple(people))
