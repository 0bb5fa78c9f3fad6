"""Small synthetic multi-view scenes for the tracker's tests and benchmark.

Not a substitute for :mod:`closecap.eval`'s scenes: a ring of pinhole cameras
around two people in close contact (they circle each other, face to face, a
pelvis-to-pelvis distance of ``gap`` metres), projected with pixel noise,
keypoint drop-outs, shuffled detection order, false positives and an optional
bystander seen by two views only. Ground-truth identities come with it.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from closecap.cameras import Camera, look_at, project
from closecap.types import FrameDetections, Person2D

# Standing template, metres, z up, person facing +y; COCO23 order.
TEMPLATE = np.array(
    [
        [0.00, 0.10, 1.62],
        [-0.03, 0.09, 1.66],
        [0.03, 0.09, 1.66],
        [-0.07, 0.04, 1.64],
        [0.07, 0.04, 1.64],
        [-0.19, 0.00, 1.42],
        [0.19, 0.00, 1.42],
        [-0.24, 0.02, 1.14],
        [0.24, 0.02, 1.14],
        [-0.26, 0.08, 0.88],
        [0.26, 0.08, 0.88],
        [-0.11, 0.00, 0.95],
        [0.11, 0.00, 0.95],
        [-0.12, 0.03, 0.52],
        [0.12, 0.03, 0.52],
        [-0.12, 0.00, 0.08],
        [0.12, 0.00, 0.08],
        [-0.13, 0.16, 0.01],
        [-0.08, 0.15, 0.01],
        [-0.12, -0.05, 0.02],
        [0.13, 0.16, 0.01],
        [0.08, 0.15, 0.01],
        [0.12, -0.05, 0.02],
    ]
)


def ring_cameras(
    n: int,
    radius: float = 4.0,
    height: float = 1.6,
    f: float = 1000.0,
    size: tuple[int, int] = (1280, 960),
    k1: float = 0.0,
) -> list[Camera]:
    """``n`` cameras on a circle looking at (0, 0, 1) (OpenCV convention, z up world)."""
    cams = []
    w, h = size
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([radius * np.cos(a), radius * np.sin(a), height + 0.3 * (i % 2)])
        R, t = look_at(c, (0.0, 0.0, 1.0))
        K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
        dist = np.array([k1, 0.0, 0.0, 0.0])
        cams.append(Camera(f"cam{i:02d}", K, dist, R, t, w, h))
    return cams


def _pose(t: float, phase: float, scale: float) -> np.ndarray:
    """Template with moving arms and legs at time ``t`` (seconds); (23, 3)."""
    X = TEMPLATE.copy() * np.array([1.0, 1.0, scale])
    swing = 0.25 * np.sin(2 * np.pi * 0.8 * t + phase)
    X[[7, 9], 1] += swing * np.array([0.5, 1.0])
    X[[8, 10], 1] -= swing * np.array([0.5, 1.0])
    X[[9, 10], 2] += 0.3 * max(0.0, np.sin(2 * np.pi * 0.3 * t + phase))
    X[[13, 15, 17, 18, 19], 1] -= 0.5 * swing
    X[[14, 16, 20, 21, 22], 1] += 0.5 * swing
    return X


@dataclass(frozen=True)
class SynthScene:
    """frames: the shuffled detections; truth[f][v][i]: ground-truth id of
    ``frames[f].views[v][i]`` (-1 for a false positive, 2 for the bystander);
    points3d: (F, 2, 23, 3) world positions of the two people."""

    cams: list
    frames: list
    truth: list
    points3d: np.ndarray


def close_contact_scene(
    num_views: int = 8,
    num_frames: int = 100,
    gap: float = 0.45,
    noise_px: float = 2.0,
    dropout: float = 0.05,
    false_positive_rate: float = 0.1,
    bystander: bool = False,
    seed: int = 0,
    fps: float = 30.0,
    absent: tuple[int, int] | None = None,
) -> SynthScene:
    """Two people facing each other ``gap`` m apart, circling their midpoint.

    absent: (start, stop) frames during which person 1 leaves (no detections).
    """
    rng = np.random.default_rng(seed)
    cams = ring_cameras(num_views)
    frames, truth, pts = [], [], []
    for f in range(num_frames):
        t = f / fps
        ang = 0.6 * t  # the pair turns slowly
        people = []
        for p in range(2):
            heading = ang + p * np.pi  # face each other
            X = _pose(t, p * 1.3, 1.0 if p == 0 else 0.93)
            c, s = np.cos(heading), np.sin(heading)
            Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            # the template faces +y; rotate so it faces the partner
            Rz = Rz @ np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]])
            centre = -0.5 * gap * np.array([np.cos(heading), np.sin(heading), 0.0])
            people.append(X @ Rz.T + centre + np.array([0.3 * np.sin(0.2 * t), 0.0, 0.0]))
        pts.append(np.stack(people))
        views, tviews = [], []
        for v, cam in enumerate(cams):
            dets, ids = [], []
            for p in range(2):
                if absent is not None and p == 1 and absent[0] <= f < absent[1]:
                    continue
                uv = project(cam, people[p]) + rng.normal(0, noise_px, (23, 2))
                conf = rng.uniform(0.5, 1.0, 23)
                conf[rng.random(23) < dropout] = 0.0
                dets.append(Person2D(np.concatenate([uv, conf[:, None]], 1)))
                ids.append(p)
            if bystander and v in (0, 1):
                B = _pose(t, 2.0, 0.97) + np.array([2.2, -0.8 + 0.01 * f, 0.0])
                uv = project(cam, B) + rng.normal(0, noise_px, (23, 2))
                dets.append(Person2D(np.concatenate([uv, np.full((23, 1), 0.8)], 1)))
                ids.append(2)
            if rng.random() < false_positive_rate:
                x0 = rng.uniform(0, cam.width - 200, 2)
                uv = x0 + rng.uniform(0, 200, (23, 2))
                dets.append(Person2D(np.concatenate([uv, rng.uniform(0.2, 0.6, (23, 1))], 1)))
                ids.append(-1)
            order = rng.permutation(len(dets))
            views.append(tuple(dets[i] for i in order))
            tviews.append([ids[i] for i in order])
        frames.append(FrameDetections(frame=f, views=tuple(views)))
        truth.append(tviews)
    return SynthScene(cams, frames, truth, np.stack(pts))


def identity_stats(tracks, truth) -> dict:
    """Per-detection identity accuracy and identity switches of tracker output.

    The map from track ids to true ids is the majority vote over all frames.
    Returns dict(correct_fraction, switches, assigned_fraction, false_merges):
    the fraction of true-person detections labelled with their person's track,
    switches = changes of the track id given to a true person in a view
    between consecutive labelled frames, false_merges = false positives or
    bystander detections that were assigned to a participant's track.
    """

    votes: dict[int, Counter] = {}
    labels = []  # (frame, view, true, track)
    for ft, tv in zip(tracks, truth, strict=True):
        for person in ft.people:
            for v, di in enumerate(person.detection_index):
                if di >= 0:
                    gt = tv[v][di]
                    labels.append((ft.frame, v, gt, person.id))
                    votes.setdefault(person.id, Counter())[gt] += 1
    owner = {tid: c.most_common(1)[0][0] for tid, c in votes.items()}
    total = sum(1 for tv in truth for ids in tv for g in ids if g in (0, 1))
    correct = sum(1 for _, _, g, tid in labels if g in (0, 1) and owner[tid] == g)
    assigned = sum(1 for _, _, g, _ in labels if g in (0, 1))
    false_merges = sum(1 for _, _, g, tid in labels if g not in (0, 1) and owner[tid] in (0, 1))
    last: dict[tuple[int, int], int] = {}
    switches = 0
    for _, v, g, tid in sorted(labels):
        if g not in (0, 1):
            continue
        if (v, g) in last and last[(v, g)] != tid:
            switches += 1
        last[(v, g)] = tid
    return dict(
        correct_fraction=correct / max(total, 1),
        switches=switches,
        assigned_fraction=assigned / max(total, 1),
        false_merges=false_merges,
    )
