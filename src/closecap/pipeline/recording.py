"""``closecap run --rerun FILE.rrd``: a Rerun recording of a finished run, read from its folder.

Everything comes from what the run wrote (``people/person_<id>.npz``, ``keypoints2d/`` or the
``--keypoints`` input, ``tracks/``) and from its inputs (calibration, videos or images), so a
recording can be made of any finished run, also with ``--from export``.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from closecap.body import BodyModel, load_body_model
from closecap.cameras import Camera
from closecap.io.frames import IMAGE_SUFFIXES
from closecap.io.keypoints import read_keypoints_dir
from closecap.io.naming import natural_sorted
from closecap.pipeline.config import RunConfig
from closecap.pipeline.export import estimate_people_up
from closecap.pipeline.inputs import DetectedFrames, view_paths
from closecap.track.records import read_tracks_frame, track_file
from closecap.types import FrameDetections
from closecap.viz.rerun import RecordingPerson, check_rerun_path, write_recording

log = logging.getLogger(__name__)


def _people(out: Path, model: BodyModel, meshes: bool) -> list[RecordingPerson]:
    people = []
    for path in natural_sorted((out / "people").glob("person_*.npz")):
        with np.load(path, allow_pickle=False) as d:
            arrays = {
                k: d[k] for k in ("frames", "present", "poses", "Rh", "Th", "betas", "keypoints3d")
            }
        pid = int(path.stem.split("_")[1])

        def vertices(t: int, a: dict[str, np.ndarray] = arrays) -> np.ndarray | None:
            if not a["present"][t]:
                return None
            body = model.forward(
                a["poses"][t : t + 1], a["betas"][None], a["Rh"][t : t + 1], a["Th"][t : t + 1]
            )
            assert body.vertices is not None  # forward() builds the mesh by default
            return body.vertices[0]

        people.append(
            RecordingPerson(
                id=pid,
                frames=arrays["frames"].astype(int),
                keypoints=arrays["keypoints3d"],
                vertices=vertices if meshes else None,
            )
        )
    return people


def _media(cfg: RunConfig, names: list[str]) -> dict[str, Path | Sequence[Path]]:
    paths = view_paths(cfg, names)
    if paths is None:
        return {}
    media: dict[str, Path | Sequence[Path]] = {}
    for name, p in zip(names, paths, strict=True):
        if p.is_dir():
            media[name] = natural_sorted(
                q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES
            )
        else:
            media[name] = p
    return media


def write_run_recording(
    cfg: RunConfig,
    cams: Sequence[Camera],
    frames: range,
    fps: float,
    path: Path,
    meshes: bool = True,
) -> Path:
    """Write the Rerun recording of the finished run ``cfg.out`` over ``frames`` to ``path``.

    cams: the run's cameras (as fitted to the image sizes); fps: its frame rate; meshes:
    also the body meshes (the largest part of the file).
    """
    check_rerun_path(path)
    out = Path(cfg.out)
    names = [c.name for c in cams]
    source: Mapping[int, FrameDetections] | DetectedFrames
    if cfg.keypoints is not None:
        kp_source = read_keypoints_dir(cfg.keypoints, names, allow_uneven=True)

        def detections(f: int) -> FrameDetections | None:
            return kp_source[f] if 0 <= f < len(kp_source) else None

    else:
        source = DetectedFrames(out / "keypoints2d", names, frames.stop)

        def detections(f: int) -> FrameDetections | None:
            return source[f] if source.has(f) else None

    def owners(f: int) -> dict[str, dict[int, int]]:
        tf = track_file(out / "tracks", f)
        if not tf.is_file():
            return {}
        own: dict[str, dict[int, int]] = {n: {} for n in names}
        for person in read_tracks_frame(tf).people:
            for v, j in enumerate(person.detection_index):
                if j >= 0 and v < len(names):
                    own[names[v]][int(j)] = person.id
        return own

    model = load_body_model(cfg.model)
    if model.num_betas > 10:  # as the run: SMPL files with 300 coefficients fit the first 10
        model = load_body_model(cfg.model, num_betas=10)
    people = _people(out, model, meshes)
    up = estimate_people_up({p.id: p.keypoints for p in people}, cams)
    faces = np.asarray(model.faces) if meshes else None
    written = write_recording(
        path, cams, list(frames), fps, people, faces, detections, owners, _media(cfg, names), up
    )
    log.info("rerun: %s (%d frames, %d people)", written, len(frames), len(people))
    return written
