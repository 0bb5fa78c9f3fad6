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

import contextlib
import dataclasses
import functools
import json
import logging
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from closecap import detect as detect_pkg  # detector chosen at call time (tests swap it)
from closecap.body import load_body_model
from closecap.calib import read_calibration
from closecap.errors import InputError
from closecap.fit.outputs import FitWriter, track_confidences
from closecap.fit.sequence import SequenceFitter
from closecap.io.atomic import (
    atomic_write_json,
    atomic_write_npz,
    clean_temporaries,
)
from closecap.io.frames import open_views
from closecap.io.jsonfile import json_ready
from closecap.io.keypoints import read_keypoints_dir
from closecap.io.progress import OverallProgress, progress_bar
from closecap.pipeline.ahead import DetectorAhead, create_detector, masks_ahead
from closecap.pipeline.chunks import CHUNK_FRAMES
from closecap.pipeline.config import RunConfig
from closecap.pipeline.export_chunks import chunked_exporter
from closecap.pipeline.inputs import (
    DetectedFrames,
    bare_message,
    fit_cameras_to_images,
    image_numbers,
    run_fps,
    segment_starts,
    select_cameras,
    view_images,
    view_paths,
)
from closecap.pipeline.job import check_job, job_meta
from closecap.pipeline.manifest import Manifest
from closecap.pipeline.masks import RunMasks, fit_masks
from closecap.pipeline.outdir import OutputLock, remove_stale
from closecap.pipeline.refine import refine_frames, refined_cameras, stage_refine
from closecap.pipeline.report_masks import report_frames
from closecap.pipeline.sync import (
    RunSync,
    SyncedDetections,
    stage_detect_views,
    synced_run,
    view_frames_needed,
)
from closecap.pipeline.timing import StageTime, add_times, keep_timings, old_table
from closecap.pipeline.timing import old_timings as read_old_timings
from closecap.pipeline.why import no_people_reason
from closecap.track import track_sequence
from closecap.track.records import read_tracks_frame, track_file, write_tracks_frame

if TYPE_CHECKING:  # annotations only: the stages import their modules when they run
    from closecap.body import BodyModel
    from closecap.cameras import Camera
    from closecap.io.keypoints import KeypointSource

log = logging.getLogger(__name__)

# What a stage reports to: True a bar of its own (or log lines), False nothing, or the run's
# one bar across the stages.
Progress = bool | OverallProgress

FIT_STATE = "fit_state.npz"  # the fitter's state after the last fitted frame (resume)
FIT_END = "fit_end.npz"  # the state after the last frame of a finished fit (extending a run)


@dataclass
class RunResult:
    """What a run did: per-stage times, frames, people, and where the outputs are."""

    out: Path
    num_frames: int
    timings: list[StageTime] = field(default_factory=list)
    people: tuple[int, ...] = ()
    report: Path | None = None
    outputs: dict[str, str] = field(default_factory=dict)
    note: str | None = None  # why nobody was found, when 2D people were
    frames: range = range(0)  # the run's frame numbers
    cameras: tuple[Camera, ...] = ()  # its cameras, as fitted to the image sizes


@dataclass
class StagesJob:
    """What the detect, track and fit stages of a run work on, for an engine that runs them
    elsewhere than in this process (:func:`run_pipeline`'s ``engine``; the frames it
    finishes are marked in ``manifest``; ``model`` is None when the run does not fit)."""

    cfg: RunConfig
    cams: list
    out: Path
    stages: tuple[str, ...]
    frames: range
    num_frames: int
    starts: frozenset[int]
    manifest: Manifest
    model: BodyModel | None
    detect_only: tuple[range, ...] | None = None  # detect only the chunks holding these frames


# Runs the detect, track and fit stages of a job; returns their times.
Engine = Callable[[StagesJob], list[StageTime]]

# Runs the export stage of a job instead of the default (in time chunks, in this process):
# a distributed run's on its workers, or export.whole_take_export; (cfg, cams, out, model,
# frames, result, run_masks, manifest, fresh: the fits changed in this run or --from redoes
# the export).
Exporter = Callable[
    [RunConfig, list, Path, "BodyModel", range, "RunResult", RunMasks, Manifest, bool], None
]


def _frame_range(cfg: RunConfig, num_frames: int, where) -> range:
    """The run's frame numbers: ``--frames`` within the input's ``num_frames`` frames."""
    if cfg.frames is None:
        if num_frames == 0:
            raise InputError("the input holds no frames", path=where, fix="check the input")
        return range(num_frames)
    a, b = cfg.frames
    if not 0 <= a < b:
        raise InputError(
            f"bad frame range {a}:{b}", fix="give --frames START:STOP with START < STOP"
        )
    if a >= num_frames:
        raise InputError(
            f"--frames {a}:{b} starts past the end of the input ({num_frames} frames, "
            f"0..{num_frames - 1})",
            path=where,
            fix=f"give --frames within 0:{num_frames}",
        )
    if b > num_frames:
        log.warning(
            "closecap: warning: --frames %d:%d ends past the input's %d frames; using %d:%d",
            a,
            b,
            num_frames,
            a,
            num_frames,
        )
    return range(a, min(b, num_frames))


# ---- progress -------------------------------------------------------------------------------
LOG_EVERY = 25  # frames between progress lines when there is no progress bar (not a terminal)


class _LogBar:
    """Stand-in for a progress bar where stderr is not a terminal: a log line when the stage
    starts, every ``LOG_EVERY`` frames (rate and time left) and when it ends."""

    def __init__(self, total: int, desc: str):
        self.total, self.desc, self.n = int(total), desc, 0
        self.t0 = time.perf_counter()

    def __enter__(self) -> _LogBar:
        log.info("%s: %d frames", self.desc, self.total)
        return self

    def update(self, k: int = 1) -> None:
        self.n += k
        if self.n % LOG_EVERY == 0 and self.n < self.total:
            dt = time.perf_counter() - self.t0
            rate = self.n / dt if dt > 0 else float("inf")
            left = (self.total - self.n) / rate if rate > 0 else float("nan")
            log.info(
                "%s: %d/%d frames, %.2f frames/s, about %.0f s left",
                self.desc,
                self.n,
                self.total,
                rate,
                left,
            )

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            dt = time.perf_counter() - self.t0
            log.info("%s: done, %d frames in %.1f s", self.desc, self.n, dt)


def _bar(total: int, desc: str, progress: Progress):
    """A progress bar on a terminal (the run's one bar when ``progress`` is an
    :class:`OverallProgress`), else log lines (see :class:`_LogBar`)."""
    if isinstance(progress, OverallProgress):
        return progress.stage(desc, total)
    return progress_bar(total, desc, True) if progress else _LogBar(total, desc)


# ---- stages ---------------------------------------------------------------------------------
def stage_detect(
    cfg: RunConfig,
    cams: Sequence[Camera],
    out: Path,
    progress: Progress,
    detector: DetectorAhead | None = None,
) -> StageTime:
    """Detect the people of every view and frame of the run; ``detector``: the detector made
    ahead (else made here, after every view was checked). The views are checked by
    :func:`run_pipeline` before (readable, the same length)."""
    names = [c.name for c in cams]
    paths = view_paths(cfg, names)
    if paths is None:
        raise InputError("the detect stage needs images", fix="give --videos or --images")
    made = detector.get() if detector is not None else create_detector(cfg)
    t0 = time.perf_counter()
    frames = list(range(*cfg.frames)) if cfg.frames else None
    overall = progress if isinstance(progress, OverallProgress) else None
    if overall is not None:
        overall.start("detect")
    summary = detect_pkg.detect_views(
        paths,
        made,
        out / "keypoints2d",
        names=names,
        allow_truncate=cfg.allow_truncate,
        progress=bool(progress) and overall is None,
        frames=frames,
        on_frame=None if overall is None else (lambda *_: overall.update(1)),
    )
    done = max((v.written for v in summary.views), default=0)
    return StageTime("detect", time.perf_counter() - t0, done)


def stage_track(
    cfg: RunConfig,
    cams: Sequence[Camera],
    out: Path,
    source,
    frames: range,
    manifest: Manifest,
    progress: Progress,
) -> StageTime:
    t0 = time.perf_counter()
    if all(manifest.is_done("track", f) for f in frames):
        log.info("track: all %d frames already done", len(frames))
        return StageTime("track", 0.0, 0)
    names = [c.name for c in cams]
    # the paper's tracker needs the images; the geometric one takes them for the
    # appearance of people re-identified across gaps (snapshots)
    wants = cfg.track.mode == "paper" or (
        cfg.track.mode == "geometric" and cfg.track.use_appearance and cfg.track.segment_starts
    )
    images = view_images(cfg, names, frames) if wants else None
    # Tracking is online and deterministic: finished frames are recomputed (cheap) to rebuild
    # the tracker's state, but not rewritten.
    people = 0
    with _bar(len(frames), "track", progress) as bar:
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


def stage_fit(
    cfg: RunConfig,
    cams: Sequence[Camera],
    out: Path,
    model: BodyModel,
    frames: range,
    manifest: Manifest,
    progress: Progress,
    starts: frozenset[int],
    run_masks: RunMasks,
) -> StageTime:
    """Fit the bodies of ``frames``; ``starts``: frames that do not follow their previous
    one in time (snapshots, gaps), where the fitter starts afresh (no warm start, no
    temporal terms, a shape of its own); ``run_masks``: the run's masks, shared with the
    export."""

    t0 = time.perf_counter()
    if all(manifest.is_done("fit", f) for f in frames):
        log.info("fit: all %d frames already done", len(frames))
        return StageTime("fit", 0.0, 0)

    state_path = out / FIT_STATE
    masks = fit_masks(run_masks, cfg, cams, out)
    fps = run_fps(cfg, cams)  # the speed limit's time step
    fitter = SequenceFitter(cams, model, cfg.fit, keep_states=True, fps=fps, **masks)
    # The fitter carries state from frame to frame (shapes, warm starts, temporal prior): a
    # resumed fit continues from the state saved after the last fitted frame, so it gives
    # the bytes of an uninterrupted run. Frames after it are refitted even when marked
    # (a kill between the mark and the state's write): the same bytes again.
    end_path = out / FIT_END
    last = _restore_fitter(fitter, state_path if state_path.is_file() else end_path, frames)
    if last is not None and any(not manifest.is_done("fit", f) for f in frames if f <= last):
        last = None  # the state is not of this manifest's frames
        fitter = SequenceFitter(cams, model, cfg.fit, keep_states=True, fps=fps, **masks)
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
    # the files, the mark and the state of a frame are written by the writer's thread, in
    # that order (the fsyncs overlap the fit of the next frames)
    with _bar(len(todo), "fit", progress) as bar, FitWriter(out, model) as writer:

        def record(frame: int, state: dict) -> None:
            manifest.mark("fit", frame)
            atomic_write_npz(state_path, False, True, **state)  # flags given: none from **state

        def write(results):
            nonlocal people
            for bodies in results:
                state = fitter.pop_state(bodies.frame)
                assert state is not None  # keep_states=True keeps one per emitted frame
                extra = track_confidences(pending.pop(bodies.frame, {}))
                writer.submit(bodies, extra, functools.partial(record, bodies.frame, state))
                people += len(bodies.people)
                bar.update(1)

        for f in todo:
            if f in starts:
                write(fitter.flush())
                fitter = SequenceFitter(cams, model, cfg.fit, keep_states=True)
            ft = read_tracks_frame(track_file(out / "tracks", f))
            pending[f] = {p.id: p for p in ft.people}
            write(fitter.push(ft))
        write(fitter.flush())
    # Every frame is fitted and marked: nothing to resume. The last state is kept aside for
    # a later run that extends this one to more frames.
    if state_path.is_file():
        state_path.replace(end_path)
    return StageTime("fit", time.perf_counter() - t0, len(todo), people)


# ---- the job --------------------------------------------------------------------------------
def _refined_rig(cfg, cams, out, source, frames, manifest, result, run_masks, say=None) -> list:
    """The cameras the track, fit and export stages use: with ``cfg.refine.refine`` the
    given ones refined on the people of the run's detections ``source`` (or, when the run
    does not track, the rig an earlier run refined), else ``cams``. say: where the lines on
    what moved go (default: the log)."""
    if not cfg.refine.refine:
        return cams
    if "track" in cfg.stage_range():
        tracked = all(manifest.is_done("track", f) for f in frames)
        cams, t, changed = stage_refine(cfg, cams, out, source, frames, not tracked, say)
        result.timings.append(t)
        if changed:  # tracks and fits of an earlier run made with another rig
            log.info("the refined calibration changed: tracks and fits are recomputed")
            for s in ("track", "fit"):
                manifest.reset(s)
            (out / FIT_STATE).unlink(missing_ok=True)
            (out / FIT_END).unlink(missing_ok=True)
    else:  # --from fit / export: the rig the tracks were made with
        cams = refined_cameras(out, cams)
    result.cameras = tuple(cams)
    run_masks.cams = cams
    return cams


def _reuse_export(
    exported: dict | None, export_id: dict, out: Path, result: RunResult, old: dict
) -> bool:
    """Fill ``result`` from the previous export when it was of the same frames and settings
    and nothing was recomputed since (a rerun of a finished run redraws nothing)."""
    if not isinstance(exported, dict):
        return False
    if any(exported.get(k) != v for k, v in export_id.items()):
        return False
    report = exported.get("report")
    if report is not None and not Path(report).is_file():
        return False
    if not all(Path(p).exists() for p in (exported.get("outputs") or {}).values()):
        return False
    result.people = tuple(int(i) for i in exported.get("people") or ())
    result.outputs = dict(exported.get("outputs") or {})
    result.report = None if report is None else Path(report)
    for stage in ("export", "pictures"):
        if stage in old:
            try:
                result.timings.append(StageTime(**old[stage]))
            except TypeError:
                pass
    return True


def _tracked_ids(out: Path, frames: range) -> tuple[int, ...]:
    """Identities in the run's track files (a run stopped before the export)."""
    ids: set[int] = set()
    for f in frames:
        path = track_file(out / "tracks", f)
        if path.is_file():
            ids.update(p.id for p in read_tracks_frame(path).people)
    return tuple(sorted(ids))


def _load_model(cfg: RunConfig) -> BodyModel:
    model = load_body_model(cfg.model)
    if model.num_betas > 10:  # SMPL files with 300 coefficients: fit the first 10
        model = load_body_model(cfg.model, num_betas=10)
    return model


def run_pipeline(
    cfg: RunConfig,
    progress: bool = True,
    engine: Engine | None = None,
    exporter: Exporter | None = None,
    started: float | None = None,
) -> RunResult:
    """Run the stages of ``cfg`` into ``cfg.out``; resumes where an earlier run stopped.

    engine: runs the detect, track and fit stages instead of this process (a distributed
    run, :func:`closecap.pipeline.distributed.run_distributed`, with its own progress
    bars); exporter: runs the export stage (the same files; a distributed run's export
    per time chunk); the input checks and the manifest stay here. started: the
    :func:`time.perf_counter` reading at which the run began, for its ``setup`` row (the
    command line: the process's start, :func:`~closecap.pipeline.timing.process_start`;
    default: now).
    """

    t_begin = time.perf_counter() if started is None else started
    out = Path(cfg.out)
    stages = cfg.stage_range()
    cams = select_cameras(read_calibration(cfg.calib), cfg.cameras, cfg.calib)
    names = [c.name for c in cams]
    paths = view_paths(cfg, names)
    detector = None
    if (
        "detect" in stages
        and cfg.keypoints is None
        and cfg.offsets is None
        and engine is None
        and paths is not None
    ):  # made while the views are probed (the sessions for the calibration's image size)
        detector = DetectorAhead(cfg, (cams[0].width, cams[0].height) if cams else None)
    num_frames = None
    numbers = None
    if paths is not None:
        # Every view checked (readable, same length, image size) before any work is done.
        allow = cfg.allow_truncate or cfg.keypoints is not None or cfg.offsets is not None
        with open_views(paths, names, allow_truncate=allow) as reader:
            cams = fit_cameras_to_images(cams, reader.sizes, reader.paths)
            num_frames = reader.num_frames
        numbers = image_numbers(paths[0]) if cfg.images else None
    source: KeypointSource | DetectedFrames | SyncedDetections
    sync: RunSync | None = None
    synced = None
    if cfg.offsets is not None:
        out.mkdir(parents=True, exist_ok=True)
        with OutputLock(out, "run"):
            synced = synced_run(cfg, cams, out, paths, stages)
        sync, source, _ = synced
        frames = _frame_range(cfg, sync.frames().stop, cfg.offsets)
        frames = range(max(frames.start, sync.frames().start), frames.stop)
        if len(frames) == 0:
            raise InputError(
                f"--frames is outside the frames every view has ({sync.frames().start}:"
                f"{sync.frames().stop})",
                path=cfg.offsets,
                fix="give --frames within them",
            )
        cfg = dataclasses.replace(
            cfg,
            sync_note=sync.text(),
            export=dataclasses.replace(cfg.export, overlays="none"),
            silhouettes=dataclasses.replace(cfg.silhouettes, mode="off"),
        )
        log.info(
            "sync offsets %s; frames %d..%d (reference numbering); overlays and silhouettes "
            "are off (they would show each view's own frames)",
            sync.text(),
            frames.start,
            frames.stop - 1,
        )
    elif cfg.keypoints is not None:
        try:
            source = read_keypoints_dir(cfg.keypoints, names, allow_uneven=cfg.allow_truncate)
        except InputError as err:
            if not err.fix or "--allow-uneven" not in err.fix:
                raise
            raise InputError(
                bare_message(err),
                path=err.path,
                fix="give every view the same frames, or add --allow-truncate to treat "
                "missing frames as empty",
            ) from None
        frames = _frame_range(cfg, len(source), cfg.keypoints)
    else:
        assert paths is not None and num_frames is not None  # videos or images: opened above
        frames = _frame_range(cfg, num_frames, paths[0].parent)
        source = DetectedFrames(out / "keypoints2d", names, num_frames)
    starts = frozenset(segment_starts(numbers, frames))
    if starts:
        assert paths is not None  # image numbers come from image folders
        snapshots = len(starts) == len(frames) - 1
        log.info(
            "%s: %s; warm starts and temporal terms are off across %s",
            paths[0],
            "the images are snapshots (their numbers are not consecutive)"
            if snapshots
            else f"the image numbers jump before frame(s) {sorted(starts)[:5]}",
            "every frame" if snapshots else "those gaps",
        )
        if snapshots:  # a new person cannot be confirmed over frames far apart in time
            cfg = dataclasses.replace(cfg, track=dataclasses.replace(cfg.track, confirm_frames=1))
    if numbers is not None:
        # the tracker re-identifies people across every gap of the image numbers (of all
        # the images, so that a run extended to more frames keeps its track settings)
        gaps = tuple(sorted(segment_starts(numbers, range(len(numbers)))))
        cfg = dataclasses.replace(cfg, track=dataclasses.replace(cfg.track, segment_starts=gaps))
    with OutputLock(out, "run"), contextlib.closing(RunMasks(cfg, cams)) as run_masks:
        manifest = Manifest(out / "manifest.json")
        meta = job_meta(cfg, frames.start)
        if sync is not None:
            meta["track"]["sync"] = sync.as_json()
        for s in check_job(manifest.meta, meta, stages, cfg.redo, out / "manifest.json"):
            manifest.reset(s)
            if s == "fit":
                (out / FIT_STATE).unlink(missing_ok=True)
                (out / FIT_END).unlink(missing_ok=True)
        exported = manifest.meta.get("exported") if not cfg.redo else None
        manifest.meta = json.loads(json.dumps(meta))
        manifest.save()  # the folder holds this job from now on (other commands refuse it)
        # Temporary files of writes cut short by a crash or kill -9 of an earlier run; never
        # in a symlinked folder leading out of OUT (its .tmp-* files are not ours).
        for folder in [out, *(p for p in out.iterdir() if p.is_dir() and not p.is_symlink())]:
            clean_temporaries(folder, root=out)
        if cfg.redo:
            # --from STAGE: redo that stage and everything after it (--from track: the
            # calibration's refinement too).
            for s in stages:
                manifest.reset(s)
            if "fit" in stages:
                (out / FIT_STATE).unlink(missing_ok=True)
                (out / FIT_END).unlink(missing_ok=True)
            if "detect" in stages and cfg.keypoints is None:
                remove_stale((out / "keypoints2d").glob("*/*_keypoints.json"), out)
        old_timings = read_old_timings(out)
        result = RunResult(out=out, num_frames=len(frames), frames=frames, cameras=tuple(cams))
        result.timings.append(StageTime("setup", time.perf_counter() - t_begin, 0))
        bar: Progress = progress
        if (
            progress and engine is None
        ):  # one bar across the stages, its ETA from each stage's measured speed
            work = {s: len(frames) for s in stages}
            if "detect" in work:
                work["detect"] = len(frames) * len(cams) if cfg.keypoints is None else 0
            bar = OverallProgress(work)
        model = None
        if engine is not None:
            said: list[str] = []  # logged after the engine (its input checks fail in one line)
            total = len(source)
            detect_first = "detect" in stages and cfg.keypoints is None
            if detect_first and "track" in stages and cfg.refine.refine:
                # the workers first detect the frames the refinement uses, as in a single
                # process (the same rig, so the same tracks and fits); the detection of the
                # others goes on with the tracking and fitting
                blocks = tuple(refine_frames(frames, cfg.refine.max_frames))
                job = StagesJob(cfg, cams, out, ("detect",), frames, total, starts, manifest, None)
                result.timings += engine(dataclasses.replace(job, detect_only=blocks))
            cams = _refined_rig(
                cfg, cams, out, source, frames, manifest, result, run_masks, said.append
            )
            if "fit" in stages or "export" in stages:
                model = _load_model(cfg)
            job = StagesJob(cfg, cams, out, stages, frames, total, starts, manifest, model)
            result.timings = add_times(result.timings, engine(job))
            for line in said:
                log.info("%s", line)
        detect_here = "detect" in stages and cfg.keypoints is None and engine is None
        if detect_here and sync is not None:
            assert isinstance(source, SyncedDetections)
            wanted = view_frames_needed(sync, frames)
            t = stage_detect_views(cfg, cams, out, wanted)
            before = synced[2] if synced is not None else 0.0  # auto: detection of all frames
            result.timings.append(StageTime("detect", t.seconds + before, t.frames))
        elif detect_here:
            log.info("detect: frames %d..%d of %d views", frames.start, frames.stop - 1, len(cams))
            result.timings.append(stage_detect(cfg, cams, out, bar, detector))
        if engine is None:
            cams = _refined_rig(cfg, cams, out, source, frames, manifest, result, run_masks)
        if "track" in stages and engine is None:
            result.timings.append(stage_track(cfg, cams, out, source, frames, manifest, bar))
        if engine is None and masks_ahead(cfg, stages, frames, manifest, result.timings):
            # the report's masks (the tracks' boxes, the images) while the fit goes on
            run_masks.start_ahead(report_frames(frames))
        if ("fit" in stages or "export" in stages) and model is None:
            model = _load_model(cfg)
        if "fit" in stages and engine is None:
            assert model is not None  # loaded above for the fit stage
            result.timings.append(
                stage_fit(cfg, cams, out, model, frames, manifest, bar, starts, run_masks)
            )
        manifest.save()
        worked = any(t.frames for t in result.timings)  # frames detected, tracked or fitted
        timed = sum(t.seconds for t in result.timings)  # this run's rows ...
        counted = len(result.timings)  # ... and those the export adds after these
        result.timings = keep_timings(result.timings, old_timings)
        reused = False
        if "export" in stages:
            export_id = json.loads(
                json.dumps(
                    {
                        "frames": [frames.start, frames.stop],
                        "settings": json_ready(asdict(cfg.export)),
                        "fps": cfg.fps,
                    }
                )
            )
            reused = not worked and _reuse_export(exported, export_id, out, result, old_timings)
            if reused:
                log.info("export: the outputs of these frames are up to date; kept")
            else:
                log.info("export: %d frames", len(frames))
                assert model is not None  # loaded above for the export stage
                if exporter is None:  # here, in time chunks: memory flat in the take's length
                    if isinstance(bar, OverallProgress):
                        bar.start("export")
                    exporter = chunked_exporter(CHUNK_FRAMES)
                fresh = worked or cfg.redo
                exporter(cfg, cams, out, model, frames, result, run_masks, manifest, fresh)
                manifest.meta["exported"] = {
                    **export_id,
                    "people": list(result.people),
                    "outputs": dict(result.outputs),
                    "report": None if result.report is None else str(result.report),
                }
                manifest.save()
        else:
            result.people = _tracked_ids(out, frames)
        if isinstance(progress, OverallProgress):
            progress.close()
        if not worked and ("export" not in stages or reused):
            # a run that had nothing to do keeps the table of the run that did the work
            result.timings = old_table(old_timings) or result.timings
        elif engine is None:  # the rows of a run in this process add up to its wall time
            timed += sum(t.seconds for t in result.timings[counted:])
            other = time.perf_counter() - t_begin - timed
            result.timings.append(StageTime("other", max(0.0, other), 0))
        atomic_write_json(out / "timings.json", [asdict(t) for t in result.timings], indent=1)
        if not result.people and any(s in stages for s in ("track", "fit", "export")):
            result.note = no_people_reason(source, frames, cams, cfg.track)
    return result
