"""Time chunks of a run: the work of one chunk of each stage, and the seams between chunks.

A distributed run (:mod:`closecap.pipeline.distributed`) cuts the run's frames into chunks
of ``size`` frames. Each chunk of a stage is one task, and every function here is what
one task does; none of them needs Ray. The outputs are the files of an unchunked run:

* detection: per (view, chunk), the frames of the chunk (:func:`detect_chunk`);
* tracking: per chunk, the tracker starts ``overlap`` frames before the chunk (its warm-up)
  and writes the chunk's frames under chunk-local identities into a staging folder
  (:func:`track_chunk`); :class:`Stitcher` then gives them the run's identities, in chunk
  order, by the 3D skeletons of the overlap (the previous chunk's last frames, which this
  chunk's tracker saw in its warm-up), by re-identification of people lost for longer
  than the warm-up, and new identities in order of appearance (:func:`relabel_chunk`);
* fitting: per chunk, a fitter that continues from the state the fit of the chunk before
  left (every person's shape, estimated once over the take's shape window, latest fits,
  speeds, the floor; :meth:`SequenceFitter.state_arrays`), with the frames it still held
  back in a shape window (:func:`fit_chunk`): the fits are those of an unchunked fitter,
  and the chain of fits runs while other workers detect and track later chunks.

Frames of the warm-ups are computed twice (once by each chunk) and written once.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from closecap import detect as detect_pkg  # detector chosen at call time (tests swap it)
from closecap.body import BodyModel
from closecap.cameras import Camera
from closecap.detect.runner import ViewStats, detect_view_frames
from closecap.fit.outputs import FitWriter, track_confidences
from closecap.fit.sequence import SequenceFitter
from closecap.io.atomic import atomic_write_npz, clean_temporaries
from closecap.io.keypoints import read_keypoints_dir
from closecap.pipeline.config import RunConfig
from closecap.pipeline.inputs import DetectedFrames, run_fps, view_images, view_paths
from closecap.pipeline.masks import RunMasks, fit_masks
from closecap.track import track_sequence
from closecap.track.config import TrackConfig
from closecap.track.hungarian import assign_min_cost
from closecap.track.records import read_tracks_frame, track_file, write_tracks_frame
from closecap.track.skeleton import bone_lengths, keypoint_distance, pelvis
from closecap.track.tracks3d import signature_distance
from closecap.types import FrameTracks

CHUNK_FRAMES = 500  # default frames per chunk
CHUNK_OVERLAP = 30  # default frames of warm-up before a chunk (tracking and fitting)
FIT_FOLDERS = ("smpl", "keypoints3d", "diagnostics")  # what a fit task writes (write_fit_frame)
STAGING = ".chunks"  # OUT/.chunks: chunk-local tracks until they are stitched (then removed)


@dataclass(frozen=True)
class Chunk:
    """Frames ``start .. stop-1`` written by this chunk; ``warm .. start-1`` its warm-up."""

    index: int
    start: int
    stop: int
    warm: int

    @property
    def frames(self) -> range:
        return range(self.start, self.stop)


def plan_chunks(frames: range, size: int, overlap: int) -> list[Chunk]:
    """The chunks of ``frames``: ``size`` frames each (the last one may be shorter), each
    after the first warmed up over the ``overlap`` frames before it (at most ``size``)."""
    size = max(1, int(size))
    overlap = max(0, min(int(overlap), size))
    out = []
    for i, a in enumerate(range(frames.start, frames.stop, size)):
        out.append(Chunk(i, a, min(a + size, frames.stop), max(frames.start, a - overlap)))
    return out


def staging_dir(out: Path, chunk: Chunk) -> Path:
    return Path(out) / STAGING / f"tracks-{chunk.index:06d}"


def remove_staging(out: Path) -> None:
    shutil.rmtree(Path(out) / STAGING, ignore_errors=True)


# ---- detection --------------------------------------------------------------------------------
def detect_chunk(
    cfg: RunConfig,
    cams: Sequence[Camera],
    view: int,
    chunk: Chunk,
    out: Path,
    frames: Sequence[int] | None = None,
) -> tuple[str, ViewStats]:
    """Detect the frames of ``chunk`` in view ``view`` (``frames``: only these of them, e.g.
    those the calibration's refinement needs first; frames already written are skipped);
    returns the detector's name and the :class:`ViewStats`. The detector runs on one thread
    (a task has one core)."""
    names = [c.name for c in cams]
    paths = view_paths(cfg, names)
    assert paths is not None  # the detect stage runs on videos or images
    detector = chunk_detector(cfg)
    wanted = chunk.frames if frames is None else frames
    stats = detect_view_frames(paths[view], names[view], wanted, detector, out / "keypoints2d")
    return getattr(detector, "name", type(detector).__name__), stats


_DETECTORS: dict[tuple, object] = {}  # per worker process: loading the graph takes seconds


def chunk_detector(cfg: RunConfig):
    """The run's detector on one thread, loaded once per (worker) process."""
    d = cfg.detect
    key = (d.backend, str(d.weights), d.conf, d.long_side, d.precision)
    if key not in _DETECTORS:
        _DETECTORS.clear()
        _DETECTORS[key] = detect_pkg.create_detector(
            d.backend,
            d.weights,
            detect_pkg.DetectConfig(conf=d.conf, long_side=d.long_side),
            threads=1,
            precision=d.precision,
        )
    return _DETECTORS[key]


def stats_of(views: Sequence[str], parts: Sequence[ViewStats]) -> list[ViewStats]:
    """Per view, the sum of the per-chunk stats ``parts`` (for ``detect_info.json``)."""
    total = {n: ViewStats(name=n) for n in views}
    for p in parts:
        t = total[p.name]
        t.frames += p.frames
        t.written += p.written
        t.skipped += p.skipped
        t.failed += p.failed
        t.people += p.people
        t.detect += p.detect
        t.wall += p.wall
    return list(total.values())


# ---- tracking ---------------------------------------------------------------------------------
def run_source(cfg: RunConfig, names: Sequence[str], num_frames: int, out: Path):
    """The run's 2D detections by frame (keypoint files, or the detect stage's outputs)."""
    if cfg.keypoints is not None:
        return read_keypoints_dir(cfg.keypoints, list(names), allow_uneven=cfg.allow_truncate)
    return DetectedFrames(out / "keypoints2d", names, num_frames)


@dataclass
class TrackSummary:
    """What stitching needs of a tracked chunk, in its local identities.

    head / tail: per local id, per frame, the (K, 4) skeleton in the warm-up / in the
    chunk's last ``overlap`` frames; first / last: per local id present in the chunk, its
    first and last frame and skeleton there (``(frame, (K, 4))``); people: person-frames.
    """

    head: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)
    tail: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)
    first: dict[int, tuple[int, np.ndarray]] = field(default_factory=dict)
    last: dict[int, tuple[int, np.ndarray]] = field(default_factory=dict)
    people: int = 0


def track_chunk(
    cfg: RunConfig,
    cams: Sequence[Camera],
    chunk: Chunk,
    overlap: int,
    num_frames: int,
    out: Path,
) -> TrackSummary:
    """Track frames ``chunk.warm .. chunk.stop-1`` and write the chunk's own frames with
    chunk-local identities into :func:`staging_dir`; returns the :class:`TrackSummary`."""
    names = [c.name for c in cams]
    source = run_source(cfg, names, num_frames, out)
    frames = range(chunk.warm, chunk.stop)
    images = view_images(cfg, names, frames) if cfg.track.mode == "paper" else None
    stage = staging_dir(out, chunk)
    summary = TrackSummary()
    tail_from = max(chunk.start, chunk.stop - overlap)
    for ft in track_sequence((source[i] for i in frames), cams, cfg.track, images):
        f = ft.frame
        for p in ft.people:
            k3 = np.asarray(p.keypoints3d, float)
            if f < chunk.start:
                summary.head.setdefault(p.id, {})[f] = k3
                continue
            summary.first.setdefault(p.id, (f, k3))
            summary.last[p.id] = (f, k3)
            if f >= tail_from:
                summary.tail.setdefault(p.id, {})[f] = k3
        if f >= chunk.start:
            write_tracks_frame(stage, ft, names)
            summary.people += len(ft.people)
    return summary


class Stitcher:
    """The run's identities for chunk-local ones, chunk after chunk (module docstring).

    State (small, kept in the manifest between runs): ``next_id``; per identity its last
    frame and skeleton (``known``); the previous chunk's tail skeletons under the run's
    identities (``tail``).
    """

    def __init__(self, config: TrackConfig, state: dict | None = None):
        self.config = config
        self.next_id = 0
        self.known: dict[int, tuple[int, np.ndarray]] = {}
        self.tail: dict[int, dict[int, np.ndarray]] = {}
        if state:
            self.next_id = int(state["next_id"])
            self.known = {int(k): (int(f), np.array(x)) for k, (f, x) in state["known"].items()}
            self.tail = {
                int(k): {int(f): np.array(x) for f, x in v.items()}
                for k, v in state["tail"].items()
            }

    def state(self) -> dict:
        """The state as JSON-ready lists (see :meth:`__init__`)."""
        return {
            "next_id": self.next_id,
            "known": {str(k): [f, np.round(x, 6).tolist()] for k, (f, x) in self.known.items()},
            "tail": {
                str(k): {str(f): np.round(x, 6).tolist() for f, x in v.items()}
                for k, v in self.tail.items()
            },
        }

    def stitch(self, chunk: Chunk, s: TrackSummary) -> dict[int, int]:
        """The run's identity of every local identity present in ``chunk`` (``s``)."""
        cfg = self.config
        mapping: dict[int, int] = {}
        local = sorted(s.first, key=lambda i: (s.first[i][0], i))
        # 1. the same person in the overlap: mean keypoint distance over the shared frames
        gids = sorted(self.tail)
        cand = [i for i in local if i in s.head]
        if gids and cand:
            cost = np.full((len(cand), len(gids)), np.inf)
            for r, lid in enumerate(cand):
                for c, gid in enumerate(gids):
                    shared = sorted(set(s.head[lid]) & set(self.tail[gid]))
                    if shared:
                        a = np.stack([s.head[lid][f] for f in shared])
                        b = np.stack([self.tail[gid][f] for f in shared])
                        d = np.diagonal(keypoint_distance(a, b))
                        d = d[np.isfinite(d)]
                        if len(d):
                            cost[r, c] = float(d.mean())
            for r, c in assign_min_cost(cost, cfg.max_track_distance):
                mapping[cand[r]] = gids[c]
        # 2. people lost before the warm-up that come back: position and bone lengths, as
        # the tracker re-identifies them
        free = [i for i in local if i not in mapping]
        taken = set(mapping.values())
        lost = [g for g, (f, _) in sorted(self.known.items()) if g not in taken and f < chunk.warm]
        if free and lost:
            pa = pelvis(np.stack([s.first[i][1] for i in free]))
            pb = pelvis(np.stack([self.known[g][1] for g in lost]))
            cost = np.full((len(free), len(lost)), np.inf)
            for r, lid in enumerate(free):
                f0 = s.first[lid][0]
                gap = np.array([f0 - self.known[g][0] for g in lost], float)
                gate = np.minimum(cfg.reid_distance + cfg.reid_speed * gap, 3 * cfg.reid_distance)
                dpos = np.linalg.norm(pa[r] - pb, axis=-1) / gate
                sig = (
                    signature_distance(
                        bone_lengths(s.first[lid][1][None]),
                        np.stack([bone_lengths(self.known[g][1][None])[0] for g in lost]),
                    )[0]
                    / cfg.reid_bone_tolerance
                )
                ok = (dpos < 1) & (sig < 1) & (gap <= cfg.max_lost_frames)
                cost[r] = np.where(ok, dpos + sig, np.inf)
            cost = np.nan_to_num(cost, nan=np.inf)
            for r, c in assign_min_cost(cost, np.inf):
                mapping[free[r]] = lost[c]
        # 3. new people, in order of appearance
        for lid in local:
            if lid not in mapping:
                mapping[lid] = self.next_id
                self.next_id += 1
        for lid, gid in mapping.items():
            f, x = s.last[lid]
            self.known[gid] = (f, x)
        self.tail = {mapping[lid]: v for lid, v in s.tail.items() if lid in mapping}
        return mapping


def relabel_chunk(out: Path, chunk: Chunk, mapping: dict[int, int], names: Sequence[str]) -> None:
    """Write the chunk's staged tracks into ``OUT/tracks`` under the run's identities."""
    stage = staging_dir(out, chunk)
    for f in chunk.frames:
        ft = read_tracks_frame(track_file(stage, f))
        people = sorted(
            (_with_id(p, mapping[p.id]) for p in ft.people),
            key=lambda p: p.id,
        )
        write_tracks_frame(out / "tracks", FrameTracks(frame=f, people=tuple(people)), list(names))
    shutil.rmtree(stage, ignore_errors=True)


def _with_id(person, pid: int):
    return dataclasses.replace(person, id=int(pid))


# ---- fitting ----------------------------------------------------------------------------------
def fit_state_file(out: Path, plan: str, chunk: Chunk) -> Path:
    """Where the fit of ``chunk`` leaves the fitter's state for the next chunk."""
    return Path(out) / STAGING / f"fit-{plan}-{chunk.index:06d}.npz"


class _LazyMasks:
    """The run's masks for the fitter's shape windows, opened on the first frame asked
    (most chunks have no shape window: they never open the videos)."""

    def __init__(self, cfg: RunConfig, cams: Sequence[Camera], out: Path):
        self.cfg, self.cams, self.out = cfg, cams, out
        self.run_masks: RunMasks | None = None
        self.fn = None

    def __call__(self, frame: int):
        if self.run_masks is None:
            self.run_masks = RunMasks(self.cfg, self.cams)
            self.fn = fit_masks(self.run_masks, self.cfg, self.cams, self.out).get("masks")
        return None if self.fn is None else self.fn(frame)

    def close(self) -> None:
        if self.run_masks is not None:
            self.run_masks.close()


def _fitter(cfg, cams, model, masks: _LazyMasks, first: bool) -> SequenceFitter:
    """The fitter of a stretch of frames as ``stage_fit`` makes it: the first with the
    run's frame rate and masks, the ones after a time gap of an image folder without."""
    if not first:
        return SequenceFitter(cams, model, cfg.fit)
    sil = cfg.silhouettes
    extra: dict = {"masks": masks, "silhouette_weight": sil.weight} if sil.mode == "shape" else {}
    if sil.limbs > 0 and sil.mode in ("shape", "auto"):  # every frame's limbs
        extra = {"silhouette_weight": 0.0, **extra, "masks": masks}
        extra["frame_silhouette_weight"] = sil.limbs
    fps = run_fps(cfg, cams)
    return SequenceFitter(cams, model, cfg.fit, fps=fps, **extra)


def fit_chunk(
    cfg: RunConfig,
    cams: Sequence[Camera],
    model: BodyModel,
    chunk: Chunk,
    frames: range,
    starts: frozenset[int],
    out: Path,
    previous: Path | None,
    state: Path,
    end_state: bool,
) -> tuple[list[int], int]:
    """Fit the frames of ``chunk``, continuing the fitter of the chunk before it from its
    state file ``previous`` (None: the run's first chunk), so that the fits are those of
    an unchunked fitter; frames it holds back in a shape window go on with the next chunk.

    Writes the fitter's state after the chunk to ``state`` (with the held-back frames), and
    with ``end_state`` also ``OUT/fit_end.npz`` (a later run may extend the fit). Returns
    the frames written (the held-back frames of the previous chunk and the chunk's own,
    but those this chunk holds back) and the people-frames fitted.
    """
    # a retried task (its worker killed while the writer's thread wrote a file) finds the
    # killed one's temporary files; the chain runs one fit task at a time: none is another's
    for folder in FIT_FOLDERS:
        clean_temporaries(Path(out) / folder, root=out)
    masks = _LazyMasks(cfg, cams, out)
    first = not any(frames.start < s < chunk.start for s in starts)
    fitter = _fitter(cfg, cams, model, masks, first)
    todo = list(chunk.frames)
    if previous is not None:
        with np.load(previous) as arrays:
            held = [int(f) for f in arrays["held"]]
            fitter.restore_state({k: arrays[k] for k in arrays.files if k != "held"})
        todo = held + todo
    written: list[int] = []
    people = 0
    last = None
    tracked: dict[int, FrameTracks] = {}  # the frames pushed and not yet written
    # the files are written (and fsync-ed) by the writer's thread while the next frames are
    # fitted; the chunk's frames are recorded by the driver once this task has returned
    try:
        with FitWriter(out, model) as writer:
            for f in todo:
                results = []
                if f in starts and f >= chunk.start:
                    results += fitter.flush()
                    fitter = _fitter(cfg, cams, model, masks, False)
                tracked[f] = read_tracks_frame(track_file(out / "tracks", f))
                results += fitter.push(tracked[f])
                if end_state and f == todo[-1]:
                    results += fitter.flush()
                for bodies in results:
                    ft = tracked.pop(bodies.frame, None) or read_tracks_frame(
                        track_file(out / "tracks", bodies.frame)
                    )
                    writer.submit(bodies, track_confidences({p.id: p for p in ft.people}))
                    written.append(bodies.frame)
                    people += len(bodies.people)
                    last = bodies.frame
    finally:
        masks.close()
    held_now = [tr.frame for tr, _ in fitter.buffer]
    arrays = fitter.state_arrays(last if last is not None else chunk.start - 1)
    atomic_write_npz(state, False, True, held=np.array(held_now, np.int64), **arrays)
    if end_state:
        atomic_write_npz(out / "fit_end.npz", False, True, **arrays)
    return written, people
