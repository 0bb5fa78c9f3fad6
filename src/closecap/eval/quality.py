"""Quality of a fit without ground truth: what a real take allows to measure.

- Silhouette precision and recall (:func:`silhouette_scores`): per view, the fitted
  bodies are z-buffered (:func:`closecap.eval.occlusion.depth_buffers`); a person's
  precision is the fraction of its visible rendered pixels on foreground; its recall the
  fraction of *its* foreground that its rendering covers, where a foreground pixel is
  the person's whose visible rendering is nearest (within ``reach`` times the person's
  rendered height; farther foreground is clutter and counts for no one).
- Leave-one-view-out error (:func:`leave_one_view_out`): the sequence fitted without
  view v, its keypoints projected into v, the median distance (pixels) to v's
  detections (confidence >= ``min_conf``).
- Motion (:func:`motion_stats`): joint speed percentiles (m/s) between consecutive
  frames and the largest frame-to-frame jump (m).
- Fitted heights (:func:`body_height`): the extent of the rest mesh (metres).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import cv2
import numpy as np

from closecap.cameras import project
from closecap.eval.occlusion import depth_buffers
from closecap.fit.sequence import fit_sequence


def silhouette_scores(
    cam, foreground: np.ndarray, people: dict[int, np.ndarray], faces, reach: float = 0.1
) -> dict[int, tuple[float, float]]:
    """{person id: (precision, recall)} in one view (NaN where undefined).

    foreground: (h, w) mask of the distorted image at any scale of the camera's
    resolution; people: {id: vertices (N, 3) world metres}; faces (F, 3).
    """
    fg = np.asarray(foreground) > 0
    scale = fg.shape[1] / cam.width
    ids = list(people)
    if not ids:
        return {}
    depth = depth_buffers(cam, [people[i] for i in ids], faces, scale)
    if depth.shape[1:] != fg.shape:
        fg = cv2.resize(fg.astype(np.uint8), depth.shape[:0:-1], cv2.INTER_NEAREST) > 0
    near = np.argmin(depth, axis=0)
    seen = np.isfinite(depth.min(axis=0))
    dists = []
    for k in range(len(ids)):
        own = seen & (near == k)
        d = cv2.distanceTransform((~own).astype(np.uint8), cv2.DIST_L2, 5) if own.any() else None
        dists.append(np.full(fg.shape, np.inf, np.float32) if d is None else d)
    dist = np.stack(dists)
    owner = np.argmin(dist, axis=0)
    out = {}
    for k, pid in enumerate(ids):
        own = seen & (near == k)
        n = int(own.sum())
        if n == 0:
            out[pid] = (float("nan"), float("nan"))
            continue
        rows = np.flatnonzero(own.any(axis=1))
        limit = reach * (rows[-1] - rows[0] + 1)
        mine = fg & (owner == k) & (dist[k] <= limit)
        prec = float((own & fg).sum() / n)
        rec = float((own & mine).sum() / mine.sum()) if mine.any() else float("nan")
        out[pid] = (prec, rec)
    return out


def motion_stats(keypoints: np.ndarray, present: np.ndarray, fps: float) -> dict[str, float]:
    """Speeds of a person's keypoints (T, K, 3) metres over frames where ``present`` (T,)
    for two consecutive frames: p50, p95, p99 and max speed (m/s), the largest jump (m)
    and its frame (the later one)."""
    X = np.asarray(keypoints, float)
    pr = np.asarray(present, bool)
    both = pr[1:] & pr[:-1]
    step = np.linalg.norm(np.diff(X, axis=0), axis=-1)[both]  # (n, K)
    return step_stats(step, np.flatnonzero(both) + 1, fps)


def step_stats(step: np.ndarray, frames: np.ndarray, fps: float) -> dict[str, float]:
    """:func:`motion_stats` of the keypoints' steps (n, K) metres between consecutive
    present frames, ``frames`` (n,) the later frame's index of each."""
    if step.size == 0:
        nan = float("nan")
        return {"p50": nan, "p95": nan, "p99": nan, "max": nan, "jump_m": nan, "jump_frame": -1}
    speed = step * fps
    i = int(np.argmax(step.max(axis=1)))
    return {
        "p50": float(np.percentile(speed, 50)),
        "p95": float(np.percentile(speed, 95)),
        "p99": float(np.percentile(speed, 99)),
        "max": float(speed.max()),
        "jump_m": float(step.max()),
        "jump_frame": int(frames[i]),
    }


def body_height(model, betas: np.ndarray) -> float:
    """Height (m) of a shape: the largest axis extent of its rest mesh."""
    return float(np.ptp(model.rest_mesh(np.asarray(betas, float)), axis=0).max())


def projection_error(cam, keypoints3d: np.ndarray, detections: np.ndarray, min_conf: float = 0.3):
    """Distances (n,) in pixels between fitted keypoints (K, 3) projected into ``cam``
    and the detections (K, 3: x, y, confidence) with confidence >= ``min_conf``."""
    det = np.asarray(detections, float)
    ok = det[:, 2] >= min_conf
    if not ok.any():
        return np.zeros(0)
    uv = project(cam, np.asarray(keypoints3d, float)[ok])
    return np.linalg.norm(uv - det[ok, :2], axis=1)


def drop_view(tracks, view: int):
    """FrameTracks with view ``view``'s 2D keypoints removed (confidence 0)."""
    out = []
    for ft in tracks:
        people = []
        for p in ft.people:
            k = np.array(p.keypoints2d, float, copy=True)
            k[view, :, 2] = 0.0
            people.append(replace(p, keypoints2d=k))
        out.append(replace(ft, people=tuple(people)))
    return out


def leave_one_view_out(
    tracks: Sequence, cams, model, config=None, min_conf: float = 0.3
) -> dict[str, float]:
    """{view name: median pixel distance} of each view's detections to the keypoints of
    the sequence fitted without that view (see module docstring)."""
    tracks = list(tracks)
    out = {}
    for v, cam in enumerate(cams):
        errs = []
        by_frame = {ft.frame: {p.id: p for p in ft.people} for ft in tracks}
        for bodies in fit_sequence(drop_view(tracks, v), cams, model, config):
            for b in bodies.people:
                tp = by_frame[bodies.frame].get(b.id)
                if tp is None:
                    continue
                kp = model.keypoints(b.poses[None], b.shapes[None], b.Rh[None], b.Th[None])[0]
                errs.append(projection_error(cam, kp, tp.keypoints2d[v], min_conf))
        e = np.concatenate(errs) if errs else np.zeros(0)
        out[cam.name] = float(np.median(e)) if e.size else float("nan")
    return out


def run_quality(model, cams, people, keypoints: dict, fps: float, frames, masks_of=None) -> dict:
    """The measures of a fitted run for its report.

    people: :class:`closecap.pipeline.sequence.PersonSequence` list; keypoints: {id: (T,
    K, 3)} metres; frames: the run's frame range; masks_of: frame -> per-view masks (a
    list, None entries allowed) or None; silhouettes are scored on up to 10 frames spread
    over the run. Returns {"height": {id: m}, "motion": {id: stats}, "silhouette":
    {(view, id): (precision, recall)}}.
    """
    out: dict = {"height": {}, "motion": {}, "silhouette": {}}
    for p in people:
        out["height"][p.id] = body_height(model, p.betas)
        out["motion"][p.id] = motion_stats(keypoints[p.id][:, :17], p.present, fps)
    if masks_of is not None and people:
        out["silhouette"] = silhouette_quality(model, cams, people, frames, masks_of)
    return out


def silhouette_picks(num_frames: int) -> list[int]:
    """The run-frame indices whose silhouettes the report scores: up to 10, spread."""
    return sorted(set(np.linspace(0, num_frames - 1, min(10, num_frames)).round().astype(int)))


def silhouette_quality(model, cams, people, frames, masks_of) -> dict:
    """{(view, id): (precision, recall)} of the fitted bodies against the masks on the
    frames of :func:`silhouette_picks` (``people`` as :func:`run_quality`'s; only their
    bodies at those frames are read)."""
    faces = np.asarray(model.faces)
    frames = list(frames)
    acc: dict = {}
    for t in silhouette_picks(len(frames)):
        views = masks_of(frames[t])
        if views is None:
            continue
        verts = {}
        for p in people:
            if p.present[t]:
                poses, betas = p.poses[t][None], p.betas[None]
                verts[p.id] = model.forward(poses, betas, p.Rh[t][None], p.Th[t][None]).vertices[0]
        for v, cam in enumerate(cams):
            if v < len(views) and views[v] is not None:
                for pid, pr in silhouette_scores(cam, views[v], verts, faces).items():
                    acc.setdefault((cam.name, pid), []).append(pr)
    out: dict = {}
    for key, vals in acc.items():
        a = np.array(vals, float)
        with np.errstate(all="ignore"):
            out[key] = (float(np.nanmean(a[:, 0])), float(np.nanmean(a[:, 1])))
    return out
