"""Benchmark: calibration of your own cameras (issue #14).

1. Intrinsics from Demo_SinglePerson's checkerboard images (4x7 inner corners, 60 mm):
   RMS per camera, focal length and principal point against Calib.qca.txt.
2. Extrinsics from the people of Demo_MultiPerson (100 frames, 4 views, YOLO11n-pose
   keypoints; intrinsics from Calib.qca.txt), and of Demo_SinglePerson's videos: camera
   centres and orientations after a similarity alignment to Calib.qca.txt; the scale with
   the default height and with the people's median height as measured in Calib.qca.txt's
   frame (so that the scale error is the rig's, not the height guess's);
   the bundle adjustment started at Calib.qca.txt itself (the floor set by the keypoints).
3. Synthetic scenes (procedural pair, detector-like noise of closecap.eval.noise) on ring
   rigs of 4, 8 and 12 cameras.

Keypoints are detected once into --cache (default /tmp/closecap-bench-selfcal).

    python benchmarks/bench_selfcal.py [--write] [--skip-synthetic]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import resource
import time
from pathlib import Path

import cv2
import numpy as np
from _bench import write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.calib import read_calibration
from closecap.calib.intrinsics import calibrate_views, parse_board
from closecap.calib.rigscore import score_rig
from closecap.calib.selfcal import refine_calibration, self_calibrate
from closecap.calib.worldframe import to_world
from closecap.commands.calibrate import (
    body_proportions,
    load_observations,
    match_views,
    one_blas_thread,
)

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "pose2sim"


def cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def similarity(A, B):
    ma, mb = A.mean(0), B.mean(0)
    U, S, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.sum((A - ma) ** 2)
    return s, R, mb - s * R @ ma


def rig_errors(est, truth):
    A = np.array([c.center for c in est])
    B = np.array([c.center for c in truth])
    s, R, t = similarity(A, B)
    centre = np.linalg.norm(s * A @ R.T + t - B, axis=1)
    rot = [
        np.degrees(np.arccos(np.clip((np.trace(e.R @ R.T @ g.R.T) - 1) / 2, -1, 1)))
        for e, g in zip(est, truth, strict=True)
    ]
    return centre, np.array(rot), s


def intrinsics_rows() -> list[str]:
    root = DATA / "Demo_SinglePerson" / "calibration"
    ref = {c.name: c for c in read_calibration(root / "Calib.qca.txt")}
    board = parse_board("checkerboard:4x7:60")
    rows = [
        "| camera | views used / images | RMS px | fx vs qca % | fy vs qca % | cx - qca (% width) "
        "| cy - qca (% width) | s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for folder in sorted((root / "intrinsics").iterdir()):
        name = folder.name.replace("int_", "").replace("_img", "")
        files = sorted(folder.glob("*.jpg"))
        t0 = time.perf_counter()
        res = calibrate_views(((f.name, cv2.imread(str(f))) for f in files), board, name)
        dt = time.perf_counter() - t0
        K, r = res.camera.K, ref[name].K
        w = res.camera.width
        rows.append(
            f"| {name} | {len(res.view_rms)} / {len(files)} | {res.rms:.3f} | "
            f"{100 * (K[0, 0] / r[0, 0] - 1):+.2f} | {100 * (K[1, 1] / r[1, 1] - 1):+.2f} | "
            f"{100 * (K[0, 2] - r[0, 2]) / w:+.2f} | {100 * (K[1, 2] - r[1, 2]) / w:+.2f} | "
            f"{dt:.1f} |"
        )
    return rows


def keypoints(demo: str, cache: Path) -> Path:
    out = cache / demo
    if not (out / "detect_info.json").exists():
        from closecap.detect import DetectConfig, create_detector
        from closecap.detect.runner import detect_views
        from closecap.io.frames import find_view_paths

        names, paths = find_view_paths(DATA / demo / "videos")
        detect_views(
            paths, create_detector("onnx", None, DetectConfig()), out, names, progress=False
        )
    return out


def floor_offset(world, ref) -> tuple[float, float]:
    """The world's floor (z = 0) in Calib.qca.txt's frame by the similarity of the camera
    centres: its tilt (degrees) and height at the world's origin (mm)."""
    A = np.array([c.center for c in world])
    B = np.array([c.center for c in ref])
    s, R, t = similarity(A, B)
    up = R @ np.array([0.0, 0.0, 1.0])
    return float(np.degrees(np.arccos(np.clip(up[2], -1, 1)))), 1000 * float(t[2])


def demo_rows(demo: str, cache: Path, body) -> list[str]:
    calib = DATA / demo / "calibration" / "Calib.qca.txt"
    obs = load_observations(keypoints(demo, cache), range(0, 100))
    ref = match_views(obs.names, read_calibration(calib), calib)
    rows = []
    # the floor: adjustment started at Calib.qca.txt itself (the same threshold and rounds)
    w0, c0 = time.perf_counter(), cpu()
    fix = refine_calibration(ref, obs)
    wall, cput = time.perf_counter() - w0, cpu() - c0
    ce, ro, _ = rig_errors(fix.cameras, ref)
    w0, c0 = time.perf_counter(), cpu()
    res = self_calibrate(ref, obs)
    wall_s, cpu_s = time.perf_counter() - w0, cpu() - c0
    # like for like: both rigs on the same observations (each one's people), the same loss
    same = {
        who: (np.median(score_rig(fix.cameras, obs, r.people)),
              np.median(score_rig(res.cameras, obs, r.people)))
        for who, r in (("floor", fix), ("self", res))
    }  # fmt: skip
    rows.append(
        f"| {demo} | adjustment started at Calib.qca.txt | {100 * ce.mean():.1f} | "
        f"{100 * ce.max():.1f} | {ro.max():.2f} | - | {np.median(fix.bundle.errors_before):.1f} "
        f"-> {np.median(fix.bundle.errors_after):.2f} | {same['floor'][0]:.2f} / "
        f"{same['self'][0]:.2f} | - | - | {wall:.1f} ({cput:.1f}) |"
    )
    # the people's median height measured in the reference frame (its adjusted points,
    # metres): given as --person-height, the scale error is then the rig's own
    _, _, ref_frame = to_world(list(fix.cameras), fix.points, body, None, support=fix.support)
    heights = [body.height / ref_frame.scale]
    ce, ro, _ = rig_errors(res.cameras, ref)
    dc, dr, _ = rig_errors(res.cameras, fix.cameras)
    reproj = np.median(res.bundle.errors_after)
    for label, h in (
        ("default height", None),
        ("--person-height " + ",".join(f"{v:.2f}" for v in heights), heights),
    ):
        world, _, frame = to_world(res.cameras, res.points, body, h, support=res.support)
        _, _, s = rig_errors(world, ref)
        old, _, _ = to_world(res.cameras, res.points, body, h)
        tilt, height = floor_offset(world, ref)
        _, old_height = floor_offset(old, ref)
        rows.append(
            f"| {demo} | self-calibration, {label} | {100 * ce.mean():.1f} | "
            f"{100 * ce.max():.1f} | "
            f"{ro.max():.2f} | {100 * (1 / s - 1):+.1f} | {np.median(res.bundle.errors_before):.1f}"
            f" -> {reproj:.2f} | {same['floor'][1]:.2f} / {same['self'][1]:.2f} | "
            f"{100 * dc.max():.2f} / {dr.max():.3f} | {height:+.0f} ({old_height:+.0f}), "
            f"{tilt:.1f} | {wall_s:.1f} ({cpu_s:.1f}) |"
        )
    return rows


def synthetic_rows(views_list, frames: int) -> list[str]:
    from closecap.calib.selfcal import Observations
    from closecap.eval.rigs import ring_rig
    from closecap.eval.synth import procedural_scene, render_detections
    from closecap.eval.toybody import load_model

    model = load_model("toy")
    rows = []
    for V in views_list:
        cams = ring_rig(V, radius=4.0, height=2.2, height_jitter=0.4, seed=V)
        scene = procedural_scene(model, cams, frames=frames, seed=1)
        dets = render_detections(scene, seed=2)
        Pm = max(len(v) for d in dets.frames for v in d.views)
        xy = np.zeros((V, frames, Pm, 23, 2))
        conf = np.zeros((V, frames, Pm, 23))
        for f, d in enumerate(dets.frames):
            for v, people in enumerate(d.views):
                for p, per in enumerate(people):
                    xy[v, f, p] = per.keypoints[:, :2]
                    conf[v, f, p] = per.keypoints[:, 2]
        obs = Observations(tuple(c.name for c in cams), xy, conf)
        w0, c0 = time.perf_counter(), cpu()
        res = self_calibrate(cams, obs)
        wall, cput = time.perf_counter() - w0, cpu() - c0
        ce, ro, _ = rig_errors(res.cameras, cams)
        rows.append(
            f"| {V} | {frames} | {100 * ce.mean():.2f} | {100 * ce.max():.2f} | {ro.max():.3f} | "
            f"{np.median(res.bundle.errors_after):.2f} | {wall:.1f} ({cput:.1f}) |"
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/selfcal.md")
    ap.add_argument("--cache", default="/tmp/closecap-bench-selfcal", help="keypoint cache")
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument("--frames", type=int, default=100, help="synthetic frames (default 100)")
    args = ap.parse_args()
    with one_blas_thread():  # as the commands run it
        run(args)


def run(args) -> None:
    load0 = " ".join(f"{v:.1f}" for v in os.getloadavg())
    body = body_proportions()
    lines = [
        f"# Self-calibration (issue #14), {datetime.date.today()}",
        "",
        f"{platform.platform()}, {cpu_name()}, {os.cpu_count()} cores. Command: "
        "`python benchmarks/bench_selfcal.py --write`. Times: wall s (CPU s).",
        "",
        "Intrinsics, Demo_SinglePerson board images (checkerboard:4x7:60):",
        "",
        *intrinsics_rows(),
        "",
        "Extrinsics from the people (intrinsics of Calib.qca.txt; first 100 frames; errors "
        "after a similarity alignment to Calib.qca.txt; scale error = the result's length "
        "unit against Calib.qca.txt's; reprojection median px over each one's own "
        "observations, first -> final; on the same observations: both rigs scored by "
        "`calib.rigscore.score_rig` on the people paired by the floor / by the "
        "self-calibration; vs floor: the self-made rig against the adjustment started at "
        "Calib.qca.txt, cm max / deg max; floor mm: the world's z = 0 in Calib.qca.txt's "
        "frame at the origin (before this change's 3-camera rule), and its tilt in deg):",
        "",
        "| data | method | centre mean cm | centre max cm | rotation max deg | scale % | "
        "reprojection px | same observations px | vs floor | floor mm, tilt | s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    cache = Path(args.cache)
    for demo in ("Demo_MultiPerson", "Demo_SinglePerson"):
        lines += demo_rows(demo, cache, body)
    if not args.skip_synthetic:
        lines += [
            "",
            "Synthetic procedural pair (toy body, default detector-like noise), ring rigs:",
            "",
            "| cameras | frames | centre mean cm | centre max cm | rotation max deg | "
            "reprojection px | s |",
            "|---|---|---|---|---|---|---|",
            *synthetic_rows((4, 8, 12), args.frames),
        ]
    lines += [
        "",
        f"Load average before / after: {load0} / " + " ".join(f"{v:.1f}" for v in os.getloadavg()),
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        print(f"wrote {write_result('selfcal.md', text)}")


if __name__ == "__main__":
    main()
