"""Benchmark of the body fit: accuracy on synthetic close-interaction scenes and speed.

Scenes come from :mod:`closecap.eval.synth` (two procedurally moving people face to
face, or CMU salsa pairs when the mocap helper's retargeting is available), seen by
a ring rig, with the evaluation helper's detector-like 2D noise (occlusion, outliers,
left/right swaps, misses). Association is the ground truth (oracle tracks, so the
numbers measure the fit alone), 3D skeletons from RANSAC triangulation (``cameras.Rig``).

Usage::

    .venv/bin/python benchmarks/bench_fit.py            # full tables
    .venv/bin/python benchmarks/bench_fit.py --quick    # fewer frames
    .venv/bin/python benchmarks/bench_fit.py --write    # also benchmarks/results/fit.md
    # fit speed side by side with git revision REV's closecap/fit (the rest of the package
    # from this checkout; --baseline-scope all: all of REV's src), alternating processes;
    # both fit the same cameras and tracks, built here (plain arrays in a file)
    .venv/bin/python benchmarks/bench_fit.py --scene salsa --baseline REV --rounds 8
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pickle
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from _bench import Worker, revision_source, write_result  # benchmarks/_bench.py

from closecap.cameras import Camera

try:
    from closecap.cameras import Rig
except ImportError:  # a --baseline worker of a revision before cameras.Rig (it needs none)
    Rig = None
from closecap.eval.metrics import mpjpe, pve
from closecap.eval.noise import NoiseConfig
from closecap.eval.rigs import ring_rig
from closecap.eval.synth import (
    procedural_scene,
    render_detections,
    salsa_scene,
    subset_detections,
)
from closecap.fit import FitConfig, fit_sequence
from closecap.types import FrameTracks, TrackedPerson

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"


def load_model(name: str):
    from closecap.body import load_body_model

    if name == "toy":
        from closecap.eval.toybody import toy_body_model

        return toy_body_model()
    try:
        return load_body_model(name)
    except Exception as err:  # noqa: BLE001 - fall back to the toy model, say so
        print(f"(model {name!r} unavailable: {err}; using the toy model)", file=sys.stderr)
        from closecap.eval.toybody import toy_body_model

        return toy_body_model()


def oracle_tracks(cams, dets, num_people: int) -> list[FrameTracks]:
    """FrameTracks with the true association of every listed detection."""
    out = []
    V = len(cams)
    rig = Rig(cams)
    for f, fd in enumerate(dets.frames):
        people = []
        for p in range(num_people):
            kp2d = np.zeros((V, 23, 3))
            idx = np.full(V, -1)
            for v in range(V):
                hits = np.nonzero(np.asarray(dets.view_ids[f][v]) == p)[0]
                if len(hits):
                    idx[v] = hits[0]
                    kp2d[v] = fd.views[v][hits[0]].keypoints
            if np.count_nonzero(idx >= 0) < 1:
                continue
            kp3d, _ = rig.triangulate(kp2d, "ransac")
            people.append(TrackedPerson(p, idx, kp2d, kp3d))
        out.append(FrameTracks(fd.frame, tuple(people)))
    return out


def penetration(verts: list[np.ndarray], faces: np.ndarray, max_points: int = 1500):
    """Exact (winding-number) interpenetration of P meshes; the query vertices are
    subsampled to at most ``max_points`` per body (the meshes themselves are complete).
    The eval module's "fast" nearest-normal method gives false positives on small
    disconnected parts (measured: 12 cm "depths" where the exact test finds none)."""
    from closecap.eval.penetration import penetration_depths, summarize_depths

    stride = max(1, len(verts[0]) // max_points)
    depths, total = [], 0
    for a, va in enumerate(verts):
        for b, vb in enumerate(verts):
            if a != b:
                depths.append(penetration_depths(va[::stride], vb, faces, method="exact"))
                total += len(va[::stride])
    return summarize_depths(depths, total)


def sequence_penetration(scene, model, every: int = 5) -> tuple[float, float]:
    """Interpenetration of a scene's true bodies: p95 over frames of the per-frame p95,
    and the max, cm (every ``every``-th frame, as for the fits)."""
    pens = [penetration(scene.vertices(f), model.faces) for f in range(0, scene.num_frames, every)]
    return 100 * float(np.percentile([p.p95 for p in pens], 95)), 100 * max(p.max for p in pens)


class TermTimer:
    """CPU time spent in the interpenetration terms (``add`` of the classes of
    ``closecap.fit.interpenetration``) while active: the term's own cost, measured
    directly rather than as a difference of two runs."""

    def __init__(self):
        self.cpu = 0.0
        self._orig = []

    def _wrap(self, orig):
        def timed(*args, **kwargs):
            c = time.process_time()
            try:
                return orig(*args, **kwargs)
            finally:
                self.cpu += time.process_time() - c

        return timed

    def __enter__(self):
        # here, not at the top: a --baseline worker runs an older closecap.fit without it
        from closecap.fit import interpenetration

        for cls in (interpenetration.SurfaceContacts, interpenetration.SphereCollisions):
            self._orig.append((cls, cls.add))
            cls.add = self._wrap(cls.add)
        return self

    def __exit__(self, *exc):
        for cls, orig in self._orig:
            cls.add = orig
        self._orig = []
        return False


def run_fit(scene, tracks, model, config, pen_every: int = 5):
    """Fit and score: MPJPE/PVE (mm), interpenetration (cm), timings (ms)."""
    t0, c0 = time.perf_counter(), time.process_time()
    with TermTimer() as term:
        bodies = list(fit_sequence(tracks, list(scene.cams), model, config))
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    kp_err, v_err, pens, warm, scratch, reproj = [], [], [], [], [], []
    warm_cpu, scratch_cpu = [], []
    faces = model.faces
    for fb in bodies:
        f = fb.frame
        verts = {}
        for b in fb.people:
            out = model.forward(b.poses[None], b.shapes[None], b.Rh[None], b.Th[None])
            gt = scene.keypoints3d[f, b.id]
            ok = np.isfinite(gt).all(-1)
            kp_err.append(mpjpe(out.keypoints[0][ok], gt[ok]))
            if scene.people:
                gp = scene.people[b.id]
                gv = model.forward(
                    gp.poses[f][None], gp.betas[None], gp.Rh[f][None], gp.Th[f][None]
                ).vertices[0]
                v_err.append(pve(out.vertices[0], gv))
            verts[b.id] = out.vertices[0]
            is_warm = b.extra["init"] == "warm"
            (warm if is_warm else scratch).append(b.extra["time_ms"])
            (warm_cpu if is_warm else scratch_cpu).append(b.extra["cpu_ms"])
            reproj.append(b.extra["reprojection_px"])
        if len(verts) >= 2 and f % pen_every == 0:
            pens.append(penetration(list(verts.values()), faces))
    n = sum(len(fb.people) for fb in bodies)
    p95 = float(np.percentile([p.p95 for p in pens], 95)) if pens else float("nan")
    return {
        "mpjpe": float(np.mean(kp_err)) if kp_err else float("nan"),
        "pve": float(np.mean(v_err)) if v_err else float("nan"),
        "pen_p95_cm": 100 * p95,
        "pen_max_cm": 100 * max((p.max for p in pens), default=float("nan")),
        "reproj_px": float(np.median(reproj)) if reproj else float("nan"),
        "ms_per_person_frame": 1e3 * wall / max(n, 1),
        "cpu_ms_per_person_frame": 1e3 * cpu / max(n, 1),
        "warm_ms": float(np.median(warm)) if warm else float("nan"),
        "scratch_ms": float(np.median(scratch)) if scratch else float("nan"),
        "warm_cpu_ms": float(np.median(warm_cpu)) if warm_cpu else float("nan"),
        "scratch_cpu_ms": float(np.median(scratch_cpu)) if scratch_cpu else float("nan"),
        "person_frames": n,
        "collision_cpu_ms_per_person_frame": 1e3 * term.cpu / max(n, 1),
    }


def speed_run(cams, tracks, model) -> dict:
    """One default-mode fit of tracks seen by cameras: the warm-started person-frames' CPU
    ms (median and mean of ``extra["cpu_ms"]``, as in the tables) and all person-frames'
    (shape estimation and first frames included)."""
    c0 = time.process_time()
    bodies = list(fit_sequence(tracks, list(cams), model, FitConfig.for_mode("default")))
    cpu = time.process_time() - c0
    warm = [b.extra["cpu_ms"] for fb in bodies for b in fb.people if b.extra["init"] == "warm"]
    n = sum(len(fb.people) for fb in bodies)
    return {
        "warm": float(np.median(warm)),
        "warm_mean": float(np.mean(warm)),
        "all": 1e3 * cpu / max(n, 1),
    }


def speed_scene(model, args):
    """The 8-view scene of the tables (salsa or procedural) and its oracle tracks."""
    rig = ring_rig(8)
    if args.scene == "salsa":
        scene = salsa_scene(model, rig, trial="01", frames=args.frames, data_root=DATA)
    else:
        scene = procedural_scene(
            model, rig, frames=args.frames, seed=args.seed, distance=args.distance
        )
    dets = render_detections(scene, NoiseConfig(), seed=args.seed)
    return scene, oracle_tracks(rig, dets, scene.num_people)


CAMERA_FIELDS = ("name", "K", "dist", "R", "t", "width", "height", "model")


def write_speed_input(path: Path, cams, tracks: list[FrameTracks]) -> None:
    """The cameras and tracks of a speed run as plain arrays (a pickle of dicts, tuples and
    arrays), which any revision's ``Camera`` and ``types`` rebuild (:func:`read_speed_input`)."""
    data = {
        "cams": [{f: getattr(c, f) for f in CAMERA_FIELDS} for c in cams],
        "tracks": [
            (
                ft.frame,
                [(p.id, p.detection_index, p.keypoints2d, p.keypoints3d) for p in ft.people],
            )
            for ft in tracks
        ],
    }
    path.write_bytes(pickle.dumps(data))


def read_speed_input(path: Path) -> tuple[list, list[FrameTracks]]:
    """The cameras and tracks written by :func:`write_speed_input` (a file of this run)."""
    data = pickle.loads(path.read_bytes())
    cams = [Camera(**c) for c in data["cams"]]
    tracks = [FrameTracks(f, tuple(TrackedPerson(*p) for p in ps)) for f, ps in data["tracks"]]
    return cams, tracks


def speed_worker(args) -> None:
    """Serve ``--baseline``: read the cameras and tracks once, then time one fit per input
    line."""
    model = load_model(args.model)
    cams, tracks = read_speed_input(Path(args.speed_input))
    speed_run(cams, tracks[:2], model)  # warm-up: the model's folded arrays and caches
    print("ready", flush=True)
    for _ in sys.stdin:
        print(json.dumps(speed_run(cams, tracks, model)), flush=True)


@contextmanager
def baseline_source(rev: str, scope: str) -> Iterator[tuple[Path, str]]:
    """A ``src`` folder for the baseline: git revision ``rev``'s (scope "all"), or this
    checkout's with ``closecap/fit`` from ``rev`` (scope "fit": the fitter's own change,
    on the same body model and the rest), and the short commit id."""
    with revision_source(ROOT, rev) as (src, commit):
        if scope == "all":
            yield src, commit
            return
        with tempfile.TemporaryDirectory() as tmp:
            dst = Path(tmp) / "src"
            shutil.copytree(
                ROOT / "src", dst, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info")
            )
            shutil.rmtree(dst / "closecap" / "fit")
            shutil.copytree(src / "closecap" / "fit", dst / "closecap" / "fit")
            yield dst, commit


def bench_baseline(args) -> list[str]:
    """Markdown lines: the speed of ``args.baseline`` and of this checkout, one fit of each
    in turn (the order alternating), the best of ``args.rounds`` per side; both fit the
    cameras and tracks built here."""
    scene, tracks = speed_scene(load_model(args.model), args)
    with (
        tempfile.TemporaryDirectory() as tmp,
        baseline_source(args.baseline, args.baseline_scope) as (src, commit),
    ):
        speed_input = Path(tmp) / "speed_input.pkl"
        write_speed_input(speed_input, scene.cams, tracks)
        worker = [
            str(Path(__file__).resolve()),
            "--speed-worker",
            "--speed-input",
            str(speed_input),
            "--model",
            args.model,
        ]
        before, after = Worker(worker, src, ROOT), Worker(worker, None, ROOT)
        runs: dict[str, list[dict]] = {"before": [], "after": []}
        try:
            for r in range(args.rounds):
                for side in ("before", "after") if r % 2 == 0 else ("after", "before"):
                    runs[side].append((before if side == "before" else after).ask("fit"))
        finally:
            before.close()
            after.close()
    best = {side: {k: min(run[k] for run in rs) for k in rs[0]} for side, rs in runs.items()}
    what = "closecap/fit" if args.baseline_scope == "fit" else "src"
    lines = [
        f"| CPU ms per person-frame | before ({commit}'s {what}) | after (this checkout) "
        "| after / before, best of each | after / before, median over rounds |",
        "|---|---|---|---|---|",
    ]
    for key, label in (
        ("warm", "warm-started (median)"),
        ("warm_mean", "warm-started (mean)"),
        ("all", "all (shape estimation, first frames)"),
    ):
        b, a = best["before"][key], best["after"][key]
        # each round's two fits ran back to back: their ratio is the least affected by drift
        paired = np.median(
            [ra[key] / rb[key] for rb, ra in zip(runs["before"], runs["after"], strict=True)]
        )
        lines.append(f"| {label} | {b:.2f} | {a:.2f} | {a / b:.2f} | {paired:.2f} |")
    return lines


def fmt(x, d=1):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{d}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="default", help="default | toy | PATH")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument(
        "--views-frames",
        type=int,
        default=12,
        help="frames of the error-against-views table (default 12)",
    )
    ap.add_argument("--quick", action="store_true", help="12 frames, fewer rows")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--panoptic", action="store_true", help="also CMU Panoptic band scenes")
    ap.add_argument(
        "--scene",
        default="procedural",
        choices=["procedural", "salsa"],
        help="procedural pair (no data needed) or CMU salsa (real contact)",
    )
    ap.add_argument(
        "--distance",
        type=float,
        default=0.4,
        help="procedural scene: pelvis distance, metres (default 0.4)",
    )
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/fit.md")
    ap.add_argument(
        "--baseline",
        metavar="REV",
        help="only the speed, side by side with git revision REV (see the usage)",
    )
    ap.add_argument(
        "--baseline-scope",
        choices=["fit", "all"],
        default="fit",
        help="REV's closecap/fit on this checkout (default), or all of REV's src",
    )
    ap.add_argument(
        "--rounds",
        type=int,
        default=8,
        help="--baseline: fits of each side, in turn (the best of each)",
    )
    ap.add_argument("--speed-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--speed-input", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.speed_worker:  # one side of --baseline, in its own process
        speed_worker(args)
        return 0
    if args.baseline:
        lines = [
            f"# Body fit speed, side by side ({datetime.date.today().isoformat()})",
            "",
            f"Machine: {platform.platform()}, Python {platform.python_version()}, NumPy "
            f"{np.__version__}; load average at start {os.getloadavg()[0]:.1f} on "
            f"{os.cpu_count()} cores (shared machine). Scene: {args.scene}, "
            f"{args.frames} frames, 8 views, default mode; each side in its own process, "
            f"{args.rounds} fits each in turn, the best of each; process (CPU) time.",
            "",
        ]
        lines += bench_baseline(args)
        text = "\n".join(lines) + "\n"
        print(text)
        if args.write:
            write_result("fit_baseline.md", text)
        return 0
    frames = 12 if args.quick else args.frames
    model = load_model(args.model)
    rig = ring_rig(8)
    if args.scene == "salsa":
        scene = salsa_scene(model, rig, trial="01", frames=frames, data_root=DATA)
        desc = "CMU salsa pair (trial 01, the closest window)"
    else:
        scene = procedural_scene(model, rig, frames=frames, seed=args.seed, distance=args.distance)
        desc = f"procedural two-person, face to face {args.distance} m apart (pelvis)"
    dets = render_detections(scene, NoiseConfig(), seed=args.seed)
    lines = [
        f"# Body fit benchmark ({datetime.date.today().isoformat()})",
        "",
        f"Machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}, NumPy {np.__version__}; load average at "
        f"start {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (shared machine).",
        f"Model: {getattr(model, 'name', args.model)} ({model.num_joints} joints, "
        f"{model.num_betas} betas, {model.num_vertices} vertices). Scene: {desc}, "
        f"{frames} frames, 8-view ring (1296x972), default 2D noise model, oracle "
        "association. Times: wall clock on a shared machine, CPU time beside it.",
        "",
    ]

    lines += [
        "## Accuracy and speed, 8 views",
        "",
        "| mode | MPJPE mm | PVE mm | interpen. p95 cm | interpen. max cm | reproj px "
        "| ms / person-frame, all (wall; CPU) | warm ms (wall; CPU) "
        "| from scratch ms (wall; CPU) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    tracks = oracle_tracks(rig, dets, scene.num_people)
    # warm-up: the body model builds folded arrays and caches on first use
    for mode in ("default", "paper"):
        list(fit_sequence(tracks[:2], list(scene.cams), model, FitConfig.for_mode(mode)))
    gp95, gmax = sequence_penetration(scene, model)
    if args.scene == "salsa":
        raw = salsa_scene(model, rig, trial="01", frames=frames, data_root=DATA, separate=False)
        rp95, rmax = sequence_penetration(raw, model)
        lines.append(
            f"| ground truth as retargeted (not used) | - | - | {rp95:.2f} | {rmax:.2f} "
            "| - | - | - | - |"
        )
    lines.append(f"| ground truth | 0 | 0 | {gp95:.2f} | {gmax:.2f} | - | - | - | - |")
    configs = {
        "default": FitConfig.for_mode("default"),
        "default, no collision": FitConfig.for_mode("default", collision_weight=0.0),
        "default, sphere proxy": FitConfig.for_mode("default", collision_proxy="spheres"),
        "paper": FitConfig.for_mode("paper"),
    }
    if args.quick:
        configs.pop("default, no collision")
        configs.pop("default, sphere proxy")
    results = {}
    for name, cfg in configs.items():
        r = run_fit(scene, tracks, model, cfg)
        results[name] = r
        lines.append(
            f"| {name} | {fmt(r['mpjpe'])} | {fmt(r['pve'])} | {fmt(r['pen_p95_cm'], 2)}"
            f" | {fmt(r['pen_max_cm'], 2)} | {fmt(r['reproj_px'])} | "
            f"{fmt(r['ms_per_person_frame'])}; {fmt(r['cpu_ms_per_person_frame'])} | "
            f"{fmt(r['warm_ms'])}; {fmt(r['warm_cpu_ms'])} | "
            f"{fmt(r['scratch_ms'])}; {fmt(r['scratch_cpu_ms'])} |"
        )
        print(lines[-1], file=sys.stderr)

    lines += [
        "",
        "Interpenetration term's own CPU time (`closecap.fit.interpenetration`, timed "
        "inside the same runs), ms per person-frame: "
        + ", ".join(
            f"{name} {r['collision_cpu_ms_per_person_frame']:.2f}"
            for name, r in results.items()
            if name != "paper"
        )
        + ".",
    ]
    gt = scene.meta.get("gt_contact")
    if gt:
        lines += [
            "",
            f"Ground truth separated where the bodies interpenetrate "
            f"(`closecap.eval.synth`, version {gt['version']}): {gt['frames_changed']} of "
            f"{scene.num_frames} frames changed, keypoints moved by "
            f"{gt['keypoint_motion_mean_mm']:.1f} mm on average (max "
            f"{gt['keypoint_motion_max_mm']:.0f} mm); proxy depth "
            f"{gt['proxy_depth_before_mm']:.0f} -> {gt['proxy_depth_after_mm']:.0f} mm.",
        ]
    lines += [
        "",
        "## Error against the number of views (MPJPE / PVE mm; `min_views=1`)",
        "",
        "| views | default MPJPE | default PVE | paper MPJPE | paper PVE |",
        "|---|---|---|---|---|",
    ]
    for nv in (1, 2, 4, 8) if not args.quick else (1, 8):
        idx = [int(round(i * 8 / nv)) for i in range(nv)]
        cams = [rig[i] for i in idx]
        sub = subset_detections(dets, idx)
        nf = min(args.views_frames, scene.num_frames)
        sc = scene.with_cams(cams)
        tr = oracle_tracks(cams, sub, scene.num_people)[:nf]
        row = [str(nv)]
        for mode in ("default", "paper"):
            r = run_fit(sc, tr, model, FitConfig.for_mode(mode, min_views=1), pen_every=10**9)
            row += [fmt(r["mpjpe"]), fmt(r["pve"])]
        lines.append("| " + " | ".join(row) + " |")
        print(lines[-1], file=sys.stderr)

    if args.panoptic and (DATA / "panoptic").is_dir():
        from closecap.eval.panoptic import panoptic_scene, panoptic_visibility

        lines += [
            "",
            "## CMU Panoptic band scenes (real 3D, projected 2D with noise)",
            "",
            "| sequence | views | people | frames | MPJPE mm (COCO-17 joints) |",
            "|---|---|---|---|---|",
        ]
        for seq in ("160906_band1", "160906_band2"):
            ps = panoptic_scene(DATA, seq, num_views=8, frames=10 if not args.quick else 5)
            pd = render_detections(
                ps, NoiseConfig(), seed=args.seed, visibility_fn=panoptic_visibility
            )
            tr = oracle_tracks(list(ps.cams), pd, ps.num_people)
            r = run_fit(ps, tr, model, FitConfig.for_mode("default"), pen_every=10**9)
            lines.append(f"| {seq} | 8 | {ps.num_people} | {ps.num_frames} | {fmt(r['mpjpe'])} |")
            print(lines[-1], file=sys.stderr)

    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        write_result("fit.md", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
