"""``closecap run``: detect -> track -> fit -> export, resumable, with per-stage timings.

Every finished frame of every stage is written atomically and recorded in
``OUT/manifest.json``; rerunning the same command after a crash or ``kill -9``
skips what is finished. A resumed run writes the same bytes as an uninterrupted one
(timing fields aside): tracking is recomputed from the first frame (online, cheap) and
only unfinished frames are written; the fitter's state after each fitted frame is kept
in ``OUT/fit_state.npz``, restored on resume, and fitting continues after that frame.
Memory stays bounded: frames stream through the stages and only small per-person
parameter arrays are gathered for the exports.
"""

from __future__ import annotations

import logging
import time
import zipfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from closecap.errors import InputError
from closecap.io.atomic import (
    Manifest,
    atomic_write_json,
    atomic_write_npz,
    clean_temporaries,
)
from closecap.io.jsonfile import json_ready
from closecap.io.progress import progress_bar
from closecap.pipeline.config import RunConfig
from closecap.pipeline.outdir import OutputLock, remove_stale
from closecap.track.records import read_tracks_frame, track_file, write_tracks_frame
from closecap.viz.report import StageTime

log = logging.getLogger(__name__)

FIT_STATE = "fit_state.npz"  # the fitter's state after the last fitted frame (resume)


@dataclass
class RunResult:
    """What a run did: per-stage times, frames, people, and where the outputs are."""

    out: Path
    num_frames: int
    timings: list[StageTime] = field(default_factory=list)
    people: tuple[int, ...] = ()
    report: Path | None = None
    outputs: dict[str, str] = field(default_factory=dict)


def job_meta(cfg: RunConfig) -> dict:
    """What identifies a job: a rerun with other settings is refused, not mixed in."""
    return {
        "calib": str(Path(cfg.calib).resolve()),
        "input": [str(Path(p).resolve()) for p in (cfg.videos or cfg.images)]
        or [str(Path(cfg.keypoints).resolve()) if cfg.keypoints else ""],
        "model": str(cfg.model),
        "frames": list(cfg.frames) if cfg.frames else None,
        "track": {k: v for k, v in asdict(cfg.track).items() if not callable(v)},
        "fit": json_ready(cfg.fit.flat()),  # the flat keys: older manifests still match
    }


def view_paths(cfg: RunConfig, names: list[str]) -> list[Path] | None:
    """Per camera, its video file or image folder (None when the run has no images)."""
    from closecap.io.frames import find_view_paths

    given = cfg.videos or cfg.images
    if not given:
        return None
    if len(given) == 1 and Path(given[0]).is_dir():
        _, paths = find_view_paths(given[0], names)
        return list(paths)
    if len(given) != len(names):
        raise InputError(
            f"{len(given)} input views for {len(names)} calibrated cameras",
            path=given[0],
            fix="give one video or image folder per camera",
        )
    return [Path(p) for p in given]


def _frame_range(cfg: RunConfig, num_frames: int) -> range:
    if cfg.frames is None:
        return range(num_frames)
    a, b = cfg.frames
    if not 0 <= a < b:
        raise InputError(
            f"bad frame range {a}:{b}", fix="give --frames START:STOP with START < STOP"
        )
    return range(a, min(b, num_frames))


# ---- stages ---------------------------------------------------------------------------------
def stage_detect(cfg: RunConfig, cams, out: Path, progress: bool) -> StageTime:
    from closecap.detect import DetectConfig, create_detector, detect_views

    names = [c.name for c in cams]
    paths = view_paths(cfg, names)
    if paths is None:
        raise InputError("the detect stage needs images", fix="give --videos or --images")
    from closecap.io.frames import open_views

    with open_views(paths, names, allow_truncate=cfg.allow_truncate):
        pass  # check every view (readable, same length) before loading the detector
    detector = create_detector(
        cfg.detect.backend,
        cfg.detect.weights,
        DetectConfig(conf=cfg.detect.conf, long_side=cfg.detect.long_side),
    )
    t0 = time.perf_counter()
    frames = list(range(*cfg.frames)) if cfg.frames else None
    summary = detect_views(
        paths,
        detector,
        out / "keypoints2d",
        names=names,
        allow_truncate=cfg.allow_truncate,
        progress=progress,
        frames=frames,
    )
    done = max((v.written for v in summary.views), default=0)
    return StageTime("detect", time.perf_counter() - t0, done)


def _images(cfg: RunConfig, names: list[str], frames: range) -> Iterator[list[np.ndarray]] | None:
    from closecap.io.frames import open_views

    paths = view_paths(cfg, names)
    if paths is None:
        return None

    def gen():
        with open_views(paths, names, allow_truncate=True) as reader:
            for i in frames:
                yield reader[i]

    return gen()


def stage_track(
    cfg: RunConfig, cams, out: Path, source, frames: range, manifest: Manifest, progress: bool
) -> StageTime:
    from closecap.track import track_sequence

    t0 = time.perf_counter()
    if all(manifest.is_done("track", f) for f in frames):
        log.info("track: all %d frames already done", len(frames))
        return StageTime("track", 0.0, 0)
    names = [c.name for c in cams]
    images = _images(cfg, names, frames) if cfg.track.mode == "paper" else None
    # Tracking is online and deterministic: finished frames are recomputed (cheap) to rebuild
    # the tracker's state, but not rewritten.
    people = 0
    with progress_bar(len(frames), "track", progress) as bar:
        for ft in track_sequence((source[i] for i in frames), cams, cfg.track, images):
            if not manifest.is_done("track", ft.frame):
                write_tracks_frame(out / "tracks", ft, names)
                manifest.mark("track", ft.frame)
            people += len(ft.people)
            bar.update(1)
    return StageTime("track", time.perf_counter() - t0, len(frames), people)


def _restore_fitter(fitter, path: Path, frames: range) -> int | None:
    """Restore the fitter's state saved after a frame of ``frames``; returns that frame.

    None (fit from the first frame) when no usable state was saved: a folder of an older
    version, or a state of a frame outside this run.
    """
    if not path.is_file():
        return None
    try:
        with np.load(path) as arrays:
            frame = fitter.restore_state(arrays)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        log.warning("%s: cannot restore the fitter (%s); fitting from the start", path, err)
        return None
    return frame if frame in frames else None


def _confidences(tracks_by_id: dict) -> dict[int, dict]:
    """Mean 2D keypoint confidence of each tracked person (for the report's plots)."""
    out = {}
    for pid, tp in tracks_by_id.items():
        c = np.asarray(tp.keypoints2d)[..., 2]
        out[pid] = {"confidence": float(c[c > 0].mean()) if (c > 0).any() else 0.0}
    return out


def stage_fit(
    cfg: RunConfig, cams, out: Path, model, frames: range, manifest: Manifest, progress: bool
) -> StageTime:
    from closecap.fit.outputs import write_fit_frame
    from closecap.fit.sequence import SequenceFitter

    t0 = time.perf_counter()
    if all(manifest.is_done("fit", f) for f in frames):
        log.info("fit: all %d frames already done", len(frames))
        return StageTime("fit", 0.0, 0)
    from closecap.pipeline.export import _fps

    state_path = out / FIT_STATE
    fps = _fps(view_paths(cfg, [c.name for c in cams]), cams)  # the speed limit's time step
    fitter = SequenceFitter(cams, model, cfg.fit, keep_states=True, fps=fps)
    # The fitter carries state from frame to frame (shapes, warm starts, temporal prior): a
    # resumed fit continues from the state saved after the last fitted frame, so it gives
    # the bytes of an uninterrupted run. Frames after it are refitted even when marked
    # (a kill between the mark and the state's write): the same bytes again.
    last = _restore_fitter(fitter, state_path, frames)
    if last is not None and any(not manifest.is_done("fit", f) for f in frames if f <= last):
        last = None  # the state is not of this manifest's frames
        fitter = SequenceFitter(cams, model, cfg.fit, keep_states=True, fps=fps)
    todo = [f for f in frames if last is None or f > last]
    if last is not None:
        log.info("fit: resuming after frame %d", last)
    missing_tracks = [f for f in todo if not track_file(out / "tracks", f).is_file()]
    if missing_tracks:
        raise InputError(
            f"tracks of frame {missing_tracks[0]} are missing",
            path=track_file(out / "tracks", missing_tracks[0]),
            fix="run the track stage first (closecap run ... --from track)",
        )
    people = 0
    pending: dict[int, dict] = {}
    with progress_bar(len(todo), "fit", progress) as bar:

        def write(results):
            nonlocal people
            for bodies in results:
                write_fit_frame(out, model, bodies, _confidences(pending.pop(bodies.frame, {})))
                people += len(bodies.people)
                manifest.mark("fit", bodies.frame)
                atomic_write_npz(state_path, False, **fitter.pop_state(bodies.frame))
                bar.update(1)

        for f in todo:
            ft = read_tracks_frame(track_file(out / "tracks", f))
            pending[f] = {p.id: p for p in ft.people}
            write(fitter.push(ft))
        write(fitter.flush())
    state_path.unlink(missing_ok=True)  # every frame is fitted and marked: nothing to resume
    return StageTime("fit", time.perf_counter() - t0, len(todo), people)


# ---- the job --------------------------------------------------------------------------------
def run_pipeline(cfg: RunConfig, progress: bool = True) -> RunResult:
    """Run the stages of ``cfg`` into ``cfg.out``; resumes where an earlier run stopped."""
    from closecap.calib import read_calibration
    from closecap.io.keypoints import read_keypoints_dir

    out = Path(cfg.out)
    stages = cfg.stage_range()
    cams = read_calibration(cfg.calib)
    names = [c.name for c in cams]
    with OutputLock(out, "run"):
        manifest = Manifest(out / "manifest.json", meta=job_meta(cfg))
        manifest.save()  # the folder holds this job from now on (other commands refuse it)
        # Temporary files of writes cut short by a crash or kill -9 of an earlier run; never
        # in a symlinked folder leading out of OUT (its .tmp-* files are not ours).
        for folder in [out, *(p for p in out.iterdir() if p.is_dir() and not p.is_symlink())]:
            clean_temporaries(folder, root=out)
        if cfg.redo:
            # --from STAGE: redo that stage and everything after it.
            for s in stages:
                manifest.reset(s)
            if "fit" in stages:
                (out / FIT_STATE).unlink(missing_ok=True)
            if "detect" in stages and cfg.keypoints is None:
                remove_stale((out / "keypoints2d").glob("*/*_keypoints.json"), out)
        result = RunResult(out=out, num_frames=0)
        if "detect" in stages and cfg.keypoints is None:
            result.timings.append(stage_detect(cfg, cams, out, progress))
        kp_dir = Path(cfg.keypoints) if cfg.keypoints is not None else out / "keypoints2d"
        # Our own detect stage leaves out frames it could not decode (a later run retries
        # them): such a frame is a frame without detections, aligned by its file number.
        source = read_keypoints_dir(
            kp_dir, names, allow_uneven=cfg.allow_truncate or cfg.keypoints is None
        )
        frames = _frame_range(cfg, len(source))
        result.num_frames = len(frames)
        if "track" in stages:
            result.timings.append(stage_track(cfg, cams, out, source, frames, manifest, progress))
        model = None
        if "fit" in stages or "export" in stages:
            from closecap.body import load_body_model

            model = load_body_model(cfg.model)
            if model.num_betas > 10:  # SMPL files with 300 coefficients: fit the first 10
                model = load_body_model(cfg.model, num_betas=10)
        if "fit" in stages:
            result.timings.append(stage_fit(cfg, cams, out, model, frames, manifest, progress))
        manifest.save()
        if "export" in stages:
            from closecap.pipeline.export import stage_export

            stage_export(cfg, cams, out, model, frames, result, progress)
        atomic_write_json(out / "timings.json", [asdict(t) for t in result.timings], indent=1)
    return result
