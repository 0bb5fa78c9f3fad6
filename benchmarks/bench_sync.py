"""Benchmark: synchronisation of the views from the people's motion (issue #14).

1. Demo_MultiPerson (examples/demo, 4 views, 100 frames at 60 fps): the YOLO11n-pose
   keypoints of ``closecap detect`` shifted per view by cropping frames with random known
   offsets (-30..30 frames per view, the first view the reference), then ``synchronise``
   with Calib.qca.txt (epipolar method) and without (keypoint speeds); a trial is exact when
   every offset rounds to the truth. CPU and wall time per synchronisation.
2. Synthetic procedural pair (toy body, 4-camera ring, detector-like noise, 90 frames at
   30 fps, no occlusion) rendered with sub-frame time shifts
   (``render_detections(time_shift=...)``): the largest error of the recovered offsets.

    python benchmarks/bench_sync.py --keypoints DIR [--trials 20] [--write]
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


def demo_trials(keypoints: Path, trials: int, seed: int) -> list[str]:
    names, frames = keypoint_views(keypoints)
    full = [motion_of(n, f, 60.0) for n, f in zip(names, frames, strict=True)]
    cams = {c.name: c for c in read_calibration(ROOT / "examples/demo/calibration/Calib.qca.txt")}
    cams = [cams[n] for n in names]
    rng = np.random.default_rng(seed)
    lines = []
    for label, use, sub in (
        ("epipolar, whole frames", cams, False),
        ("epipolar", cams, True),
        ("speed, whole frames", None, False),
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
                res = synchronise(views, use, subframe=sub)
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


def synthetic(seed: int) -> list[str]:
    model = load_model("toy")
    sc = procedural_scene(model, rigs.ring_rig(4), frames=90, seed=1)
    rng = np.random.default_rng(seed)
    errs = []
    for _ in range(3):
        shift = np.r_[0.0, rng.uniform(-3, 3, 3)]
        dets = render_detections(sc, seed=2, time_shift=shift, visibility_fn=_no_occlusion)
        views = []
        for v, c in enumerate(sc.cams):
            per = [fr.views[v] for fr in dets.frames]
            views.append(motion_of(c.name, per, 30.0))
        res = synchronise(views, sc.cams)
        errs.append(float(np.abs(res.offsets - shift).max()))
    return [
        f"| synthetic ring of 4, sub-frame shifts | max error {max(errs):.2f} frames "
        f"(per trial {', '.join(f'{e:.2f}' for e in errs)}) | |"
    ]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--keypoints", type=Path, required=True, help="closecap detect of the demo")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    rows = demo_trials(args.keypoints, args.trials, args.seed)
    if not args.skip_synthetic:
        rows += synthetic(args.seed)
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
        write_result("sync", text)


if __name__ == "__main__":
    main()
