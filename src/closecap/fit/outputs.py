"""Per-frame output files of the fit: ``smpl/``, ``keypoints3d/`` and ``diagnostics/``.

One writer for ``closecap fit`` and the ``fit`` stage of ``closecap run``: every file is
written atomically; ``keypoints3d`` holds 25 BODY_25 rows computed from the fitted model.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from closecap.body import BodyModel
from closecap.io.atomic import atomic_write_json
from closecap.io.easymocap import write_keypoints3d_frame, write_smpl_frame
from closecap.io.jsonfile import json_ready
from closecap.types import FrameBodies, TrackedPerson


def model_keypoints3d(model, bodies: FrameBodies) -> dict[int, np.ndarray]:
    """{id: (23, 4)} COCO23 keypoints of the fitted bodies (confidence 1), metres."""
    if not bodies.people:
        return {}
    kps = np.asarray(
        model.keypoints(
            np.stack([b.poses for b in bodies.people]),
            np.stack([b.shapes for b in bodies.people]),
            np.stack([b.Rh for b in bodies.people]),
            np.stack([b.Th for b in bodies.people]),
        )
    )
    return {
        int(b.id): np.concatenate([k, np.ones((len(k), 1))], axis=1)
        for b, k in zip(bodies.people, kps, strict=True)
    }


def track_confidences(tracks_by_id: dict[int, TrackedPerson]) -> dict[int, dict]:
    """Mean 2D keypoint confidence of each tracked person, {id: {"confidence": c}} (the
    diagnostics beside a fitted frame, for the report's plots)."""
    out = {}
    for pid, tp in tracks_by_id.items():
        c = np.asarray(tp.keypoints2d)[..., 2]
        out[pid] = {"confidence": float(c[c > 0].mean()) if (c > 0).any() else 0.0}
    return out


def write_fit_frame(
    out_dir: str | Path, model: BodyModel, bodies: FrameBodies, extra: dict[int, dict] | None = None
) -> None:
    """Write one fitted frame: smpl/%06d.json, keypoints3d/%06d.json, diagnostics/%06d.json.

    extra: per person id, more diagnostics to record beside ``BodyParams.extra``.
    """
    out_dir = Path(out_dir)
    write_smpl_frame(out_dir, bodies)
    write_keypoints3d_frame(out_dir, bodies.frame, model_keypoints3d(model, bodies))
    diag = [
        json_ready({"id": int(b.id), **b.extra, **(extra or {}).get(b.id, {})})
        for b in bodies.people
    ]
    atomic_write_json(out_dir / "diagnostics" / f"{bodies.frame:06d}.json", diag)
