"""Real-video motion and shape measures of ``closecap run`` outputs, side by side.

Usage::

    python benchmarks/bench_real_motion.py OUT_BEFORE OUT_AFTER [...]   # print the table
    python benchmarks/bench_real_motion.py A B --labels base,new --write  # + results file

Each OUT is a ``closecap run`` output folder of the same take (e.g. the bundled
``Demo_MultiPerson``: run it once, copy the folder, then refit the copy with ``--from fit``
under another revision). Per person, from ``people/person_<id>.npz`` (the fitted model
keypoints) and ``tracks/`` (the triangulated skeletons):

- joint speed between consecutive frames (m/s): median, 95th and 99th percentile, max;
- the largest speed of a joint whose triangulated point (detections in 2+ views) did not
  move faster than 8 m/s itself, and how many joint-frames exceed 8 m/s so;
- feet (ankle, toes, heel): planted runs (speed < 0.1 m/s for at least 6 frames); their
  horizontal drift (net horizontal displacement over the run's duration, cm/s): median
  over runs and the duration-weighted mean;
- the standing height of the person's shape (m) and its largest |beta|.
"""

from __future__ import annotations

import argparse
import json
import platform
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from _bench import write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.body import load_body_model
from closecap.body.height import shape_height

FEET = (15, 16, 17, 18, 19, 20, 21, 22)
SPEED_LIMIT = 8.0  # m/s
PLANTED = 0.1  # m/s
MIN_RUN = 6  # frames


def _tracks(out: Path, frames: np.ndarray) -> dict[int, np.ndarray]:
    """Triangulated skeletons per person (T, K, 4), NaN where absent."""
    acc: dict[int, np.ndarray] = {}
    for t, f in enumerate(frames):
        path = out / "tracks" / f"tracks_{int(f):06d}.json"
        if not path.is_file():
            continue
        for p in json.loads(path.read_text())["people"]:
            k = np.asarray(p["keypoints3d"], float)
            a = acc.setdefault(int(p["id"]), np.full((len(frames),) + k.shape, np.nan))
            a[t] = k
    return acc


def _up(kps: np.ndarray) -> np.ndarray:
    v = kps[:, [5, 6]].mean(1) - kps[:, [15, 16]].mean(1)
    m = np.nanmean(v[np.isfinite(v).all(1)], axis=0)
    m /= np.linalg.norm(m)
    k = int(np.argmax(np.abs(m)))
    return np.sign(m[k]) * np.eye(3)[k] if abs(m[k]) > 0.94 else m


def _planted_drift(foot: np.ndarray, fps: float, up: np.ndarray) -> list[tuple[float, float]]:
    """(drift m/s, duration s) of each planted run of one foot point's track (T, 3)."""
    v = np.linalg.norm(np.diff(foot, axis=0), axis=1) * fps  # (T-1,)
    slow = np.isfinite(v) & (v < PLANTED)
    runs, t = [], 0
    P = np.eye(3) - np.outer(up, up)
    while t < len(slow):
        if not slow[t]:
            t += 1
            continue
        s = t
        while t < len(slow) and slow[t]:
            t += 1
        if t - s >= MIN_RUN:  # frames s .. t
            d = np.linalg.norm((foot[t] - foot[s]) @ P)
            runs.append((d / ((t - s) / fps), (t - s) / fps))
    return runs


def measure(out: Path, model) -> dict[int, dict[str, float]]:
    """The measures (module docstring) of every person of output folder ``out``."""
    res = {}
    for path in sorted((out / "people").glob("person_*.npz")):
        d = np.load(path)
        pid = int(path.stem.split("_")[1])
        fps = float(d["fps"])
        kps = np.where(d["present"][:, None, None], d["keypoints3d"], np.nan)
        skel = _tracks(out, d["frames"]).get(pid)
        speed = np.linalg.norm(np.diff(kps, axis=0), axis=2) * fps  # (T-1, K)
        ok = np.isfinite(speed)
        s = speed[ok]
        fast = np.zeros_like(ok)
        if skel is not None:
            sk = np.where(skel[..., 3:] > 0.05, skel[..., :3], np.nan)
            sks = np.linalg.norm(np.diff(sk, axis=0), axis=2) * fps
            explained = np.isfinite(sks) & (sks > SPEED_LIMIT)
            fast = ok & (np.nan_to_num(speed) > SPEED_LIMIT) & ~explained
            unexplained = np.where(ok & ~explained, speed, 0.0)
        else:
            unexplained = np.where(ok, speed, 0.0)
        up = _up(kps)
        runs = [r for k in FEET for r in _planted_drift(kps[:, k], fps, up)]
        drift = np.array([r[0] for r in runs]) if runs else np.zeros(0)
        dur = np.array([r[1] for r in runs]) if runs else np.zeros(0)
        res[pid] = {
            "speed p50 m/s": float(np.percentile(s, 50)),
            "speed p95 m/s": float(np.percentile(s, 95)),
            "speed p99 m/s": float(np.percentile(s, 99)),
            "speed max m/s": float(s.max()),
            "max unexplained m/s": float(unexplained.max()),
            "joint-frames > 8 m/s": float(np.count_nonzero(fast)),
            "planted runs": float(len(runs)),
            "foot drift median cm/s": float(np.median(drift) * 100) if len(drift) else np.nan,
            "foot drift mean cm/s": float(np.sum(drift * dur) / np.sum(dur) * 100)
            if len(drift)
            else np.nan,
            "height m": shape_height(model, d["betas"]),
            "max |beta|": float(np.abs(d["betas"]).max()),
        }
    return res


def table(results: list[dict[int, dict[str, float]]], labels: list[str]) -> str:
    pids = sorted(set().union(*[r.keys() for r in results]))
    keys = list(next(iter(results[0].values())).keys())
    head = "| measure | " + " | ".join(f"person {p} {lab}" for p in pids for lab in labels) + " |"
    lines = [head, "|" + "---|" * (1 + len(pids) * len(labels))]
    for k in keys:
        cells = []
        for p in pids:
            for r in results:
                v = r.get(p, {}).get(k, np.nan)
                cells.append(
                    f"{v:.0f}" if k in ("planted runs", "joint-frames > 8 m/s") else f"{v:.2f}"
                )
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outs", nargs="+", type=Path, help="closecap run output folders")
    ap.add_argument("--labels", help="comma-separated column labels (default: folder names)")
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/real_motion.md")
    args = ap.parse_args()
    labels = args.labels.split(",") if args.labels else [o.name for o in args.outs]
    model = load_body_model("default")
    text = table([measure(o, model) for o in args.outs], labels)
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    text = f"Real motion ({stamp}, {cpu_name()}, {platform.machine()})\n\n{text}\n"
    print(text)
    if args.write:
        print(write_result("real_motion.md", text))


if __name__ == "__main__":
    main()
