"""Benchmark: the INT8 YOLO11n-pose graph against the float one, and the batched views path.

Accuracy (int8 vs fp32, both through closecap's decoding at the default thresholds):
on every view-frame of the demo (Pose2Sim Demo_MultiPerson, 4 views x 100 frames of
1088x1920) and every CMU Panoptic demo image (1920x1080):

- *same people found*: the float graph's people (score > 0.25 after NMS) and the int8
  graph's can be paired one to one with box IoU >= 0.5 (greedy, highest IoU first),
  nobody left over on either side; the figure is the share of view-frames where that holds.
- *keypoint difference*: over the paired people, the distance in image pixels between the
  two graphs' keypoints where the float graph's confidence > 0.5; median (and p90).

Speed: CPU time (``time.process_time``, all threads of this process) and wall time per image
for each variant, in alternating rounds in one run (the order of the variants reverses every
round), medians over rounds: today's per-image path (one session, all threads) and the batched
views path (4 views in one call: one session with 2 intra-op threads, or two 1-thread sessions
each taking half the batch), fp32 and int8. ``--loop`` also times the whole ``detect_views``
loop (decoding ahead in a thread, JSON written in a thread) view by view vs frame by frame.

The int8 graphs are made in a temporary cache (calibrated on Demo_MultiPerson, Demo_SinglePerson
and the Panoptic images, 64 frames) so the figures do not depend on what the user's cache holds.

    python benchmarks/bench_detect_int8.py [--rounds 5] [--speed-frames 8] [--loop] [--write]

Needs the ``detect`` extra, the weights (``closecap detect export``) and ../shared/data.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from _bench import write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.detect import DetectConfig
from closecap.detect.export import export_onnx
from closecap.detect.geometry import box_iou
from closecap.detect.weights import find_weights
from closecap.detect.yolo_onnx import YoloOnnxDetector
from closecap.io.frames import open_views

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
DEMO = DATA / "pose2sim" / "Demo_MultiPerson" / "videos"
SINGLE = DATA / "pose2sim" / "Demo_SinglePerson" / "videos"
PANOPTIC = DATA / "panoptic" / "demo"
SIZES = ((384, 640), (640, 384))  # (w, h): portrait demo, landscape Panoptic


def match(ref, got, iou_min: float = 0.5) -> tuple[bool, list[float]]:
    """Whether ``ref`` and ``got`` (Person2D lists) pair one to one with box IoU >= iou_min,
    and the keypoint distances (px) of the pairs where the reference confidence > 0.5."""
    if not ref or not got:
        return len(ref) == len(got), []
    iou = np.stack([box_iou(np.asarray(p.box), np.array([q.box for q in got])) for p in ref])
    pairs, used_r, used_g = [], set(), set()
    for flat in np.argsort(-iou, axis=None):
        r, g = np.unravel_index(flat, iou.shape)
        if iou[r, g] < iou_min:
            break
        if r in used_r or g in used_g:
            continue
        used_r.add(r)
        used_g.add(g)
        pairs.append((r, g))
    same = len(pairs) == len(ref) == len(got)
    dists = []
    for r, g in pairs:
        a, b = ref[r].keypoints[:17], got[g].keypoints[:17]
        vis = a[:, 2] > 0.5
        dists += list(np.linalg.norm(a[vis, :2] - b[vis, :2], axis=1))
    return same, dists


def demo_frames() -> list[list[np.ndarray]]:
    """All frames of the demo: per frame, the 4 views' images."""
    cams = sorted(DEMO.glob("*.mp4"))
    with open_views(cams) as reader:
        return [images for _, images in reader]


def panoptic_images() -> list[np.ndarray]:
    return [cv2.imread(str(p)) for p in sorted(PANOPTIC.rglob("*.jpg"))]


def accuracy(fp32, int8, frames, images) -> dict:
    rows = {}
    for label, groups in (("demo", frames), ("panoptic", [[img] for img in images])):
        same, dists, people = [], [], 0
        for views in groups:
            for a, b in zip(fp32.detect_batch(views), int8.detect_batch(views), strict=True):
                ok, d = match(a, b)
                same.append(ok)
                dists += d
                people += len(a)
        rows[label] = (len(same), float(np.mean(same)), dists, people)
    return rows


def speed(variants: dict, frames, rounds: int) -> dict:
    """Median CPU and wall ms per image of each variant over ``rounds`` alternating rounds."""
    out = {k: ([], []) for k in variants}
    names = list(variants)
    n_img = sum(len(v) for v in frames)
    for k in names:  # warm-up: sessions made, first-run allocations done
        variants[k](frames[:1])
    for r in range(rounds):
        for k in names if r % 2 == 0 else names[::-1]:
            c0, w0 = time.process_time(), time.perf_counter()
            variants[k](frames)
            out[k][0].append(1000 * (time.process_time() - c0) / n_img)
            out[k][1].append(1000 * (time.perf_counter() - w0) / n_img)
    return {k: (statistics.median(c), statistics.median(w)) for k, (c, w) in out.items()}


def loop_times(weights, cache, frames_dir_count: int) -> dict:
    from closecap.detect.runner import detect_views

    cams = sorted(DEMO.glob("*.mp4"))
    res = {}
    for label, batch in (("view by view, per image", False), ("frame by frame, batched", True)):
        det = YoloOnnxDetector(weights, DetectConfig(), cache=cache, sessions=1 if not batch else 2)
        with tempfile.TemporaryDirectory() as out:
            c0, w0 = time.process_time(), time.perf_counter()
            detect_views(
                cams, det, out, progress=False, frames=range(frames_dir_count), batch=batch
            )
            n = frames_dir_count * len(cams)
            res[label] = (
                1000 * (time.process_time() - c0) / n,
                1000 * (time.perf_counter() - w0) / n,
            )
    return res


def _load() -> str:
    try:
        return " ".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:
        return "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--speed-frames", type=int, default=8, help="demo frames (x4 views) a round")
    ap.add_argument("--loop", action="store_true", help="also time detect_views (40 frames)")
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/detect_int8.md")
    args = ap.parse_args()
    load0 = _load()
    weights = find_weights()
    frames = demo_frames()
    images = panoptic_images()
    with tempfile.TemporaryDirectory(prefix="closecap-bench-int8-") as cache:
        t0 = time.perf_counter()
        calib = [DEMO, SINGLE, PANOPTIC]
        export_onnx(weights, SIZES, cache=cache, precision="int8", calib=calib)
        quant_s = time.perf_counter() - t0
        cfg = DetectConfig()

        def det(precision, threads, sessions):
            return YoloOnnxDetector(
                weights, cfg, threads=threads, cache=cache, precision=precision, sessions=sessions
            )

        fp32, int8 = det("fp32", 2, 2), det("int8", 2, 2)
        acc = accuracy(fp32, int8, frames, images)
        # batched == per image (same sessions)
        worst = 0.0
        for views in frames[::25]:
            for a, b in zip(fp32.detect_batch(views), [fp32.detect(v) for v in views], strict=True):
                assert len(a) == len(b)
                for p, q in zip(a, b, strict=True):
                    worst = max(worst, float(np.abs(p.keypoints - q.keypoints).max()))
        dets = {
            (p, t, s): det(p, t, s) for p in ("fp32", "int8") for t, s in ((2, 1), (1, 1), (2, 2))
        }

        def per_image(d):
            return lambda fs: [d.detect(img) for views in fs for img in views]

        def batched(d):
            return lambda fs: [d.detect_batch(views) for views in fs]

        variants = {}
        for p in ("fp32", "int8"):
            variants[f"{p}, per image, 1 session x 2 threads"] = per_image(dets[(p, 2, 1)])
            variants[f"{p}, per image, 1 session x 1 thread"] = per_image(dets[(p, 1, 1)])
            variants[f"{p}, 4 views batched, 1 session x 2 threads"] = batched(dets[(p, 2, 1)])
            variants[f"{p}, 4 views batched, 2 sessions x 1 thread"] = batched(dets[(p, 2, 2)])
        step = max(1, len(frames) // args.speed_frames)
        sample = frames[::step][: args.speed_frames]
        times = speed(variants, sample, args.rounds)
        loops = loop_times(weights, cache, 40) if args.loop else {}
    load1 = _load()
    base = times["fp32, per image, 1 session x 2 threads"][0]
    lines = [
        f"## 2D detection: INT8 graph and batched views (YOLO11n-pose), "
        f"{datetime.date.today().isoformat()}",
        "",
        f"{platform.platform()}, {cpu_name()}, {os.cpu_count()} cores; onnxruntime "
        f"{__import__('onnxruntime').__version__}. Load average before / after: {load0} / "
        f"{load1} (other sessions were loading the shared machine: wall times are inflated; "
        "CPU time = process CPU time per image, all threads). `python "
        "benchmarks/bench_detect_int8.py --rounds "
        f"{args.rounds} --speed-frames {args.speed_frames}{' --loop' if args.loop else ''}`. "
        f"int8 graphs made in {quant_s:.0f} s (both sizes, 64 calibration frames).",
        "",
        "**Accuracy, int8 vs fp32** (same people: one-to-one pairing by box IoU >= 0.5 of the "
        "detections above score 0.25 after NMS, nobody left over; keypoints: distance in image "
        "pixels where the fp32 confidence > 0.5; targets: >= 99 % and <= 1.5 px):",
        "",
        "| images | view-frames | people (fp32) | same people | median kp px | p90 kp px |",
        "|---|---|---|---|---|---|",
    ]
    for label, (n, same, dists, people) in acc.items():
        med = f"{np.median(dists):.2f}" if dists else "-"
        p90 = f"{np.percentile(dists, 90):.2f}" if dists else "-"
        lines.append(f"| {label} | {n} | {people} | {100 * same:.1f} % | {med} | {p90} |")
    lines += [
        "",
        f"Batched == per image: largest keypoint difference {worst:.2g} px over "
        f"{len(frames[::25])} frames x 4 views (fp32).",
        "",
        f"**Speed** ({len(sample)} demo frames x 4 views a round, {args.rounds} rounds, "
        "medians; ratio = CPU time against today's fp32 per-image path):",
        "",
        "| variant | CPU ms/image | wall ms/image | CPU ratio |",
        "|---|---|---|---|",
    ]
    for k, (c, w) in times.items():
        lines.append(f"| {k} | {c:.1f} | {w:.1f} | {c / base:.2f} |")
    if loops:
        lines += ["", "**Whole `detect_views` loop**, fp32, 40 demo frames x 4 views:", ""]
        lines += ["| loop | CPU ms/image | wall ms/image |", "|---|---|---|"]
        lines += [f"| {k} | {c:.1f} | {w:.1f} |" for k, (c, w) in loops.items()]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        print("wrote", write_result("detect_int8.md", text))


if __name__ == "__main__":
    main()
