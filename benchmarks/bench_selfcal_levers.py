"""Benchmark: what lowers the keypoint floor of the self-calibration? (issue #14)

The levers of :class:`closecap.calib.selfcal.Levers` side by side on the same YOLO11n-pose
keypoints of Demo_MultiPerson and Demo_SinglePerson (first 100 frames, 4 views, intrinsics
of Calib.qca.txt): keypoints left out of the bundle adjustment, and bone-length constancy
terms. Each is run as the adjustment started at Calib.qca.txt (``refine_calibration``, the
floor) and, for some, as the self-calibration from no start (``self_calibrate``). Errors
after a similarity alignment to Calib.qca.txt; reprojection = median over every keypoint
observation, the left-out ones included.

Keypoints are detected once into --cache (shared with bench_selfcal.py).

    python benchmarks/bench_selfcal_levers.py [--write]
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
from bench_selfcal import DATA, cpu, keypoints, rig_errors

from closecap.calib import read_calibration
from closecap.calib.selfcal import Levers, refine_calibration, self_calibrate
from closecap.commands.calibrate import load_observations, match_views, one_blas_thread

NOSE, EYES, EARS, SHOULDERS, HIPS, KNEES = (0,), (1, 2), (3, 4), (5, 6), (11, 12), (13, 14)
REFINE = (
    ("every keypoint (before #14's levers)", Levers(drop_joints=())),
    ("without shoulders", Levers(drop_joints=SHOULDERS)),
    ("without hips", Levers(drop_joints=HIPS)),
    ("without shoulders, hips", Levers(drop_joints=SHOULDERS + HIPS)),
    ("without shoulders, eyes", Levers(drop_joints=SHOULDERS + EYES)),
    ("without shoulders, ears", Levers(drop_joints=SHOULDERS + EARS)),
    ("without shoulders, knees", Levers(drop_joints=SHOULDERS + KNEES)),
    ("without nose, shoulders [default]", Levers()),
    ("default + bone lengths, weight 1", Levers(bone_weight=1.0)),
    ("default + bone lengths, weight 3", Levers(bone_weight=3.0)),
    ("every keypoint + bone lengths, weight 1", Levers(drop_joints=(), bone_weight=1.0)),
)
SELF = (
    ("every keypoint (before #14's levers)", Levers(drop_joints=())),
    ("without shoulders", Levers(drop_joints=SHOULDERS)),
    ("without nose, shoulders [default]", Levers()),
    ("default + bone lengths, weight 1", Levers(bone_weight=1.0)),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", action="store_true", help="write results/selfcal_levers.md")
    ap.add_argument("--cache", default="/tmp/closecap-bench-selfcal", help="keypoint cache")
    args = ap.parse_args()
    load0 = " ".join(f"{v:.1f}" for v in os.getloadavg())
    lines = [
        f"# Self-calibration levers (issue #14), {datetime.date.today()}",
        "",
        f"{cpu_name()}. `python benchmarks/bench_selfcal_levers.py --write`: camera centres "
        "and rotations against Calib.qca.txt after a similarity alignment; CPU s per run.",
        "",
        "| data | start | levers | centre mean cm | centre max cm | rotation max deg | "
        "reprojection px | CPU s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    with one_blas_thread():
        for demo in ("Demo_MultiPerson", "Demo_SinglePerson"):
            calib = DATA / demo / "calibration" / "Calib.qca.txt"
            obs = load_observations(keypoints(demo, Path(args.cache)), range(0, 100))
            ref = match_views(obs.names, read_calibration(calib), calib)
            for start, variants in (("Calib.qca.txt", REFINE), ("none (self)", SELF)):
                for label, lv in variants:
                    c0 = cpu()
                    if start == "Calib.qca.txt":
                        res = refine_calibration(ref, obs, levers=lv)
                    else:
                        res = self_calibrate(ref, obs, levers=lv)
                    dt = cpu() - c0
                    ce, ro, _ = rig_errors(res.cameras, ref)
                    lines.append(
                        f"| {demo} | {start} | {label} | {100 * ce.mean():.1f} | "
                        f"{100 * ce.max():.1f} | {ro.max():.2f} | "
                        f"{np.median(res.bundle.errors_after):.1f} | {dt:.1f} |"
                    )
                    print(lines[-1], flush=True)
    lines += [
        "",
        f"Load average before / after: {load0} / " + " ".join(f"{v:.1f}" for v in os.getloadavg()),
        f"Measured {time.strftime('%H:%M UTC', time.gmtime())}.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        print(f"wrote {write_result('selfcal_levers.md', text)}")


if __name__ == "__main__":
    main()
