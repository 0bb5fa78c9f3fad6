"""Score a ``closecap run`` output folder against ground truth (``closecap eval``).

Predictions come from ``OUT/keypoints3d/%06d.json`` (BODY_25 rows in metres, converted to
COCO23; a joint of confidence 0 is missing) or, when that folder is absent, from
``OUT/people/person_<id>.npz``. Ground truth comes from :mod:`closecap.eval.groundtruth`.
Only frames present in both are scored (after ``frame_offset`` is added to the ground
truth's frame numbers).

Matching and metrics (errors in mm, from :mod:`closecap.eval.metrics`):

* **Person matching**: one Hungarian assignment between true and predicted ids over the
  whole sequence, on the mean over co-present frames of the mean 3D joint distance.
  Every per-person metric uses this match. A true person-frame whose match has no
  prediction in that frame is *missed* and left out of MPJPE / PA-MPJPE / PCK / PVE.
* **MPJPE, PA-MPJPE** (per-frame Procrustes with scale), **PCK** at each threshold (share
  of joints with error <= t) over the joints both sides have.
* **PCP**, Shelf/Campus protocol (:func:`closecap.eval.metrics.pcp_shelf`): on the 14
  Shelf joints (COCO joints through :func:`~closecap.eval.metrics.coco_to_shelf14`), each
  true person takes, per frame, the prediction closest to it; a frame without prediction
  counts as all parts wrong. Only frames whose truth has all 14 joints count (none: no PCP).
* **PVE**: mean vertex distance, when the truth has vertices (``synth --vertices``) and
  the fitted meshes can be rebuilt (``people/*.npz`` and the run's body model, same topology).
* **Identity switches**, CLEAR-MOT (:func:`closecap.eval.identity.identity_scores`): per
  frame, Hungarian matching within ``id_gate_m`` (0.5 m); a switch is a true person matched
  to another id than at its previous match. Per person also ``id_mismatch``: frames where
  its per-frame match is an id other than its sequence match. IDF1 is reported too.

The mean row averages the per-person values (NaN ignored); its frame counts and identity
switches are sums.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from closecap.errors import InputError
from closecap.eval.groundtruth import GroundTruth
from closecap.eval.identity import (
    IdentityFrame,
    _frame_match,
    identity_scores,
    keypoint_distance_matrix,
)
from closecap.eval.metrics import coco_to_shelf14, mpjpe, pa_mpjpe, pck, pcp_shelf
from closecap.eval.tables import markdown_table
from closecap.io.easymocap import KEYPOINTS3D_DIR, read_keypoints3d_frame
from closecap.io.jsonfile import load_json
from closecap.io.layouts import to_coco23
from closecap.io.naming import natural_sorted

ID_GATE_M = 0.5


@dataclass
class Prediction:
    """Predicted people: keypoints (F, P, 23, 3) COCO23 world metres (NaN = absent) for
    frame numbers ``frames`` (F,) and predicted ids ``ids`` (P,); ``params`` per id:
    the ``people/person_<id>.npz`` arrays (for PVE), when read."""

    source: str
    frames: np.ndarray
    ids: np.ndarray
    keypoints: np.ndarray
    params: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)


def _number_in_name(path: Path) -> int:
    nums = re.findall(r"\d+", path.stem)
    if not nums:
        raise InputError("file name has no frame number", path=path, fix="name it like 000012.json")
    return int(nums[-1])


def _read_people_npz(folder: Path) -> dict[int, dict[str, np.ndarray]]:
    out = {}
    for f in natural_sorted(folder.glob("person_*.npz"), key=lambda p: p.name):
        try:
            with np.load(f, allow_pickle=False) as z:
                out[_number_in_name(f)] = {k: np.asarray(z[k]) for k in z.files}
        except (OSError, ValueError) as err:
            raise InputError(f"cannot read ({err})", path=f, fix="rerun closecap run") from err
    return out


def read_prediction(out: str | Path) -> Prediction:
    """Read the predictions of a run folder (see the module docstring)."""
    out = Path(out)
    kdir = out if out.name == KEYPOINTS3D_DIR else out / KEYPOINTS3D_DIR
    params = _read_people_npz(out / "people") if (out / "people").is_dir() else {}
    if kdir.is_dir() and any(kdir.glob("*.json")):
        files = natural_sorted(kdir.glob("*.json"), key=lambda p: p.name)
        frames = [_number_in_name(f) for f in files]
        docs = [read_keypoints3d_frame(f) for f in files]
        ids = sorted({i for d in docs for i in d})
        kp = np.full((len(files), len(ids), 23, 3), np.nan)
        for t, d in enumerate(docs):
            for pid, k in d.items():
                if k.shape[0] != 25:
                    raise InputError(
                        f"person {pid} has {k.shape[0]} keypoints, not the 25 of BODY_25",
                        path=files[t],
                        fix="give the keypoints3d folder closecap run writes",
                    )
                c = to_coco23(k, "body25")
                kp[t, ids.index(pid)] = np.where(c[:, 3:4] > 0, c[:, :3], np.nan)
        return Prediction("keypoints3d", np.array(frames), np.array(ids, int), kp, params)
    if params:
        frames = np.array(sorted({int(f) for p in params.values() for f in p["frames"]}))
        ids = sorted(params)
        kp = np.full((len(frames), len(ids), 23, 3), np.nan)
        for j, pid in enumerate(ids):
            p = params[pid]
            rows = np.searchsorted(frames, p["frames"].astype(int))
            keep = p["present"].astype(bool)
            kp[rows[keep], j] = p["keypoints3d"][keep]
        return Prediction("people", frames, np.array(ids, int), kp, params)
    raise InputError(
        "no keypoints3d/*.json and no people/person_*.npz here",
        path=out,
        fix="point to the output folder of closecap run (after its fit and export stages)",
    )


def _model_vertices(model, p: dict[str, np.ndarray], rows: np.ndarray) -> np.ndarray:
    """(len(rows), V, 3) fitted vertices at positions ``rows`` of a person's npz arrays."""
    betas = np.repeat(np.asarray(p["betas"], float)[None], len(rows), 0)
    return model.forward(p["poses"][rows], betas, p["Rh"][rows], p["Th"][rows]).vertices


def _pve(pred: Prediction, gt: GroundTruth, g: int, pid: int, f_gt, f_pred, model) -> float:
    """PVE in mm of true person index g against predicted id pid on matched frames."""
    p = pred.params.get(pid)
    if p is None or gt.vertices is None or model is None:
        return float("nan")
    if model.num_vertices != gt.vertices.shape[2]:
        return float("nan")
    frame_row = {int(f): r for r, f in enumerate(p["frames"]) if p["present"][r]}
    pairs = [
        (a, frame_row[int(b)]) for a, b in zip(f_gt, f_pred, strict=True) if int(b) in frame_row
    ]
    if not pairs:
        return float("nan")
    errs = []
    for s in range(0, len(pairs), 64):
        chunk = pairs[s : s + 64]
        v = _model_vertices(model, p, np.array([r for _, r in chunk]))
        gv = gt.vertices[[a for a, _ in chunk], g]
        errs.append(np.linalg.norm(v - gv, axis=-1).mean(-1))
    return float(np.concatenate(errs).mean() * 1000.0)


def evaluate_run(
    pred: Prediction,
    gt: GroundTruth,
    pck_mm: tuple[float, ...] = (50.0, 150.0),
    id_gate_m: float = ID_GATE_M,
    frame_offset: int = 0,
    frames: range | None = None,
    model=None,
) -> dict:
    """Score ``pred`` against ``gt`` (see the module docstring); a JSON-ready dict.

    frame_offset: added to the ground truth's frame numbers to get the run's; frames:
    only these (run) frame numbers; model: the run's body model, for PVE.
    """
    gt_frames = np.asarray(gt.frames, int) + int(frame_offset)
    common = np.intersect1d(gt_frames, pred.frames)
    if frames is not None:
        common = common[(common >= frames.start) & (common < frames.stop)]
    if not len(common):
        raise InputError(
            f"no frame in common: ground truth {_span(gt_frames)}, run {_span(pred.frames)}",
            fix="check --gt, or shift the ground truth's frame numbers with --frame-offset",
        )
    ig = np.searchsorted(gt_frames, common)
    ip = np.searchsorted(pred.frames, common)
    G = gt.keypoints[ig]  # (F, Pg, K, 3)
    P = pred.keypoints[ip]  # (F, Pp, 23, 3)
    if gt.space == "shelf14":
        P = coco_to_shelf14(P)
    # (F, Pg, Pp) mean distance over the joints both have; inf where they share none
    D = np.stack([keypoint_distance_matrix(g, p) for g, p in zip(G, P, strict=True)])
    gt_present = np.isfinite(G).all(-1).any(-1)  # (F, Pg)
    pred_present = np.isfinite(P).all(-1).any(-1)  # (F, Pp)

    # Sequence matching on the mean distance over co-present frames.
    seen = np.isfinite(D)
    n_seen = seen.sum(0)
    cost = np.where(n_seen > 0, np.where(seen, D, 0.0).sum(0) / np.maximum(n_seen, 1), np.inf)
    match: dict[int, int] = {}
    if cost.size and np.isfinite(cost).any():
        rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e12))
        match = {int(r): int(c) for r, c in zip(rows, cols, strict=True) if np.isfinite(cost[r, c])}

    # Per-frame matching within the gate: identity switches and mismatched frames.
    id_frames, per_frame = [], []
    for t in range(len(common)):
        gi = np.flatnonzero(gt_present[t])
        pi = np.flatnonzero(pred_present[t])
        dist = D[t][np.ix_(gi, pi)]
        fr = IdentityFrame(gi, pi, dist)
        id_frames.append(fr)
        per_frame.append(dict(_frame_match(fr, id_gate_m)))
    ids_all = identity_scores(id_frames, id_gate_m)

    # PCP (Shelf protocol) on 14 joints.
    G14 = G if gt.space == "shelf14" else coco_to_shelf14(G)
    P14 = P if gt.space == "shelf14" else coco_to_shelf14(P)
    pcp_gt = [np.where(gt_present[t][:, None, None], G14[t], np.nan) for t in range(len(common))]
    pcp_pred = [np.nan_to_num(P14[t][pred_present[t]], nan=1e6) for t in range(len(common))]
    pcp = pcp_shelf(pcp_pred, pcp_gt)
    pcp_counted = np.isfinite(G14).all((-1, -2)).sum(0)  # (Pg,)

    people = []
    for g, gid in enumerate(gt.ids):
        n_gt = int(gt_present[:, g].sum())
        if n_gt == 0:
            continue
        c = match.get(g)
        row: dict = {"gt_id": int(gid), "pred_id": None if c is None else int(pred.ids[c])}
        row["frames"] = n_gt
        both = gt_present[:, g] & (pred_present[:, c] if c is not None else False)
        row["matched_frames"] = int(both.sum())
        row["missed"] = 1.0 - row["matched_frames"] / n_gt
        if both.any():
            gg, pp = G[both, g], P[both, c]
            valid = np.isfinite(gg).all(-1) & np.isfinite(pp).all(-1)
            gg, pp = np.nan_to_num(gg), np.nan_to_num(pp)
            row["mpjpe"] = mpjpe(pp, gg, valid)
            row["pa_mpjpe"] = pa_mpjpe(pp, gg, valid)
            for t_mm, v in zip(pck_mm, pck(pp, gg, pck_mm, valid), strict=True):
                row[f"pck{t_mm:g}"] = float(v)
            row["pve"] = _pve(pred, gt, g, int(pred.ids[c]), ig[both], common[both], model)
        else:
            row["mpjpe"] = row["pa_mpjpe"] = row["pve"] = float("nan")
            for t_mm in pck_mm:
                row[f"pck{t_mm:g}"] = float("nan")
        row["pcp"] = float(pcp["per_actor"][g]) if pcp_counted[g] else float("nan")
        if pcp_counted[g]:
            row["pcp_groups"] = {k: float(v[g]) for k, v in pcp["groups"].items()}
        mism, sw, last = 0, 0, None
        for t in range(len(common)):
            m = per_frame[t].get(g)
            if m is None:
                continue
            mism += int(c is None or m != c)
            sw += int(last is not None and m != last)
            last = m
        row["id_mismatch"] = mism
        row["id_switches"] = sw
        people.append(row)

    mean: dict = {"gt_id": "mean", "pred_id": None}
    for key in ("frames", "matched_frames", "id_mismatch", "id_switches"):
        mean[key] = int(sum(r[key] for r in people))
    keys = ["missed", "mpjpe", "pa_mpjpe", *[f"pck{t:g}" for t in pck_mm], "pcp", "pve"]
    for key in keys:
        vals = np.array([r[key] for r in people], float)
        mean[key] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
    mean["id_switches"] = int(ids_all.switches)
    matched_pred = {int(pred.ids[c]) for c in match.values()}
    return {
        "ground_truth": {
            "format": gt.format,
            "joint_space": gt.space,
            "joints": list(gt.joint_names),
            "frames": len(gt_frames),
            "people": [int(i) for i in gt.ids],
        },
        "prediction": {"source": pred.source, "people": [int(i) for i in pred.ids]},
        "frames": {"scored": len(common), "first": int(common[0]), "last": int(common[-1])},
        "settings": {
            "pck_mm": [float(t) for t in pck_mm],
            "id_gate_m": id_gate_m,
            "frame_offset": int(frame_offset),
            "person_matching": "Hungarian on mean 3D joint distance over the sequence",
            "identity_switches": "CLEAR-MOT, per-frame Hungarian within id_gate_m",
        },
        "people": people,
        "mean": mean,
        "identity": {
            "switches": int(ids_all.switches),
            "idf1": ids_all.idf1,
            "idp": ids_all.idp,
            "idr": ids_all.idr,
        },
        "unmatched_predictions": sorted(int(i) for i in pred.ids if int(i) not in matched_pred),
    }


def _span(frames: np.ndarray) -> str:
    return f"frames {int(frames.min())}..{int(frames.max())}" if len(frames) else "no frames"


def result_table(result: dict) -> str:
    """The Markdown table of :func:`evaluate_run`'s result: one row per true person + mean."""
    pcks = [f"pck{t:g}" for t in result["settings"]["pck_mm"]]
    columns = (
        ("pred_id", "pred id", "{}"),
        ("frames", "frames", "{:d}"),
        ("missed", "missed", "{:.1%}"),
        ("mpjpe", "MPJPE mm", "{:.1f}"),
        ("pa_mpjpe", "PA-MPJPE mm", "{:.1f}"),
        *[(k, f"PCK@{k[3:]}mm", "{:.1%}") for k in pcks],
        ("pcp", "PCP", "{:.1%}"),
        ("pve", "PVE mm", "{:.1f}"),
        ("id_switches", "ID sw.", "{:d}"),
        ("id_mismatch", "ID mism. frames", "{:d}"),
    )
    rows = [*result["people"], result["mean"]]
    # a column that is NaN for everybody (no vertices, no 14-joint truth) is left out
    keep = [
        col
        for col in columns
        if any(r.get(col[0]) is not None and not _is_nan(r.get(col[0])) for r in rows)
    ]
    return markdown_table(rows, "gt_id", "true person", tuple(keep))


def _is_nan(v) -> bool:
    return isinstance(v, float) and not np.isfinite(v)


def run_model_name(out: str | Path) -> str | None:
    """The body model a run used (from ``OUT/manifest.json``), or None."""
    path = Path(out) / "manifest.json"
    if not path.is_file():
        return None
    data = load_json(path)
    meta = data.get("meta", {}) if isinstance(data, dict) else {}
    if not isinstance(meta, dict):
        return None
    model = meta.get("model") or (meta.get("input") or {}).get("model")  # older / newer runs
    return str(model) if model else None


def json_safe(obj):
    """``obj`` with NaN / inf floats as None (JSON has no NaN), NumPy values as Python ones."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
