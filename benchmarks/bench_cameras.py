"""Benchmark: projection, undistortion and triangulation in closecap.cameras.

A synthetic 12-camera ring (1920x1080, 5-coefficient distortion) and the 23 COCO23
points of one person: the per-frame, per-person workload of the tracker and fitter.
Each row is the best of 5 repeats, in CPU microseconds per call, with OpenCV's own
functions measured side by side where one exists (cv2 loops over views in Python,
as a caller would have to).

    python benchmarks/bench_cameras.py [--write]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time
import timeit
from pathlib import Path

import cv2
import numpy as np
from _bench import write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.cameras import Camera, Rig, undistort_pixels

ROOT = Path(__file__).resolve().parents[1]


def ring(n: int) -> list[Camera]:
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([4 * np.cos(a), 4 * np.sin(a), 2.0 + 0.3 * (i % 2)])
        z = np.array([0, 0, 1.0]) - c
        z /= np.linalg.norm(z)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        K = [[1000 + 20 * i, 0, 960], [0, 1000 + 20 * i, 540], [0, 0, 1]]
        cams.append(Camera(f"cam{i:02d}", K, [-0.1, 0.05, 1e-3, -1e-3, 0.0], R, -R @ c, 1920, 1080))
    return cams


def best_us(fn, number: int) -> float:
    """Best of 5 repeats of CPU time of this process per call (less inflated than wall
    time when other processes share the cores)."""
    runs = timeit.repeat(fn, number=number, repeat=5, timer=time.process_time)
    return min(runs) / number * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", action="store_true", help="also write benchmarks/results/cameras.md")
    args = ap.parse_args()

    rng = np.random.default_rng(0)
    V, N = 12, 23
    cams = ring(V)
    rig, rig4 = Rig(cams), Rig(cams[:4])
    X = rng.uniform([-1, -1, 0.2], [1, 1, 1.8], (N, 3))
    uv = rig.project(X) + rng.normal(scale=1.0, size=(V, N, 2))
    p2d = np.concatenate([uv, np.ones((V, N, 1))], axis=-1)
    bad = p2d.copy()
    bad[3, :, :2] += 150.0  # one view detecting someone else
    rvecs = [cv2.Rodrigues(np.array(c.R))[0] for c in cams]
    Ps = [np.hstack([c.R, c.t[:, None]]) for c in cams]

    def cv2_project():
        pairs = zip(rvecs, cams, strict=True)
        return [cv2.projectPoints(X, r, c.t, c.K, c.dist)[0] for r, c in pairs]

    def cv2_undistort():
        return [cv2.undistortPoints(uv[i][:, None], c.K, c.dist) for i, c in enumerate(cams)]

    def cv2_two_view():  # OpenCV's DLT takes only two views at a time
        a = cv2.undistortPoints(uv[0][:, None], cams[0].K, cams[0].dist)[:, 0].T
        b = cv2.undistortPoints(uv[1][:, None], cams[1].K, cams[1].dist)[:, 0].T
        return cv2.triangulatePoints(Ps[0], Ps[1], a, b)

    rows = [
        (
            "project 23 points into 12 views",
            best_us(lambda: rig.project(X), 300),
            best_us(cv2_project, 300),
            "cv2.projectPoints x 12",
        ),
        (
            "undistort 23 points in 12 views, undistort_pixels x 12",
            best_us(lambda: [undistort_pixels(c, uv[i]) for i, c in enumerate(cams)], 100),
            best_us(cv2_undistort, 300),
            "cv2.undistortPoints x 12 (5 iterations)",
        ),
        (
            "undistort 23 points in 12 views, Rig.undistort",
            best_us(lambda: rig.undistort(uv), 300),
            None,
            "",
        ),
        (
            "triangulate 23 points, 12 views",
            best_us(lambda: rig.triangulate(p2d), 300),
            best_us(cv2_two_view, 300),
            "undistort + cv2.triangulatePoints, 2 views only",
        ),
        (
            "triangulate ransac 23 points, 12 views, no outliers",
            best_us(lambda: rig.triangulate(p2d, "ransac"), 100),
            None,
            "",
        ),
        (
            "triangulate ransac 23 points, 12 views, one bad view (66 pairs)",
            best_us(lambda: rig.triangulate(bad, "ransac"), 30),
            None,
            "",
        ),
        (
            "triangulate trimmed 23 points, 12 views, one bad view",
            best_us(lambda: rig.triangulate(bad, "trimmed"), 100),
            None,
            "",
        ),
        (
            "triangulate 23 points, 4 views",
            best_us(lambda: rig4.triangulate(p2d[:4]), 300),
            None,
            "",
        ),
        (
            "triangulate ransac 23 points, 4 views, one bad view",
            best_us(lambda: rig4.triangulate(bad[:4], "ransac"), 100),
            None,
            "",
        ),
    ]
    out, inl = rig.triangulate(bad, "ransac")
    err_mm = 1000 * np.linalg.norm(out[:, :3] - X, axis=1)
    plain_mm = 1000 * np.linalg.norm(rig.triangulate(bad)[0][:, :3] - X, axis=1)

    lines = [
        f"# closecap.cameras timings ({datetime.date.today().isoformat()})",
        "",
        f"Machine: {cpu_name()}, {platform.system()} {platform.machine()}, Python "
        f"{platform.python_version()}, NumPy {np.__version__}, OpenCV {cv2.__version__}.",
        f"Best of 5 repeats, CPU microseconds per call; load average {os.getloadavg()[0]:.1f} "
        f"on {os.cpu_count()} cores while measuring.",
        "",
        "| operation | closecap [us] | OpenCV [us] | OpenCV reference |",
        "|---|---:|---:|---|",
    ]
    for name, ours, ref, what in rows:
        ref_text = f"{ref:.0f}" if ref is not None else "-"
        lines.append(f"| {name} | {ours:.0f} | {ref_text} | {what} |")
    lines += [
        "",
        f"Robust triangulation with view 3 shifted by 150 px (1 px noise elsewhere): "
        f"view 3 rejected for {int((~inl[3]).sum())}/{N} points, median 3D error "
        f"{np.median(err_mm):.1f} mm (plain DLT: {np.median(plain_mm):.1f} mm).",
    ]
    table = "\n".join(lines)
    print(table)
    if args.write:
        path = write_result("cameras.md", table + "\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
