"""A whole run with the self-made calibration against the same run with Calib.qca.txt (#14).

    python benchmarks/bench_selfcal_run.py [--keypoints DIR] [--write]

On Pose2Sim's Demo_MultiPerson (4 views, 100 frames, 2 people): the demo's YOLO keypoints
(detected once, or ``--keypoints``), ``closecap calib extrinsics`` from them with only the
intrinsics taken from ``Calib.qca.txt``, then ``closecap run --keypoints`` with each
calibration. The self-made world is brought onto Calib.qca.txt's by the similarity of the
camera centres; then per person (matched by mean distance) the mean distance of the fitted
3D keypoints (COCO23, mm) and, per calibration, the leave-one-view-out median error (px:
each view's detections against the sequence fitted without it,
:func:`closecap.eval.quality.leave_one_view_out`). The same distances for a run with the
floor: ``closecap calib refine`` of Calib.qca.txt on the same keypoints.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import write_result  # noqa: E402
from _machine import cpu_name  # noqa: E402
from bench_selfcal import similarity  # noqa: E402

from closecap.body import load_body_model  # noqa: E402
from closecap.calib import read_calibration  # noqa: E402
from closecap.eval.quality import leave_one_view_out  # noqa: E402
from closecap.track.records import read_tracks_dir  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / ".." / "shared" / "data" / "pose2sim" / "Demo_MultiPerson"
QCA = DEMO / "calibration" / "Calib.qca.txt"


def cli(*args: str) -> float:
    """Run ``closecap ARGS`` (this checkout); returns its wall seconds."""
    t0 = time.perf_counter()
    env = {"PYTHONPATH": str(ROOT / "src")}
    cmd = [sys.executable, "-m", "closecap", *args]
    subprocess.run(cmd, check=True, env={**os.environ, **env}, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def people(out: Path) -> dict[int, np.ndarray]:
    res = {}
    for f in sorted((out / "people").glob("person_*.npz")):
        with np.load(f) as d:
            res[int(f.stem.split("_")[1])] = d["keypoints3d"]
    return res


def compare(ref: dict[int, np.ndarray], ref_cams, calib: Path, run: Path) -> dict:
    """The people of ``run`` (made with ``calib``) against ``ref`` (the Calib.qca.txt run):
    similarity of the camera centres (s, centre_cm), people paired by mean distance, one
    similarity fitted to the paired keypoints (s2), and table rows per person and 'all'."""
    cams = {c.name: c for c in read_calibration(calib)}
    A = np.array([cams[c.name].center for c in ref_cams])
    B = np.array([c.center for c in ref_cams])
    s, R, t = similarity(A, B)
    centre_cm = 100 * np.linalg.norm(s * A @ R.T + t - B, axis=1)
    raw = people(run)
    own = {k: s * v @ R.T + t for k, v in raw.items()}
    ids_r, ids_s = sorted(ref), sorted(own)
    cost = np.array(
        [[np.nanmean(np.linalg.norm(ref[a] - own[b], axis=-1)) for b in ids_s] for a in ids_r]
    )
    rows, cols = linear_sum_assignment(np.nan_to_num(cost, nan=1e9))
    # the other reading of "after the similarity alignment": one similarity fitted to the
    # matched people's keypoints themselves
    pairs = [(ids_r[r], ids_s[c]) for r, c in zip(rows, cols, strict=True)]
    both = {(a, b): np.isfinite(ref[a]).all(-1) & np.isfinite(raw[b]).all(-1) for a, b in pairs}
    s2, R2, t2 = similarity(
        np.concatenate([raw[b][both[a, b]] for a, b in pairs]),
        np.concatenate([ref[a][both[a, b]] for a, b in pairs]),
    )
    kp_aligned = {b: s2 * raw[b] @ R2.T + t2 for _, b in pairs}

    def d(a: int, pts: np.ndarray, k: int = 23) -> np.ndarray:
        return 1000 * np.linalg.norm(pts[:, :k] - ref[a][:, :k], axis=-1)

    out = []
    for a, b in pairs:
        frames = int(np.isfinite(ref[a]).all((1, 2)).sum())
        vals = [d(a, own[b]), d(a, own[b], 17), d(a, kp_aligned[b]), d(a, kp_aligned[b], 17)]
        out.append([f"{a} / {b}", str(frames)] + [f"{np.nanmean(v):.1f}" for v in vals])
    every = [
        np.concatenate([d(a, x[b], k).ravel() for a, b in pairs])
        for x in (own, kp_aligned)
        for k in (23, 17)
    ]
    out.append(["all", "-"] + [f"{np.nanmean(v):.1f}" for v in every])
    # per keypoint group, aligned by the keypoints
    per_kp = np.concatenate([d(a, kp_aligned[b]) for a, b in pairs])  # (frames, 23)
    groups = {name: float(np.nanmean(per_kp[:, idx])) for name, idx in GROUPS.items()}
    # the feet above each run's own floor (z = 0), median over people and frames, mm
    feet = {
        name: float(1000 * np.nanmedian(np.concatenate([raw[b][:, idx, 2] for _, b in pairs])))
        for name, idx in FEET.items()
    }
    return {"s": s, "centre_cm": centre_cm, "s2": s2, "rows": out, "groups": groups, "feet": feet}


GROUPS = {
    "head (0-4)": [0, 1, 2, 3, 4],
    "shoulders, elbows, wrists": [5, 6, 7, 8, 9, 10],
    "hips, knees": [11, 12, 13, 14],
    "ankles": [15, 16],
    "big and small toes": [17, 18, 20, 21],
    "heels": [19, 22],
}
FEET = {"ankles": [15, 16], "toes": [17, 18, 20, 21], "heels": [19, 22]}


def own_feet(run: Path) -> dict[str, float]:
    """The feet above a run's own z = 0 (median over people and frames, mm)."""
    pts = list(people(run).values())
    return {
        name: float(1000 * np.nanmedian(np.concatenate([p[:, idx, 2] for p in pts])))
        for name, idx in FEET.items()
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keypoints", type=Path, help="the demo's detections (default: detect)")
    ap.add_argument("--work", type=Path, help="working folder (default: a temporary one)")
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/selfcal_run.md")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="closecap-selfcal-run-"))
    kp = args.keypoints
    if kp is None:
        kp = work / "keypoints2d"
        if not (kp / "detect_info.json").exists():
            cli("detect", "--videos", str(DEMO / "videos"), "--out", str(kp))
    self_calib = work / "Calib_self.toml"
    t_cal = cli(
        "calib", "extrinsics", "--keypoints", str(kp), "--intrinsics", str(QCA),
        "--out", str(self_calib), "--frames", "0:100",
    )  # fmt: skip
    # the floor: the same keypoints' adjustment started at Calib.qca.txt itself, which any
    # self-calibration from these keypoints can at best reach
    refined = work / "Calib_refined.toml"
    cli("calib", "refine", "--calib", str(QCA), "--keypoints", str(kp), "--out", str(refined),
        "--frames", "0:100")  # fmt: skip
    runs = {}
    calibs = (("qca", QCA), ("self", self_calib), ("refined", refined))
    for name, calib in calibs:
        out = work / f"run-{name}"
        cli("run", "--keypoints", str(kp), "--calib", str(calib), "--out", str(out),
            "--overlays", "none", "--no-progress")  # fmt: skip
        runs[name] = out
    ref_cams = read_calibration(QCA)
    ref = people(runs["qca"])
    cmp = {name: compare(ref, ref_cams, calib, runs[name]) for name, calib in calibs[1:]}
    model = load_body_model("default")
    lovo = {}
    for name, calib in calibs[:2]:
        cams = read_calibration(calib)
        tracks = list(read_tracks_dir(runs[name] / "tracks"))
        lovo[name] = leave_one_view_out(tracks, cams, model)
    c = cmp["self"]
    lines = [
        "<!-- benchmarks/results/selfcal_run.md -->",
        "## A whole run with the self-made calibration (bench_selfcal_run.py)",
        "",
        f"{date.today()}, {cpu_name()}. `python benchmarks/bench_selfcal_run.py --write`: "
        "Demo_MultiPerson's 100 frames from the same YOLO keypoints; `calib extrinsics` "
        f"({t_cal:.0f} s wall with start-up) with the intrinsics of Calib.qca.txt; the "
        "self-made world aligned to Calib.qca.txt's by the similarity of the camera centres "
        f"(scale {c['s']:.3f}; centres after it {c['centre_cm'].mean():.1f} cm mean, "
        f"{c['centre_cm'].max():.1f} cm max). The floor: `calib refine` of Calib.qca.txt on "
        "the same keypoints (the optimum these keypoints give, reached from the reference "
        f"itself; its centres {cmp['refined']['centre_cm'].mean():.1f} cm mean, "
        f"{cmp['refined']['centre_cm'].max():.1f} cm max from Calib.qca.txt's).",
        "",
        "Mean distance of the fitted 3D keypoints (mm) to those of the run with Calib.qca.txt, "
        "all 23 COCO23 points and the 17 the detector observes; aligned by the camera centres, "
        f"or by one similarity (scale {c['s2']:.3f} for the self-made one) fitted to the "
        "people's keypoints; 'all' = the mean over every person, frame and keypoint.",
        "",
        "| calibration | person (qca id / its id) | frames | by centres, 23 | 17 | "
        "by keypoints, 23 | 17 |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, label in (("self", "self-made"), ("refined", "floor: refined Calib.qca.txt")):
        for row in cmp[name]["rows"]:
            lines.append(f"| {label} | " + " | ".join(row) + " |")
    qca_feet = own_feet(runs["qca"])
    lines += [
        "",
        "Per keypoint group (aligned by the keypoints, mm; COCO23 points 17-22 are not "
        "detected: the fit's pose prior places them):",
        "",
        "| keypoints | self-made | floor: refined Calib.qca.txt |",
        "|---|---|---|",
    ]
    for g in GROUPS:
        own, floor = cmp["self"]["groups"][g], cmp["refined"]["groups"][g]
        lines.append(f"| {g} | {own:.1f} | {floor:.1f} |")
    lines += [
        "",
        "The feet above each run's own floor (z = 0 of its calibration; median, mm):",
        "",
        "| run | ankles | toes | heels |",
        "|---|---|---|---|",
        f"| Calib.qca.txt | {qca_feet['ankles']:.0f} | {qca_feet['toes']:.0f} | "
        f"{qca_feet['heels']:.0f} |",
    ]
    for name, label in (("self", "self-made"), ("refined", "refined Calib.qca.txt")):
        f = cmp[name]["feet"]
        lines.append(f"| {label} | {f['ankles']:.0f} | {f['toes']:.0f} | {f['heels']:.0f} |")
    lines += [
        "",
        "| view | leave-one-view-out px, Calib.qca.txt | self-made |",
        "|---|---|---|",
    ]
    for v in lovo["qca"]:
        lines.append(f"| {v} | {lovo['qca'][v]:.1f} | {lovo['self'].get(v, float('nan')):.1f} |")
    med = {k: float(np.median(list(d.values()))) for k, d in lovo.items()}
    lines.append(f"| median over views | {med['qca']:.1f} | {med['self']:.1f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        write_result("selfcal_run.md", text)


if __name__ == "__main__":
    main()
