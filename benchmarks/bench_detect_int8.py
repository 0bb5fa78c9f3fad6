"""Benchmark: the INT8 YOLO11n-pose graph against the float one, and the batched views path.

Accuracy (int8 vs fp32, both through closecap's decoding at the default thresholds):
on every view-frame of the demo (Pose2Sim Demo_MultiPerson, 4 views x 100 frames of
1088x1920) and every CMU Panoptic demo image (1920x1080):

- *same people found*: the float graph's people (score > 0.25 after NMS) and the int8
  graph's can be paired one to one with box IoU >= 0.5 (greedy, highest IoU first),
  nobody left over on either side; the figure is the share of view-frames where that holds.
- *keypoint difference*: over the paired people, the distance in image pixels between the
  two graphs' keypoints where the float graph's confidence > 0.5; median (and p90).

Recipes (``RECIPES``: what stays float, int8 or uint8 weights, range method): each one's
accuracy, and its CPU time per image on the default path (4 views batched, 2 sessions x 1
thread) against fp32's, in alternating rounds. The activation ranges are calibrated once per
range method at the two default sizes (Demo_MultiPerson, Demo_SinglePerson and the Panoptic
images, 64 frames), merged, and every recipe's graphs are made from them
(:mod:`closecap.detect.quantize`), in a temporary folder, so the figures do not depend on
what the user's cache holds.

Speed: CPU time (``time.process_time``, all threads of this process) and wall time per image
for each variant, in alternating rounds in one run (the order of the variants reverses every
round), medians over rounds: the per-image path (one session, all threads) and the batched
views path (4 views in one call: one session with 2 intra-op threads, or two 1-thread sessions
each taking half the batch), fp32 and the default int8 recipe; ``--session-options`` also
onnxruntime's session options (graph optimisation level, spinning threads). ``--loop`` also
times the whole ``detect_views`` loop (decoding ahead in a thread, JSON written in a thread)
view by view vs frame by frame.

    python benchmarks/bench_detect_int8.py [--rounds 5] [--speed-frames 8] [--recipes NAME...]
        [--session-options] [--loop] [--write]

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
from closecap.detect.export import DEFAULT_INPUT_SIZES, export_onnx
from closecap.detect.geometry import box_iou
from closecap.detect.quantize import (
    DEFAULT_RECIPE,
    Int8Recipe,
    calibrate_ranges,
    calibration_images,
    merge_ranges,
    quantize_pose_onnx,
)
from closecap.detect.weights import find_weights
from closecap.detect.yolo_onnx import YoloOnnxDetector
from closecap.io.frames import open_views

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
DEMO = DATA / "pose2sim" / "Demo_MultiPerson" / "videos"
SINGLE = DATA / "pose2sim" / "Demo_SinglePerson" / "videos"
PANOPTIC = DATA / "panoptic" / "demo"
SIZES = DEFAULT_INPUT_SIZES  # (w, h): portrait demo, landscape Panoptic

# The recipes compared (Int8Recipe fields; docs/detection.md has the figures).
RECIPES = {
    "v1: head branches float (before)": Int8Recipe(stem=0, attention=False),
    "v1 + uint8 weights": Int8Recipe(stem=0, attention=False, weights="uint8"),
    "+ stem float": Int8Recipe(attention=False),
    "+ stem + attention float": Int8Recipe(),
    "+ stem + attention, uint8 weights": Int8Recipe(weights="uint8"),
    "+ stem + attention, percentile ranges": Int8Recipe(method="percentile"),
    "default: + stem + attention, head 6 deep": DEFAULT_RECIPE,
}
DEFAULT = "default: + stem + attention, head 6 deep"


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


def _groups(frames, images):
    return (("demo", frames, SIZES[0]), ("panoptic", [[img] for img in images], SIZES[1]))


def detect_all(dets: dict, frames, images) -> dict:
    """Per image set, per group of views, the people ``dets`` (a detector per input size
    (w, h)) find."""
    return {
        label: [dets[size].detect_batch(views) for views in groups]
        for label, groups, size in _groups(frames, images)
    }


def accuracy(ref: dict, int8: dict, frames, images) -> dict:
    """Per image set: view-frames, share with the same people, keypoint distances, people.
    ref: :func:`detect_all` of fp32; int8: detectors per input size (w, h)."""
    rows = {}
    got = detect_all(int8, frames, images)
    for label in ref:
        same, dists, people = [], [], 0
        for a_all, b_all in zip(ref[label], got[label], strict=True):
            for a, b in zip(a_all, b_all, strict=True):
                ok, d = match(a, b)
                same.append(ok)
                dists += d
                people += len(a)
        rows[label] = (len(same), float(np.mean(same)), dists, people)
    return rows


def make_graphs(weights, folder: Path, recipes: dict) -> tuple[dict, dict, float]:
    """The float graphs and each recipe's int8 graphs (paths per size) in ``folder``, and
    the CPU seconds of calibrating the ranges (once per range method, both sizes)."""
    floats = dict(zip(SIZES, export_onnx(weights, SIZES, cache=folder), strict=True))
    calib = [DEMO, SINGLE, PANOPTIC]
    ranges, t0 = {}, time.process_time()
    for method in sorted({r.method for r in recipes.values()}):
        found = [
            calibrate_ranges(floats[size].read_bytes(), calibration_images(calib, size), method)
            for size in SIZES
        ]
        ranges[method] = merge_ranges(*found)
    calib_s = time.process_time() - t0
    graphs = {}
    for i, (name, recipe) in enumerate(recipes.items()):
        graphs[name] = {}
        for w, h in SIZES:
            path = folder / f"recipe{i}_{w}x{h}.onnx"
            model = floats[(w, h)].read_bytes()
            path.write_bytes(quantize_pose_onnx(model, ranges[recipe.method], recipe))
            graphs[name][(w, h)] = path
    return floats, graphs, calib_s


EXTENDED, BASIC = "ORT_ENABLE_EXTENDED", "ORT_ENABLE_BASIC"


class _Options(YoloOnnxDetector):
    """The detector with other onnxruntime session options (graph optimisation level,
    spinning threads)."""

    def __init__(self, *args, level: str = "ORT_ENABLE_ALL", spin: bool = False, **kw):
        self._level, self._spin = level, spin
        super().__init__(*args, **kw)

    def _options(self, threads: int):
        so = super()._options(threads)
        so.graph_optimization_level = getattr(self._ort.GraphOptimizationLevel, self._level)
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if self._spin else "0")
        return so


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


def per_image(d):
    return lambda fs: [d.detect(img) for views in fs for img in views]


def batched(d):
    return lambda fs: [d.detect_batch(views) for views in fs]


def _load() -> str:
    try:
        return " ".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:
        return "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--speed-frames", type=int, default=8, help="demo frames (x4 views) a round")
    ap.add_argument("--recipes", nargs="+", default=None, help="names of RECIPES to compare")
    ap.add_argument("--session-options", action="store_true", help="also session options")
    ap.add_argument("--loop", action="store_true", help="also time detect_views (40 frames)")
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/detect_int8.md")
    args = ap.parse_args()
    load0 = _load()
    weights = find_weights()
    frames = demo_frames()
    images = panoptic_images()
    recipes = {k: RECIPES[k] for k in (args.recipes or RECIPES)}
    recipes.setdefault(DEFAULT, DEFAULT_RECIPE)
    cfg = DetectConfig()
    step = max(1, len(frames) // args.speed_frames)
    sample = frames[::step][: args.speed_frames]
    with tempfile.TemporaryDirectory(prefix="closecap-bench-int8-") as cache:
        floats, graphs, calib_s = make_graphs(weights, Path(cache), recipes)

        def fixed(path, threads=2, sessions=2, cls=YoloOnnxDetector, **kw):
            prec = "fp32" if path in floats.values() else "int8"
            return cls(path, cfg, threads=threads, precision=prec, sessions=sessions, **kw)

        fp32 = {size: fixed(path) for size, path in floats.items()}
        ref = detect_all(fp32, frames, images)
        acc, dets = {}, {}
        for name in recipes:
            dets[name] = {size: fixed(path) for size, path in graphs[name].items()}
            acc[name] = accuracy(ref, dets[name], frames, images)
            print(
                name,
                {
                    k: (f"{100 * v[1]:.1f} %", f"{np.median(v[2]):.2f}")
                    for k, v in acc[name].items()
                },
                flush=True,
            )
        # batched == per image (same sessions)
        worst = 0.0
        for views in frames[::25]:
            d = fp32[SIZES[0]]
            for a, b in zip(d.detect_batch(views), [d.detect(v) for v in views], strict=True):
                assert len(a) == len(b)
                for p, q in zip(a, b, strict=True):
                    worst = max(worst, float(np.abs(p.keypoints - q.keypoints).max()))
        portrait = {"fp32": fp32[SIZES[0]]} | {k: v[SIZES[0]] for k, v in dets.items()}
        recipe_times = speed({k: batched(d) for k, d in portrait.items()}, sample, args.rounds)
        best = graphs[DEFAULT][SIZES[0]]
        paths = {}
        for prec, path in (("fp32", floats[SIZES[0]]), ("int8", best)):
            for t, ns in ((2, 1), (1, 1), (2, 2)):
                paths[(prec, t, ns)] = fixed(path, t, ns)
        variants = {}
        for prec in ("fp32", "int8"):
            variants[f"{prec}, per image, 1 session x 2 threads"] = per_image(paths[(prec, 2, 1)])
            variants[f"{prec}, per image, 1 session x 1 thread"] = per_image(paths[(prec, 1, 1)])
            variants[f"{prec}, 4 views batched, 1 session x 2 threads"] = batched(
                paths[(prec, 2, 1)]
            )
            variants[f"{prec}, 4 views batched, 2 sessions x 1 thread"] = batched(
                paths[(prec, 2, 2)]
            )
        times = speed(variants, sample, args.rounds)
        opt_times = {}
        if args.session_options:
            opts = {}
            for prec, path in (("fp32", floats[SIZES[0]]), ("int8", best)):
                for label, kw in (
                    ("2 sessions x 1 thread, all optimisations, no spinning", {}),
                    ("2 sessions x 1 thread, spinning threads", {"spin": True}),
                    ("1 session x 2 threads, spinning threads", {"spin": True, "sessions": 1}),
                    (
                        "2 sessions x 1 thread, extended optimisations",
                        {"level": "ORT_ENABLE_EXTENDED"},
                    ),
                    ("2 sessions x 1 thread, basic optimisations", {"level": "ORT_ENABLE_BASIC"}),
                ):
                    ns = kw.pop("sessions", 2)
                    opts[f"{prec}, {label}"] = batched(fixed(path, 2, ns, cls=_Options, **kw))
            opt_times = speed(opts, sample, args.rounds)
        loops = loop_times(weights, cache, 40) if args.loop else {}
    load1 = _load()
    lines = report(args, load0, load1, calib_s, recipes, acc, recipe_times, worst, times)
    if opt_times:
        base = opt_times[next(iter(opt_times))][0]
        lines += [
            "",
            "**onnxruntime session options**, 4 views batched (ratio = CPU time against the "
            "first row):",
            "",
            "| session options | CPU ms/image | wall ms/image | CPU ratio |",
            "|---|---|---|---|",
        ]
        lines += [
            f"| {k} | {c:.1f} | {w:.1f} | {c / base:.2f} |" for k, (c, w) in opt_times.items()
        ]
    if loops:
        lines += ["", "**Whole `detect_views` loop**, fp32, 40 demo frames x 4 views:", ""]
        lines += ["| loop | CPU ms/image | wall ms/image |", "|---|---|---|"]
        lines += [f"| {k} | {c:.1f} | {w:.1f} |" for k, (c, w) in loops.items()]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        print("wrote", write_result("detect_int8.md", text))


def report(args, load0, load1, calib_s, recipes, acc, recipe_times, worst, times) -> list[str]:
    base = recipe_times["fp32"][0]
    lines = [
        f"## 2D detection: INT8 graph and batched views (YOLO11n-pose), "
        f"{datetime.date.today().isoformat()}",
        "",
        f"{platform.platform()}, {cpu_name()}, {os.cpu_count()} cores; onnxruntime "
        f"{__import__('onnxruntime').__version__}. Load average before / after: {load0} / "
        f"{load1} (other sessions were loading the shared machine: wall times are inflated; "
        "CPU time = process CPU time per image, all threads). `python "
        f"benchmarks/bench_detect_int8.py --rounds {args.rounds} --speed-frames "
        f"{args.speed_frames}{' --session-options' if args.session_options else ''}"
        f"{' --loop' if args.loop else ''}`. Activation ranges calibrated in {calib_s:.0f} s "
        "CPU (both sizes, 64 calibration frames, per range method); each recipe's graphs "
        "made from them.",
        "",
        "**Accuracy, int8 vs fp32** (same people: one-to-one pairing by box IoU >= 0.5 of the "
        "detections above score 0.25 after NMS, nobody left over; keypoints: distance in image "
        "pixels where the fp32 confidence > 0.5; targets: >= 99 % and <= 1.5 px), and CPU time "
        "per image, 4 demo views batched on 2 sessions x 1 thread, against fp32 (alternating "
        "rounds):",
        "",
        "| recipe | demo same people | demo median kp px | demo p90 | Panoptic same people | "
        "Panoptic median kp px | Panoptic p90 | CPU ms/image | CPU ratio |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| fp32 | - | - | - | - | - | - | {base:.1f} | 1.00 |",
    ]
    for name, rows in acc.items():
        cells = []
        for label in ("demo", "panoptic"):
            n, same, dists, people = rows[label]
            med = f"{np.median(dists):.2f}" if dists else "-"
            p90 = f"{np.percentile(dists, 90):.2f}" if dists else "-"
            cells += [f"{100 * same:.1f} %", med, p90]
        c = recipe_times[name][0]
        tag = recipes[name].tag
        lines.append(f"| {name} (`{tag}`) | {' | '.join(cells)} | {c:.1f} | {c / base:.2f} |")
    n_demo, _, _, p_demo = acc[DEFAULT]["demo"]
    n_pan, _, _, p_pan = acc[DEFAULT]["panoptic"]
    lines += [
        "",
        f"Demo: {n_demo} view-frames, {p_demo} people (fp32); Panoptic: {n_pan} images, "
        f"{p_pan} people. Batched == per image: largest keypoint difference {worst:.2g} px "
        "over 4 frames x 4 views (fp32).",
        "",
        f"**Speed** ({args.speed_frames} demo frames x 4 views a round, {args.rounds} rounds, "
        "medians; int8 = the default recipe; ratio = CPU time against fp32 per image, 1 "
        "session x 2 threads):",
        "",
        "| variant | CPU ms/image | wall ms/image | CPU ratio |",
        "|---|---|---|---|",
    ]
    ref = times["fp32, per image, 1 session x 2 threads"][0]
    lines += [f"| {k} | {c:.1f} | {w:.1f} | {c / ref:.2f} |" for k, (c, w) in times.items()]
    return lines


if __name__ == "__main__":
    main()
