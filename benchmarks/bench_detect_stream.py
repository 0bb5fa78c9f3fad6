"""Benchmark: the detector where needed (full image every N frames, person crops in
between) and its refinements (crops at other sizes, mirrored inputs), side by side.

Every variant sees the same decoded frames: frame after frame, the variants take turns
in a rotating order on the same images (each keeps its own per-view stream), and each
call's process CPU time is summed (decoding is outside the timed calls). Accuracy:

- ``--synth DIR`` (a ``closecap synth --images`` scene): against the true 2D keypoints
  (the scene's 3D keypoints projected): per true person and view, the detection whose
  keypoints are nearest (as they are or with left and right swapped, which the trackers
  repair); found = true people (at least 8 keypoints inside the image)
  with a detection within 10 % of their height; median / p90 pixel error over the 17
  COCO keypoints of the found ones.
- the real demo (``--videos``, ``--calib``; default Pose2Sim's Demo_MultiPerson): the
  variant's detections are tracked (geometric mode), and for every tracked keypoint of
  view v with confidence >= 0.5 seen in two other views, the point triangulated from
  the other views is projected into v: the median distance (leave-one-view-out
  consistency, pixels), and the share of wrists nearer to the other wrist's projection
  (left/right swaps), per view.

    python benchmarks/bench_detect_stream.py [--frames 100] [--synth DIR] [--write]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time
from pathlib import Path

import numpy as np
from _bench import write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.calib import read_calibration
from closecap.cameras import project, undistort_pixels
from closecap.detect import create_detector
from closecap.detect.stream import StreamConfig, StreamCounts, StreamDetector
from closecap.io.frames import open_views
from closecap.keypoints import COCO23_FLIP
from closecap.track import TrackConfig, track_sequence
from closecap.types import FrameDetections

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / ".." / "shared" / "data" / "pose2sim" / "Demo_MultiPerson"
WRISTS = (9, 10)  # COCO left, right wrist

# Windows with less context: 5 % of a person's height per side, sizes in steps of 32 px.
TIGHT = {"window_margin": 0.05, "window_step": 32}

VARIANTS = {
    "full 640 (before)": StreamConfig(),
    "full 640 + flip": StreamConfig(flip=True),
    "crops 256 every frame": StreamConfig(crops=True, crop_size=256),
    "crops 320 every frame": StreamConfig(crops=True, crop_size=320),
    "crops 384 every frame": StreamConfig(crops=True, crop_size=384),
    "crops 320 + flip": StreamConfig(crops=True, crop_size=320, flip=True),
    "crops 256, full every 10": StreamConfig(every=10, crops=True, crop_size=256),
    "crops 320, full every 10": StreamConfig(every=10, crops=True, crop_size=320),
    "crops 256, full every 30": StreamConfig(every=30, crops=True, crop_size=256),
    "crops 192, full every 30": StreamConfig(every=30, crops=True, crop_size=192),
    "crops 224, full every 30": StreamConfig(every=30, crops=True, crop_size=224),
    "windows, full every 5": StreamConfig(every=5, windows=True),
    "windows, full every 10": StreamConfig(every=10, windows=True),
    "windows, full every 20": StreamConfig(every=20, windows=True),
    "windows tight, full every 10": StreamConfig(every=10, windows=True, **TIGHT),
    "windows tight h256, full every 10": StreamConfig(
        every=10, windows=True, window_height=256, **TIGHT
    ),
    "windows tight h224, full every 10": StreamConfig(
        every=10, windows=True, window_height=224, **TIGHT
    ),
    "windows tight h224, full every 20": StreamConfig(
        every=20, windows=True, window_height=224, **TIGHT
    ),
    "windows tight h192, full every 20": StreamConfig(
        every=20, windows=True, window_height=192, **TIGHT
    ),
    # the same on the int8 graphs (every window size quantized with the same ranges)
    "full 640 int8": (StreamConfig(), "int8"),
    "windows, full every 20, int8": (StreamConfig(every=20, windows=True), "int8"),
    "windows, full every 10, int8": (StreamConfig(every=10, windows=True), "int8"),
    "windows tight h224, full every 20, int8": (
        StreamConfig(every=20, windows=True, window_height=224, **TIGHT),
        "int8",
    ),
}


def _split(variant, precision: str) -> tuple[StreamConfig, str]:
    """(config, precision) of a VARIANTS entry (a bare config runs at ``precision``)."""
    return variant if isinstance(variant, tuple) else (variant, precision)


def _run(
    variants: dict, paths: list[Path], frames: int, precision: str = "fp32"
) -> tuple[dict, dict]:
    """Per variant: FrameDetections per frame, and CPU seconds / images / counts. The CPU
    time of making and loading a graph (once per input size, on first use) is left out
    of the variant's time and summed in ``load_s``."""
    loading = [0.0]
    bases = {}

    def base_for(prec: str):
        if prec not in bases:
            base = bases[prec] = create_detector("onnx", precision=prec)
            model_at = base.model_at

            def timed_model_at(size, model_at=model_at):
                t = time.process_time()
                try:
                    return model_at(size)
                finally:
                    loading[0] += time.process_time() - t

            base.model_at = timed_model_at  # type: ignore[method-assign]
        return bases[prec]

    dets = {}
    for k, v in variants.items():
        cfg, prec = _split(v, precision)
        dets[k] = StreamDetector(base_for(prec), cfg)
    out: dict[str, list[FrameDetections]] = {k: [] for k in variants}
    cpu = dict.fromkeys(variants, 0.0)
    load_s = dict.fromkeys(variants, 0.0)
    names = list(variants)
    with open_views(paths) as reader:
        n = min(frames, reader.num_frames)
        first = reader[0]
        for d in dets.values():  # graphs made and loaded outside the timing
            d.detect_batch(first)
            d.reset()
            d.counts = StreamCounts()
        for i in range(n):
            images = reader[i]
            order = names[i % len(names) :] + names[: i % len(names)]
            for k in order:
                t0, l0 = time.process_time(), loading[0]
                found = dets[k].detect_stream(i, range(len(images)), images)
                cpu[k] += time.process_time() - t0 - (loading[0] - l0)
                load_s[k] += loading[0] - l0
                out[k].append(FrameDetections(i, tuple(tuple(f) for f in found)))
    stats = {
        k: {
            "cpu_ms": 1000 * cpu[k] / max(1, n * len(paths)),
            "load_s": load_s[k],
            "counts": dets[k].counts.as_dict(),
            "pixels": _pixel_share(dets[k], first),
        }
        for k in variants
    }
    return out, stats


def _pixel_share(det: StreamDetector, images) -> float:
    """Model input pixels run per image, as a share of the full pass's."""
    c = det.counts
    full_px = int(np.prod(det.base.model_for((images[0].shape[1], images[0].shape[0])).size))
    w, h = det.config.crop_input
    px = c.full * full_px + c.crops * w * h + c.window_pixels
    return px / max(1, c.images * full_px)


def _triangulate(cams, xy: np.ndarray, w: np.ndarray) -> np.ndarray:
    """DLT of one point from undistorted pixels xy (V, 2) with weights w (V,)."""
    rows = []
    for c, p, wi in zip(cams, xy, w, strict=True):
        if wi <= 0:
            continue
        P = c.K @ np.c_[c.R, c.t]
        rows += [wi * (p[0] * P[2] - P[0]), wi * (p[1] * P[2] - P[1])]
    X = np.linalg.svd(np.asarray(rows))[2][-1]
    return X[:3] / X[3]


def loo_consistency(frames: list[FrameDetections], cams, min_conf: float = 0.5) -> dict:
    """Leave-one-view-out reprojection distances (px) per view, and wrist swap shares."""
    errs: dict[int, list[float]] = {v: [] for v in range(len(cams))}
    swaps: dict[int, list[bool]] = {v: [] for v in range(len(cams))}
    for ft in track_sequence(frames, cams, TrackConfig()):
        for person in ft.people:
            kp = person.keypoints2d  # (V, K, 3)
            und = np.stack([undistort_pixels(c, kp[v, :, :2]) for v, c in enumerate(cams)])
            ok = kp[:, :, 2] >= min_conf
            for k in range(17):
                views = np.flatnonzero(ok[:, k])
                if len(views) < 3:
                    continue
                for v in views:
                    w = ok[:, k].astype(float)
                    w[v] = 0
                    X = _triangulate(cams, und[:, k], w)
                    errs[v].append(float(np.linalg.norm(project(cams[v], X) - kp[v, k, :2])))
                    if k in WRISTS:
                        o = WRISTS[1 - WRISTS.index(k)]
                        wo = ok[:, o].astype(float)
                        wo[v] = 0
                        if wo.sum() >= 2:
                            Xo = _triangulate(cams, und[:, o], wo)
                            d_o = np.linalg.norm(project(cams[v], Xo) - kp[v, k, :2])
                            swaps[v].append(bool(d_o < errs[v][-1]))
    return {
        "median": float(np.median(np.concatenate([errs[v] for v in errs]))),
        "per_view": {cams[v].name: float(np.median(errs[v])) if errs[v] else None for v in errs},
        "wrist_swaps": {
            cams[v].name: float(np.mean(swaps[v])) if swaps[v] else None for v in swaps
        },
    }


def synth_accuracy(frames: list[FrameDetections], gt: dict, cams) -> dict:
    """Detections against the true 2D keypoints of a synthetic scene."""
    X = gt["keypoints3d"]  # (F, P, 23, 3)
    errs, found, total = [], 0, 0
    for fd in frames:
        for v, cam in enumerate(cams):
            people = fd.views[v]
            for p in range(X.shape[1]):
                true = project(cam, X[fd.frame, p, :17])
                inside = (
                    np.isfinite(true).all(1)
                    & (true[:, 0] >= 0)
                    & (true[:, 0] < cam.width)
                    & (true[:, 1] >= 0)
                    & (true[:, 1] < cam.height)
                )
                if inside.sum() < 8:
                    continue
                total += 1
                if not people:
                    continue
                height = np.ptp(true[inside, 1])
                # a whole-body left/right swap counts as found: the trackers swap it back
                d = [
                    np.linalg.norm(kp[:17, :2] - true, axis=1)
                    for q in people
                    for kp in (q.keypoints, q.keypoints[list(COCO23_FLIP)])
                ]
                best = int(np.argmin([np.nanmedian(x) for x in d]))
                if np.nanmedian(d[best]) <= 0.1 * height:
                    found += 1
                    errs.append(d[best][inside])
    e = np.concatenate(errs) if errs else np.array([np.nan])
    return {
        "found": found / max(total, 1),
        "median": float(np.median(e)),
        "p90": float(np.percentile(e, 90)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--videos", type=Path, default=DEMO / "videos")
    ap.add_argument("--calib", type=Path, default=DEMO / "calibration" / "Calib.qca.txt")
    ap.add_argument("--synth", type=Path, default=None, help="a closecap synth --images folder")
    ap.add_argument("--variants", nargs="+", default=None, help="names of VARIANTS to run")
    ap.add_argument("--no-demo", action="store_true", help="the synthetic scene only")
    ap.add_argument("--precision", default="fp32", choices=("fp32", "int8"))
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    variants = {k: VARIANTS[k] for k in (args.variants or VARIANTS)}
    t_start = time.time()
    load0 = os.getloadavg()[0]

    paths = sorted(args.videos.glob("*.mp4"))
    cams = read_calibration(args.calib, [p.stem for p in paths])
    rows = {}
    if not args.no_demo:
        real, real_stats = _run(variants, paths, args.frames, args.precision)
        rows = {k: {**real_stats[k], **loo_consistency(real[k], cams)} for k in variants}
    synth_rows = {}
    if args.synth is not None:
        scams = read_calibration(args.synth / "calib")
        spaths = [args.synth / "images" / c.name for c in scams]
        gt = dict(np.load(args.synth / "gt.npz"))
        sdet, sstats = _run(variants, spaths, args.frames, args.precision)
        synth_rows = {k: {**sstats[k], **synth_accuracy(sdet[k], gt, scams)} for k in variants}

    ref = next(iter(variants))
    lines = [
        "## closecap benchmark: detection where needed, crops and flips",
        "",
        f"{datetime.date.today()}, {cpu_name()} ({os.cpu_count()} CPUs, {platform.machine()}), "
        f"load average {load0:.1f} at start, {time.time() - t_start:.0f} s. Demo: {args.videos} "
        f"({args.frames} frames x {len(paths)} views); variants interleaved frame by frame.",
        "",
        "CPU time excludes making and loading each input size's graph on its first use "
        f"({sum(r['load_s'] for r in rows.values()):.1f} s CPU in all).",
        "",
        "| variant | CPU ms / image | x before | input px x full | full passes | crops | "
        "windows | lost | LOO px (median) | LOO px per view | wrist swaps per view |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k, r in rows.items():
        c = r["counts"]
        pv = " / ".join(f"{x:.1f}" if x is not None else "-" for x in r["per_view"].values())
        ws = " / ".join(
            f"{100 * x:.0f}%" if x is not None else "-" for x in r["wrist_swaps"].values()
        )
        lines.append(
            f"| {k} | {r['cpu_ms']:.1f} | {r['cpu_ms'] / rows[ref]['cpu_ms']:.2f} | "
            f"{r['pixels']:.2f} | {c['full']} | {c['crops']} | {c['windows']} | {c['lost']} | "
            f"{r['median']:.2f} | {pv} | {ws} |"
        )
    if synth_rows:
        lines += [
            "",
            f"Synthetic image scene {args.synth} (true 2D keypoints):",
            "",
            "| variant | CPU ms / image | x before | input px x full | found | median px | "
            "p90 px | full | crops | windows | lost |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for k, r in synth_rows.items():
            c = r["counts"]
            lines.append(
                f"| {k} | {r['cpu_ms']:.1f} | {r['cpu_ms'] / synth_rows[ref]['cpu_ms']:.2f} | "
                f"{r['pixels']:.2f} | {100 * r['found']:.1f} % | {r['median']:.2f} | "
                f"{r['p90']:.2f} | {c['full']} | {c['crops']} | {c['windows']} | {c['lost']} |"
            )
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_result("detect_stream.md", text)


if __name__ == "__main__":
    main()
