"""closecap run end to end: time per stage and peak memory versus sequence length.

Usage::

    python benchmarks/bench_pipeline.py            # print the table
    python benchmarks/bench_pipeline.py --write    # also write benchmarks/results/pipeline.md

Synthetic two-person scenes (4-view ring, detector-like noise) of increasing length run through
``closecap run --keypoints`` (track, fit, export; no pictures) in a fresh process each, side by
side in one run. Peak resident memory should not grow with the number of frames: frames stream
through the stages and only per-person parameter arrays are gathered for the exports.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

from _bench import write_result  # benchmarks/_bench.py

ROOT = Path(__file__).resolve().parents[1]


def _scene(folder: Path, frames: int, model: str) -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "closecap",
            "synth",
            "--scene",
            "procedural",
            "--model",
            model,
            "--views",
            "4",
            "--frames",
            str(frames),
            "--out",
            str(folder),
        ],
        check=True,
        capture_output=True,
    )


def _run_child(scene: Path, out: Path, model: str) -> dict:
    code = f"""
import json, resource, sys, time
from closecap import cli
t = time.perf_counter()
rc = cli.main(["run", "--no-progress", "--keypoints", {str(scene / "keypoints")!r},
               "--calib", {str(scene / "calib")!r}, "--out", {str(out)!r}, "--model", {model!r},
               "--overlays", "none"])
wall = time.perf_counter() - t
print(json.dumps({{"rc": rc, "wall": wall,
                   "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    row = json.loads(res.stdout.strip().splitlines()[-1])
    row["timings"] = json.loads((out / "timings.json").read_text())
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/pipeline.md")
    ap.add_argument("--model", default="default", help="body model ('default' or a file)")
    ap.add_argument("--lengths", default="30,120,480", help="sequence lengths in frames")
    args = ap.parse_args()
    lengths = [int(x) for x in args.lengths.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if model == "toy":  # the evaluation module's tiny model, saved as a file for `run`
            import numpy as np

            from closecap.eval.toybody import _arrays

            a = dict(_arrays())
            a["up_axis"] = np.array(a["up_axis"])
            model = str(Path(tmp) / "toy.npz")
            np.savez(model, **a)
        for n in lengths:
            scene = Path(tmp) / f"scene{n}"
            _scene(scene, n, "toy" if args.model == "toy" else args.model)
            row = _run_child(scene, Path(tmp) / f"out{n}", model)
            row["frames"] = n
            rows.append(row)
    load = os.getloadavg()[0]
    lines = [
        f"# closecap run: time per stage and peak memory vs length ({datetime.date.today()})",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}; load average {load:.1f}; model `{args.model}`; "
        "synthetic two-person scene, 4 views; `closecap run --keypoints ... --overlays none`.",
        "",
        "| frames | track s/frame | fit s/frame | fit s/person-frame | export s | total s | "
        "peak RSS MB |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        t = {d["stage"]: d for d in r["timings"]}
        tr, fi, ex = t.get("track", {}), t.get("fit", {}), t.get("export", {})
        lines.append(
            f"| {r['frames']} | {tr.get('seconds', 0) / max(tr.get('frames', 1), 1):.4f} | "
            f"{fi.get('seconds', 0) / max(fi.get('frames', 1), 1):.4f} | "
            f"{fi.get('seconds', 0) / max(fi.get('person_frames', 1), 1):.4f} | "
            f"{ex.get('seconds', 0):.2f} | {r['wall']:.1f} | {r['peak_mb']:.0f} |"
        )
    first, last = rows[0], rows[-1]
    mem = last["peak_mb"] / first["peak_mb"]
    more = last["frames"] / first["frames"]
    lines += [
        "",
        f"Peak memory ratio {last['frames']} / {first['frames']} frames: {mem:.2f}x "
        f"for {more:.0f}x the frames.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        write_result("pipeline.md", text)


if __name__ == "__main__":
    main()
