"""Run a detector over every frame of every view and write OpenPose JSON.

Output layout (read back by :func:`closecap.io.read_keypoints_dir`)::

    OUT/<view>/<view>_<frame:012d>_keypoints.json   # COCO-17 + closecap_box/score
    OUT/detect_info.json                            # detector, settings, timings

Views are processed one after another, frames streamed one at a time (never a
whole video in memory: a decoding thread reads at most two frames ahead, a writing
thread writes the files, both overlapping detection), each file written atomically.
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
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from closecap.detect.base import Detector
from closecap.io.atomic import atomic_write_json, clean_temporaries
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
    reader, indices: Sequence[int], depth: int = 2
) -> Iterator[tuple[int, np.ndarray | None, float]]:
    """Yield ``(frame, image or None, decode seconds)``, decoding up to ``depth`` frames
    ahead in a thread (OpenCV releases the GIL), so decoding overlaps detection.

    At most ``depth + 1`` frames are in memory. The reader is used by that thread only.
    """
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for i in indices:
                t0 = time.perf_counter()
                image = reader[i][0]
                if not put((i, image, time.perf_counter() - t0)):
                    return
        except BaseException as err:  # noqa: BLE001 - handed to the consumer and re-raised
            put(err)
            return
        put(_DONE)

    thread = threading.Thread(target=work, name="closecap-decode", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is _DONE:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()


class _Writer:
    """Writes OpenPose files in a background thread (the fsync waits overlap detection).

    Leaving the ``with`` block waits for every pending write, also after an error or
    an interrupt, so only complete files and no stray temporaries remain; the first
    write error is re-raised there.
    """

    def __init__(self, stats: ViewStats, max_pending: int = 8):
        self.stats = stats
        self.max_pending = max_pending
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="closecap-write")
        self.pending: list[Future] = []

    def _write(self, path: Path, people: list[Person2D]) -> None:
        t0 = time.perf_counter()
        write_openpose_frame(path, rounded(people), layout=OUTPUT_LAYOUT)
        self.stats.write.append(time.perf_counter() - t0)
        self.stats.written += 1
        self.stats.people += len(people)

    def submit(self, path: Path, people: list[Person2D]) -> None:
        still = []
        for f in self.pending:
            if f.done():
                f.result()  # re-raise a write error as soon as it is seen
            else:
                still.append(f)
        self.pending = still
        if len(self.pending) >= self.max_pending:
            self.pending.pop(0).result()
        self.pending.append(self.pool.submit(self._write, path, people))

    def __enter__(self) -> _Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.pool.shutdown(wait=True)
        for f in self.pending:
            f.result()  # re-raise the first write error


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
) -> DetectSummary:
    """Detect people in every frame of every view and write OpenPose JSON under ``out_dir``.

    paths: per view, a video file or a folder of images; names: view names
        (default: file stem / folder name). All views are checked first (readable,
        same frame count unless ``allow_truncate``; see :func:`closecap.io.open_views`).
    on_frame: optional callback ``(view, frame, image, people)`` after each
        detected frame (e.g. to draw overlays).
    info: extra settings recorded in ``OUT/detect_info.json``.
    frames: frame indices to detect (default: all); indices past the end are ignored.
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    with open_views(paths, names, allow_truncate=allow_truncate) as probe:
        view_names = probe.names
        num_frames = probe.num_frames
        view_paths = probe.paths
    _warn_if_settings_changed(out_dir / "detect_info.json", info or {})
    stats = []
    for name, path in zip(view_names, view_paths, strict=True):
        wanted = (
            range(num_frames)
            if frames is None
            else sorted({int(i) for i in frames if 0 <= int(i) < num_frames})
        )
        vs = ViewStats(name=name, frames=len(wanted))
        stats.append(vs)
        folder = out_dir / path_component(name, "view name")
        if folder.is_dir():
            clean_temporaries(folder)
        todo = [i for i in wanted if not frame_path(out_dir, name, i).is_file()]
        vs.skipped = len(wanted) - len(todo)
        if not todo:
            log.info("%s: all %d frames already written", name, len(wanted))
            continue
        t_view = time.perf_counter()
        with (
            open_views([path], [name], allow_truncate=True) as reader,
            progress_bar(len(todo), name, progress) as bar,
            _Writer(vs) as writer,
            closing(_prefetch(reader, todo)) as decoded,
        ):
            for i, image, decode_s in decoded:
                if image is None:
                    vs.failed += 1
                    bar.update(1)
                    continue
                t1 = time.perf_counter()
                people = detector.detect(image)
                vs.decode.append(decode_s)
                vs.detect.append(time.perf_counter() - t1)
                writer.submit(frame_path(out_dir, name, i), people)
                if on_frame is not None:
                    on_frame(name, i, image, people)
                bar.update(1)
        vs.wall = time.perf_counter() - t_view
    summary = DetectSummary(views=tuple(stats), wall=time.perf_counter() - t_start)
    record = {
        "detector": getattr(detector, "name", type(detector).__name__),
        "views": list(view_names),
        "num_frames": num_frames,
        "layout": OUTPUT_LAYOUT,
        **(info or {}),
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
    atomic_write_json(out_dir / "detect_info.json", record, indent=1)
    return summary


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
    with open_views(paths, names, allow_truncate=allow_truncate) as reader:
        for i, images in reader:
            yield FrameDetections(
                frame=i,
                views=tuple(() if img is None else tuple(detector.detect(img)) for img in images),
            )
