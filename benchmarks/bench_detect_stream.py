"""Benchmark: the detector where needed (full image every N frames, windows or person crops
in between, keyframes with the frames between interpolated) and its refinements (crops at
other sizes, mirrored inputs), side by side.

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
- against the full fp32 pass on every frame (the variant ``full 640 (before)`` of the same
  run, when it is one of the variants), on every view-frame, skipped ones included: *same
  people* (the two pair one to one with box IoU >= 0.5, as in ``bench_detect_int8.py``),
  median and p90 keypoint difference (px, where the full pass's confidence > 0.5), and the
  median over the view-frames a keyframe variant interpolated, and over the demo's frames
  44-56 (the man's kick).

``--step 2`` takes every other frame (30 fps from the 60 fps demo).

    python benchmarks/bench_detect_stream.py [--frames 100] [--step 1] [--synth DIR]
        [--write | --append]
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
from closecap.detect.keyframes import KeyframeDetector, greedy_pairs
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
    # keyframes: the detector on every k-th frame, the frames between interpolated
    "keyframes 2": StreamConfig(keyframes=2),
    "keyframes 3": StreamConfig(keyframes=3),
    "keyframes 4": StreamConfig(keyframes=4),
    "keyframes 2, move 20": StreamConfig(keyframes=2, keyframe_move=20),
    "keyframes 3, move 20": StreamConfig(keyframes=3, keyframe_move=20),
    "keyframes 3, move 30": StreamConfig(keyframes=3, keyframe_move=30),
    "windows every 20 + keyframes 2": StreamConfig(every=20, windows=True, keyframes=2),
    "windows every 20 + keyframes 3": StreamConfig(every=20, windows=True, keyframes=3),
    "keyframes 3, int8": (StreamConfig(keyframes=3), "int8"),
}
REF = "full 640 (before)"  # the full fp32 pass on every frame
KICK = range(44, 57)  # the demo's frames of the man's kick


def _split(variant, precision: str) -> tuple[StreamConfig, str]:
    """(config, precision) of a VARIANTS entry (a bare config runs at ``precision``)."""
    return variant if isinstance(variant, tuple) else (variant, precision)


def _run(
    variants: dict, paths: list[Path], frames: int, precision: str = "fp32", step: int = 1
) -> tuple[dict, dict]:
    """Per variant: FrameDetections per frame (frames 0, step, 2 step, ... of the videos,
    numbered 0, 1, 2, ...), and CPU seconds / images / counts / the view-frames it
    interpolated. The CPU time of making and loading a graph (once per input size, on
    first use) is left out of the variant's time and summed in ``load_s``."""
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

    dets: dict[str, StreamDetector | KeyframeDetector] = {}
    for k, v in variants.items():
        cfg, prec = _split(v, precision)
        stream = StreamDetector(base_for(prec), cfg)
        dets[k] = KeyframeDetector(stream) if cfg.keyframes > 1 else stream
    found_at: dict[str, dict[tuple[int, int], list]] = {k: {} for k in variants}
    filled: dict[str, set] = {k: set() for k in variants}
    cpu = dict.fromkeys(variants, 0.0)
    load_s = dict.fromkeys(variants, 0.0)
    names = list(variants)

    def call(k: str, i: int, images) -> None:
        d = dets[k]
        t0, l0 = time.process_time(), loading[0]
        if isinstance(d, KeyframeDetector):
            ready = d.push(i, range(len(images)), images) if images is not None else d.flush()
        else:
            found = d.detect_stream(i, range(len(images)), images)
            ready = [(i, v, None, f, False) for v, f in enumerate(found)]
        cpu[k] += time.process_time() - t0 - (loading[0] - l0)
        load_s[k] += loading[0] - l0
        for f, v, _, people, interpolated in ready:
            found_at[k][(f, v)] = list(people)
            if interpolated:
                filled[k].add((f, v))

    with open_views(paths) as reader:
        n = min(frames, -(-reader.num_frames // step))
        first = reader[0]
        for d in dets.values():  # graphs made and loaded outside the timing
            d.detect_batch(first)
            d.reset()
            getattr(d, "stream", d).counts = StreamCounts()
        for i in range(n):
            images = reader[i * step]
            order = names[i % len(names) :] + names[: i % len(names)]
            for k in order:
                call(k, i, images)
        for k in names:
            if isinstance(dets[k], KeyframeDetector):
                call(k, n, None)
    num_views = len(paths)
    out = {
        k: [
            FrameDetections(i, tuple(tuple(found_at[k][(i, v)]) for v in range(num_views)))
            for i in range(n)
        ]
        for k in variants
    }
    stats = {
        k: {
            "cpu_ms": 1000 * cpu[k] / max(1, n * len(paths)),
            "load_s": load_s[k],
            "counts": dets[k].counts.as_dict(),
            "pixels": _pixel_share(getattr(dets[k], "stream", dets[k]), first),
            "filled": filled[k],
        }
        for k in variants
    }
    return out, stats


def _pair(ref, got, iou_min: float = 0.5) -> tuple[bool, list[float]]:
    """Whether ``ref`` and ``got`` (Person2D lists) pair one to one with box IoU >=
    ``iou_min`` (greedy), and the keypoint distances (px) of the pairs where the reference
    confidence > 0.5 (the measure of ``bench_detect_int8.py``)."""
    if not ref or not got:
        return len(ref) == len(got), []
    pairs = greedy_pairs(ref, got, iou_min)
    dists = []
    for r, g in pairs:
        a, b = ref[r].keypoints[:17], got[g].keypoints[:17]
        vis = a[:, 2] > 0.5
        dists += list(np.linalg.norm(a[vis, :2] - b[vis, :2], axis=1))
    return len(pairs) == len(ref) == len(got), dists


def against_full(
    frames: list[FrameDetections], ref: list[FrameDetections], filled: set, kick=frozenset()
) -> dict:
    """Same people (share of view-frames) and keypoint differences (px) against the full
    pass ``ref`` on every view-frame; ``filled``: (frame, view) the variant interpolated;
    ``kick``: frames whose differences are also given alone."""
    same, dists, dist_filled, dist_kick = [], [], [], []
    for fd, fr in zip(frames, ref, strict=True):
        for v, (got, want) in enumerate(zip(fd.views, fr.views, strict=True)):
            ok, d = _pair(list(want), list(got))
            same.append(ok)
            dists += d
            if (fd.frame, v) in filled:
                dist_filled += d
            if fd.frame in kick:
                dist_kick += d

    def q(xs, p):
        return float(np.percentile(xs, p)) if xs else float("nan")

    return {
        "same": float(np.mean(same)),
        "kp_median": q(dists, 50),
        "kp_p90": q(dists, 90),
        "filled_median": q(dist_filled, 50),
        "filled_p90": q(dist_filled, 90),
        "kick_median": q(dist_kick, 50),
        "kick_p90": q(dist_kick, 90),
        "filled_share": len(filled) / max(1, len(same)),
    }


def _pixel_share(det: StreamDetector, images) -> float:
    """Model input pixels run per image (interpolated ones included), as a share of the
    full pass's."""
    c = det.counts
    full_px = int(np.prod(det.base.model_for((images[0].shape[1], images[0].shape[0])).size))
    w, h = det.config.crop_input
    px = c.full * full_px + c.crops * w * h + c.window_pixels
    return px / max(1, (c.images + c.interpolated) * full_px)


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


def _vs_full_cells(r: dict) -> str:
    """Table cells of :func:`against_full`'s figures (``-`` without the reference)."""
    if "same" not in r:
        return "- | - | - | - | -"
    return (
        f"{100 * r['same']:.1f} % | {r['kp_median']:.2f} / {r['kp_p90']:.2f} | "
        f"{100 * r['filled_share']:.0f} % | {r['filled_median']:.2f} / {r['filled_p90']:.2f} | "
        f"{r['kick_median']:.2f} / {r['kick_p90']:.2f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--step", type=int, default=1, help="demo: every step-th frame (2: 30 fps)")
    ap.add_argument("--videos", type=Path, default=DEMO / "videos")
    ap.add_argument("--calib", type=Path, default=DEMO / "calibration" / "Calib.qca.txt")
    ap.add_argument("--synth", type=Path, default=None, help="a closecap synth --images folder")
    ap.add_argument("--variants", nargs="+", default=None, help="names of VARIANTS to run")
    ap.add_argument("--no-demo", action="store_true", help="the synthetic scene only")
    ap.add_argument("--precision", default="fp32", choices=("fp32", "int8"))
    ap.add_argument("--write", action="store_true", help="write results/detect_stream.md")
    ap.add_argument("--append", action="store_true", help="append to results/detect_stream.md")
    args = ap.parse_args()
    variants = {k: VARIANTS[k] for k in (args.variants or VARIANTS)}
    t_start = time.time()
    load0 = os.getloadavg()[0]
    kick = {i for i in range(args.frames) if i * args.step in KICK}

    paths = sorted(args.videos.glob("*.mp4"))
    cams = read_calibration(args.calib, [p.stem for p in paths])
    rows = {}
    if not args.no_demo:
        real, real_stats = _run(variants, paths, args.frames, args.precision, args.step)
        rows = {k: {**real_stats[k], **loo_consistency(real[k], cams)} for k in variants}
        if REF in variants:
            for k in variants:
                rows[k].update(against_full(real[k], real[REF], rows[k]["filled"], kick))
    synth_rows = {}
    if args.synth is not None:
        scams = read_calibration(args.synth / "calib")
        spaths = [args.synth / "images" / c.name for c in scams]
        gt = dict(np.load(args.synth / "gt.npz"))
        sdet, sstats = _run(variants, spaths, args.frames, args.precision)
        synth_rows = {k: {**sstats[k], **synth_accuracy(sdet[k], gt, scams)} for k in variants}
        if REF in variants:
            for k in variants:
                synth_rows[k].update(against_full(sdet[k], sdet[REF], synth_rows[k]["filled"]))

    ref = next(iter(variants))
    vs_full = (
        "same people vs full | kp px vs full (median / p90) | interpolated | "
        "interpolated kp px (median / p90)"
    )
    lines = [
        "## closecap benchmark: detection where needed, windows, keyframes, crops and flips",
        "",
        f"{datetime.date.today()}, {cpu_name()} ({os.cpu_count()} CPUs, {platform.machine()}), "
        f"load average {load0:.1f} at start, {os.getloadavg()[0]:.1f} at the end, "
        f"{time.time() - t_start:.0f} s. Demo: {args.videos} "
        f"({args.frames} frames x {len(paths)} views, every {args.step}. frame); variants "
        "interleaved frame by frame; `vs full`: against the full fp32 pass of the same run on "
        "every view-frame, the interpolated ones included.",
        "",
        "CPU time excludes making and loading each input size's graph on its first use "
        f"({sum(r['load_s'] for r in rows.values()):.1f} s CPU in all).",
        "",
        "| variant | CPU ms / image | x before | input px x full | full passes | windows | "
        f"lost | {vs_full} | kick frames 44-56 kp px (median / p90) | LOO px (median) | "
        "LOO px per view | wrist swaps per view |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k, r in rows.items():
        c = r["counts"]
        pv = " / ".join(f"{x:.1f}" if x is not None else "-" for x in r["per_view"].values())
        ws = " / ".join(
            f"{100 * x:.0f}%" if x is not None else "-" for x in r["wrist_swaps"].values()
        )
        lines.append(
            f"| {k} | {r['cpu_ms']:.1f} | {r['cpu_ms'] / rows[ref]['cpu_ms']:.2f} | "
            f"{r['pixels']:.2f} | {c['full']} | {c['windows']} | {c['lost']} | "
            f"{_vs_full_cells(r)} | {r['median']:.2f} | {pv} | {ws} |"
        )
    if synth_rows:
        lines += [
            "",
            f"Synthetic image scene {args.synth} (true 2D keypoints):",
            "",
            "| variant | CPU ms / image | x before | input px x full | found | median px | "
            f"p90 px | full | windows | lost | {vs_full} |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for k, r in synth_rows.items():
            c = r["counts"]
            cells = " | ".join(_vs_full_cells(r).split(" | ")[:4])
            lines.append(
                f"| {k} | {r['cpu_ms']:.1f} | {r['cpu_ms'] / synth_rows[ref]['cpu_ms']:.2f} | "
                f"{r['pixels']:.2f} | {100 * r['found']:.1f} % | {r['median']:.2f} | "
                f"{r['p90']:.2f} | {c['full']} | {c['windows']} | {c['lost']} | {cells} |"
            )
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_result("detect_stream.md", text)
    elif args.append:
        old = (ROOT / "benchmarks" / "results" / "detect_stream.md").read_text().rstrip("\n")
        write_result("detect_stream.md", old + "\n\n" + text + "\n")


if __name__ == "__main__":
    main()
