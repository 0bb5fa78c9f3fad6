"""Body model timings: keypoints + Jacobian (one person, batch 256) and the full mesh.

Usage::

    python benchmarks/bench_body.py            # print the table
    python benchmarks/bench_body.py --write    # also write benchmarks/results/body.md
    python benchmarks/bench_body.py --model path/to/SMPL_NEUTRAL.pkl
    python benchmarks/bench_body.py --baseline 48f2b3e --write   # side by side with a revision
    python benchmarks/bench_body.py --watch 30 --interval 120 --write   # over an hour

Targets (NumPy, 2-core CPU): keypoints + Jacobian <= 0.5 ms for one person and
<= 20 us per person at batch 256; full mesh <= 5 ms for one person. Rows marked float32
use the model's single-precision mode (``BodyModel.astype("float32")``); the two
precisions are also timed in alternating rounds in one process.

BLAS runs single-threaded (its products here are small; on 2 cores its worker threads
only spin), and the batch-256 row is measured twice: with glibc's malloc defaults and
with the allocator settings the ``closecap`` command applies (``closecap.runtime``).
``--baseline REV`` also times the batch-256 case of another git revision, alternating
between a worker process for it and one for this checkout (the shared machine's speed
drifts by up to 2x within minutes; only runs side by side compare).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from datetime import date
from functools import partial
from pathlib import Path

import numpy as np
from _bench import Worker, loop_count, revision_source, write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.body import load_body_model
from closecap.runtime import tune_allocator

RESULTS = Path(__file__).resolve().parent / "results" / "body.md"


def run(model_path: str, repeat: int) -> str:
    from closecap.body.timing import best_time, random_params  # not in old revisions

    model = load_body_model(model_path)
    m32 = model.astype("float32")
    rng = np.random.default_rng(0)
    p1, p16, p256 = (random_params(model, b, rng) for b in (1, 16, 256))
    q1, q256 = (tuple(a.astype(np.float32) for a in p) for p in (p1, p256))
    model.keypoints_jacobian(*p1)  # warm the folded regressor
    ref = np.ones(1_000_000)
    plain = best_time(lambda: model.keypoints_jacobian(*p256), repeat)  # glibc malloc defaults
    tuned = tune_allocator()
    rows = [
        ("reference: 1M float64 multiply", best_time(lambda: ref * 2.0, repeat), 1, None),
        ("keypoints only, 1 person", best_time(lambda: model.keypoints(*p1), repeat), 1, None),
        (
            "keypoints + Jacobian, 1 person",
            best_time(lambda: model.keypoints_jacobian(*p1), repeat),
            1,
            0.5e-3,
        ),
        ("keypoints + Jacobian, batch 256, glibc malloc defaults", plain, 256, None),
        (
            "keypoints + Jacobian, batch 256" + (", closecap allocator settings" if tuned else ""),
            best_time(lambda: model.keypoints_jacobian(*p256), repeat),
            256,
            20e-6 * 256,
        ),
        ("keypoints only, batch 256", best_time(lambda: model.keypoints(*p256), repeat), 256, None),
        (
            "float32: keypoints + Jacobian, 1 person",
            best_time(lambda: m32.keypoints_jacobian(*q1), repeat),
            1,
            0.5e-3,
        ),
        (
            "float32: keypoints + Jacobian, batch 256",
            best_time(lambda: m32.keypoints_jacobian(*q256), repeat),
            256,
            20e-6 * 256,
        ),
        ("float32: full mesh, 1 person", best_time(lambda: m32.forward(*q1), repeat), 1, 5e-3),
        (
            "keypoints + joints + both Jacobians, 1 person",
            best_time(lambda: model.jacobian(*p1, joints=True), repeat),
            1,
            None,
        ),
        (
            "keypoints + joints + both Jacobians, batch 256",
            best_time(lambda: model.jacobian(*p256, joints=True), repeat),
            256,
            None,
        ),
        ("full mesh, 1 person", best_time(lambda: model.forward(*p1), repeat), 1, 5e-3),
        ("full mesh, batch 16", best_time(lambda: model.forward(*p16), repeat), 16, None),
    ]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = [
        f"# Body model timings ({date.today().isoformat()})",
        "",
        f"Model `{model_path}`: {model.num_joints} joints, {model.num_vertices} vertices, "
        f"{model.num_betas} betas, pose correctives: {model.posedirs is not None}.",
        f"Machine: {cpu_name()}, {os.cpu_count()} CPUs, {platform.machine()}, Python "
        f"{platform.python_version()}, NumPy {np.__version__}; load average {load:.1f} "
        f"at the start; best of {repeat}.",
        "",
        "| case | wall per call | CPU per call | CPU per person | target | ok (CPU) |",
        "|---|---:|---:|---:|---:|:-:|",
    ]
    for name, (wall, cpu), b, target in rows:
        tgt = "" if target is None else f"{target * 1e3:.3f} ms"
        ok = "" if target is None else ("yes" if cpu <= target else "no")
        lines.append(
            f"| {name} | {wall * 1e3:.3f} ms | {cpu * 1e3:.3f} ms | "
            f"{cpu / b * 1e6:.1f} us | {tgt} | {ok} |"
        )
    return "\n".join(lines) + "\n"


def _batch256_calls(model_path: str):
    """The batch-256 keypoints + Jacobian call in float64 and in float32 (same people)."""
    from closecap.body.timing import random_params

    model = load_body_model(model_path)
    p = random_params(model, 256, np.random.default_rng(0))
    q = tuple(a.astype(np.float32) for a in p)
    return (
        partial(model.keypoints_jacobian, *p),
        partial(model.astype("float32").keypoints_jacobian, *q),
    )


def precisions(model_path: str, rounds: int) -> str:
    """Batch-256 keypoints + Jacobian in float64 and float32, alternating in this process."""
    from closecap.body.timing import best_time

    f64, f32 = _batch256_calls(model_path)
    t64, t32 = [], []
    for _ in range(rounds):
        t64.append(best_time(f64, 3)[1])
        t32.append(best_time(f32, 3)[1])
    lines = [
        "",
        f"Precisions side by side: keypoints + Jacobian, batch 256, CPU per call, {rounds} "
        "alternating rounds in one process (best of 3 loops each).",
        "",
        "| precision | best | median | worst | per person (best) | per person (worst) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, ts in (("float64", t64), ("float32", t32)):
        lines.append(
            f"| {name} | {min(ts) * 1e3:.3f} ms | {np.median(ts) * 1e3:.3f} ms | "
            f"{max(ts) * 1e3:.3f} ms | {min(ts) / 256 * 1e6:.1f} us | "
            f"{max(ts) / 256 * 1e6:.1f} us |"
        )
    ratios = np.array(t32) / np.array(t64)
    lines += [
        "",
        f"Ratio float32 / float64: {np.median(ratios):.2f} (median of the rounds); "
        f"per round {ratios.min():.2f}-{ratios.max():.2f}.",
    ]
    return "\n".join(lines) + "\n"


def watch(model_path: str, samples: int, interval: float) -> str:
    """Batch 256 in both precisions, sampled every ``interval`` seconds: the VM's phases."""
    from closecap.body.timing import best_time

    f64, f32 = _batch256_calls(model_path)
    ref = np.ones(1_000_000)
    rows = []
    for i in range(samples):
        if i:
            time.sleep(interval)
        rows.append(
            (
                time.strftime("%H:%M:%S"),
                best_time(lambda: ref * 2.0, 3)[1],
                best_time(f64, 3)[1] / 256,
                best_time(f32, 3)[1] / 256,
            )
        )
        print(
            f"{rows[-1][0]}  float64 {rows[-1][2] * 1e6:.1f} us  "
            f"float32 {rows[-1][3] * 1e6:.1f} us",
            file=sys.stderr,
            flush=True,
        )
    us64, us32 = (np.array([r[k] for r in rows]) * 1e6 for k in (2, 3))
    lines = [
        f"# Body model over time ({date.today().isoformat()})",
        "",
        f"Keypoints + Jacobian, batch 256, CPU per person (best of 3 loops), sampled {samples} "
        f"times every {interval:.0f} s (`--watch {samples} --interval {interval:.0f}`), with "
        f"the 1M-element float64 multiply as a gauge of the machine's speed. Machine: "
        f"{cpu_name()}, {os.cpu_count()} CPUs, NumPy {np.__version__}.",
        "",
        "| | float64 | float32 |",
        "|---|---:|---:|",
        f"| best | {us64.min():.1f} us | {us32.min():.1f} us |",
        f"| median | {np.median(us64):.1f} us | {np.median(us32):.1f} us |",
        f"| worst | {us64.max():.1f} us | {us32.max():.1f} us |",
        f"| samples <= 20 us (target) | {(us64 <= 20).sum()} of {samples} | "
        f"{(us32 <= 20).sum()} of {samples} |",
        "",
        "| time (UTC) | 1M multiply | float64 | float32 |",
        "|---|---:|---:|---:|",
    ]
    lines += [
        f"| {t} | {r * 1e3:.3f} ms | {a * 1e6:.1f} us | {b * 1e6:.1f} us |" for t, r, a, b in rows
    ]
    return "\n".join(lines) + "\n"


def worker(model_path: str) -> None:
    """Serve ``--baseline``: each input line asks for one batch-256 timing (CPU seconds).

    It runs on the source of another revision, so it uses only what every revision has.
    """
    model = load_body_model(model_path)
    tune_allocator()
    rng = np.random.default_rng(0)
    p256 = (
        rng.normal(scale=0.4, size=(256, model.num_joints * 3)),
        rng.normal(size=(256, model.num_betas)),
        rng.normal(size=(256, 3)),
        rng.normal(size=(256, 3)),
    )
    fn = lambda: model.keypoints_jacobian(*p256)  # noqa: E731
    n, _ = loop_count(fn, 0.2)
    print("ready", flush=True)
    for _ in sys.stdin:
        best = float("inf")
        for _ in range(3):
            c0 = time.process_time()
            for _ in range(n):
                fn()
            best = min(best, (time.process_time() - c0) / n)
        print(json.dumps(best), flush=True)


def baseline(rev: str, model_path: str, rounds: int) -> str:
    """Batch-256 keypoints + Jacobian of revision ``rev`` and of this checkout, in turn."""
    argv = [str(Path(__file__).resolve()), "--worker", "--model", model_path]
    root = Path(__file__).resolve().parents[1]
    with revision_source(root, rev) as (src, commit):
        before, after = Worker(argv, src, root), Worker(argv, None, root)
        try:
            old, new = [], []
            for _ in range(rounds):
                old.append(before.ask("256"))
                new.append(after.ask("256"))
        finally:
            before.close()
            after.close()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = [
        "",
        f"Side by side with `{commit}` (`--baseline {rev}`): keypoints + Jacobian, batch "
        f"256, CPU per call, {rounds} alternating runs of a worker process for each (best of "
        f"3 loops each); load average {load:.1f} at the end.",
        "",
        "| code | best | median | worst | per person (best) |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, ts in ((f"`{commit}`", old), ("this checkout", new)):
        lines.append(
            f"| {name} | {min(ts) * 1e3:.3f} ms | {np.median(ts) * 1e3:.3f} ms | "
            f"{max(ts) * 1e3:.3f} ms | {min(ts) / 256 * 1e6:.1f} us |"
        )
    ratios = np.array(new) / np.array(old)
    lines += [
        "",
        f"Ratio this checkout / `{commit}`: {min(new) / min(old):.2f} (best against "
        f"best); per run {ratios.min():.2f}-{ratios.max():.2f}.",
    ]
    return "\n".join(lines) + "\n"


BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def main(argv=None) -> int:
    if argv is None and any(os.environ.get(v) != "1" for v in BLAS_VARS):
        # BLAS reads its thread count when NumPy loads: start again single-threaded
        env = {**os.environ, **{v: "1" for v in BLAS_VARS}}
        os.execve(sys.executable, [sys.executable, *sys.argv], env)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--write", action="store_true", help=f"also write {RESULTS}")
    ap.add_argument(
        "--baseline", metavar="REV", help="also time batch 256 of git revision REV side by side"
    )
    ap.add_argument(
        "--rounds", type=int, default=9, help="alternating runs of the precisions and of --baseline"
    )
    ap.add_argument(
        "--watch",
        type=int,
        metavar="N",
        help="instead: sample batch 256 in both precisions N times "
        "(writes benchmarks/results/body_watch.md with --write)",
    )
    ap.add_argument(
        "--interval",
        type=float,
        default=120.0,
        help="seconds between --watch samples (default 120)",
    )
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:  # one side of --baseline, in its own process
        worker(args.model)
        return 0
    if args.watch:
        table = watch(args.model, args.watch, args.interval)
        print(table, end="")
        if args.write:
            write_result("body_watch.md", table)
        return 0
    table = run(args.model, args.repeat)
    table += precisions(args.model, args.rounds)
    if args.baseline:
        table += baseline(args.baseline, args.model, args.rounds)
    print(table, end="")
    if args.write:
        write_result("body.md", table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
