"""The input of a ``closecap run``: which camera gets which view, at which image size, and
which frames exist.

Frame numbers are frame numbers everywhere: frame ``f`` of a run is frame ``f`` of every
video (the ``f``-th image of every image folder), its detections are
``keypoints2d/<view>/<view>_<f:012d>_keypoints.json``, its tracks ``tracks/tracks_<f>.json``
and its fit ``smpl/<f>.json``, whatever ``--frames`` range the run covers.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from closecap.cameras import Camera
from closecap.detect.runner import frame_path
from closecap.errors import CloseCapError, InputError
from closecap.io.frames import IMAGE_SUFFIXES, find_view_paths, open_views
from closecap.io.naming import match_names, natural_sorted
from closecap.io.openpose import read_openpose_frame
from closecap.pipeline.config import RunConfig
from closecap.types import FrameDetections

log = logging.getLogger(__name__)

_NUMBER = re.compile(r"\d+")


def bare_message(err: Exception) -> str:
    """The message of a CloseCapError without its path and fix (to re-raise it with others)."""
    text = str(err)
    path, fix = getattr(err, "path", None), getattr(err, "fix", None)
    if path is not None and text.startswith(f"{path}: "):
        text = text[len(f"{path}: ") :]
    if fix and text.endswith(f" ({fix})"):
        text = text[: -len(f" ({fix})")]
    return text


def select_cameras(cams: list, wanted: Sequence[str], calib: Path) -> list:
    """The cameras named in ``wanted`` (in that order); all of them when ``wanted`` is empty.

    Raises InputError naming the calibration when a name is not one of its cameras.
    """
    if not wanted:
        return list(cams)
    by_name = {c.name: c for c in cams}
    unknown = [n for n in wanted if n not in by_name]
    if unknown:
        shown = ", ".join(list(by_name)[:40])
        raise InputError(
            f"--cameras names {', '.join(unknown)}, not in the calibration (it has {shown})",
            path=calib,
            fix="give names of calibrated cameras, e.g. --cameras " + " ".join(list(by_name)[:2]),
        )
    if len(set(wanted)) != len(wanted):
        raise InputError("--cameras names a camera twice", fix="give each camera once")
    return [by_name[n] for n in wanted]


def match_view_files(given: Sequence[Path], names: Sequence[str]) -> list[Path]:
    """One video file or image folder per camera, matched by name (``cam01.mp4`` is camera
    ``cam01``, whatever the order on the command line); InputError when a path does not
    exist or the names do not match the calibration's cameras."""
    paths = [Path(p) for p in given]
    for p in paths:
        if not p.exists():
            raise InputError("input not found", path=p, fix="check the path")
    stems = [p.stem if p.is_file() else p.name for p in paths]
    if len(set(stems)) != len(stems):
        raise InputError(
            f"two inputs have the same name ({', '.join(stems)})",
            path=paths[0],
            fix="name each video or image folder after its camera",
        )
    extra = (
        "; use --cameras to pick the calibrated cameras these views show"
        if len(names) > len(paths)
        else ""
    )
    try:
        mapping = match_names(list(names), stems, paths[0].parent, what="video or image folder")
    except InputError as err:
        raise InputError(
            f"{bare_message(err)}{extra}",
            path=paths[0].parent,
            fix="name each video or image folder after its camera (cam01.mp4 is camera cam01)",
        ) from None
    by_stem = dict(zip(stems, paths, strict=True))
    return [by_stem[mapping[n]] for n in names]


def fit_cameras_to_images(cams: list, sizes: Sequence[tuple[int, int]], paths) -> list:
    """Cameras whose image size is that of their view's images.

    A view of another size than its calibration: when both sides scale by one exact
    factor (e.g. half resolution), the camera's intrinsics are scaled to the images (a
    warning says so); otherwise InputError naming the view and both sizes.
    sizes: per view (width, height) of the decoded images, in camera order.
    """
    out = []
    for cam, (w, h), path in zip(cams, sizes, paths, strict=True):
        if (w, h) == (cam.width, cam.height):
            out.append(cam)
            continue
        s = w / cam.width
        if abs(h / cam.height - s) < 1e-9 and round(cam.width * s) == w:
            K = np.array(cam.K, float)
            K[0, 0] *= s
            K[1, 1] *= s
            K[0, 1] *= s
            # pixel centres: x' + 0.5 = s (x + 0.5), as image resizing maps them
            K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
            K[1, 2] = (K[1, 2] + 0.5) * s - 0.5
            log.warning(
                "closecap: warning: %s: images are %dx%d, camera %s is calibrated at %dx%d; "
                "its intrinsics are scaled by %g",
                path,
                w,
                h,
                cam.name,
                cam.width,
                cam.height,
                s,
            )
            out.append(dataclasses.replace(cam, K=K, width=int(w), height=int(h)))
            continue
        raise InputError(
            f"images are {w}x{h} but camera {cam.name} is calibrated at "
            f"{cam.width}x{cam.height} (not one scale factor)",
            path=path,
            fix="give the images the calibration was made for, or a calibration of these images",
        )
    return out


def image_numbers(path: Path) -> list[int] | None:
    """The frame numbers in the names of an image folder's images (natural order), or None
    when a name has no number (or numbers repeat)."""

    if not Path(path).is_dir():
        return None
    files = natural_sorted(
        (p for p in Path(path).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
        key=lambda p: p.name,
    )
    numbers = []
    for p in files:
        found = _NUMBER.findall(p.stem)
        if not found:
            return None
        numbers.append(int(found[-1]))
    if len(set(numbers)) != len(numbers):
        return None
    return numbers


def segment_starts(numbers: Sequence[int] | None, frames: range) -> set[int]:
    """Frames of ``frames`` that do not follow their previous frame in time: the first frame
    of each run of consecutive frames after a gap (snapshots: every frame).

    numbers: the time stamps (numbers in the image names) of frame 0, 1, ...; None (videos,
    keypoints): every frame follows the previous one.
    """
    if numbers is None:
        return set()
    starts = set()
    for f in frames:
        if f == frames.start or f >= len(numbers):
            continue
        if numbers[f] - numbers[f - 1] != 1:
            starts.add(f)
    return starts


class DetectedFrames:
    """Detections of the run's own detect stage, by frame number.

    ``source[f]`` -> :class:`FrameDetections` of frame ``f`` (views in camera order; a
    view whose file for ``f`` is missing, e.g. a frame that did not decode, has no people).
    """

    def __init__(self, folder: Path, names: Sequence[str], num_frames: int):
        self._path = frame_path
        self.folder = Path(folder)
        self.view_names = tuple(names)
        self.num_frames = int(num_frames)

    def __len__(self) -> int:
        return self.num_frames

    def has(self, frame: int) -> bool:
        """Whether any view has a detection file for ``frame``."""
        return any(self._path(self.folder, n, frame).is_file() for n in self.view_names)

    def __getitem__(self, frame: int) -> FrameDetections:
        views = []
        for name in self.view_names:
            path = self._path(self.folder, name, int(frame))
            views.append(read_openpose_frame(path) if path.is_file() else ())
        return FrameDetections(frame=int(frame), views=tuple(views))


def view_paths(cfg: RunConfig, names: list[str]) -> list[Path] | None:
    """Per camera, its video file or image folder (None when the run has no images).

    A folder is searched for one entry per camera; files are matched to the cameras by
    name (``cam01.mp4`` is camera ``cam01``, in any order).
    """
    given = cfg.videos or cfg.images
    if not given:
        return None
    if len(given) == 1 and Path(given[0]).is_dir():
        try:
            _, paths = find_view_paths(given[0], names)
        except InputError as err:
            if "match no camera" not in str(err) and "no video or image folder" not in str(err):
                raise
            raise InputError(
                bare_message(err),
                path=given[0],
                fix="name each video or image folder after its camera; to use some of the "
                "calibrated cameras, give --cameras NAME ...",
            ) from None
        return list(paths)
    if len(given) == 1 and not Path(given[0]).exists():
        raise InputError("input not found", path=given[0], fix="check the path")
    return match_view_files(given, names)


def view_images(
    cfg: RunConfig, names: list[str], frames: range
) -> Iterator[list[np.ndarray | None]] | None:
    """The images of ``frames`` (per frame, one BGR image per view, None where a view's
    image cannot be read), read as the run goes; None when the run has no images."""
    paths = view_paths(cfg, names)
    if paths is None:
        return None

    def gen() -> Iterator[list[np.ndarray | None]]:
        with open_views(paths, names, allow_truncate=True) as reader:
            for i in frames:
                yield reader[i]

    return gen()


def run_fps(cfg: RunConfig, cams: Sequence[Camera]) -> float:
    """The run's frame rate: ``--fps``, else that of the input videos, else 30 (keypoint
    input and image folders without one)."""
    if cfg.fps:
        return cfg.fps
    paths = view_paths(cfg, [c.name for c in cams])
    if paths:
        try:
            with open_views(paths, [c.name for c in cams], allow_truncate=True) as r:
                if r.fps:
                    return float(r.fps)
        except CloseCapError:
            pass
    return 30.0
