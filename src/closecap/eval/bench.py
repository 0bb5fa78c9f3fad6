"""``closecap bench``: the paper's tables with this project's numbers on synthetic scenes.

* Table 1 (paper 4.2.1): error vs number of views (1, 2, 3, 4, 8 of a 12-camera MHHI-like
  ring, evenly spread; ``benchmarks/bench_sparse.py`` has the sparse rigs on every salsa
  trial and two clip pairs). The tracker needs two views, so the 1-view row fits the body to
  the true association (``oracle`` tracks) — the paper's 1-view row is a monocular fit.
* Table 2 (paper 4.2.2): no tracking / temporal / spatio-temporal tracking, mapped to
  ``TrackConfig(mode="none" | "temporal" | "geometric")``, all followed by the fit. With
  ``images=True`` the views are rendered (:mod:`closecap.eval.images`), the temporal
  tracker gets them (ORB similarity) and the paper's own spatio-temporal tracker
  (``mode="paper"``) is added.
* Section 4.4: time per stage per frame (CPU time of this process, this machine).

Every row has MPJPE, PA-MPJPE, PVE, the 38-marker error (mean, std over frames),
missed people, identity switches / IDF1 (3D and 2D) and interpenetration (fast path).
The triangulation baseline (true association, no tracker, no body model) is the first
row of both tables.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from closecap.eval import rigs, synth
from closecap.eval.images import scene_images
from closecap.eval.markers import model_marker_vertices
from closecap.eval.noise import NoiseConfig
from closecap.eval.panoptic import panoptic_scene, panoptic_visibility
from closecap.eval.tables import (
    RunResult,
    evaluate,
    ground_truth_penetration,
    machine_line,
    markdown_table,
    run_pipeline,
    timing_table,
    triangulation_baseline,
)
from closecap.eval.toybody import load_model, toy_body_model
from closecap.fit import FitConfig, fit_sequence
from closecap.types import FrameTracks, TrackedPerson

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BenchConfig:
    """What the bench runs. ``quick`` shrinks frames and views for a fast smoke run."""

    scene: str = "auto"  # "auto" (salsa when available, else procedural), ...
    model: str = "default"  # "default", "toy" or a path
    frames: int = 60
    views: tuple[int, ...] = (1, 2, 3, 4, 8)
    table2_views: int = 8
    seed: int = 0
    noise: str = "default"
    trial: str = "01"
    data_root: str = "../shared/data"
    fit: bool = True
    images: bool = False  # render images for Table 2 (paper tracker, ORB temporal)
    panoptic: bool = True  # Table 3: real Panoptic skeletons and rig (when present)

    @classmethod
    def quick(cls, **kw) -> BenchConfig:
        base = dict(frames=12, views=(1, 2, 3, 4), table2_views=4)
        base.update(kw)
        return cls(**base)


def oracle_tracks(scene: synth.Scene, dets: synth.SynthDetections) -> list[FrameTracks]:
    """FrameTracks from the true association (no 3D: keypoints3d confidence 0)."""
    K = scene.keypoints3d.shape[2]
    V = len(scene.cams)
    out = []
    for fr, ids in zip(dets.frames, dets.view_ids, strict=True):
        people = []
        for p in range(scene.num_people):
            di = np.full(V, -1)
            k2 = np.zeros((V, K, 3))
            for v in range(V):
                hit = np.nonzero(ids[v] == p)[0]
                if len(hit):
                    di[v] = hit[0]
                    k2[v] = fr.views[v][hit[0]].keypoints
            if (di >= 0).any():
                people.append(TrackedPerson(p, di, k2, np.zeros((K, 4))))
        out.append(FrameTracks(fr.frame, tuple(people)))
    return out


def run_oracle_fit(scene, dets, model, name="fit (true association)") -> RunResult:
    tracks = oracle_tracks(scene, dets)
    cfg = FitConfig.for_mode("default", min_views=1)
    t0 = time.process_time()
    bodies = list(fit_sequence(tracks, list(scene.cams), model, cfg))
    dt = (time.process_time() - t0) / max(len(tracks), 1)
    kps, verts = [], []
    for fb in bodies:
        kd, vd = {}, {}
        for b in fb.people:
            o = model.forward(b.poses[None], b.shapes[None], b.Rh[None], b.Th[None])
            kd[b.id], vd[b.id] = o.keypoints[0], o.vertices[0]
        kps.append(kd)
        verts.append(vd)
    return RunResult(name, kps, verts, None, {"fit": dt})


def build_bench_scene(cfg: BenchConfig):
    """(scene on the full 12-view rig, model, description)."""
    full = rigs.mhhi_rig()
    try:
        model = load_model(cfg.model)
    except Exception as err:  # noqa: BLE001 - fall back to the toy model, say so
        log.warning("body model %r unavailable (%s); using the toy model", cfg.model, err)
        model = toy_body_model()
    kind = cfg.scene
    if kind in ("auto", "salsa"):
        try:
            sc = synth.salsa_scene(
                model, full, trial=cfg.trial, frames=cfg.frames, data_root=cfg.data_root
            )
            return sc, model, f"CMU salsa pair trial {cfg.trial}"
        except Exception as err:  # noqa: BLE001
            if kind == "salsa":
                raise
            log.warning("salsa scene unavailable (%s); using the procedural scene", err)
    sc = synth.procedural_scene(model, full, frames=cfg.frames, seed=cfg.seed)
    return sc, model, "procedural pair 0.7 m apart"


def _row(scene, dets, result, label_key, label, markers):
    r = evaluate(scene, dets, result, markers=markers)
    r[label_key] = label
    return r


PANOPTIC_VIEWS = 8


def panoptic_rows(cfg: BenchConfig) -> list[dict]:
    """Table 3: Panoptic band1 skeletons through 8 real HD cameras with the 2D noise model;
    triangulation baseline and the three tracking modes (no fit: the truth has no mesh)."""

    try:
        sc = panoptic_scene(cfg.data_root, "160906_band1", num_views=PANOPTIC_VIEWS)
    except Exception as err:  # noqa: BLE001 - the table is optional
        log.warning("Panoptic data unavailable (%s); skipping Table 3", err)
        return []
    d = synth.render_detections(
        sc, NoiseConfig.preset(cfg.noise), seed=cfg.seed, visibility_fn=panoptic_visibility
    )
    rows = [_row(sc, d, triangulation_baseline(sc, d), "tracking", "baseline", None)]
    for mode, label in (
        ("none", "N. track"),
        ("temporal", "T. track"),
        ("geometric", "S. T. track"),
    ):
        rows.append(
            _row(sc, d, run_pipeline(sc, d, mode, fit=False, name=mode), "tracking", label, None)
        )
    return rows


def run_bench(cfg: BenchConfig) -> str:
    """Run both tables and the timing; returns the Markdown report."""

    scene_full, model, desc = build_bench_scene(cfg)
    t0 = time.process_time()
    dets_full = synth.render_detections(scene_full, NoiseConfig.preset(cfg.noise), seed=cfg.seed)
    t_render = (time.process_time() - t0) / scene_full.num_frames
    markers = model_marker_vertices(model)
    n_full = len(scene_full.cams)

    def subset(n):
        idx = [int(i) for i in np.floor(np.arange(n) * n_full / n)]
        return (
            scene_full.with_cams([scene_full.cams[i] for i in idx]),
            synth.subset_detections(dets_full, idx),
        )

    rows1 = []
    for n in cfg.views:
        sc, d = subset(n)
        label = f"{n} view" + ("s" if n > 1 else "")
        if n >= 2:
            rows1.append(_row(sc, d, triangulation_baseline(sc, d), "views", label, markers))
            if cfg.fit:
                res = run_pipeline(sc, d, "geometric", fit=True, model=model, name="track + fit")
                rows1.append(_row(sc, d, res, "views", label, markers))
        elif cfg.fit:
            rows1.append(_row(sc, d, run_oracle_fit(sc, d, model), "views", label, markers))
    sc, d = subset(cfg.table2_views)
    ims = None
    if cfg.images:
        t0 = time.process_time()
        idx = [int(i) for i in np.floor(np.arange(cfg.table2_views) * n_full / cfg.table2_views)]
        ims = list(scene_images(sc, seed=cfg.seed, camera_index=idx))
        t_images = (time.process_time() - t0) / max(sc.num_frames, 1)
    rows2 = [_row(sc, d, triangulation_baseline(sc, d), "tracking", "baseline", markers)]
    modes = [("none", "N. track", None), ("temporal", "T. track", ims)]
    if ims is not None:
        modes.append(("paper", "S. T. track", ims))
    modes.append(("geometric", "S. T. track", None))
    for mode, label, im in modes:
        res = run_pipeline(
            sc,
            d,
            mode,
            fit=cfg.fit,
            model=model,
            images=im,
            name=f"{mode}{' + images' if im is not None else ''} + fit",
        )
        rows2.append(_row(sc, d, res, "tracking", label, markers))
    gt_pen = ground_truth_penetration(scene_full, step=max(1, scene_full.num_frames // 10))
    rows3 = panoptic_rows(cfg) if cfg.panoptic else []

    rows1t = [dict(r, label=f"{r['views']}: {r['method']}") for r in rows1]
    rows2t = [dict(r, label=f"{r['tracking']}: {r['method']}") for r in rows2]
    rows3t = [dict(r, label=f"{r['tracking']}: {r['method']}") for r in rows3]
    lines = [
        "# closecap benchmark: the paper's tables on synthetic scenes",
        "",
        f"{machine_line()}",
        "",
        f"Scene: {desc}, {scene_full.num_frames} frames at {scene_full.fps:.0f} fps, "
        f"{scene_full.num_people} people, model '{getattr(model, 'name', '?')}' "
        f"({model.num_vertices} vertices), noise '{cfg.noise}', seed {cfg.seed}; "
        f"MHHI-like ring of {n_full} cameras 1296x972, subsets evenly spread.",
        f"True meshes' own interpenetration: max {gt_pen.get('pen_max', 0):.1f} mm, "
        f"p95 {gt_pen.get('pen_p95', 0):.1f} mm. 2D rendering (z-buffer occlusion + noise): "
        f"{t_render * 1000:.0f} ms/frame for {n_full} views"
        + (
            f"; images: {t_images * 1000:.0f} ms/frame for {cfg.table2_views} views."
            if cfg.images
            else "."
        ),
        "",
        "## Table 1: error vs number of views",
        "",
        markdown_table(rows1t, "label", "views: method"),
        "",
        f"## Table 2: tracking ablation ({cfg.table2_views} views)",
        "",
        markdown_table(rows2t, "label", "tracking: method"),
        "",
        *(
            [
                f"## Table 3: real motion, real rig (CMU Panoptic 160906_band1, 3 people, "
                f"{PANOPTIC_VIEWS} of 31 HD views; tracking, no fit)",
                "",
                markdown_table(rows3t, "label", "tracking: method"),
                "",
            ]
            if rows3
            else []
        ),
        "## Section 4.4: time per stage per frame (CPU ms of this process)",
        "",
        timing_table([dict(r, method=r["label"]) for r in rows1t + rows2t + rows3t]),
        "",
        "MPJPE/PA-MPJPE over the 23 COCO23 keypoints (per-frame Hungarian matching); "
        "marker: the 38 surface points (mean over all, std over the person-frame means); "
        "missed: true person-frames with no prediction; ID sw./IDF1 3D: per person "
        "(0.5 m gate), 2D: per view from the detections each identity took; pen.: depth "
        "of one person's vertices inside the other's mesh.",
    ]
    return "\n".join(lines) + "\n"
