"""Compare the output folders of two runs of one job (a distributed run against the
single-process one): the same files, the same identities, 3D points how far apart."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

# Files that differ between two runs of one job whatever the engine (times, a Ray
# run's chunk records).
VARYING = {"manifest.json", "timings.json"}


def files(out: Path) -> set[str]:
    return {str(p.relative_to(out)) for p in Path(out).rglob("*") if p.is_file()}


def _ids_points(folder: Path, key: str) -> dict[str, dict[int, np.ndarray]]:
    out = {}
    for p in sorted(folder.glob("*.json")):
        doc = json.loads(p.read_text())
        people = doc["people"] if isinstance(doc, dict) else doc
        out[p.name] = {int(q["id"]): np.asarray(q[key], float) for q in people}
    return out


def compare_runs(a: Path, b: Path) -> dict:
    """``files``: names only in one folder; ``ids``: frames whose identities differ (in
    tracks/ or keypoints3d/); ``track_mm`` / ``fit_mm``: the largest distance in
    millimetres between the triangulated skeletons / the fitted model keypoints."""
    a, b = Path(a), Path(b)
    fa, fb = files(a), files(b)
    res: dict = {"files": sorted(fa ^ fb), "ids": [], "track_mm": 0.0, "fit_mm": 0.0}
    for sub, key, name in (
        ("tracks", "keypoints3d", "track_mm"),
        ("keypoints3d", "keypoints3d", "fit_mm"),
    ):
        if not (a / sub).is_dir():
            continue
        pa, pb = _ids_points(a / sub, key), _ids_points(b / sub, key)
        for frame in sorted(set(pa) | set(pb)):
            x, y = pa.get(frame, {}), pb.get(frame, {})
            if set(x) != set(y):
                res["ids"].append(f"{sub}/{frame}: {sorted(x)} vs {sorted(y)}")
                continue
            for pid in x:
                d = np.linalg.norm(x[pid][:, :3] - y[pid][:, :3], axis=-1)
                res[name] = max(res[name], 1000 * float(np.nanmax(d)) if d.size else 0.0)
    return res
