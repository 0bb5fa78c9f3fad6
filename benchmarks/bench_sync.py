"""Benchmark: synchronisation of the views from the people's motion (issue #14).

1. Demo_MultiPerson (examples/demo, 4 views, 100 frames at 60 fps): the YOLO11n-pose
   keypoints of ``closecap detect`` shifted per view by cropping frames with random known
   offsets (-30..30 frames per view, the first view the reference), then ``synchronise``
   with Calib.qca.txt (epipolar method) and without (keypoint speeds); a trial is exact when
   every offset rounds to the truth. CPU and wall time per synchronisation.
2. Synthetic procedural pair (toy body, rings of 4 and 8 cameras, detector-like noise,
   90 frames at 30 fps, no occlusion) rendered with sub-frame time shifts (-3..3 frames,
   ``render_detections(time_shift=...)``), one scene and shifts per seed; and a 180-frame
   60 fps scene whose odd views keep every other frame (30 fps): the error of the
   recovered sub-frame offsets, in each view's own frames.

``--joint`` adds the same cases with the joint triangulation cost over all views
(``synchronise(..., joint=True)``, :mod:`closecap.calib.sync_joint`) beside the default.

    python benchmarks/bench_sync.py --keypoints DIR [--trials 20] [--seeds 0,1,2] [--joint]
        [--write]
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from pathlib import Path

import numpy as np
from _bench import write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.calib import read_calibration
from closecap.calib.sync import ViewMotion, synchronise
from closecap.eval import rigs
from closecap.eval.occlusion import keypoint_visibility
from closecap.eval.synth import procedural_scene, render_detections
from closecap.eval.toybody import load_model
from closecap.pipeline.sync import keypoint_views, motion_of

ROOT = Path(__file__).resolve().parents[1]


def demo_trials(keypoints: Path, trials: int, seeds: list[int], joint: bool) -> list[str]:
    names, frames = keypoint_views(keypoints)
    full = [motion_of(n, f, 60.0) for n, f in zip(names, frames, strict=True)]
    cams = {c.name: c for c in read_calibration(ROOT / "examples/demo/calibration/Calib.qca.txt")}
    cams = [cams[n] for n in names]
    lines = []
    kinds = [
        ("epipolar, whole frames", cams, False, False),
        ("epipolar", cams, True, False),
        ("speed, whole frames", None, False, False),
    ]
    if joint:
        kinds.insert(1, ("joint triangulation, whole frames", cams, False, True))
    for label, use, sub, jnt, seed in (
        (f"{what}, seed {seed}", use, sub, jnt, seed)
        for seed in seeds
        for what, use, sub, jnt in kinds
    ):
        exact, cpu, wall = 0, [], []
        rng = np.random.default_rng(seed)
        for _ in range(trials):
            o = np.r_[0, rng.integers(-30, 31, len(names) - 1)]
            s = max(0, o.max()) - o
            views = [
                ViewMotion(v.name, v.xy[s[k] :], v.conf[s[k] :], v.fps) for k, v in enumerate(full)
            ]
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                res = synchronise(views, use, subframe=sub, joint=jnt)
                exact += bool(np.all(np.round(res.offsets) == o))
            except Exception:  # noqa: BLE001 - a failed trial counts as not exact
                pass
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        lines.append(
            f"| demo, {label} | {exact}/{trials} exact | {np.mean(cpu):.2f} s CPU, "
            f"{np.mean(wall):.2f} s wall (mean), {max(wall):.2f} s wall (max) |"
        )
    return lines


def _no_occlusion(cam, kp, f):
    """Visibility without the mesh z-buffer (in-image keypoints visible; faster)."""
    return keypoint_visibility(cam, kp, np.full((0, 1, 1), np.inf))


def _synthetic_views(n: int, seed: int, mixed: bool):
    """(views, cameras, true offsets) of one synthetic scene (see the module docstring)."""
    model = load_model("toy")
    rng = np.random.default_rng(seed)
    fps = 60.0 if mixed else 30.0
    sc = procedural_scene(model, rigs.ring_rig(n), frames=180 if mixed else 90, fps=fps, seed=seed)
    shift = np.r_[0.0, rng.uniform(-6, 6, n - 1) if mixed else rng.uniform(-3, 3, n - 1)]
    dets = render_detections(sc, seed=seed + 1, time_shift=shift, visibility_fn=_no_occlusion)
    views, truth = [], shift.copy()
    for v, c in enumerate(sc.cams):
        per = [fr.views[v] for fr in dets.frames]
        if mixed and v % 2:
            views.append(motion_of(c.name, per[::2], fps / 2))
            truth[v] = shift[v] / 2
        else:
            views.append(motion_of(c.name, per, fps))
    return views, sc.cams, truth


def synthetic(seeds: list[int], joint: bool) -> list[str]:
    lines = []
    for label, n, mixed, jnt in (
        (f"{what}{', joint triangulation' if jnt else ''}", n, mixed, jnt)
        for what, n, mixed in (
            ("ring of 4, 30 fps", 4, False),
            ("ring of 8, 30 fps", 8, False),
            ("ring of 4, 60 and 30 fps", 4, True),
        )
        for jnt in ((False, True) if joint else (False,))
    ):
        errs, cpu = [], []
        for seed in seeds:
            views, cams, truth = _synthetic_views(n, seed, mixed)
            c0 = time.process_time()
            res = synchronise(views, cams, joint=jnt)
            cpu.append(time.process_time() - c0)
            errs.append(np.abs(res.offsets - truth)[1:])
        e = np.concatenate(errs)
        worst = ", ".join(f"{x.max():.2f}" for x in errs)
        lines.append(
            f"| synthetic {label}, sub-frame shifts, seeds {','.join(map(str, seeds))} | "
            f"error mean {e.mean():.3f}, max {e.max():.2f} frames (max per seed {worst}); "
            f"{np.mean(e <= 0.1):.0%} of views within 0.1 | {np.mean(cpu):.2f} s CPU (mean) |"
        )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--keypoints", type=Path, required=True, help="closecap detect of the demo")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated seeds")
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument(
        "--joint", action="store_true", help="also the joint triangulation cost (synchronise joint)"
    )
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    seeds = [int(x) for x in args.seeds.split(",")]
    rows = demo_trials(args.keypoints, args.trials, seeds, args.joint)
    if not args.skip_synthetic:
        rows += synthetic(seeds + [seeds[-1] + 1, seeds[-1] + 2], args.joint)
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    text = "\n".join(
        [
            f"## Synchronisation ({when}, {cpu_name()}, {os.cpu_count()} cores, shared)",
            "",
            "| case | result | time |",
            "|---|---|---|",
            *rows,
            "",
        ]
    )
    print(text)
    if args.write:
        write_result("sync.md", text)


if __name__ == "__main__":
    main()
