"""Benchmark: 2D detection time per 1088x1920 frame on this CPU (default back-end: onnxruntime).

Runs YOLO11n-pose on real frames of Pose2Sim's Demo_MultiPerson (portrait 1088x1920) and
reports the median milliseconds per image for letterbox, inference, decoding + NMS, and
the total, for several input sizes / thread counts side by side, plus how far each
variant's keypoints are from the 640-px portrait reference (agreement in people count,
median keypoint distance in image pixels).

    python benchmarks/bench_detect.py [--frames 20] [--write] [--ultralytics-onnx FILE]
           [--torch]

Needs the ``detect`` extra and the weights (``closecap detect export``).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
from _bench import write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.detect import DetectConfig, create_detector
from closecap.io.frames import open_views

ROOT = Path(__file__).resolve().parents[1]
VIDEOS = ROOT / ".." / "shared" / "data" / "pose2sim" / "Demo_MultiPerson" / "videos"


def _frames(n: int) -> list[np.ndarray]:
    imgs = []
    cams = sorted(VIDEOS.glob("*.mp4"))
    per = max(1, n // len(cams))
    for cam in cams:
        with open_views([cam]) as r:
            for i in np.linspace(0, r.num_frames - 1, per).astype(int):
                imgs.append(r[int(i)][0])
    return imgs[:n]


def _load() -> str:
    try:
        return " ".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:
        return "-"


def _decode_ms(n: int) -> float:
    cam = sorted(VIDEOS.glob("*.mp4"))[0]
    with open_views([cam]) as r:
        t = time.perf_counter()
        for i in range(min(n, r.num_frames)):
            r[i]
        return 1000 * (time.perf_counter() - t) / min(n, r.num_frames)


def _runner_ms(det, n: int) -> float:
    """Wall ms per frame of the full runner (decode + detect + atomic JSON write) on one view."""
    import tempfile

    from closecap.detect.runner import detect_views

    cam = sorted(VIDEOS.glob("*.mp4"))[0]
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        detect_views([cam], det, tmp, progress=False, frames=range(n))
        return 1000 * (time.perf_counter() - t) / n


def _match(ref, got) -> float | None:
    """Median keypoint distance (px) between matched people (nearest box centre)."""
    d = []
    for p in got:
        if not ref:
            return None
        c = p.box.reshape(2, 2).mean(0)
        r = min(ref, key=lambda q: np.linalg.norm(q.box.reshape(2, 2).mean(0) - c))
        ok = (p.keypoints[:17, 2] > 0.5) & (r.keypoints[:17, 2] > 0.5)
        d.extend(np.linalg.norm(p.keypoints[:17][ok, :2] - r.keypoints[:17][ok, :2], axis=1))
    return float(np.median(d)) if d else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--write", action="store_true", help="also write benchmarks/results/detect.md")
    ap.add_argument(
        "--ultralytics-onnx",
        default=None,
        help="also time ultralytics' own ONNX export (imgsz 640,384)",
    )
    ap.add_argument("--torch", action="store_true", help="also time the ultralytics back-end")
    ap.add_argument("--rounds", type=int, default=2, help="passes over the frames")
    args = ap.parse_args()
    load0 = _load()
    imgs = _frames(args.frames)
    cores = os.cpu_count()
    from closecap.detect.export import export_onnx
    from closecap.detect.weights import find_weights

    (square,) = export_onnx(find_weights(), [(640, 640)])
    variants = [
        ("onnx, 640 px (384x640), all threads [default]", dict(), {}),
        ("onnx, 640 px, 1 thread", dict(threads=1), {}),
        ("onnx, square 640x640 input", dict(weights=square), {}),
        ("onnx, 512 px (288x512)", dict(), {"long_side": 512}),
        ("onnx, 800 px (480x800)", dict(), {"long_side": 800}),
    ]
    if args.ultralytics_onnx:
        variants.append(
            ("ultralytics ONNX export, 384x640", dict(weights=args.ultralytics_onnx), {})
        )
    names = [v[0] for v in variants]
    dets = [
        create_detector("onnx", kw.get("weights"), DetectConfig(**cfg), threads=kw.get("threads"))
        for _, kw, cfg in variants
    ]
    for det in dets:  # warm-up: session creation, first-run allocations
        det.detect(imgs[0])
        det.timings.clear()
    # Interleave: every image goes through every variant before the next image, so a change
    # of load on the shared machine hits all variants alike.
    results: list[list] = [[] for _ in dets]
    cpu: list[list[float]] = [[] for _ in dets]

    def timed(k, det, im):
        c0 = time.process_time()
        results[k].append(det.detect(im))
        cpu[k].append(1000 * (time.process_time() - c0))

    for _ in range(args.rounds):
        for k in range(len(dets)):
            results[k] = []
        for im in imgs:
            for k, det in enumerate(dets):
                timed(k, det, im)
    if args.torch:
        # Its own pass, after the others: torch's OpenMP threads keep spinning after each
        # call and would slow whatever runs next.
        names.append("ultralytics on torch (CPU), imgsz 640")
        dets.append(create_detector("torch", device="cpu"))
        results.append([])
        cpu.append([])
        dets[-1].detect(imgs[0])
        dets[-1].timings.clear()
        for _ in range(args.rounds):
            results[-1] = []
            for im in imgs:
                timed(len(dets) - 1, dets[-1], im)
    rows = []
    ref = results[0]
    for name, det, res, c in zip(names, dets, results, cpu, strict=True):
        t = np.array(det.timings) * 1000
        total = t.sum(1)
        same = sum(len(a) == len(b) for a, b in zip(ref, res, strict=True))
        dists = [d for a, b in zip(ref, res, strict=True) if (d := _match(a, b)) is not None]
        rows.append(
            (
                name,
                *(statistics.median(t[:, k]) for k in range(3)),
                statistics.median(total),
                float(np.min(total)),
                statistics.median(c),
                f"{same}/{len(imgs)}",
                f"{np.median(dists):.2f}" if dists else "-",
            )
        )
    runner_ms = _runner_ms(dets[0], 30)
    lines = [
        f"## 2D detection (YOLO11n-pose), {datetime.date.today().isoformat()}",
        "",
        f"{platform.platform()}, {cpu_name()}, {cores} cores; {len(imgs)} real 1088x1920 frames "
        f"(Pose2Sim Demo_MultiPerson, 4 views) x {args.rounds} rounds, variants interleaved per "
        "image; median ms per image (best = fastest image). Video decode alone: "
        f"{_decode_ms(30):.1f} ms/frame; the whole `closecap detect` loop (decode ahead, detect, "
        f"write JSON in a thread) {runner_ms:.1f} ms/frame. Load average before / after: {load0} / "
        f"{_load()}, this process at nice {os.nice(0)} (other processes share the cores: wall "
        "times grow with the load, CPU time much less). CPU ms = process CPU time per image "
        "summed over threads. Agreement vs the "
        "default: same people count, median keypoint distance (px, confidence > 0.5).",
        "",
        "| variant | letterbox ms | inference ms | decode+NMS ms | total ms (wall) | best ms "
        "| CPU ms | same count | median kp dist px |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, pre, inf, post, total, best, cpu_ms, same, dist in rows:
        lines.append(
            f"| {label} | {pre:.1f} | {inf:.1f} | {post:.1f} | {total:.1f} | {best:.1f} "
            f"| {cpu_ms:.1f} | {same} | {dist} |"
        )
    table = "\n".join(lines) + "\n"
    print(table)
    if args.write:
        out = write_result("detect.md", table)
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
