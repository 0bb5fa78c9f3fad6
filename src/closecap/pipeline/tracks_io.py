"""Per-frame files of the tracking stage: ``tracks/%06d.json``.

Each file is a list of people ``{"id", "detection_index" (V,), "keypoints3d"
(K, 4), "keypoints2d" (V, K, 3)}`` so the fitting stage (or a user) can start
from them without re-running detection and tracking.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from closecap.errors import InputError
from closecap.io.atomic import atomic_write_json
from closecap.io.jsonfile import load_json
from closecap.types import FrameTracks, TrackedPerson


def tracks_file(out_dir: str | Path, frame: int) -> Path:
    return Path(out_dir) / "tracks" / f"{int(frame):06d}.json"


def write_tracks_frame(out_dir: str | Path, ft: FrameTracks) -> Path:
    doc = [{
        "id": int(p.id),
        "detection_index": np.asarray(p.detection_index, int).tolist(),
        "keypoints3d": np.round(np.asarray(p.keypoints3d, float), 5).tolist(),
        "keypoints2d": np.round(np.asarray(p.keypoints2d, float), 3).tolist(),
    } for p in ft.people]
    return atomic_write_json(tracks_file(out_dir, ft.frame), doc)


def read_tracks_frame(out_dir: str | Path, frame: int) -> FrameTracks:
    path = tracks_file(out_dir, frame)
    data = load_json(path)
    try:
        people = tuple(TrackedPerson(
            id=int(d["id"]),
            detection_index=np.asarray(d["detection_index"], int),
            keypoints3d=np.asarray(d["keypoints3d"], float).reshape(-1, 4),
            keypoints2d=np.asarray(d["keypoints2d"], float).reshape(
                len(d["detection_index"]), -1, 3),
        ) for d in data)
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"malformed tracks file ({err})", path=path,
                         fix="rerun the track stage: closecap run ... --from track") from None
    return FrameTracks(frame=int(frame), people=people)
