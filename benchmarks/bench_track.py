"""Tracking: identity accuracy on synthetic close-contact scenes, and speed.

Usage::

    python benchmarks/bench_track.py                 # print the tables
    python benchmarks/bench_track.py --write         # also write benchmarks/results/track.md
    python benchmarks/bench_track.py --frames 1000   # longer sequences (slow to render)

Accuracy: the evaluation helper's scenes (:mod:`closecap.eval.synth`): the CMU salsa pair
(real close contact; procedural pair when the mocap is absent) on the paper's 12-view
MHHI-like rig, 8 and 4 of those views, occlusion from the toy body's z-buffer, the
"default" and "hard" detector noise (swaps, misses, false positives, outliers). Per view,
identity switches (CLEAR-MOT) and IDF1 from :mod:`closecap.eval.identity`, and the share
of true 2D detections given their person's identity (majority map, one per track).
Also our own skeleton scene with a bystander seen by two views and a person leaving
for 2 s (re-identification).

Speed: process time per frame of ``GeometricTracker.step`` (association + robust
triangulation + track update) at 12, 8 and 4 views and 2 people, after 10 warm-up
frames; the paper mode (ORB + SIFT feature matching) and the geometric mode on the
real Demo_MultiPerson videos (4 views, 1088x1920; video decoding not counted).

Before / after, side by side::

    python benchmarks/bench_track.py --speed-only --baseline 6b6b749   # any git revision

runs the synthetic speed rows of this checkout and of that revision (``git archive`` into
a temporary folder, its ``src`` first on the path) in alternating subprocesses, several
rounds, and keeps the best median of each: the machine is shared, so both sides see the
same load. ``--speed-only`` alone prints the speed table without the accuracy tables.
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
from collections import Counter
from pathlib import Path

import numpy as np
from _bench import Worker, revision_source, write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap import cameras
from closecap.eval import rigs, synth
from closecap.eval.identity import detection_frames_2d, identity_scores
from closecap.eval.noise import NoiseConfig
from closecap.eval.toybody import toy_body_model
from closecap.track import TrackConfig, track_sequence
from closecap.track._synth import close_contact_scene, identity_stats
from closecap.track.multiview import GeometricTracker

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
DEMO = DATA / "pose2sim" / "Demo_MultiPerson"
DEMO_DETS = ROOT / ".." / "tmp" / "detections" / "Demo_MultiPerson"


def _table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


CACHE = Path(os.environ.get("CLOSECAP_CACHE", Path.home() / ".cache" / "closecap")) / "bench_track"


def cached(key: str, make):
    """Rendering the scenes dominates the run time: keep them between runs."""
    path = CACHE / f"{key}.pkl"
    if path.exists():
        with open(path, "rb") as fh:
            return pickle.load(fh)
    obj = make()
    CACHE.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(obj, fh)
    return obj


def predicted_ids(out, frames) -> list[list[np.ndarray]]:
    pred = []
    for ft, fd in zip(out, frames, strict=True):
        pv = [np.full(len(v), -1) for v in fd.views]
        for p in ft.people:
            for v, d in enumerate(p.detection_index):
                if d >= 0:
                    pv[v][d] = p.id
        pred.append(pv)
    return pred


def scores(out, dets) -> dict:
    gt = [list(x) for x in dets.view_ids]
    pred = predicted_ids(out, dets.frames)
    per_view = [identity_scores(f, 0.5) for f in detection_frames_2d(gt, pred)]
    votes: dict[int, Counter] = {}
    for g, p in zip(gt, pred, strict=True):
        for gv, pv in zip(g, p, strict=True):
            for a, b in zip(gv, pv, strict=True):
                if b >= 0:
                    votes.setdefault(int(b), Counter())[int(a)] += 1
    owner = {k: c.most_common(1)[0][0] for k, c in votes.items()}
    true = sum(int((np.asarray(gv) >= 0).sum()) for g in gt for gv in g)
    right = sum(
        1
        for g, p in zip(gt, pred, strict=True)
        for gv, pv in zip(g, p, strict=True)
        for a, b in zip(gv, pv, strict=True)
        if a >= 0 and b >= 0 and owner[b] == a
    )
    return dict(
        switches=sum(s.switches for s in per_view),
        idf1=float(np.mean([s.idf1 for s in per_view])),
        right=right / max(true, 1),
        ids=len(owner),
    )


def bench_accuracy(frames: int, seed: int, modes) -> tuple[str, str]:
    model = toy_body_model()
    full = rigs.mhhi_rig()
    try:
        step = 4 if frames * 4 <= 2240 else 2  # trial 01 has 2242 frames at 120 fps
        scene = synth.salsa_scene(model, full, frames=frames, step=step, data_root=str(DATA))
        what = f"CMU salsa pair 60/61 trial 01 ({120 // step} fps)"
    except Exception as err:  # noqa: BLE001 - fall back, and say so in the table
        scene = synth.procedural_scene(model, full, frames=frames, seed=seed, distance=0.5)
        what = f"procedural pair 0.5 m apart ({type(err).__name__}: salsa unavailable)"
    rows = []
    for noise in ("default", "hard"):
        for V in (8, 4):
            cams = rigs.select_views(full, V)
            idx = [full.index(c) for c in cams]
            dets = cached(
                f"{scene.name}_{frames}_{scene.fps:g}_{noise}_{V}_{seed}",
                lambda cams=cams, idx=idx, noise=noise: synth.render_detections(
                    scene.with_cams(cams), NoiseConfig.preset(noise), seed=seed, camera_index=idx
                ),
            )
            for mode in modes:
                out = list(track_sequence(dets.frames, cams, TrackConfig(mode=mode)))
                s = scores(out, dets)
                per_k = 1000.0 * s["switches"] / frames
                rows.append(
                    [
                        noise,
                        V,
                        mode,
                        s["switches"],
                        f"{per_k:.1f}",
                        f"{s['idf1']:.4f}",
                        f"{100 * s['right']:.2f}",
                        s["ids"],
                    ]
                )
    header = [
        "noise",
        "views",
        "mode",
        "switches",
        "switches / 1000 frames",
        "IDF1 (mean of views)",
        "% 2D right id",
        "ids",
    ]
    return what, _table(header, rows)


def bench_own_scene(frames: int) -> str:
    rows = []
    for V in (8, 4):
        sc = close_contact_scene(
            num_views=V,
            num_frames=frames,
            gap=0.3,
            noise_px=4,
            dropout=0.15,
            false_positive_rate=0.3,
            bystander=True,
            seed=2,
            absent=(frames // 3, frames // 3 + 60),
        )
        for mode in ("geometric", "temporal", "none"):
            out = list(track_sequence(sc.frames, sc.cams, TrackConfig(mode=mode)))
            st = identity_stats(out, sc.truth)
            rows.append(
                [
                    V,
                    mode,
                    st["switches"],
                    f"{100 * st['correct_fraction']:.2f}",
                    st["false_merges"],
                    len({p.id for f in out for p in f.people}),
                ]
            )
    return _table(
        ["views", "mode", "switches", "% 2D right id", "bystander/FP merged", "ids"], rows
    )


SPEED_ROWS = [(V, tri) for V in (12, 8, 4) for tri in ("fast", "ransac")]


def speed_streams(frames: int, seed: int) -> dict[int, tuple]:
    """Cameras and detections of the synthetic speed scene, per number of views."""
    model = toy_body_model()
    full = rigs.mhhi_rig()
    scene = synth.procedural_scene(model, full, frames=frames, seed=seed, distance=0.5)
    dets = cached(
        f"speed_{frames}_{seed}",
        lambda: synth.render_detections(scene, NoiseConfig.preset("default"), seed=seed),
    )
    out = {}
    for V in sorted({v for v, _ in SPEED_ROWS}):
        cams = rigs.select_views(full, V)
        out[V] = (cams, synth.subset_detections(dets, [full.index(c) for c in cams]).frames)
    return out


def time_row(cams, frames, tri: str) -> tuple[float, float]:
    """Median and mean process time (seconds) of one step, after 10 warm-up frames."""
    # the tracker takes a Rig; a --baseline revision from before it, the cameras
    rig = cameras.Rig(cams) if hasattr(cameras, "Rig") else cams
    tr = GeometricTracker(rig, TrackConfig(triangulation=tri))
    for fd in frames[:10]:
        tr.step(fd)
    times = []
    for fd in frames[10:]:
        t0 = time.process_time()
        tr.step(fd)
        times.append(time.process_time() - t0)
    return float(np.median(times)), float(np.mean(times))


def speed_label(V: int, tri: str) -> list[str]:
    return [f"geometric, triangulation {tri}", f"synthetic, {V} views, 2 people"]


def bench_speed(frames: int, seed: int) -> list[list]:
    streams = speed_streams(frames, seed)
    rows = []
    for V, tri in SPEED_ROWS:
        # the machine is shared: keep the best of three runs
        med, mean = min(time_row(*streams[V], tri) for _ in range(3))
        rows.append(speed_label(V, tri) + [f"{1000 * med:.2f} (mean {1000 * mean:.2f})"])
    return rows


def speed_worker(frames: int, seed: int) -> None:
    """Serve ``--baseline``: read "V triangulation" lines, answer one JSON timing each."""
    streams = speed_streams(frames, seed)
    print("ready", flush=True)
    for line in sys.stdin:
        V, tri = line.split()
        print(json.dumps(time_row(*streams[int(V)], tri)), flush=True)


def bench_baseline(rev: str, frames: int, seed: int, rounds: int) -> tuple[str, list[list]]:
    """Speed rows of git revision ``rev`` and of this checkout, one run of each in turn."""
    worker = [
        str(Path(__file__).resolve()),
        "--speed-worker",
        "--speed-frames",
        str(frames),
        "--seed",
        str(seed),
    ]
    with revision_source(ROOT, rev) as (src, commit):
        before, after = Worker(worker, src, ROOT), Worker(worker, None, ROOT)
        rows = []
        try:
            for V, tri in SPEED_ROWS:
                b, a = [], []
                for _ in range(rounds):
                    b.append(tuple(before.ask(f"{V} {tri}")))
                    a.append(tuple(after.ask(f"{V} {tri}")))
                (bm, bmean), (am, amean) = min(b), min(a)
                rows.append(
                    speed_label(V, tri)
                    + [
                        f"{1000 * bm:.2f} (mean {1000 * bmean:.2f})",
                        f"{1000 * am:.2f} (mean {1000 * amean:.2f})",
                        f"{am / bm:.2f}",
                    ]
                )
        finally:
            before.close()
            after.close()
    return commit, rows


def numpy_call_latency_us() -> float:
    """Process time of one tiny NumPy operation: the per-call overhead that dominates here."""
    x = np.random.default_rng(0).random(100)
    t0 = time.process_time()
    for _ in range(100_000):
        x + 1.0
    return 10.0 * (time.process_time() - t0)


def bench_demo(frames: int) -> list[list]:
    if not (DEMO / "videos").exists() or not DEMO_DETS.exists():
        return [["paper / geometric", "Demo_MultiPerson (not available)", "-"]]
    from closecap.calib import read_calibration
    from closecap.io import find_view_paths, open_views, read_keypoints_dir

    cams = read_calibration(DEMO / "calibration" / "Calib.qca.txt")
    names = [c.name for c in cams]
    src = read_keypoints_dir(DEMO_DETS, names)
    _, paths = find_view_paths(DEMO / "videos", names)
    with open_views(paths, names) as reader:
        images = [imgs for _, imgs in reader.frames(0, frames)]
    dets = [src[i] for i in range(frames)]
    rows = []
    for mode in ("geometric", "temporal", "paper"):
        t0 = time.process_time()
        out = list(
            track_sequence(
                dets, cams, TrackConfig(mode=mode), images=images if mode != "geometric" else None
            )
        )
        ms = 1000 * (time.process_time() - t0) / frames
        ids = len({p.id for f in out for p in f.people})
        rows.append(
            [mode, f"Demo_MultiPerson, 4 views 1088x1920, {frames} frames, {ids} ids", f"{ms:.1f}"]
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames of the accuracy scenes")
    ap.add_argument("--speed-frames", type=int, default=110)
    ap.add_argument("--demo-frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--speed-only", action="store_true", help="only the speed table (no accuracy tables)"
    )
    ap.add_argument(
        "--baseline",
        metavar="REV",
        help="with --speed-only: also time git revision REV, side by side",
    )
    ap.add_argument(
        "--rounds",
        type=int,
        default=5,
        help="alternating runs per row of --baseline (best median of each side)",
    )
    ap.add_argument("--speed-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    if args.speed_worker:  # one side of --baseline, in its own process
        speed_worker(args.speed_frames, args.seed)
        return
    head = [
        "# Tracking benchmark",
        "",
        f"{datetime.date.today().isoformat()}, {platform.platform()}, {cpu_name()}, "
        f"Python {platform.python_version()}, NumPy {np.__version__}",
        "",
    ]
    load = (
        f"Load average while measuring: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
        "(other jobs shared the machine); one tiny NumPy operation (100-element add) took "
        f"{numpy_call_latency_us():.2f} us."
    )
    if args.speed_only:
        if args.baseline:
            commit, rows = bench_baseline(args.baseline, args.speed_frames, args.seed, args.rounds)
            table = _table(
                [
                    "method",
                    "input",
                    f"before ({commit}) ms / frame",
                    "after ms / frame",
                    "after / before",
                ],
                rows,
            )
            note = (
                f"Median (mean) process time per frame over {args.speed_frames - 10} frames; "
                f"per row, {args.rounds} runs of each side in turn (before, after, before, "
                "...), the best of each."
            )
        else:
            table = _table(
                ["method", "input", "ms / frame"], bench_speed(args.speed_frames, args.seed)
            )
            note = "Median (mean) per frame, best of 3 runs."
        text = "\n".join(
            head + ["## Speed (process time per frame)", "", load + " " + note, "", table, ""]
        )
        print(text)
        if args.write:
            write_result("track_quiet.md", text)
        return
    what, acc = bench_accuracy(args.frames, args.seed, ("geometric", "temporal", "none"))
    own = bench_own_scene(args.frames)
    speed = bench_speed(args.speed_frames, args.seed) + bench_demo(args.demo_frames)
    text = "\n".join(
        head
        + [
            f"## Identity accuracy: {what}, {args.frames} frames (`closecap.eval` scenes)",
            "",
            acc,
            "",
            f"## Identity accuracy: own skeleton scene (30 cm apart, bystander in 2 views, "
            f"FP 30%/view, one person away for 60 frames), {args.frames} frames",
            "",
            own,
            "",
            "## Speed (process time per frame)",
            "",
            load + " Synthetic rows: median (mean) per frame, best of 3 runs.",
            "",
            _table(["method", "input", "ms / frame"], speed),
            "",
        ]
    )
    print(text)
    if args.write:
        write_result("track.md", text)


if __name__ == "__main__":
    main()
