"""Distributed runs on Ray: throughput of 2 workers against 1, and Ray's overhead per task.

Usage::

    python benchmarks/bench_ray.py                  # print the tables
    python benchmarks/bench_ray.py --write          # also write benchmarks/results/ray.md
    python benchmarks/bench_ray.py --frames 0:100 --rounds 2 --chunk-frames 25
    python benchmarks/bench_ray.py --long 600 --chunk-frames 500 --chunk-overlap 30

1. The whole run from videos (the demo: 4 views, detect, track, fit, export with the default
   pictures) as one process, with ``--workers 1`` and with ``--workers 2``, side by side in
   alternating rounds (the machine is shared: its load is printed with each round). CPU time
   is the sum over the run's processes (driver, Ray's daemons, workers), sampled every 0.2 s.
   ``--long N``: instead of the demo's 100 frames (1.7 s), a take of ``N`` frames made from
   them by playing every view forward and backward (0..99, 98..1, 0..99, ...: the views stay
   synchronised, the motion continuous), written once as MP4 (``mp4v``) into the
   benchmark's temporary folder before the rounds (the encoding is not timed).
2. Ray's own cost per chunk task: the round trip of a task that does nothing but takes the
   arguments of a real chunk task (the run's configuration, the cameras, a chunk), against
   the work of a chunk at the default size (500 frames), from the per-frame costs measured
   in 1.

Ray runs inside a network namespace of its own (tests/_netns.py): needs root and unshare.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _bench import write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from _netns import run_isolated, unavailable  # noqa: E402  tests/_netns.py

DEMO = ROOT / "examples" / "demo"
DEFAULT_CHUNK = 500


def _cpu_of_namespace() -> dict[int, float]:
    """CPU seconds (user + system) of every process visible (the namespace's)."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
                out[int(d.name)] = (int(fields[11]) + int(fields[12])) / tick
            except (OSError, IndexError, ValueError):
                continue
    return out


def _run(args: list[str], out: Path) -> dict:
    """One ``closecap run``; wall seconds, CPU seconds of all its processes, stage times."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "closecap", "run", "--no-progress", *args, "--out", str(out)]
    seen: dict[int, float] = {}
    base = _cpu_of_namespace()
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while proc.poll() is None:
        for pid, cpu in _cpu_of_namespace().items():
            if pid not in base:
                seen[pid] = max(seen.get(pid, 0.0), cpu)
        time.sleep(0.2)
    wall = time.perf_counter() - t0
    _, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(err[-3000:])
    stages = {r["stage"]: r for r in json.loads((out / "timings.json").read_text())}
    return {
        "wall": wall,
        "cpu": sum(seen.values()),
        "load": (load0 + os.getloadavg()[0]) / 2,
        "stages": {k: v["seconds"] for k, v in stages.items()},
        "frames": stages["detect"]["frames"] if "detect" in stages else None,
    }


def _overhead(n: int) -> dict:
    """Round trip of ``n`` no-op tasks with a chunk task's arguments, one at a time (ms)."""
    import ray  # optional extra: this benchmark is about it

    from closecap.calib import read_calibration
    from closecap.commands.run import build_config, register
    from closecap.pipeline.chunks import plan_chunks

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    calib = DEMO / "calibration" / "Calib.qca.txt"
    args = parser.parse_args(
        ["run", "--videos", str(DEMO / "videos"), "--calib", str(calib), "--out", "/tmp/x"]
    )
    cfg = build_config(args)
    cams = read_calibration(calib)
    chunk = plan_chunks(range(0, 10 * DEFAULT_CHUNK), DEFAULT_CHUNK, 30)[3]
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:

        @ray.remote(num_cpus=1, max_retries=3)
        def noop(cfg, cams, view, chunk, out):
            return chunk.index

        cams_ref = ray.put(cams)
        ray.get(noop.remote(cfg, cams_ref, 0, chunk, Path("/tmp/x")))  # the worker starts
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            ray.get(noop.remote(cfg, cams_ref, 0, chunk, Path("/tmp/x")))
            times.append(time.perf_counter() - t0)
    finally:
        ray.shutdown()
    times.sort()
    return {"median_ms": 1000 * times[len(times) // 2], "p90_ms": 1000 * times[int(0.9 * n)]}


def palindrome(n: int, length: int) -> list[int]:
    """The first ``n`` frame indices of ``0 .. length-1`` played forward and backward
    (0, 1, .., length-1, length-2, .., 1, 0, 1, ..): no frame repeated at a turn."""
    period = 2 * (length - 1)
    return [i % period if i % period < length else period - i % period for i in range(n)]


def long_take(n: int, folder: Path) -> Path:
    """The demo's views played forward and backward to ``n`` frames (:func:`palindrome`),
    one MP4 per view under ``folder`` (same names, frame rate and size); the folder."""
    import cv2  # the encoding, before any timed run

    folder.mkdir(parents=True, exist_ok=True)
    for video in sorted((DEMO / "videos").glob("*.mp4")):
        cap = cv2.VideoCapture(str(video))
        fps = cap.get(cv2.CAP_PROP_FPS)
        frames = []  # JPEG-encoded (q 98): 100 full frames of 1088x1920 would be 600 MB
        while True:
            ok, image = cap.read()
            if not ok:
                break
            frames.append(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 98])[1])
        cap.release()
        h, w = cv2.imdecode(frames[0], cv2.IMREAD_COLOR).shape[:2]
        writer = cv2.VideoWriter(str(folder / video.name), cv2.VideoWriter_fourcc(*"mp4v"),
                                 fps, (w, h))  # fmt: skip
        for i in palindrome(n, len(frames)):
            writer.write(cv2.imdecode(frames[i], cv2.IMREAD_COLOR))
        writer.release()
    return folder


def inner(opts) -> dict:
    """Inside the namespace: the rounds and the overhead; returns the measurements."""
    calib = DEMO / "calibration" / "Calib.qca.txt"
    videos = DEMO / "videos"
    tmp_root = Path(tempfile.mkdtemp(prefix="bench-ray-"))
    if opts.long and opts.take_dir and len(list(Path(opts.take_dir).glob("*.mp4"))) > 0:
        videos = Path(opts.take_dir)  # written by an earlier run with the same --long
        print(f"long take: {videos}", file=sys.stderr, flush=True)
    elif opts.long:
        t0 = time.perf_counter()
        videos = long_take(opts.long, Path(opts.take_dir) if opts.take_dir else tmp_root / "v")
        print(f"long take of {opts.long} frames written in {time.perf_counter() - t0:.1f} s",
              file=sys.stderr, flush=True)  # fmt: skip
    frames = [] if opts.long else ["--frames", opts.frames]
    base = ["--videos", str(videos), "--calib", str(calib), *frames]
    chunked = ["--chunk-frames", str(opts.chunk_frames), "--chunk-overlap", str(opts.overlap)]
    modes = {
        "single process": base,
        "--workers 1": [*base, "--workers", "1", *chunked],
        "--workers 2": [*base, "--workers", "2", *chunked],
    }
    if opts.no_single:
        del modes["single process"]
    rows: dict[str, list] = {k: [] for k in modes}
    try:
        for r in range(opts.rounds):
            order = list(modes) if r % 2 == 0 else list(reversed(modes))
            for name in order:
                res = _run(modes[name], tmp_root / "out")
                line = (f"round {r + 1} {name}: {res['wall']:.1f} s wall, {res['cpu']:.1f} s CPU, "
                        f"load {res['load']:.1f}; stages {json.dumps(res['stages'])}")  # fmt: skip
                print(line, file=sys.stderr, flush=True)
                if opts.log:  # as each run ends (the table comes at the end)
                    with open(opts.log, "a") as fh:
                        fh.write(f"{datetime.datetime.now():%H:%M:%S} {line}\n")
                rows[name].append(res)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return {"rows": rows, "overhead": _overhead(opts.tasks)}


def table(found: dict, opts) -> str:
    rows, ov = found["rows"], found["overhead"]
    wall = {k: sum(r["wall"] for r in v) / len(v) for k, v in rows.items()}
    cpu = {k: sum(r["cpu"] for r in v) / len(v) for k, v in rows.items()}
    one = rows.get("single process") or rows["--workers 1"]  # stage times (--no-single: w1's)
    frames = one[0]["frames"] or 1
    views = len(list((DEMO / "videos").glob("*.mp4")))
    detect_s = sum(r["stages"]["detect"] for r in one) / len(one) / (frames * views)
    fit_s = sum(r["stages"]["fit"] for r in one) / len(one) / frames
    if opts.long:
        take_opt = f"--long {opts.long}"
        take = (
            f"a take of {opts.long} frames made from the demo's videos played forward and "
            "backward (0..99, 98..1, 0..99, ...; MP4 mp4v, written before the rounds)"
        )
    else:
        take_opt, take = f"--frames {opts.frames}", f"the demo, frames {opts.frames}"
    nice = "" if opts.worker_nice is None else f"--worker-nice {opts.worker_nice} "
    lines = [
        "# Distributed runs on Ray (bench_ray.py)",
        "",
        f"{datetime.date.today()}, {cpu_name()}, {os.cpu_count()} CPUs shared with other "
        f"sessions (load average printed per mode), Python {sys.version.split()[0]}, ray 2.60.0. "
        f"`python benchmarks/bench_ray.py {take_opt} --rounds {opts.rounds} {nice}"
        f"--chunk-frames {opts.chunk_frames} --chunk-overlap {opts.overlap}`.",
        "",
        f"Whole run from videos: {take} ({views} views, detect, track, "
        "fit, export with the default pictures), modes alternating in each round, means over "
        f"{opts.rounds} round(s). CPU: all processes of the run (driver, Ray, workers).",
        "",
        "| mode | wall s | CPU s | mean load | speed-up (wall) vs --workers 1 | vs one process |",
        "|---|---|---|---|---|---|",
    ]
    for k in rows:
        load = sum(r["load"] for r in rows[k]) / len(rows[k])
        lines.append(
            f"| {k} | {wall[k]:.1f} | {cpu[k]:.1f} | {load:.1f} | "
            f"{wall['--workers 1'] / wall[k]:.2f}x | "
            + (f"{wall['single process'] / wall[k]:.2f}x |" if "single process" in wall else "- |")
        )
    work_ms = 1000 * DEFAULT_CHUNK * min(detect_s, fit_s)
    ratio = wall["--workers 1"] / wall["--workers 2"]
    lines += [
        "",
        f"**2 workers against 1: {ratio:.2f}x wall** (#16's target: >= 1.7x; "
        f"{'met' if ratio >= 1.7 else 'not met'}); CPU {cpu['--workers 1']:.1f} s against "
        f"{cpu['--workers 2']:.1f} s.",
        "",
        f"Ray's own cost per chunk task (a no-op task with a chunk task's arguments, one at a "
        f"time, {opts.tasks} tasks): median {ov['median_ms']:.1f} ms, 90th percentile "
        f"{ov['p90_ms']:.1f} ms. A chunk's work at the default {DEFAULT_CHUNK} frames, from the "
        f"single-process stage times above: detection {DEFAULT_CHUNK * detect_s:.0f} s per "
        f"(view, chunk), fit {DEFAULT_CHUNK * fit_s:.0f} s per chunk; the overhead is "
        f"{100 * ov['p90_ms'] / work_ms:.3f} % of the smaller (90th percentile).",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="0:100")
    ap.add_argument("--long", type=int, default=0, metavar="N",
                    help="a take of N frames: the demo played forward and backward")  # fmt: skip
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--chunk-frames", type=int, default=25)
    ap.add_argument("--chunk-overlap", dest="overlap", type=int, default=10)
    ap.add_argument("--tasks", type=int, default=50)
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--log", help="append a line per run to this file as it ends")
    ap.add_argument("--no-single", action="store_true", help="only --workers 1 and 2")
    ap.add_argument("--worker-nice", type=int, help="Ray's worker niceness (Ray: 15)")
    ap.add_argument("--take-dir", help="keep the --long take here (reused when already there)")
    ap.add_argument("--inner", type=Path, help=argparse.SUPPRESS)
    opts = ap.parse_args()
    if opts.inner is not None:
        opts.inner.write_text(json.dumps(inner(opts)))
        return
    why = unavailable()
    if why is not None:
        sys.exit(f"bench_ray: Ray must run in a namespace of its own: {why}")
    with tempfile.TemporaryDirectory() as tmp:
        found_path = Path(tmp) / "found.json"
        argv = [a for a in sys.argv[1:] if a != "--write"]
        env = {"PYTHONPATH": str(ROOT / "src")}
        if opts.worker_nice is not None:  # Ray's workers run at nice 15 by default
            env["RAY_worker_niceness"] = str(opts.worker_nice)
        res = run_isolated(__file__, *argv, "--inner", str(found_path), timeout=7200, env=env)
        sys.stderr.write(res.stderr[-4000:])
        if res.returncode != 0:
            sys.exit(res.returncode)
        found = json.loads(found_path.read_text())
    text = table(found, opts)
    print(text)
    if opts.write:
        print(f"wrote {write_result('ray.md', text)}")


if __name__ == "__main__":
    main()
