"""The pictures of a run (mesh overlays on every frame of every view, their videos, the
thumbnails, the scene renders), and the whole demo run, side by side with another revision.

The inputs are the Pose2Sim demo (``examples/demo``: 4 views x 100 frames of 1088x1920, two
people) and a run folder fitted on it (``--run DIR``; by default this script makes one in a
temporary folder with ``closecap run --until fit``, a few minutes). The pictures are those of
``make demo`` (``--overlays all``: every frame of every view at half size, one H.264 video per
view, the thumbnails of the worst frames, 3 x 4 renders).

Usage::

    # pictures stage: this checkout against git revision REV, alternating rounds
    python benchmarks/bench_pictures.py --baseline a117b01 --rounds 4 --write
    # the same with a run folder fitted before (e.g. make demo's out/demo)
    python benchmarks/bench_pictures.py --baseline a117b01 --run out/demo
    # the whole demo, videos to report (closecap run), side by side
    python benchmarks/bench_pictures.py --baseline a117b01 --demo --rounds 2 --write

Each side runs in its own process with its revision's ``src`` first on the path (``git
archive``); rounds alternate which side goes first. Times: wall clock, and CPU time of the
process (all its threads: the OpenGL rasteriser's, the decoder's) plus that of its children
(the ffmpeg encoders), with the load average around each round: the machine is shared.
Every frame given to the video writers, every thumbnail and render is hashed on both sides:
the table says how many are identical.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _bench import Worker, revision_source, write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "examples" / "demo"
CALIB = DEMO / "calibration" / "Calib.qca.txt"
VIDEOS = DEMO / "videos"


def _cpu() -> tuple[float, float]:
    """CPU seconds (user + system) of this process's threads and of its waited children."""
    s = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime, c.ru_utime + c.ru_stime


def _load() -> float:
    return os.getloadavg()[0]


# -- one side of the pictures benchmark, in its own process -----------------------------------
def _inputs(run: Path):
    """What the export stage hands the pictures: cameras, view paths, model, people, frames."""
    from closecap.body import load_body_model
    from closecap.calib import read_calibration
    from closecap.io.frames import open_views
    from closecap.pipeline.config import ExportOptions
    from closecap.pipeline.export import estimate_people_up, people_keypoints, worst_frames
    from closecap.pipeline.inputs import fit_cameras_to_images, select_cameras
    from closecap.pipeline.people import choice_of, choose_people
    from closecap.pipeline.sequence import gather_sequence

    cams = select_cameras(read_calibration(CALIB), None, CALIB)
    paths = sorted(VIDEOS.glob("*.mp4"))
    with open_views(paths, [c.name for c in cams]) as reader:
        cams = fit_cameras_to_images(cams, reader.sizes, reader.paths)
        frames = range(reader.num_frames)
    model = load_body_model("default")
    if model.num_betas > 10:  # as closecap run
        model = load_body_model("default", num_betas=10)
    opts = ExportOptions(overlays="all")
    people, _ = choose_people(
        gather_sequence(run, frames, model.num_joints, model.num_betas), choice_of(opts)
    )
    up = estimate_people_up(people_keypoints(model, people), cams)
    worst = [t for t, _, _ in worst_frames(people, opts.thumbnails_per_view)]
    return cams, paths, model, people, frames, up, worst, opts


def _hash_writes(digests: dict[str, str], keep: list[Path | None]):
    """Record an md5 of every frame given to a VideoWriter (either revision's), and keep the
    frame as a PNG in folder ``keep[0]``, while that is set: the check round, not timed."""
    import cv2

    from closecap.viz import video

    orig = video.VideoWriter.write
    counts: dict[int, int] = {}

    def write(self, frame):
        if keep[0] is not None:
            n = counts[id(self)] = counts.get(id(self), -1) + 1
            key = f"{self.path.stem}_{n:05d}"
            digests[key] = hashlib.md5(np.ascontiguousarray(frame)).hexdigest()
            cv2.imwrite(str(keep[0] / f"{key}.png"), frame, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        return orig(self, frame)

    video.VideoWriter.write = write


def pictures_worker(run: Path) -> None:
    """Serve "time" and "check" lines: draw the pictures into a fresh folder, answer the
    timings (and with "check", the hashes of every frame and file)."""
    from closecap.pipeline.pictures import write_overlays, write_renders
    from closecap.viz.render import MeshRenderer

    cams, paths, model, people, frames, up, worst, opts = _inputs(run)
    renderer = MeshRenderer()
    digests: dict[str, str] = {}
    keep: list[Path | None] = [None]
    _hash_writes(digests, keep)
    print("ready", flush=True)
    for line in sys.stdin:
        digests.clear()
        words = line.split()
        keep[0] = Path(words[1]) if words[0] == "check" else None
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp)
            load0 = _load()
            w0, (s0, c0) = time.perf_counter(), _cpu()
            thumbs, videos = write_overlays(
                out,
                cams,
                paths,
                model,
                people,
                frames,
                opts.overlays,
                opts.overlay_scale,
                opts.thumbnails_per_view,
                renderer,
                False,
                at=worst,
            )
            w1 = time.perf_counter()
            renders = write_renders(out, model, people, up, renderer, frames=frames)
            w2, (s2, c2) = time.perf_counter(), _cpu()
            files = {
                rel: hashlib.md5((out / rel).read_bytes()).hexdigest()
                for _, rel in thumbs + renders
            }
            sizes = {rel: (out / rel).stat().st_size for _, rel in videos}
        print(
            json.dumps(
                {
                    "wall": w2 - w0,
                    "overlays_wall": w1 - w0,
                    "renders_wall": w2 - w1,
                    "cpu": (s2 - s0) + (c2 - c0),
                    "cpu_process": s2 - s0,
                    "cpu_children": c2 - c0,
                    "load": (load0 + _load()) / 2,
                    "frames": digests,
                    "files": files,
                    "videos": sizes,
                }
            ),
            flush=True,
        )


# -- the whole demo run ------------------------------------------------------------------------
def demo_run(src: Path | None, out: Path) -> dict:
    """``make demo`` with ``src`` first on the path: ``closecap detect export`` (the graphs
    are there: a check) then ``closecap run`` on the demo; the run's wall and CPU time (its
    process and children), the export's, and the run's timing rows."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(src or ROOT / "src")])
    exe = [sys.executable, "-m", "closecap"]
    cmd = [*exe, "run", "--videos", str(VIDEOS), "--calib"]
    cmd += [str(CALIB), "--out", str(out), "--overlays", "all"]
    load0 = _load()
    c0 = sum(_cpu())
    w0 = time.perf_counter()
    subprocess.run([*exe, "detect", "export"], env=env, capture_output=True, check=True)
    export_wall = time.perf_counter() - w0
    export_cpu = sum(_cpu()) - c0
    c0 = sum(_cpu())
    w0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tempfile.gettempdir())
    wall = time.perf_counter() - w0
    if proc.returncode:
        raise RuntimeError(f"closecap run failed:\n{proc.stderr[-2000:]}")
    stages = {t["stage"]: t["seconds"] for t in json.loads((out / "timings.json").read_text())}
    return {
        "wall": wall,
        "cpu": sum(_cpu()) - c0,
        "make_wall": wall + export_wall,
        "make_cpu": sum(_cpu()) - c0 + export_cpu,
        "table": sum(stages.values()),
        "load": (load0 + _load()) / 2,
        **stages,
    }


_TIMING_KEYS = ("time_ms", "cpu_ms", "detect_ms_mean", "seconds")


def _untimed(value):
    """A JSON value without its timing fields (they differ from run to run)."""
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if k not in _TIMING_KEYS}
    if isinstance(value, list):
        return [_untimed(v) for v in value]
    return value


def _data_files(out: Path) -> dict[str, str]:
    """md5 of the run's data files (not the pictures, the report, the lock or the timing
    records; JSON files without their timing fields)."""
    skip_suffix = {".mp4", ".jpg", ".png", ".html", ".js"}
    skip_name = {"timings.json", "manifest.json", ".closecap.lock"}
    found = {}
    for p in sorted(out.rglob("*")):
        if not p.is_file() or p.suffix in skip_suffix or p.name in skip_name:
            continue
        data = p.read_bytes()
        if p.suffix == ".json":
            data = json.dumps(_untimed(json.loads(data)), sort_keys=True).encode()
        found[str(p.relative_to(out))] = hashlib.md5(data).hexdigest()
    return found


def _report_text(out: Path) -> str:
    """report.html without its timings table and its folder's name (what differs run to run)."""
    import re

    text = (out / "report.html").read_text().replace(out.name, "OUT")
    return re.sub(
        r"<table>(?:(?!</table>).)*per person-frame \(s\).*?</table>", "", text, flags=re.S
    )


def bench_demo(args) -> list[str]:
    with revision_source(ROOT, args.baseline) as (src, commit):
        runs: dict[str, list[dict]] = {"before": [], "after": []}
        same_data = same_report = True
        for r in range(args.rounds):
            outs = {}
            for side in ("before", "after") if r % 2 == 0 else ("after", "before"):
                outs[side] = Path(tempfile.mkdtemp(prefix=f"demo-{side}-"))
                runs[side].append(demo_run(src if side == "before" else None, outs[side]))
                print(side, json.dumps(runs[side][-1]), file=sys.stderr, flush=True)
            same_data &= _data_files(outs["before"]) == _data_files(outs["after"])
            same_report &= _report_text(outs["before"]) == _report_text(outs["after"])
            if args.keep:
                print(f"kept {outs}", file=sys.stderr)
            else:
                for o in outs.values():
                    subprocess.run(["rm", "-rf", str(o)], check=True)
    lines = [
        f"Whole demo (`make demo`: `closecap detect export`, then `closecap run --overlays "
        f"all`, videos to report), {args.rounds} rounds alternating; before = {commit}, after "
        f"= this checkout. Data files (npz, json, glb, bvh, trc, c3d) identical: "
        f"{'yes' if same_data else 'NO'}; report.html identical but for its timings: "
        f"{'yes' if same_report else 'NO'}. Run wall / CPU: the `closecap run` process "
        "(CPU: its threads and the ffmpeg encoders); make: with `closecap detect export`; "
        "table: the sum of the run's timing rows (- where a side has no such row).",
        "",
        "| round | side | load | make wall s | make CPU s | run wall s | run CPU s | table s "
        + "".join(f"| {s} s " for s in _DEMO_ROWS)
        + "|",
        "|---|---|---|---|---|---|---|---|" + "---|" * len(_DEMO_ROWS),
    ]
    for r in range(args.rounds):
        for side in ("before", "after"):
            x = runs[side][r]
            lines.append(
                f"| {r + 1} | {side} | {x['load']:.1f} | {x['make_wall']:.1f} | "
                f"{x['make_cpu']:.1f} | {x['wall']:.1f} | {x['cpu']:.1f} | {x['table']:.1f} | "
                + " | ".join(f"{x[s]:.1f}" if s in x else "-" for s in _DEMO_ROWS)
                + " |"
            )
    lines += ["", _ratio_line(runs, ("make_wall", "make_cpu", "wall", "cpu"))]
    return lines


# the timing rows of the run shown (setup, quality, report, other: since 2026-12-18, wall4)
_DEMO_ROWS = (
    "setup", "detect", "refine", "track", "fit", "export", "pictures", "quality", "report", "other"
)  # fmt: skip


def _ratio_line(runs: dict[str, list[dict]], keys: tuple[str, ...]) -> str:
    parts = []
    for k in keys:
        b = [x[k] for x in runs["before"]]
        a = [x[k] for x in runs["after"]]
        paired = np.median([y / x for x, y in zip(b, a, strict=True)])
        parts.append(
            f"{k}: best {min(b):.1f} -> {min(a):.1f} s ({min(a) / min(b):.2f}x), "
            f"median of the rounds' ratios {paired:.2f}x"
        )
    return "After / before: " + "; ".join(parts) + "."


def fitted_run(args) -> tuple[Path, tempfile.TemporaryDirectory | None]:
    if args.run:
        return Path(args.run).resolve(), None
    tmp = tempfile.TemporaryDirectory(prefix="bench-pictures-")
    out = Path(tmp.name) / "run"
    print(f"fitting the demo into {out} (closecap run --until fit) ...", file=sys.stderr)
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    subprocess.run(
        [sys.executable, "-m", "closecap", "run", "--videos", str(VIDEOS), "--calib", str(CALIB)]
        + ["--out", str(out), "--until", "fit"],
        env=env,
        check=True,
        capture_output=True,
    )
    return out, tmp


def bench_pictures(args) -> list[str]:
    run, tmp = fitted_run(args)
    worker = [str(Path(__file__).resolve()), "--pictures-worker", str(run)]
    try:
        with revision_source(ROOT, args.baseline) as (src, commit):
            # the after side imports this checkout's src even where another closecap is installed
            before, after = Worker(worker, src, ROOT), Worker(worker, ROOT / "src", ROOT)
            runs: dict[str, list[dict]] = {"before": [], "after": []}
            try:
                # untimed: the outputs' hashes and frames (and each side's caches warmed)
                kept = {side: Path(tempfile.mkdtemp(prefix=f"pictures-{side}-")) for side in runs}
                checks = {
                    "before": before.ask(f"check {kept['before']}"),
                    "after": after.ask(f"check {kept['after']}"),
                }
                diff = _frame_differences(kept["before"], kept["after"])
                for d in kept.values():
                    subprocess.run(["rm", "-rf", str(d)], check=True)
                for r in range(args.rounds):
                    for side in ("before", "after") if r % 2 == 0 else ("after", "before"):
                        x = (before if side == "before" else after).ask("time")
                        runs[side].append(x)
                        print(
                            side,
                            {k: round(v, 2) for k, v in x.items() if isinstance(v, float)},
                            file=sys.stderr,
                            flush=True,
                        )
            finally:
                before.close()
                after.close()
    finally:
        if tmp is not None:
            tmp.cleanup()
    b0, a0 = checks["before"], checks["after"]
    same_frames = sum(b0["frames"].get(k) == v for k, v in a0["frames"].items())
    same_files = sum(b0["files"].get(k) == v for k, v in a0["files"].items())
    lines = [
        f"Pictures of the demo as `make demo` writes them (4 views x 100 frames of 1088x1920, "
        f"overlays at half size: {len(a0['frames'])} video frames, {len(a0['videos'])} H.264 "
        f"videos, {len(a0['files'])} thumbnails and renders); before = {commit}, after = this "
        f"checkout, {args.rounds} rounds alternating. Identical to the before side: "
        f"{same_frames} of {len(a0['frames'])} video frames (md5 of the arrays given to the "
        f"encoder; the before side wrote {len(b0['frames'])}), {same_files} of "
        f"{len(a0['files'])} thumbnail and render files. {diff} Video sizes, kB: before "
        f"{_sizes(b0)}, after {_sizes(a0)}.",
        "",
        "| round | side | load | wall s | overlays s | renders s | CPU s (all) "
        "| CPU s (process) | CPU s (ffmpeg) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in range(args.rounds):
        for side in ("before", "after"):
            x = runs[side][r]
            lines.append(
                f"| {r + 1} | {side} | {x['load']:.1f} | {x['wall']:.2f} | "
                f"{x['overlays_wall']:.2f} | {x['renders_wall']:.2f} | {x['cpu']:.2f} | "
                f"{x['cpu_process']:.2f} | {x['cpu_children']:.2f} |"
            )
    lines += ["", _ratio_line(runs, ("wall", "cpu"))]
    return lines


def _frame_differences(before: Path, after: Path) -> str:
    """How the video frames kept by the two sides differ, in words."""
    import cv2

    pixels = changed = frames = over1 = 0
    worst = 0
    for b in sorted(before.glob("*.png")):
        x, y = cv2.imread(str(b)), cv2.imread(str(after / b.name))
        if y is None or x.shape != y.shape:
            return f"Frame {b.stem} differs in size or is missing after."
        d = np.abs(x.astype(int) - y.astype(int)).max(-1)
        pixels += d.size
        changed += int((d > 0).sum())
        over1 += int((d > 1).sum())
        frames += bool((d > 0).any())
        worst = max(worst, int(d.max()))
    return (
        f"Pixels that differ: {changed} of {pixels} ({100 * changed / max(pixels, 1):.3f} %, "
        f"in {frames} frames), by at most {worst} levels of 255; by more than one level: "
        f"{over1} ({100 * over1 / max(pixels, 1):.3f} %)."
    )


def _sizes(x: dict) -> str:
    return ", ".join(f"{round(v / 1000)}" for _, v in sorted(x["videos"].items()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", metavar="REV", default="a117b01", help="git revision")
    ap.add_argument("--rounds", type=int, default=3, help="runs of each side, alternating")
    ap.add_argument("--run", metavar="DIR", help="a run folder fitted on the demo")
    ap.add_argument("--demo", action="store_true", help="the whole closecap run instead")
    ap.add_argument("--keep", action="store_true", help="--demo: keep the output folders")
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/*.md")
    ap.add_argument(
        "--compare", nargs=2, metavar="OUT", help="compare two kept --demo output folders"
    )
    ap.add_argument("--pictures-worker", metavar="RUN", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.pictures_worker:
        pictures_worker(Path(args.pictures_worker))
        return 0
    if args.compare:
        a, b = (Path(x) for x in args.compare)
        print(
            f"data files identical: {_data_files(a) == _data_files(b)}; report.html "
            f"identical but for its timings: {_report_text(a) == _report_text(b)}"
        )
        return 0
    what = "whole demo run" if args.demo else "pictures stage"
    start = f"{_load():.1f}"
    body = bench_demo(args) if args.demo else bench_pictures(args)
    lines = [
        f"# Pictures (#22): {what}, side by side "
        f"({datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC)",
        "",
        f"Machine: {platform.platform()}, {cpu_name()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}; load average at the start {start}, at the end "
        f"{_load():.1f} (a shared machine: wall times grow with the load, CPU times less).",
        "",
        *body,
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        write_result("pictures_demo.md" if args.demo else "pictures.md", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
