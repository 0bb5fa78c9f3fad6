"""Paper-style benchmark tables: run a method on a synthetic scene, score it, format it.

Methods (each returns a :class:`RunResult`):

* :func:`triangulation_baseline`: true 2D association (from the scene's ground truth)
  and robust triangulation per frame; no tracker, no body model. The yardstick the
  tracker and fitter must approach.
* :func:`run_pipeline`: ``closecap.track.track_sequence`` then (optionally)
  ``closecap.fit.fit_sequence``, timed per stage in CPU seconds of this process
  (``time.process_time``: the shared benchmark machine's wall clock depends on its load).

:func:`evaluate` scores a result against the scene: MPJPE / PA-MPJPE (COCO23, per frame
Hungarian matching of predicted to true people), the share of true person-frames with
no prediction (``miss``), PVE and the 38-marker error (fitted meshes only), identity
switches and IDF1 in 3D (per person, 0.5 m gate) and in 2D (per view, from the
detections each identity took), and interpenetration of the predicted meshes.

The bench (:func:`run_bench`) builds Table 1 (error vs number of views), Table 2
(no / temporal / spatio-temporal tracking) and the time per stage per frame.
"""

from __future__ import annotations

import logging
import os
import platform
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone

import numpy as np
from scipy.optimize import linear_sum_assignment

from closecap.cameras import Rig
from closecap.eval.identity import (
    IdentityFrame,
    detection_frames_2d,
    identity_scores,
    keypoint_distance_matrix,
)
from closecap.eval.markers import marker_error_stats, marker_errors, model_marker_vertices
from closecap.eval.metrics import mpjpe, pa_mpjpe
from closecap.eval.penetration import interpenetration, penetration_depths, summarize_depths
from closecap.eval.synth import Scene, SynthDetections
from closecap.fit import FitConfig, fit_sequence
from closecap.track import TrackConfig, track_sequence

log = logging.getLogger(__name__)

ID_GATE_M = 0.5  # a prediction farther than this (mean joint distance) is another person


@dataclass
class RunResult:
    """Per frame: predicted ids -> COCO23 keypoints (23, 3) m (NaN = not estimated), and
    optionally meshes (V, 3); per view the identity given to each listed detection."""

    name: str
    keypoints: list[dict[int, np.ndarray]]
    vertices: list[dict[int, np.ndarray]] | None = None
    detection_ids: list[list[np.ndarray]] | None = None
    seconds_per_frame: dict[str, float] = field(default_factory=dict)


def triangulation_baseline(scene: Scene, dets: SynthDetections, min_conf: float = 0.1) -> RunResult:
    """True association + RANSAC triangulation (:meth:`closecap.cameras.Rig.triangulate`)
    per person and frame."""
    rig = Rig.from_cameras(scene.cams)
    out: list[dict[int, np.ndarray]] = []
    t0 = time.process_time()
    K = scene.keypoints3d.shape[2]
    for fr, ids in zip(dets.frames, dets.view_ids, strict=True):
        people: dict[int, np.ndarray] = {}
        for p in range(scene.num_people):
            pts = np.zeros((len(rig), K, 3))
            for v, (dv, iv) in enumerate(zip(fr.views, ids, strict=True)):
                hit = np.nonzero(iv == p)[0]
                if len(hit):
                    kp = dv[hit[0]].keypoints
                    pts[v] = np.where(kp[:, 2:3] >= min_conf, kp, 0.0)
            if (pts[..., 2] > 0).sum(0).max(initial=0) < 2:
                continue
            X, _ = rig.triangulate(pts, "ransac")
            xyz = np.where(X[:, 3:4] > 0, X[:, :3], np.nan)
            if np.isfinite(xyz).any():
                people[p] = xyz
        out.append(people)
    dt = (time.process_time() - t0) / max(len(dets.frames), 1)
    return RunResult("triangulation (true association)", out, seconds_per_frame={"triangulate": dt})


def _detection_ids(tracks, dets: SynthDetections) -> list[list[np.ndarray]]:
    out = []
    for ft, fr in zip(tracks, dets.frames, strict=True):
        per_view = [np.full(len(v), -1, dtype=int) for v in fr.views]
        for person in ft.people:
            for v, di in enumerate(np.asarray(person.detection_index)):
                if 0 <= di < len(per_view[v]):
                    per_view[v][di] = person.id
        out.append(per_view)
    return out


def run_pipeline(
    scene: Scene,
    dets: SynthDetections,
    track_mode: str = "geometric",
    fit: bool = True,
    fit_config=None,
    model=None,
    name: str | None = None,
    images: list[list[np.ndarray]] | None = None,
) -> RunResult:
    """Track (mode ``track_mode``; ``images``: per frame the V views, for image-based
    modes) and fit; times each stage over the whole sequence."""

    cams = list(scene.cams)
    n = max(len(dets.frames), 1)
    t0 = time.process_time()
    tracks = list(
        track_sequence(list(dets.frames), cams, TrackConfig(mode=track_mode), images=images)
    )
    t_track = (time.process_time() - t0) / n
    kps = [
        {p.id: np.where(p.keypoints3d[:, 3:4] > 0, p.keypoints3d[:, :3], np.nan) for p in ft.people}
        for ft in tracks
    ]
    result = RunResult(
        name or f"track={track_mode}", kps, None, _detection_ids(tracks, dets), {"track": t_track}
    )
    model = model if model is not None else scene.model
    if fit and model is not None:
        t0 = time.process_time()
        bodies = list(fit_sequence(tracks, cams, model, fit_config or FitConfig.for_mode()))
        result.seconds_per_frame["fit"] = (time.process_time() - t0) / n
        result.keypoints, result.vertices = [], []
        for fb in bodies:
            kd, vd = {}, {}
            if fb.people:
                o = model.forward(
                    np.stack([b.poses for b in fb.people]),
                    np.stack([b.shapes for b in fb.people]),
                    np.stack([b.Rh for b in fb.people]),
                    np.stack([b.Th for b in fb.people]),
                )
                for i, b in enumerate(fb.people):
                    kd[b.id], vd[b.id] = o.keypoints[i], o.vertices[i]
            result.keypoints.append(kd)
            result.vertices.append(vd)
    return result


def evaluate(
    scene: Scene,
    dets: SynthDetections,
    result: RunResult,
    markers: np.ndarray | None = None,
    penetration: str = "auto",
) -> dict:
    """Score ``result`` on ``scene`` (see the module docstring). Errors in mm.

    penetration: "exact", "fast" or "auto" (exact for small meshes, V x F < 4e6)."""
    gt_all = scene.keypoints3d
    F, P = gt_all.shape[:2]
    pairs_pred, pairs_gt, pairs_valid = [], [], []
    pv_err, mk_err, id_frames, depths = [], [], [], []
    missed = total = 0
    total_verts = 0
    if penetration == "auto" and scene.model is not None:
        penetration = "exact" if scene.model.num_vertices * len(scene.model.faces) < 4e6 else "fast"
    if markers is None and scene.model is not None and result.vertices is not None:
        markers = model_marker_vertices(scene.model)
    for f in range(F):
        gt = gt_all[f]
        present = np.isfinite(gt).all(-1).any(-1)
        gt_ids = np.nonzero(present)[0]
        pred = result.keypoints[f] if f < len(result.keypoints) else {}
        pid = np.array(list(pred), dtype=int)
        pk = np.stack([pred[i] for i in pid]) if len(pid) else np.zeros((0,) + gt.shape[1:])
        total += len(gt_ids)
        valid_g = np.isfinite(gt[gt_ids]).all(-1)
        # mean distance over the joints both have (NaN = not estimated)
        dist = keypoint_distance_matrix(np.nan_to_num(gt[gt_ids]), pk, valid_g)
        rows, cols = (
            linear_sum_assignment(np.where(np.isfinite(dist), dist, 1e9))
            if dist.size
            else (np.zeros(0, int), np.zeros(0, int))
        )
        ok = np.isfinite(dist[rows, cols]) if dist.size else np.zeros(0, bool)
        rows, cols = rows[ok], cols[ok]
        missed += len(gt_ids) - len(rows)
        for r, c in zip(rows, cols, strict=True):
            g = gt[gt_ids[r]]
            valid = np.isfinite(g).all(-1) & np.isfinite(pk[c]).all(-1)
            pairs_pred.append(np.nan_to_num(pk[c]))
            pairs_gt.append(np.nan_to_num(g))
            pairs_valid.append(valid)
        id_frames.append(IdentityFrame(gt_ids, pid, dist))
        if result.vertices is not None and scene.model is not None:
            verts_gt = scene.vertices(f)
            vd = result.vertices[f]
            for r, c in zip(rows, cols, strict=True):
                pvv = vd.get(int(pid[c]))
                if pvv is None:
                    continue
                gv = verts_gt[gt_ids[r]]
                pv_err.append(np.linalg.norm(pvv - gv, axis=-1).mean())
                if markers is not None:
                    mk_err.append(marker_errors(pvv, gv[markers], markers))
            meshes = list(vd.values())
            if len(meshes) > 1:
                for a, va in enumerate(meshes):
                    for b, vb in enumerate(meshes):
                        if a != b:
                            depths.append(
                                penetration_depths(va, vb, scene.model.faces, method=penetration)
                            )
                            total_verts += len(va)
    row: dict = {"method": result.name}
    if pairs_pred:
        pp, gg, vv = np.stack(pairs_pred), np.stack(pairs_gt), np.stack(pairs_valid)
        row["mpjpe"] = mpjpe(pp, gg, vv)
        row["pa_mpjpe"] = pa_mpjpe(pp, gg, vv)
        per = np.array([mpjpe(a, b, c) for a, b, c in zip(pp, gg, vv, strict=True)])
        row["mpjpe_std"] = float(np.nanstd(per))
    else:
        row["mpjpe"] = row["pa_mpjpe"] = row["mpjpe_std"] = float("nan")
    row["miss"] = missed / total if total else float("nan")
    ids3d = identity_scores(id_frames, ID_GATE_M)
    row["id_switches_3d"] = ids3d.switches
    row["idf1_3d"] = ids3d.idf1
    if result.detection_ids is not None:
        per_view = detection_frames_2d([list(x) for x in dets.view_ids], result.detection_ids)
        scores = [identity_scores(fr, 0.5) for fr in per_view]
        row["id_switches_2d"] = int(sum(s.switches for s in scores))
        row["idf1_2d"] = float(np.nanmean([s.idf1 for s in scores])) if scores else np.nan
    if pv_err:
        row["pve"] = float(np.mean(pv_err) * 1000)
    if mk_err:
        st = marker_error_stats(np.stack(mk_err))
        row["marker_mean"], row["marker_std"] = st["mean"], st["std"]
    if result.vertices is not None:
        pen = summarize_depths(depths, total_verts)
        row["pen_max"], row["pen_p95"] = pen.max * 1000, pen.p95 * 1000
    for k, v in result.seconds_per_frame.items():
        row[f"t_{k}"] = v
    return row


def ground_truth_penetration(scene: Scene, method: str = "auto", step: int = 1) -> dict:
    """Interpenetration of the true meshes (mm): mocap pairs touch, so the truth is not 0."""
    if scene.model is None:
        return {}
    if method == "auto":
        method = "exact" if scene.model.num_vertices * len(scene.model.faces) < 4e6 else "fast"
    pens = [
        interpenetration(scene.vertices(f), scene.model.faces, method)
        for f in range(0, scene.num_frames, step)
    ]
    return {
        "pen_max": max(p.max for p in pens) * 1000,
        "pen_p95": float(np.mean([p.p95 for p in pens]) * 1000),
    }


# ----------------------------------------------------------------------------- formatting

COLUMNS = (
    ("mpjpe", "MPJPE mm", "{:.1f}"),
    ("mpjpe_std", "std", "{:.1f}"),
    ("pa_mpjpe", "PA-MPJPE mm", "{:.1f}"),
    ("pve", "PVE mm", "{:.1f}"),
    ("marker_mean", "marker mm", "{:.1f}"),
    ("marker_std", "marker std", "{:.1f}"),
    ("miss", "missed", "{:.1%}"),
    ("id_switches_3d", "ID sw. 3D", "{:d}"),
    ("idf1_3d", "IDF1 3D", "{:.3f}"),
    ("id_switches_2d", "ID sw. 2D", "{:d}"),
    ("idf1_2d", "IDF1 2D", "{:.3f}"),
    ("pen_max", "pen. max mm", "{:.1f}"),
    ("pen_p95", "pen. p95 mm", "{:.1f}"),
)


def _fmt(value, spec: str) -> str:
    if value is None:
        return "-"
    try:
        if isinstance(value, float) and not np.isfinite(value):
            return "-"
        return spec.format(int(value) if spec == "{:d}" else value)
    except (TypeError, ValueError):
        return str(value)


def markdown_table(rows: list[dict], first: str, first_title: str, columns=COLUMNS) -> str:
    """A Markdown table with one row per dict; columns absent from every row are left out."""
    cols = [c for c in columns if any(c[0] in r for r in rows)]
    head = [first_title] + [c[1] for c in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r.get(first, ""))] + [_fmt(r.get(k), spec) for k, _, spec in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def timing_table(rows: list[dict]) -> str:
    """Seconds per frame per stage (``t_*`` keys) as milliseconds."""
    stages = sorted({k[2:] for r in rows for k in r if k.startswith("t_")})
    head = ["method"] + [f"{s} ms/frame" for s in stages]  # CPU time
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r["method"])] + [
            f"{r['t_' + s] * 1000:.1f}" if f"t_{s}" in r else "-" for s in stages
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def machine_line() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass

    return (
        f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.system()} "
        f"{platform.python_implementation()} {platform.python_version()}, {cpu}, "
        f"{os.cpu_count()} CPUs"
    )
