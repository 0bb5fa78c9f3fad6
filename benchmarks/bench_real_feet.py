"""The fitted feet of ``closecap run`` outputs of one take, side by side (#15).

Usage::

    python benchmarks/bench_real_feet.py OUT_A OUT_B [OUT_C OUT_D] [--labels a,b,...] [--write]

Each OUT is a run folder (its ``smpl/*.json``). Per person and foot, from the fitted model's
COCO23 keypoints (ankle, big toe, small toe, heel), with world up +z (the demo's Qualisys
frame):

- sole tilt: the angle (degrees) between the floor and the heel-to-toes line (toes: the mean
  of the big and small toe), median over the frames whose ankle is within 5 cm of that foot's
  5th-percentile ankle height (standing on the floor);
- toe turn: the mean change (degrees per frame) of the foot's horizontal direction;
- off the leg plane: the median angle (degrees) between the foot's direction and the plane of
  hip, knee and ankle, over frames whose knee bends more than 15 degrees.

Given two pairs (A, B) and (C, D) of the same take fitted on two calibrations (e.g. the
given and the refined rig) by two revisions, it also gives how far the toes and heels of A
and B (and of C and D) lie apart: the sensitivity of the foot to small changes elsewhere,
against that of the ankles themselves.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from _bench import write_result  # benchmarks/_bench.py

from closecap.body import load_body_model

UP = np.array([0.0, 0.0, 1.0])
# per foot: hip, knee, ankle, big toe, small toe, heel (COCO23)
FEET = {"L": (11, 13, 15, 17, 18, 19), "R": (12, 14, 16, 20, 21, 22)}


def keypoints(out: Path, model) -> dict[int, np.ndarray]:
    """{person id: (T, 23, 3)} fitted keypoints, NaN where the person is absent."""
    files = sorted((out / "smpl").glob("*.json"))
    res: dict[int, np.ndarray] = {}
    for t, path in enumerate(files):
        for b in json.loads(path.read_text()):
            g = {k: np.asarray(b[k], float).reshape(1, -1) for k in ("poses", "shapes", "Rh", "Th")}
            X = model.keypoints(g["poses"], g["shapes"], g["Rh"], g["Th"])[0]
            res.setdefault(int(b["id"]), np.full((len(files), 23, 3), np.nan))[t] = X
    return res


def _deg(x):
    return np.degrees(x)


def foot_stats(X: np.ndarray) -> dict[str, dict[str, float]]:
    """The module docstring's measures of one person's keypoints (T, 23, 3), per foot."""
    out = {}
    for side, (hip, knee, ankle, big, small, heel) in FEET.items():
        f = 0.5 * (X[:, big] + X[:, small]) - X[:, heel]
        fn = f / np.linalg.norm(f, axis=1, keepdims=True)
        tilt = _deg(np.arcsin(np.clip(fn @ UP, -1, 1)))
        h = X[:, ankle] @ UP
        low = h <= np.nanpercentile(h, 5) + 0.05
        yaw = _deg(np.arctan2(fn[:, 1], fn[:, 0]))
        turn = np.abs((np.diff(yaw) + 180) % 360 - 180)
        thigh, shin = X[:, knee] - X[:, hip], X[:, ankle] - X[:, knee]
        n = np.cross(thigh, shin)
        nn = np.linalg.norm(n, axis=1)
        bend = _deg(
            np.arcsin(
                np.clip(nn / (np.linalg.norm(thigh, axis=1) * np.linalg.norm(shin, axis=1)), 0, 1)
            )
        )
        plane = _deg(np.arcsin(np.abs(np.einsum("ij,ij->i", n / nn[:, None], fn))))
        bent = bend > 15
        out[side] = {
            "sole tilt deg (feet on the floor, median |.|)": float(np.nanmedian(np.abs(tilt[low]))),
            "toe turn deg per frame (mean)": float(np.nanmean(turn)),
            "off the leg plane deg (bent knee, median)": (
                float(np.nanmedian(plane[bent])) if bent.any() else float("nan")
            ),
        }
    return out


def apart(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> dict[int, dict[str, float]]:
    """Per person: max and 95th percentile (mm) of the toes'/heels' and the ankles' distance."""
    res = {}
    for pid in sorted(set(a) & set(b)):
        d = np.linalg.norm(a[pid] - b[pid], axis=2) * 1000
        res[pid] = {
            "toes+heels max": float(np.nanmax(d[:, 17:])),
            "toes+heels p95": float(np.nanpercentile(d[:, 17:], 95)),
            "ankles max": float(np.nanmax(d[:, 15:17])),
            "ankles p95": float(np.nanpercentile(d[:, 15:17], 95)),
        }
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outs", nargs="+", type=Path)
    ap.add_argument("--labels", default=None, help="comma-separated column labels")
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/real_feet.md")
    args = ap.parse_args()
    labels = args.labels.split(",") if args.labels else [o.name for o in args.outs]
    if len(labels) != len(args.outs):
        sys.exit("one label per output folder")
    model = load_body_model("default")
    kps = [keypoints(o, model) for o in args.outs]
    stats = [{pid: foot_stats(X) for pid, X in k.items()} for k in kps]
    lines = ["| measure | " + " | ".join(labels) + " |", "|---" * (len(labels) + 1) + "|"]
    for pid in sorted(stats[0]):
        for side in FEET:
            for key in stats[0][pid][side]:
                vals = [s[pid][side][key] if pid in s else float("nan") for s in stats]
                cells = " | ".join(f"{v:.1f}" for v in vals)
                lines.append(f"| person {pid} {side} foot: {key} | {cells} |")
    if len(kps) in (2, 4):
        lines += ["", "| pair | person | " + " | ".join(apart(kps[0], kps[1])[0]) + " (mm) |"]
        lines.append("|---|---" + "|---" * 4 + "|")
        for i in range(0, len(kps), 2):
            for pid, d in apart(kps[i], kps[i + 1]).items():
                cells = " | ".join(f"{v:.0f}" for v in d.values())
                lines.append(f"| {labels[i]} / {labels[i + 1]} | {pid} | {cells} |")
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_result("real_feet.md", text + "\n")


if __name__ == "__main__":
    main()
