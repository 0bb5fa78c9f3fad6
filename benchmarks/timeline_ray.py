"""The timeline of one distributed run: when each Ray task ran, and what the driver did between.

Usage::

    python benchmarks/timeline_ray.py --workers 2 --frames 0:100 --chunk-frames 25 --chunk-overlap 5
    python benchmarks/timeline_ray.py --videos DIR --frames all --chunk-frames 500

Runs ``closecap run --videos <demo> ... --workers N`` in this process (inside network, PID and
mount namespaces of its own, tests/_netns.py) after starting Ray itself, so that Ray's
start-up is timed apart, then reads Ray's task events (``ray.timeline``) and prints, in
seconds from the start: Ray's start-up, every task (stage, worker, start, end) merged into
spans per stage and worker, the driver's log lines (its phases: the video checks, the
calibration's refinement, the export's phases, the report) and the idle time of each worker.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from _netns import run_isolated, unavailable  # noqa: E402  tests/_netns.py

DEMO = ROOT / "examples" / "demo"
_INSIDE = "CLOSECAP_TIMELINE_INSIDE"


class _Since(logging.Formatter):
    def __init__(self, t0: float):
        super().__init__()
        self.t0 = t0

    def format(self, record: logging.LogRecord) -> str:
        return f"{record.created - self.t0:7.2f}  {record.getMessage()}"


def inner(opts) -> None:
    t0 = time.time()
    lines: list[tuple[float, str]] = []

    class Keep(logging.Handler):
        def emit(self, record):
            lines.append((record.created - t0, record.getMessage()))

    logging.basicConfig(level=logging.INFO, handlers=[Keep()])
    import ray  # optional extra: this benchmark is about it

    from closecap.cli import main as cli_main

    t_import = time.time() - t0
    ray.init(num_cpus=opts.workers, include_dashboard=False, log_to_driver=False)
    t_init = time.time() - t0
    calib = DEMO / "calibration" / "Calib.qca.txt"
    with tempfile.TemporaryDirectory() as tmp:
        frames = ["--frames", opts.frames] if opts.frames != "all" else []
        argv = ["run", "--no-progress", "--videos", str(opts.videos), "--calib", str(calib),
                *frames, "--out", f"{tmp}/out", "--workers", str(opts.workers),
                "--chunk-frames", str(opts.chunk_frames), "--chunk-overlap",
                str(opts.chunk_overlap), *opts.extra]  # fmt: skip
        t_run = time.time() - t0
        rc = cli_main(argv)
        t_end = time.time() - t0
        timings = json.loads((Path(tmp) / "out" / "timings.json").read_text())
    events = ray.timeline()
    ray.shutdown()
    if opts.events:
        Path(opts.events).write_text(json.dumps({"t0": t0, "events": events}))
    tasks = []
    for e in events:
        name = str(e.get("name", "")).rsplit(".", 1)[-1].removeprefix("_")  # ray_tasks.*_task
        if e.get("ph") != "X" or not name.endswith("_task"):
            continue
        start = e["ts"] / 1e6 - t0
        tasks.append((start, start + e["dur"] / 1e6, name[:-5], str(e.get("tid"))))
    tasks.sort()
    print(f"rc {rc}; import {t_import:.2f} s, ray.init done at {t_init:.2f} s, run from "
          f"{t_run:.2f} to {t_end:.2f} s")  # fmt: skip
    workers = sorted({t[3] for t in tasks})
    print("\n| worker | stage | tasks | first start | last end | busy s |")
    print("|---|---|---:|---:|---:|---:|")
    for w in workers:
        for stage in dict.fromkeys(t[2] for t in tasks if t[3] == w):
            mine = [t for t in tasks if t[3] == w and t[2] == stage]
            busy = sum(b - a for a, b, *_ in mine)
            print(f"| {workers.index(w)} | {stage} | {len(mine)} | {mine[0][0]:.2f} | "
                  f"{mine[-1][1]:.2f} | {busy:.2f} |")  # fmt: skip
    print("\nspans (consecutive tasks of one stage on one worker merged):")
    for w in workers:
        spans: list[list] = []
        for a, b, stage, tid in tasks:
            if tid != w:
                continue
            if spans and spans[-1][2] == stage and a - spans[-1][1] < 0.5:
                spans[-1][1], spans[-1][3] = b, spans[-1][3] + 1
            else:
                spans.append([a, b, stage, 1])
        print(f"  worker {workers.index(w)}: " + ", ".join(
            f"{s}x{n} {a:.1f}-{b:.1f}" for a, b, s, n in spans))  # fmt: skip
        busy = sum(b - a for a, b, *_ in spans)
        print(f"    busy {busy:.1f} s of {t_end - t_init:.1f} s after ray.init")
    print("\ndriver log:")
    for t, msg in lines:
        if msg.startswith(("detect:", "track:", "fit:", "export ")) and "chunks," in msg:
            continue
        print(f"  {t:7.2f}  {msg[:150]}")
    stages = ", ".join(f"{r['stage']} {r['seconds']:.1f}" for r in timings)
    print(f"\nstage times (timings.json): {stages}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--frames", default="0:100", help='START:STOP, or "all"')
    ap.add_argument("--videos", type=Path, default=DEMO / "videos",
                    help="the views (the demo's, or a bench_ray.py --take-dir)")  # fmt: skip
    ap.add_argument("--chunk-frames", type=int, default=25)
    ap.add_argument("--chunk-overlap", type=int, default=5)
    ap.add_argument("--events", help="write Ray's task events (JSON) here")
    ap.add_argument("extra", nargs="*", help="more options of closecap run (after --)")
    opts = ap.parse_args()
    if os.environ.get(_INSIDE):
        inner(opts)
        return
    why = unavailable()
    if why is not None:
        sys.exit(f"timeline_ray: Ray must run in a namespace of its own: {why}")
    res = run_isolated(__file__, *sys.argv[1:], timeout=3600, env={_INSIDE: "1"})
    sys.stdout.write(res.stdout)
    sys.stderr.write(res.stderr[-4000:])
    sys.exit(res.returncode)


if __name__ == "__main__":
    main()
