"""Retargeting speed (batched LM vs one scipy least_squares per frame) and prior costs.

Usage::

    python benchmarks/bench_prior.py            # print the table
    python benchmarks/bench_prior.py --write    # also write benchmarks/results/prior.md

Retargets the CMU ASF/AMC walk 07_05 (every 4th frame) onto the body model with
both solvers, side by side in one run, and times the pose prior's max-mixture
residuals + Jacobian and exact energy for one pose and a batch of 256.
"""

from __future__ import annotations

import argparse
import platform
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from _bench import loop_count, write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.body import load_body_model
from closecap.body.prior import GMMPosePrior, JointLimitPrior
from closecap.mocap import load_clip, retarget

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "prior.md"
CLIP = (
    ROOT / ".." / "shared" / "data" / "mocap" / "cmu_asfamc_usc_csci520_samples" / "07_05-walk.amc"
)


def _per_call(fn, min_time: float = 0.3) -> float:
    n, dt = loop_count(fn, min_time)
    return dt / n


def run(model_path: str, frames: int) -> str:
    model = load_body_model(model_path)
    clip = load_clip(CLIP).subsample(4).frames(0, frames)
    rows = []
    t0 = time.perf_counter()
    fast = retarget(clip, model)
    t_fast = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = retarget(clip, model, method="scipy")
    t_ref = time.perf_counter() - t0
    F = clip.num_frames
    rows.append(
        (
            "retarget, batched LM (default)",
            f"{1000 * t_fast / F:.1f} ms/frame",
            f"residual {fast.residual_mm.mean():.1f} mm",
        )
    )
    rows.append(
        (
            "retarget, scipy least_squares per frame",
            f"{1000 * t_ref / F:.1f} ms/frame",
            f"residual {ref.residual_mm.mean():.1f} mm; batched is {t_ref / t_fast:.1f}x faster",
        )
    )
    if model_path == "default":
        prior = GMMPosePrior.load("default")
        x1 = fast.poses[:1, 3:]
        xb = np.tile(fast.poses[:, 3:], (256 // F + 1, 1))[:256]
        for name, x in (("1 pose", x1), ("256 poses", xb)):
            t = _per_call(lambda x=x: prior.residuals_and_jacobian(x))
            rows.append(
                (f"pose prior residuals + Jacobian, {name}", f"{1e6 * t / len(x):.1f} us/pose", "")
            )
            t = _per_call(lambda x=x: prior.energy(x))
            rows.append((f"pose prior exact energy, {name}", f"{1e6 * t / len(x):.1f} us/pose", ""))
    lim = JointLimitPrior.from_model(model)
    t = _per_call(lambda: lim.residuals_and_jacobian(fast.poses[:1]))
    rows.append(("joint-limit residuals + Jacobian, 1 pose", f"{1e6 * t:.1f} us", ""))
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        f"# Retargeting and priors ({stamp})",
        "",
        f"Machine: {cpu_name()}, {platform.system()} {platform.machine()}, Python "
        f"{platform.python_version()}, NumPy {np.__version__}. Model: `{model_path}` "
        f"({model.num_joints} joints). Clip: CMU 07_05 walk, every 4th frame, {F} frames.",
        "",
        "| what | time | note |",
        "|---|---|---|",
    ] + [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    table = run(args.model, args.frames)
    print(table)
    if args.write:
        write_result("prior.md", table)


if __name__ == "__main__":
    main()
