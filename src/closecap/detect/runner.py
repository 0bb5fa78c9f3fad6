"""Run a detector over every frame of every view and write OpenPose JSON.

Output layout (read back by :func:`closecap.io.read_keypoints_dir`)::

    OUT/<view>/<view>_<frame:012d>_keypoints.json   # COCO-17 + closecap_box/score
    OUT/detect_info.json                            # detector, settings, timings

A detector with ``detect_batch`` (the onnx one) gets the views of one frame as
one batch, frame after frame; one with ``detect_stream`` (the onnx one with crops,
:mod:`closecap.detect.stream`) gets them with the frame index, each view continuing its
stream (a frame skipped because its file exists restarts it); one with ``push`` (keyframes,
:mod:`closecap.detect.keyframes`) settles frames late, in any order, and is flushed at
the end; any other detector runs view after view. Frames
stream (never a whole video in memory: a decoding thread reads at most two frames
ahead, a writing thread writes the files, both overlapping detection), each file
written atomically.
A rerun skips the frames whose file exists, so a killed run resumes where it
stopped. A frame that fails to decode writes nothing (it is retried by the next
run); a frame with nobody in it writes an empty ``people`` list.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, closing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from closecap.detect.base import Detector
from closecap.detect.keyframes import Ready
from closecap.io.atomic import atomic_write_json, clean_temporaries
from closecap.io.background import OrderedWriter
from closecap.io.frames import open_views
from closecap.io.naming import path_component
from closecap.io.openpose import openpose_name, write_openpose_frame
from closecap.io.progress import progress_bar
from closecap.types import FrameDetections, Person2D

log = logging.getLogger(__name__)

OUTPUT_LAYOUT = "coco17"


@dataclass
class ViewStats:
    """Per-view counters and per-image times (seconds) of one run."""

    name: str
    frames: int = 0
    written: int = 0
    skipped: int = 0
    failed: int = 0
    people: int = 0
    decode: list[float] = field(default_factory=list)
    detect: list[float] = field(default_factory=list)
    write: list[float] = field(default_factory=list)
    wall: float = 0.0  # seconds spent on this view (decode, detect and write overlap)


@dataclass(frozen=True)
class DetectSummary:
    """What a run did: per-view stats and wall time (seconds)."""

    views: tuple[ViewStats, ...]
    wall: float

    @property
    def written(self) -> int:
        return sum(v.written for v in self.views)

    def table(self) -> str:
        """Per-image timing summary as Markdown: mean ms per image of each step (decoding
        and writing run in their own threads, overlapping detection) and frames/s of the view."""
        rows = [
            "| view | frames | written | skipped | failed | people/frame | decode ms | "
            "detect ms | write ms | frames/s |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]

        def ms(xs):
            return f"{1000 * float(np.mean(xs)):.1f}" if xs else "-"

        for v in self.views:
            fps = f"{v.written / v.wall:.1f}" if v.written and v.wall > 0 else "-"
            ppf = f"{v.people / v.written:.2f}" if v.written else "-"
            rows.append(
                f"| {v.name} | {v.frames} | {v.written} | {v.skipped} | {v.failed} | "
                f"{ppf} | {ms(v.decode)} | {ms(v.detect)} | {ms(v.write)} | {fps} |"
            )
        return "\n".join(rows)


def rounded(people: Sequence[Person2D]) -> list[Person2D]:
    """Copies for writing: pixels to 0.01, confidences and scores to 1e-4 (halves the JSON)."""
    out = []
    for p in people:
        kp = np.array(p.keypoints, dtype=float)
        kp[:, :2] = np.round(kp[:, :2], 2)
        kp[:, 2] = np.round(kp[:, 2], 4)
        box = None if p.box is None else np.round(np.asarray(p.box, dtype=float), 2)
        out.append(Person2D(keypoints=kp, box=box, score=round(float(p.score), 4)))
    return out


def frame_path(out_dir: str | Path, view: str, frame: int) -> Path:
    """``OUT/<view>/<view>_<frame:012d>_keypoints.json``."""
    return Path(out_dir) / path_component(view, "view name") / openpose_name(view, frame)


_DONE = object()


def _prefetch(
    load: Callable[[object], object], items: Sequence, depth: int = 2
) -> Iterator[tuple[object, object, float]]:
    """Yield ``(item, load(item), seconds)``, loading up to ``depth`` items ahead in a
    thread (OpenCV decodes without the GIL), so decoding overlaps detection.

    At most ``depth + 1`` loaded items are in memory. ``load`` runs in that thread only.
    """
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(entry) -> bool:
        while not stop.is_set():
            try:
                q.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in items:
                t0 = time.perf_counter()
                loaded = load(item)
                if not put((item, loaded, time.perf_counter() - t0)):
                    return
        except BaseException as err:  # noqa: BLE001 - handed to the consumer and re-raised
            put(err)
            return
        put(_DONE)

    thread = threading.Thread(target=work, name="closecap-decode", daemon=True)
    thread.start()
    try:
        while True:
            entry = q.get()
            if entry is _DONE:
                return
            if isinstance(entry, BaseException):
                raise entry
            yield entry
    finally:
        stop.set()
        thread.join()


class _Writer:
    """Writes OpenPose files in a background thread (the fsync waits overlap detection).

    Leaving the ``with`` block waits for every pending write, also after an error or
    an interrupt, so only complete files and no stray temporaries remain; the first
    write error is re-raised there. ``submit`` counts into ``stats`` or the one given.
    """

    def __init__(self, stats: ViewStats | None = None, max_pending: int = 8):
        self.stats = stats
        self.writer = OrderedWriter(max_pending, "closecap-write")

    def _write(self, path: Path, people: list[Person2D], stats: ViewStats) -> None:
        t0 = time.perf_counter()
        write_openpose_frame(path, rounded(people), layout=OUTPUT_LAYOUT)
        stats.write.append(time.perf_counter() - t0)
        stats.written += 1
        stats.people += len(people)

    def submit(self, path: Path, people: list[Person2D], stats: ViewStats | None = None) -> None:
        stats = stats or self.stats
        assert stats is not None, "a _Writer without stats needs them per submit"
        self.writer.submit(self._write, path, people, stats)

    def __enter__(self) -> _Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.writer.close()  # waits for every pending write; re-raises the first error


def detect_views(
    paths: Sequence[str | Path],
    detector: Detector,
    out_dir: str | Path,
    names: Sequence[str] | None = None,
    allow_truncate: bool = False,
    progress: bool = True,
    on_frame: Callable[[str, int, np.ndarray, list[Person2D]], None] | None = None,
    info: dict | None = None,
    frames: Sequence[int] | None = None,
    batch: bool = True,
) -> DetectSummary:
    """Detect people in every frame of every view and write OpenPose JSON under ``out_dir``.

    paths: per view, a video file or a folder of images; names: view names
        (default: file stem / folder name). All views are checked first (readable,
        same frame count unless ``allow_truncate``; see :func:`closecap.io.open_views`).
    on_frame: optional callback ``(view, frame, image, people)`` after each
        detected frame (e.g. to draw overlays).
    info: extra settings recorded in ``OUT/detect_info.json``.
    frames: frame indices to detect (default: all); indices past the end are ignored.
    batch: run the views of a frame as one ``detector.detect_batch`` call when the
        detector has one (the files are the same as view by view; each view's
        ``wall`` is then the whole run's).
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    with open_views(paths, names, allow_truncate=allow_truncate) as probe:
        view_names = probe.names
        num_frames = probe.num_frames
        view_paths = probe.paths
    _warn_if_settings_changed(out_dir / "detect_info.json", info or {})
    wanted = (
        range(num_frames)
        if frames is None
        else sorted({int(i) for i in frames if 0 <= int(i) < num_frames})
    )
    stats = [ViewStats(name=name, frames=len(wanted)) for name in view_names]
    todo = []
    for vs in stats:
        folder = out_dir / path_component(vs.name, "view name")
        if folder.is_dir():
            clean_temporaries(folder)
        todo.append([i for i in wanted if not frame_path(out_dir, vs.name, i).is_file()])
        vs.skipped = len(wanted) - len(todo[-1])
        if not todo[-1]:
            log.info("%s: all %d frames already written", vs.name, len(wanted))
    batched = callable(getattr(detector, "detect_batch", None))
    run = _by_frame if batch and (batched or _streams(detector)) else _by_view
    run(view_paths, stats, todo, detector, out_dir, progress, on_frame)
    summary = DetectSummary(views=tuple(stats), wall=time.perf_counter() - t_start)
    name = getattr(detector, "name", type(detector).__name__)
    passes = detector.counts.as_dict() if _streams(detector) else None
    record = detect_record(name, stats, num_frames, info, passes)
    atomic_write_json(out_dir / "detect_info.json", record, indent=1)
    return summary


def detect_view_frames(
    path: str | Path, name: str, frames: Sequence[int], detector: Detector, out_dir: str | Path
) -> ViewStats:
    """Detect ``frames`` of one view (a video file or image folder ``path``) and write each
    frame's OpenPose JSON under ``out_dir/<name>/`` (atomically, the files of
    :func:`detect_views`); frames already written are skipped.

    Unlike :func:`detect_views` it neither removes temporary files of the view's folder nor
    writes ``detect_info.json``: many calls may run at once on one view (the time chunks of
    a distributed run, :mod:`closecap.pipeline.distributed`), and the caller writes it.
    """
    vs = ViewStats(name=name, frames=len(frames))
    todo = [int(i) for i in frames if not frame_path(out_dir, name, int(i)).is_file()]
    vs.skipped = len(frames) - len(todo)
    if todo:
        _by_view([Path(path)], [vs], [todo], detector, Path(out_dir), False, None)
    return vs


def detect_record(
    detector: str,
    stats: Sequence[ViewStats],
    num_frames: int,
    info=None,
    passes: dict | None = None,
) -> dict:
    """The content of ``detect_info.json``: the ``detector``'s name, per-view ``stats`` and,
    for a per-view stream (``--detect-every``, crops), how many passes of each kind ran."""
    return {
        "detector": detector,
        "views": [v.name for v in stats],
        "num_frames": num_frames,
        "layout": OUTPUT_LAYOUT,
        **(info or {}),
        **({"passes": passes} if passes is not None else {}),
        "last_run": {
            v.name: {
                "written": v.written,
                "skipped": v.skipped,
                "failed": v.failed,
                "detect_ms_mean": round(1000 * float(np.mean(v.detect)), 2) if v.detect else None,
            }
            for v in stats
        },
    }


def _by_view(view_paths, stats, todo, detector, out_dir, progress, on_frame) -> None:
    """One view after another, ``detector.detect`` per image."""
    for path, vs, frames in zip(view_paths, stats, todo, strict=True):
        if not frames:
            continue
        name = vs.name
        t_view = time.perf_counter()
        with (
            open_views([path], [name], allow_truncate=True) as reader,
            progress_bar(len(frames), name, progress) as bar,
            _Writer(vs) as writer,
            closing(_prefetch(lambda i, r=reader: r[i][0], frames)) as decoded,
        ):
            for i, image, decode_s in decoded:
                if image is None:
                    vs.failed += 1
                    bar.update(1)
                    continue
                t1 = time.perf_counter()
                if _lags(detector):
                    ready = detector.push(i, [name], [image])  # type: ignore[attr-defined]
                elif _streams(detector):
                    ready = [Ready(i, name, image, detector.detect_stream(i, [name], [image])[0])]  # type: ignore[attr-defined]
                else:
                    ready = [Ready(i, name, image, detector.detect(image))]
                vs.decode.append(decode_s)
                vs.detect.append(time.perf_counter() - t1)
                for f, _, img, people, _ in ready:
                    writer.submit(frame_path(out_dir, name, f), people)
                    if on_frame is not None:
                        on_frame(name, f, img, people)
                bar.update(1)
            if _lags(detector):
                for f, _, img, people, _ in detector.flush():  # type: ignore[attr-defined]
                    writer.submit(frame_path(out_dir, name, f), people)
                    if on_frame is not None:
                        on_frame(name, f, img, people)
        vs.wall = time.perf_counter() - t_view


def _by_frame(view_paths, stats, todo, detector, out_dir, progress, on_frame) -> None:
    """Frame after frame, the views still missing that frame as one ``detect_batch`` call."""
    need: dict[int, list[int]] = {}
    for v, frames in enumerate(todo):
        for i in frames:
            need.setdefault(i, []).append(v)
    items = sorted(need.items())
    if not items:
        return
    t_run = time.perf_counter()
    with ExitStack() as stack:
        readers = [
            stack.enter_context(open_views([p], [vs.name], allow_truncate=True))
            for p, vs in zip(view_paths, stats, strict=True)
        ]

        def load(item):
            i, views = item
            return [readers[v][i][0] for v in views]

        label = stats[0].name if len(stats) == 1 else f"{len(stats)} views"
        bar = stack.enter_context(progress_bar(len(items), label, progress))
        writer = stack.enter_context(_Writer())
        decoded = stack.enter_context(closing(_prefetch(load, items)))
        for (i, views), images, decode_s in decoded:
            ok = [(v, img) for v, img in zip(views, images, strict=True) if img is not None]
            for v, img in zip(views, images, strict=True):
                if img is None:
                    stats[v].failed += 1
            t1 = time.perf_counter()
            if _lags(detector):
                ready = detector.push(i, [v for v, _ in ok], [img for _, img in ok])
            else:
                found = _detect_frame(detector, i, [v for v, _ in ok], [img for _, img in ok])
                ready = [Ready(i, v, img, f) for (v, img), f in zip(ok, found, strict=True)]
            per_image = (time.perf_counter() - t1) / max(1, len(ok))
            for v, _ in ok:
                stats[v].decode.append(decode_s / len(views))
                stats[v].detect.append(per_image)
            for f, v, img, people, _ in ready:
                writer.submit(frame_path(out_dir, stats[v].name, f), people, stats[v])
                if on_frame is not None:
                    on_frame(stats[v].name, f, img, people)
            bar.update(1)
        if _lags(detector):
            for f, v, img, people, _ in detector.flush():
                writer.submit(frame_path(out_dir, stats[v].name, f), people, stats[v])
                if on_frame is not None:
                    on_frame(stats[v].name, f, img, people)
    wall = time.perf_counter() - t_run
    for vs, frames in zip(stats, todo, strict=True):
        if frames:
            vs.wall = wall


def _lags(detector) -> bool:
    """True for a detector that settles frames late (``push`` and ``flush``: keyframes)."""
    return callable(getattr(detector, "push", None)) and callable(getattr(detector, "flush", None))


def _streams(detector) -> bool:
    """True for a detector that runs each view as a stream (``detect_stream``)."""
    return callable(getattr(detector, "detect_stream", None))


def _detect_frame(detector, frame: int, views: list[int], images: list) -> list[list[Person2D]]:
    """People in the images of views ``views`` at ``frame``: ``detect_stream`` (each view
    continuing its stream) when the detector has one, else one ``detect_batch`` call."""
    if not images:
        return []
    if _streams(detector):
        return detector.detect_stream(frame, views, images)
    return detector.detect_batch(images)


def _warn_if_settings_changed(info_path: Path, info: dict) -> None:
    """Warn when an earlier run into the same folder used other detector settings."""
    if not info or not info_path.is_file():
        return
    try:
        old = json.loads(info_path.read_text())
    except (OSError, ValueError):
        return
    changed = sorted(k for k in info if k in old and old[k] != info[k])
    if changed:
        log.warning(
            "%s: frames already written with other settings (%s) are kept; delete the folder "
            "to redo them",
            info_path.parent,
            ", ".join(f"{k}: {old[k]} -> {info[k]}" for k in changed),
        )


def detect_sequence(
    paths: Sequence[str | Path],
    detector: Detector,
    names: Sequence[str] | None = None,
    allow_truncate: bool = False,
) -> Iterator[FrameDetections]:
    """Detections of all views frame by frame, in memory (for the pipeline).

    Yields FrameDetections whose ``views[v]`` are the people of view v (an
    empty tuple where a frame failed to decode).
    """
    if _lags(detector):
        yield from _lagged_sequence(paths, detector, names, allow_truncate)
        return
    batched = callable(getattr(detector, "detect_batch", None)) or _streams(detector)
    with open_views(paths, names, allow_truncate=allow_truncate) as reader:
        for i, images in reader:
            views = [v for v, img in enumerate(images) if img is not None]
            ok = [images[v] for v in views]
            found = iter(
                _detect_frame(detector, i, views, ok)
                if batched
                else [detector.detect(x) for x in ok]
            )
            yield FrameDetections(
                frame=i,
                views=tuple(() if img is None else tuple(next(found)) for img in images),
            )


def _lagged_sequence(paths, detector, names, allow_truncate) -> Iterator[FrameDetections]:
    """:func:`detect_sequence` for a detector that settles frames late (``push``): a frame
    is yielded once all its views are settled (a view that failed to decode: empty)."""
    held: dict[int, dict[int, list[Person2D]]] = {}
    expected: dict[int, int] = {}
    num_views = 0

    def complete(upto: int | None) -> Iterator[FrameDetections]:
        for i in sorted(held):
            if upto is not None and (i > upto or len(held[i]) < expected[i]):
                return
            got = held.pop(i)
            yield FrameDetections(
                frame=i, views=tuple(tuple(got.get(v, ())) for v in range(num_views))
            )

    with open_views(paths, names, allow_truncate=allow_truncate) as reader:
        for i, images in reader:
            num_views = len(images)
            views = [v for v, img in enumerate(images) if img is not None]
            held[i] = {}
            expected[i] = len(views)
            for f, v, _, people, _ in detector.push(i, views, [images[v] for v in views]):
                held[f][v] = list(people)
            yield from complete(i)
    for f, v, _, people, _ in detector.flush():
        held[f][v] = list(people)
    yield from complete(None)
