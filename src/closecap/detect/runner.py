"""Run a detector over every frame of every view and write OpenPose JSON.

Output layout (read back by :func:`closecap.io.read_keypoints_dir`)::

    OUT/<view>/<view>_<frame:012d>_keypoints.json   # COCO-17 + closecap_box/score
    OUT/detect_info.json                            # detector, settings, timings

Views are processed one after another, frames streamed one at a time (never a
whole video in memory), each file written atomically. A rerun skips the frames
whose file exists, so a killed run resumes where it stopped. A frame that fails
to decode writes nothing (it is retried by the next run); a frame with nobody
in it writes an empty ``people`` list.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from closecap.detect.base import Detector
from closecap.io.atomic import atomic_write_json, clean_temporaries
from closecap.io.frames import open_views
from closecap.io.openpose import openpose_name, write_openpose_frame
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


@dataclass(frozen=True)
class DetectSummary:
    """What a run did: per-view stats and wall time (seconds)."""

    views: tuple[ViewStats, ...]
    wall: float

    @property
    def written(self) -> int:
        return sum(v.written for v in self.views)

    def table(self) -> str:
        """Per-image timing summary as Markdown (milliseconds)."""
        rows = ["| view | frames | written | skipped | failed | people/frame | decode ms | "
                "detect ms | write ms | frames/s |", "|---|---|---|---|---|---|---|---|---|---|"]

        def ms(xs):
            return f"{1000 * float(np.mean(xs)):.1f}" if xs else "-"

        for v in self.views:
            total = sum(v.decode) + sum(v.detect) + sum(v.write)
            fps = f"{v.written / total:.1f}" if v.written and total > 0 else "-"
            ppf = f"{v.people / v.written:.2f}" if v.written else "-"
            rows.append(f"| {v.name} | {v.frames} | {v.written} | {v.skipped} | {v.failed} | "
                        f"{ppf} | {ms(v.decode)} | {ms(v.detect)} | {ms(v.write)} | {fps} |")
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
    return Path(out_dir) / view / openpose_name(view, frame)


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", disable=not enabled, dynamic_ncols=True,
                leave=True, smoothing=0.1)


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
        wanted = range(num_frames) if frames is None else sorted(
            {int(i) for i in frames if 0 <= int(i) < num_frames})
        vs = ViewStats(name=name, frames=len(wanted))
        stats.append(vs)
        folder = out_dir / name
        if folder.is_dir():
            clean_temporaries(folder)
        todo = [i for i in wanted if not frame_path(out_dir, name, i).is_file()]
        vs.skipped = len(wanted) - len(todo)
        if not todo:
            log.info("%s: all %d frames already written", name, len(wanted))
            continue
        with open_views([path], [name], allow_truncate=True) as reader, \
                _progress(len(todo), name, progress) as bar:
            for i in todo:
                t0 = time.perf_counter()
                image = reader[i][0]
                t1 = time.perf_counter()
                if image is None:
                    vs.failed += 1
                    bar.update(1)
                    continue
                people = detector.detect(image)
                t2 = time.perf_counter()
                write_openpose_frame(frame_path(out_dir, name, i), rounded(people),
                                     layout=OUTPUT_LAYOUT)
                t3 = time.perf_counter()
                vs.decode.append(t1 - t0)
                vs.detect.append(t2 - t1)
                vs.write.append(t3 - t2)
                vs.written += 1
                vs.people += len(people)
                if on_frame is not None:
                    on_frame(name, i, image, people)
                bar.update(1)
    summary = DetectSummary(views=tuple(stats), wall=time.perf_counter() - t_start)
    record = {
        "detector": getattr(detector, "name", type(detector).__name__),
        "views": list(view_names),
        "num_frames": num_frames,
        "layout": OUTPUT_LAYOUT,
        **(info or {}),
        "last_run": {
            v.name: {"written": v.written, "skipped": v.skipped, "failed": v.failed,
                     "detect_ms_mean": round(1000 * float(np.mean(v.detect)), 2)
                     if v.detect else None}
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
            "to redo them", info_path.parent, ", ".join(f"{k}: {old[k]} -> {info[k]}"
                                                       for k in changed))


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
