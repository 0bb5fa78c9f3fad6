"""Benchmark of sparse rigs (issue #21): two and three cameras on close-contact pairs.

Scenes: every CMU salsa trial the data has (subjects 60/61, real close contact) and two
pairs of single-person clips face to face, at hugging (0.5 m) and fighting (1.0 m)
distance; the default body model's meshes occlude (z-buffer) and the detector-like 2D
noise of :mod:`closecap.eval.noise` ("default": keypoint noise, occlusion shifts, left /
right swaps, misses, false positives). Rigs, all cameras of the paper's MHHI-like ring
(12 views, 1296x972, radius 4 m):

* ``ring2``, ``ring3``, ``ring4``, ``ring8``: 2, 3, 4, 8 views evenly spread (2: opposite);
* ``pair60``, ``pair90``: two cameras 60 and 90 degrees apart;
* ``far90``: the 90-degree pair with the second camera twice as far from the centre.

Each rig runs the whole chain, ``track_sequence`` (geometric) then ``fit_sequence``
(default), and is scored on the 23 COCO23 keypoints of the fitted bodies: MPJPE (per frame
Hungarian matching), the share of true person-frames with a fitted body within 0.5 m
(associated), identity switches (3D, 0.5 m gate) and the fit's CPU time per person-frame.

``--baseline REV`` runs git revision REV's ``src`` in a second worker process on the same
detections, alternating with this checkout config by config (the machine is shared: the
figures are measured side by side). Detections are rendered once into ``--cache``.

Usage::

    .venv/bin/python benchmarks/bench_sparse.py --baseline main --write
    .venv/bin/python benchmarks/bench_sparse.py --quick          # 2 trials, 20 frames

On a shared machine, subsets of the scenes can run at once, each saving its figures
(``--save part1.json``), and one table be made of them (``--merge part*.json --write``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pickle
import platform
import sys
import time
from pathlib import Path

import numpy as np
from _bench import Worker, revision_source, write_result  # benchmarks/_bench.py
from scipy.optimize import linear_sum_assignment

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
MOCAP = DATA / "mocap"
TRIALS = ("01", "02", "03", "04", "05", "06", "07", "09", "10")
PAIRS = {
    "hug": ("cmu_asfamc_usc_csci520_samples/131_04-dance.amc", "cmu_bvh_131_bvh11/131_01.bvh", 0.5),
    "fight": (
        "cmu_asfamc_usc_csci520_samples/135_06-martialArts.amc",
        "cmu_bvh_131_bvh11/131_02.bvh",
        1.0,
    ),
}
# rig -> indices into the rendered views (see ``render_views``)
RIGS = {
    "ring2": (0, 6),
    "ring3": (0, 4, 8),
    "ring4": (0, 3, 6, 9),
    "ring8": (0, 1, 3, 4, 6, 7, 9, 10),
    "pair60": (0, 2),
    "pair90": (0, 3),
    "far90": (0, 12),
}
GATE_M = 0.5


def render_views():
    """The 12 MHHI-like ring cameras, then camera 4 (index 3) moved twice as far from the
    capture centre along its line of sight (index 12)."""
    from closecap.cameras import Camera
    from closecap.eval.rigs import mhhi_rig

    cams = mhhi_rig()
    c = cams[3]
    target = np.array([0.0, 0.0, 1.0])
    centre = c.center
    far = target + 2.0 * (centre - target)
    t = -c.R @ far
    farcam = Camera(name="cam04far", K=c.K, dist=c.dist, R=c.R, t=t, width=c.width, height=c.height)
    return cams + [farcam]


def build_cache(cache: Path, frames: int, trials, pairs, noise: str, views) -> list[str]:
    """Render the detections of every scene in the views ``views`` (indices into
    :func:`render_views`) once, one file per scene and view; returns the scene names."""
    from closecap.eval import synth
    from closecap.eval.noise import NoiseConfig
    from closecap.eval.toybody import load_model

    model = load_model("default")
    cams = render_views()
    cache.mkdir(parents=True, exist_ok=True)
    names = []
    jobs = [(f"salsa{t}", ("salsa", t)) for t in trials] + [(p, ("pair", p)) for p in pairs]
    for name, (kind, arg) in jobs:
        stem = f"{name}_{frames}_{noise}"
        names.append(stem)
        todo = [v for v in views if not (cache / f"{stem}_v{v}.pkl").is_file()]
        if not todo and (cache / f"{stem}_gt.pkl").is_file():
            continue
        t0 = time.process_time()
        sub = [cams[v] for v in todo]
        if kind == "salsa":
            sc = synth.salsa_scene(model, sub, trial=arg, frames=frames, data_root=DATA)
        else:
            a, b, dist = PAIRS[arg]
            sc = synth.pair_scene(model, sub, MOCAP / a, MOCAP / b, distance=dist, frames=frames)
        with open(cache / f"{stem}_gt.pkl", "wb") as fh:
            pickle.dump({"gt": sc.keypoints3d, "fps": sc.fps}, fh)
        if todo:
            # seeds per camera of the full rig, so a view renders the same in any subset
            dets = synth.render_detections(sc, NoiseConfig.preset(noise), seed=0, camera_index=todo)
            for i, v in enumerate(todo):
                one = synth.subset_detections(dets, [i])
                with open(cache / f"{stem}_v{v}.pkl", "wb") as fh:
                    pickle.dump({"cam": cams[v], "dets": one}, fh)
        dt = time.process_time() - t0
        print(f"rendered {name} views {todo}: {dt:.0f} s CPU", file=sys.stderr)
    return names


def load_views(cache: Path, scene: str, views):
    """(ground truth (F, P, K, 3), cameras, FrameDetections per frame) of ``views``."""
    with open(cache / f"{scene}_gt.pkl", "rb") as fh:
        gt = pickle.load(fh)["gt"]
    cams, per_view = [], []
    for v in views:
        with open(cache / f"{scene}_v{v}.pkl", "rb") as fh:
            d = pickle.load(fh)
        cams.append(d["cam"])
        per_view.append(d["dets"].frames)
    frames = [
        type(fr)(fr.frame, tuple(pv[f].views[0] for pv in per_view))
        for f, fr in enumerate(per_view[0])
    ]
    return gt, cams, frames


def score(gt: np.ndarray, pred: list[dict[int, np.ndarray]]) -> dict:
    """MPJPE (mm), associated share, identity switches of predicted keypoints (F, dicts)."""
    from closecap.eval.identity import IdentityFrame, identity_scores, keypoint_distance_matrix

    errs, frames = [], []
    total = hit = 0
    for f in range(gt.shape[0]):
        g = gt[f]
        ids = np.nonzero(np.isfinite(g).all(-1).any(-1))[0]
        pid = np.array(sorted(pred[f]), dtype=int)
        pk = np.stack([pred[f][i] for i in pid]) if len(pid) else np.zeros((0, 23, 3))
        valid = np.isfinite(g[ids]).all(-1)
        dist = keypoint_distance_matrix(np.nan_to_num(g[ids]), pk, valid)
        total += len(ids)
        if dist.size:
            r, c = linear_sum_assignment(np.where(np.isfinite(dist), dist, 1e9))
            for a, b in zip(r, c, strict=True):
                if not np.isfinite(dist[a, b]):
                    continue
                hit += dist[a, b] < GATE_M
                ok = valid[a] & np.isfinite(pk[b]).all(-1)
                errs.append(np.linalg.norm(pk[b][ok] - g[ids[a]][ok], axis=-1).mean())
        frames.append(IdentityFrame(ids, pid, dist))
    ident = identity_scores(frames, GATE_M)
    return {
        "mpjpe": float(np.mean(errs) * 1000) if errs else float("nan"),
        "assoc": hit / max(total, 1),
        "switches": int(ident.switches),
        "person_frames": total,
    }


def run_one(cache: Path, scene: str, rig: str) -> dict:
    """Track + fit one scene on one rig; the scores and the fit's CPU time."""
    from closecap.eval.toybody import load_model
    from closecap.fit import FitConfig, fit_sequence
    from closecap.track import TrackConfig, track_sequence

    gt, cams, frames = load_views(cache, scene, RIGS[rig])
    model = _MODEL.get("m") or _MODEL.setdefault("m", load_model("default"))
    t0 = time.process_time()
    tracks = list(track_sequence(frames, cams, TrackConfig()))
    t_track = time.process_time() - t0
    t0 = time.process_time()
    bodies = list(fit_sequence(tracks, cams, model, FitConfig.for_mode()))
    t_fit = time.process_time() - t0
    pred = []
    fitted = 0
    for fb in bodies:
        kd = {}
        if fb.people:
            o = model.forward(
                np.stack([b.poses for b in fb.people]),
                np.stack([b.shapes for b in fb.people]),
                np.stack([b.Rh for b in fb.people]),
                np.stack([b.Th for b in fb.people]),
            )
            for i, b in enumerate(fb.people):
                kd[b.id] = o.keypoints[i]
        fitted += len(kd)
        pred.append(kd)
    out = score(gt, pred)
    out.update(
        fit_ms_pf=1000 * t_fit / max(fitted, 1),
        track_ms_f=1000 * t_track / max(len(frames), 1),
    )
    return out


_MODEL: dict = {}


def serve(cache: Path) -> None:
    print("ready", flush=True)
    for line in sys.stdin:
        scene, rig = line.split()
        print(json.dumps(run_one(cache, scene, rig)), flush=True)


def table(results: dict, scenes: list[str], labels: list[str]) -> list[str]:
    lines = []
    head = ["rig", "code", "MPJPE mm (mean of scenes)", "worst scene mm", "associated %"]
    head += ["ID switches", "fit CPU ms / person-frame"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for rig in RIGS:
        for lab in labels:
            rs = [results[(lab, s, rig)] for s in scenes if (lab, s, rig) in results]
            if not rs:
                continue
            m = [r["mpjpe"] for r in rs]
            pf = sum(r["person_frames"] for r in rs)
            assoc = sum(r["assoc"] * r["person_frames"] for r in rs) / max(pf, 1)
            cells = [rig, lab, f"{np.nanmean(m):.1f}", f"{np.nanmax(m):.1f}"]
            cells += [f"{100 * assoc:.2f}", str(sum(r["switches"] for r in rs))]
            cells += [f"{np.median([r['fit_ms_pf'] for r in rs]):.1f}"]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def per_scene(results: dict, scenes: list[str], labels: list[str]) -> list[str]:
    head = ["scene", *[f"{r} {lab}" for r in ("ring2", "ring3") for lab in labels]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in scenes:
        cells = [s]
        for r in ("ring2", "ring3"):
            for lab in labels:
                x = results.get((lab, s, r))
                cells.append("-" if x is None else f"{x['mpjpe']:.1f} / {100 * x['assoc']:.0f}%")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--noise", default="default")
    ap.add_argument("--quick", action="store_true", help="2 trials, 20 frames, no pairs")
    ap.add_argument("--rigs", nargs="*", default=list(RIGS))
    ap.add_argument("--scenes", nargs="*", default=None, help="e.g. salsa01 hug")
    ap.add_argument("--baseline", default=None, help="git revision run side by side")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/closecap_bench_sparse"))
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/sparse.md")
    ap.add_argument("--save", type=Path, default=None, help="also write the figures as JSON")
    ap.add_argument("--merge", type=Path, nargs="*", default=None, help="tables of saved runs")
    args = ap.parse_args()
    if args.serve:
        serve(args.cache)
        return 0
    if args.merge:
        return merge(args.merge, args.write)
    trials, pairs, frames = TRIALS, tuple(PAIRS), args.frames
    if args.quick:
        trials, pairs, frames = TRIALS[:2], (), 20
    if args.scenes:
        trials = tuple(s[5:] for s in args.scenes if s.startswith("salsa"))
        pairs = tuple(s for s in args.scenes if s in PAIRS)
    load0 = os.getloadavg()
    views = sorted({v for r in args.rigs for v in RIGS[r]})
    scenes = build_cache(args.cache, frames, trials, pairs, args.noise, views)
    me = [__file__, "--serve", "--cache", str(args.cache)]
    workers = {"this": Worker(me, None, ROOT)}
    labels = ["this"]
    ctx = None
    if args.baseline:
        ctx = revision_source(ROOT, args.baseline)
        src, commit = ctx.__enter__()
        lab = f"`{commit}`"
        workers[lab] = Worker(me, src, ROOT)
        labels = [lab, "this"]
    results = {}
    t0 = time.time()
    try:
        for i, (scene, rig) in enumerate((s, r) for s in scenes for r in args.rigs):
            order = labels if i % 2 == 0 else labels[::-1]  # alternate who goes first
            for lab in order:
                results[(lab, scene, rig)] = workers[lab].ask(f"{scene} {rig}")
            print(scene, rig, {lab: results[(lab, scene, rig)] for lab in labels}, file=sys.stderr)
    finally:
        for w in workers.values():
            w.close()
        if ctx is not None:
            ctx.__exit__(None, None, None)
    load1 = os.getloadavg()
    if args.save is not None:
        runs = [{"code": k[0], "scene": k[1], "rig": k[2], **v} for k, v in results.items()]
        meta = {"labels": labels, "scenes": scenes, "load": [load0, load1], "frames": frames}
        args.save.write_text(json.dumps({"meta": meta, "runs": runs}))
    lines = [
        f"## Sparse rigs: 2 and 3 cameras on close-contact pairs, "
        f"{datetime.date.today().isoformat()}",
        "",
        f"{platform.platform()}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores; load average before / after: "
        f"{' '.join(f'{x:.1f}' for x in load0)} / {' '.join(f'{x:.1f}' for x in load1)}; "
        f"{time.time() - t0:.0f} s. `python benchmarks/bench_sparse.py --frames {frames}"
        + (f" --baseline {args.baseline}" if args.baseline else "")
        + "`.",
        "",
        f"Scenes ({len(scenes)}): {', '.join(scenes)}; {frames} frames at 30 fps each, "
        f"noise '{args.noise}', z-buffer occlusion by the default model's meshes. Rigs: "
        "ring2/3/4/8 = 2, 3, 4, 8 of the 12-camera MHHI-like ring evenly spread (ring2: "
        "opposite cameras), pair60 / pair90 = two ring cameras 60 / 90 degrees apart, far90 = "
        "pair90 with the second camera twice as far (8 m). Whole chain: geometric tracking, "
        "default fit; MPJPE over the 23 COCO23 keypoints of the fitted bodies; associated = "
        "true person-frames with a fitted body within 0.5 m; fit CPU time per fitted "
        "person-frame (median over scenes)"
        + (", this checkout and the baseline alternating config by config." if ctx else "."),
        "",
        *table(results, scenes, labels),
        "",
        "Per scene, 2 and 3 ring views (MPJPE mm / associated):",
        "",
        *per_scene(results, scenes, labels),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if args.write:
        print(f"wrote {write_result('sparse.md', text)}", file=sys.stderr)
    return 0


def merge(paths: list[Path], write: bool) -> int:
    """Print (and with ``write`` record) the tables of runs saved with ``--save``."""
    results, scenes, labels, loads = {}, [], [], []
    for path in paths:
        d = json.loads(path.read_text())
        for r in d["runs"]:
            results[(r["code"], r["scene"], r["rig"])] = r
        scenes += [s for s in d["meta"]["scenes"] if s not in scenes]
        labels += [lab for lab in d["meta"]["labels"] if lab not in labels]
        loads += [x for pair in d["meta"]["load"] for x in pair]
    lines = [
        f"## Sparse rigs: 2 and 3 cameras on close-contact pairs, "
        f"{datetime.date.today().isoformat()}",
        "",
        f"Merged from {len(paths)} runs at once ({', '.join(p.name for p in paths)}); load "
        f"average {min(loads):.1f}-{max(loads):.1f}. Scenes ({len(scenes)}): "
        f"{', '.join(scenes)}.",
        "",
        *table(results, scenes, labels),
        "",
        "Per scene, 2 and 3 ring views (MPJPE mm / associated):",
        "",
        *per_scene(results, scenes, labels),
        "",
        "Per scene, every rig (MPJPE mm, " + " / ".join(labels) + "):",
        "",
        *per_rig(results, scenes, labels),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if write:
        print(f"wrote {write_result('sparse.md', text)}", file=sys.stderr)
    return 0


def per_rig(results: dict, scenes: list[str], labels: list[str]) -> list[str]:
    rigs = [r for r in RIGS if any((lab, s, r) in results for lab in labels for s in scenes)]
    lines = ["| scene | " + " | ".join(rigs) + " |", "|" + "---|" * (len(rigs) + 1)]
    for s in scenes:
        cells = [s]
        for r in rigs:
            xs = [results.get((lab, s, r)) for lab in labels]
            cells.append(" / ".join("-" if x is None else f"{x['mpjpe']:.1f}" for x in xs))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


if __name__ == "__main__":
    sys.exit(main())
