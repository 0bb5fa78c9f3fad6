"""Per-frame track files: ``<out>/tracks_<frame:06d>.json``, written atomically.

Format (one JSON object per frame)::

    {"frame": 12, "views": ["cam01", ...],
     "people": [{"id": 0,
                 "detection_index": [0, -1, 1, 0],          # per view, -1 = none
                 "keypoints3d": [[x, y, z, quality], ...],   # 23 rows, metres
                 "keypoints2d": [[[u, v, conf], ...], ...]}]} # per view, 23 rows, pixels

Keypoints are COCO23; a 3D row with quality 0 was not triangulated (its xyz are 0).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from closecap.errors import InputError
from closecap.io.atomic import atomic_write_json
from closecap.io.jsonfile import load_json
from closecap.types import FrameTracks, TrackedPerson

PREFIX = "tracks_"


def track_file(out_dir: str | Path, frame: int) -> Path:
    return Path(out_dir) / f"{PREFIX}{int(frame):06d}.json"


def tracks_document(tracks: FrameTracks, view_names: list[str]) -> dict:
    def r(a, d):
        return np.round(np.nan_to_num(np.asarray(a, dtype=float)), d).tolist()

    return {
        "frame": int(tracks.frame),
        "views": list(view_names),
        "people": [
            {
                "id": int(p.id),
                "detection_index": [int(i) for i in p.detection_index],
                "keypoints3d": r(p.keypoints3d, 5),
                "keypoints2d": r(p.keypoints2d, 2),
            }
            for p in tracks.people
        ],
    }


def write_tracks_frame(out_dir: str | Path, tracks: FrameTracks, view_names: list[str]) -> Path:
    """Write one frame's tracks atomically; returns the file."""
    return atomic_write_json(track_file(out_dir, tracks.frame), tracks_document(tracks, view_names))


def read_tracks_frame(path: str | Path) -> FrameTracks:
    """Read one file written by :func:`write_tracks_frame`."""
    doc = load_json(path)
    try:
        people = tuple(
            TrackedPerson(
                id=int(p["id"]),
                detection_index=np.asarray(p["detection_index"], dtype=int),
                keypoints2d=np.asarray(p["keypoints2d"], dtype=float).reshape(
                    len(p["detection_index"]), -1, 3
                ),
                keypoints3d=np.asarray(p["keypoints3d"], dtype=float).reshape(-1, 4),
            )
            for p in doc["people"]
        )
        return FrameTracks(frame=int(doc["frame"]), people=people)
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(
            f"not a closecap track file ({err})",
            path=path,
            fix="give the output folder of 'closecap track'",
        ) from err


def read_tracks_dir(out_dir: str | Path) -> Iterator[FrameTracks]:
    """All track files of a folder in frame order."""
    root = Path(out_dir)
    if not root.is_dir():
        raise InputError("track folder not found", path=root, fix="run 'closecap track' first")
    for p in sorted(root.glob(f"{PREFIX}*.json")):
        yield read_tracks_frame(p)
