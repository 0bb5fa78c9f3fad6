"""Input/output speed: keypoint folders, video decoding, atomic writes.

Usage::

    python benchmarks/bench_io.py            # print the table
    python benchmarks/bench_io.py --write    # also write benchmarks/results/io.md

Rows are measured side by side in one run on this machine. The video rows need
``../shared/data/pose2sim/Demo_MultiPerson/videos`` and are skipped without it.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from _bench import write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.io.atomic import atomic_write_json
from closecap.io.frames import open_views
from closecap.io.keypoints import read_keypoints_dir
from closecap.io.openpose import openpose_document, openpose_name, write_openpose_frame
from closecap.types import Person2D

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / ".." / "shared" / "data" / "pose2sim" / "Demo_MultiPerson" / "videos"


def _people(rng, n=2):
    return [
        Person2D(
            np.concatenate([rng.uniform(0, 1000, (23, 2)), rng.uniform(0, 1, (23, 1))], 1),
            np.array([0.0, 0, 100, 200]),
            0.9,
        )
        for _ in range(n)
    ]


def bench_keypoints(rows, views=4, frames=200):
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "keypoints"
        scratch = Path(tmp) / "scratch"
        scratch.mkdir()
        t0 = time.perf_counter()
        for v in range(views):
            for f in range(frames):
                write_openpose_frame(
                    root / f"cam{v:02d}" / openpose_name(f"cam{v:02d}", f), _people(rng)
                )
        t_write = time.perf_counter() - t0
        doc = openpose_document(_people(rng))
        t0 = time.perf_counter()
        for f in range(views * frames):
            (scratch / f"plain_{f}.json").write_text(json.dumps(doc))
        t_plain = time.perf_counter() - t0
        t0 = time.perf_counter()
        for f in range(views * frames):
            atomic_write_json(scratch / f"atomic_{f}.json", doc)
        t_atomic = time.perf_counter() - t0
        t0 = time.perf_counter()
        for f in range(views * frames):
            atomic_write_json(scratch / f"fast_{f}.json", doc, durable=False)
        t_fast = time.perf_counter() - t0
        src = read_keypoints_dir(root, [f"cam{v:02d}" for v in range(views)])
        t0 = time.perf_counter()
        n = sum(1 for _ in src)
        t_read = time.perf_counter() - t0
    files = views * frames
    rows.append(
        (
            f"write OpenPose JSON ({views} views x {frames} frames, 2 people)",
            f"{1e3 * t_write / files:.3f} ms / file",
            "",
        )
    )
    rows.append(
        (
            "plain json write (no temp file, no fsync)",
            f"{1e3 * t_plain / files:.3f} ms / file",
            "1.0x",
        )
    )
    rows.append(
        (
            "atomic_write_json (temp + fsync + replace)",
            f"{1e3 * t_atomic / files:.3f} ms / file",
            f"{t_atomic / t_plain:.1f}x plain",
        )
    )
    rows.append(
        (
            "atomic_write_json(durable=False) (temp + replace, no fsync)",
            f"{1e3 * t_fast / files:.3f} ms / file",
            f"{t_fast / t_plain:.1f}x plain",
        )
    )
    rows.append(
        (
            f"read_keypoints_dir, {views} views (COCO23 FrameDetections)",
            f"{1e3 * t_read / n:.2f} ms / frame",
            f"{n / t_read:.0f} frames/s",
        )
    )


def bench_video(rows, frames=30):
    paths = sorted(DEMO.glob("*.mp4")) if DEMO.is_dir() else []
    if not paths:
        rows.append(("video rows", "skipped (no demo videos)", ""))
        return
    t0 = time.perf_counter()
    reader = open_views(paths)
    t_open = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in reader.frames(0, frames):
        pass
    t_seq = time.perf_counter() - t0
    t0 = time.perf_counter()
    reader[frames + 40]  # a forward jump beyond the grab window: seeks
    t_seek = time.perf_counter() - t0
    reader.close()
    t0 = time.perf_counter()
    open_views(paths[:1], check_end=True).close()
    t_check = time.perf_counter() - t0
    w, h = reader.sizes[0]
    rows.append((f"open_views, 4 demo videos {w}x{h}", f"{1e3 * t_open:.0f} ms", ""))
    rows.append(
        (
            "decode, sequential, 4 views",
            f"{1e3 * t_seq / frames:.0f} ms / frame",
            f"{frames / t_seq:.1f} frames/s",
        )
    )
    rows.append(
        (
            "random access by seeking (one frame, 4 views)",
            f"{1e3 * t_seek:.0f} ms",
            f"{t_seek / (t_seq / frames):.0f}x a sequential frame",
        )
    )
    rows.append(("open one video with check_end=True", f"{1e3 * t_check:.0f} ms", ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="also write benchmarks/results/io.md")
    args = ap.parse_args()
    rows: list[tuple[str, str, str]] = []
    bench_keypoints(rows)
    bench_video(rows)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    head = (
        f"# I/O benchmark\n\n{datetime.date.today()}, {platform.platform()}, {cpu_name()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"load average {load:.1f} at start\n\n"
    )
    table = "| what | time | ratio |\n|---|---|---|\n" + "".join(
        f"| {a} | {b} | {c} |\n" for a, b, c in rows
    )
    print(head + table)
    if args.write:
        out = write_result("io.md", head + table)
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
