"""Where the error of a sparse rig lies (issue #21): a decomposition of the fitted keypoints'
error on the scenes of ``bench_sparse.py`` (same cache, same chain: geometric tracking, then
the default fit).

Per scene and rig, over the matched person-frames (Hungarian per frame, as the benchmark):

* the mean absolute error along the rig's baseline (the horizontal direction from the first
  camera to the second), across it (horizontal) and up, in mm;
* the pelvis (hip midpoint) error and the error of the keypoints relative to it;
* the error split by how the person-frame was fitted (``BodyParams.extra``: seen by one
  view, from scratch, recovered, warm-started with two views) and each kind's share of the
  summed error;
* the constant part of each person's error over the clip (its mean vector) against the rest;
* the over-extension of limbs along the baseline: mean |along-baseline component| of
  elbow -> wrist, knee -> ankle and hip -> knee, fitted minus true, and the share of limbs
  whose sign along the baseline is flipped (true component over 8 cm);
* the fitted sequence height of each person against the true one (salsa scenes).

Usage::

    .venv/bin/python benchmarks/sparse_errors.py --scenes salsa02 salsa05 --rigs ring2
    .venv/bin/python benchmarks/sparse_errors.py --rigs ring2 ring3 --write   # all 9 salsa

``--write`` records the table as ``benchmarks/results/sparse_errors.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
from pathlib import Path

import numpy as np
from _bench import write_result  # benchmarks/_bench.py
from bench_sparse import DATA, RIGS, TRIALS, build_cache, load_views
from scipy.optimize import linear_sum_assignment

LIMBS = {"wrist": ((7, 9), (8, 10)), "knee": ((11, 13), (12, 14)), "ankle": ((13, 15), (14, 16))}
KINDS = ("one view", "scratch", "recovered", "warm")


def baseline_axes(cams) -> np.ndarray:
    """(3, 3) rows: along the horizontal baseline of cams[0] -> cams[1], across, up (+z)."""
    up = np.array([0.0, 0.0, 1.0])
    b = cams[1].center - cams[0].center
    b = b - up * (b @ up)
    b /= np.linalg.norm(b)
    return np.stack([b, np.cross(up, b), up])


def fit_scene(cache: Path, scene: str, rig: str, overrides: dict | None = None):
    """(ground truth (F, P, K, 3), cameras, [(frame, true person, keypoints (K, 3), kind,
    body)], the body model) of one scene on one rig; ``overrides``: FitConfig flat keys."""
    from closecap.eval.toybody import load_model
    from closecap.fit import FitConfig, fit_sequence
    from closecap.track import TrackConfig, track_sequence

    gt, cams, frames = load_views(cache, scene, RIGS[rig])
    model = load_model("default")
    tracks = list(track_sequence(frames, cams, TrackConfig()))
    bodies = list(fit_sequence(tracks, cams, model, FitConfig.for_mode(**(overrides or {}))))
    rows = []
    for f, fb in enumerate(bodies):
        if not fb.people:
            continue
        o = model.forward(
            np.stack([b.poses for b in fb.people]),
            np.stack([b.shapes for b in fb.people]),
            np.stack([b.Rh for b in fb.people]),
            np.stack([b.Th for b in fb.people]),
        )
        cost = np.array(
            [[np.nanmean(np.linalg.norm(k - g, axis=-1)) for k in o.keypoints] for g in gt[f]]
        )
        for a, b in zip(*linear_sum_assignment(np.nan_to_num(cost, nan=1e9)), strict=True):
            body = fb.people[b]
            ex = body.extra or {}
            kind = "one view" if ex.get("views") == 1 else ex.get("init", "warm")
            kind = {"scratch": "scratch", "recovered": "recovered"}.get(kind, kind)
            rows.append((f, int(a), o.keypoints[b], kind if kind in KINDS else "warm", body))
    return gt, cams, rows, model


def decompose(gt, cams, rows, model, true_heights=None) -> dict:
    """The figures of the module docstring for one scene and rig (mm unless stated)."""
    from closecap.body.height import shape_height

    A = baseline_axes(cams)
    E = np.stack([r[2] - gt[r[0], r[1]] for r in rows]) @ A.T  # (N, K, 3) along/across/up
    P = np.stack([r[2] for r in rows]) @ A.T
    G = np.stack([gt[r[0], r[1]] for r in rows]) @ A.T
    err = np.linalg.norm(E, axis=-1).mean(1)  # (N,) per person-frame
    pelvis = 0.5 * (E[:, 11] + E[:, 12])
    out = {
        "mpjpe": 1000 * err.mean(),
        "axes": 1000 * np.abs(E).mean((0, 1)),
        "pelvis": 1000 * np.abs(pelvis).mean(0),
        "relative": 1000 * np.linalg.norm(E - pelvis[:, None], axis=-1).mean(),
    }
    kinds = np.array([r[3] for r in rows])
    out["kinds"] = {
        k: (int((kinds == k).sum()), 1000 * err[kinds == k].mean() if (kinds == k).any() else 0.0)
        for k in KINDS
    }
    out["share"] = {k: float(err[kinds == k].sum() / err.sum()) for k in KINDS}
    who = np.array([r[1] for r in rows])
    const = np.zeros_like(E)
    for a in np.unique(who):
        const[who == a] = E[who == a].mean(0)
    out["constant"] = 1000 * np.linalg.norm(const, axis=-1).mean()
    out["varying"] = 1000 * np.linalg.norm(E - const, axis=-1).mean()
    over, flips = {}, {}
    for name, pairs in LIMBS.items():
        pv = np.concatenate([P[:, c, 0] - P[:, p, 0] for p, c in pairs])
        gv = np.concatenate([G[:, c, 0] - G[:, p, 0] for p, c in pairs])
        over[name] = 1000 * (np.abs(pv) - np.abs(gv)).mean()
        big = np.abs(gv) > 0.08
        flips[name] = float(np.mean(np.sign(pv[big]) != np.sign(gv[big]))) if big.any() else 0.0
    out["over"], out["flips"] = over, flips
    fitted = {}
    for r in rows:
        fitted.setdefault(r[1], shape_height(model, np.asarray(r[4].shapes).reshape(-1)))
    known = true_heights is not None
    out["height"] = {a: (fitted[a], true_heights[a] if known else None) for a in fitted}
    return out


def true_heights(scene: str) -> list[float] | None:
    """The true standing heights (m) of a salsa scene's two dancers, else None."""
    if not scene.startswith("salsa"):
        return None
    from closecap.body.height import shape_height
    from closecap.eval import synth
    from closecap.eval.toybody import load_model

    model = load_model("default")
    sc = synth.salsa_scene(model, [], trial=scene[5:7], frames=30, data_root=DATA)
    return [shape_height(model, p.betas) for p in sc.people]


def lines_of(results: list[tuple[str, str, dict]]) -> list[str]:
    head = [
        "scene",
        "rig",
        "MPJPE",
        "along / across / up",
        "pelvis along / across / up",
        "rel. to pelvis",
        "constant / varying",
        "one view / scratch / recovered / warm: n, mm (share of error)",
        "over-extension along: wrist / knee / ankle (flipped %)",
        "height fitted / true m",
    ]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for scene, rig, d in results:
        kinds = ", ".join(
            f"{n}, {mm:.0f} ({100 * d['share'][k]:.0f}%)"
            for k, (n, mm) in ((k, d["kinds"][k]) for k in KINDS)
        )
        over = " / ".join(
            f"{d['over'][k]:+.0f} ({100 * d['flips'][k]:.0f})" for k in ("wrist", "knee", "ankle")
        )
        hts = ", ".join(
            f"{f:.2f}" + ("" if t is None else f" / {t:.2f}") for f, t in d["height"].values()
        )
        cells = [
            scene.split("_")[0],
            rig,
            f"{d['mpjpe']:.1f}",
            " / ".join(f"{x:.0f}" for x in d["axes"]),
            " / ".join(f"{x:.0f}" for x in d["pelvis"]),
            f"{d['relative']:.0f}",
            f"{d['constant']:.0f} / {d['varying']:.0f}",
            kinds,
            over,
            hts,
        ]
        out.append("| " + " | ".join(cells) + " |")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="*", default=[f"salsa{t}" for t in TRIALS])
    ap.add_argument("--rigs", nargs="*", default=["ring2"])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/closecap_bench_sparse"))
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--set", nargs="*", default=[], help="FitConfig flat keys, e.g. a=1")
    args = ap.parse_args()
    trials = tuple(s[5:] for s in args.scenes if s.startswith("salsa"))
    pairs = tuple(s for s in args.scenes if not s.startswith("salsa"))
    views = sorted({v for r in args.rigs for v in RIGS[r]})
    scenes = build_cache(args.cache, args.frames, trials, pairs, "default", views)
    overrides = {k: json.loads(v) for k, v in (a.split("=", 1) for a in args.set)}
    load0 = os.getloadavg()[0]
    results = []
    for scene in scenes:
        heights = true_heights(scene)
        for rig in args.rigs:
            d = decompose(*fit_scene(args.cache, scene, rig, overrides), heights)
            results.append((scene, rig, d))
            print(scene, rig, f"{d['mpjpe']:.1f} mm", file=sys.stderr)
    text = "\n".join(
        [
            f"## Sparse rigs: where the error lies, {datetime.date.today().isoformat()}",
            "",
            f"`python benchmarks/sparse_errors.py --scenes {' '.join(args.scenes)} --rigs "
            f"{' '.join(args.rigs)}"
            + (f" --set {' '.join(args.set)}" if args.set else "")
            + f"` (load average {load0:.1f}). mm unless stated; along = the "
            "horizontal baseline from the rig's first camera to its second.",
            "",
            *lines_of(results),
            "",
        ]
    )
    print(text)
    if args.write:
        print(f"wrote {write_result('sparse_errors.md', text)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
