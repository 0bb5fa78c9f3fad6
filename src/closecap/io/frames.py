"""Synchronized multi-view input: one video file or one image folder per view.

:func:`open_views` checks every view when it opens (readable, frame count,
fps, image size) and then reads one frame of every view at a time: the whole
video is never in memory.

Orientation: frames are the arrays OpenCV decodes, ``(height, width, 3)`` BGR
uint8. OpenCV >= 4.5 applies a video's rotation metadata itself
(``CAP_PROP_ORIENTATION_AUTO``); the Pose2Sim demo videos carry none and decode
upright as ``(1920, 1088, 3)``, i.e. portrait, width 1088, height 1920, which is
the image size their calibration uses. ``sizes`` reports ``(width, height)`` of
the decoded frames, not of the container's header.

Image folders: ``.jpg/.jpeg/.png/.bmp/.tif/.tiff`` files in natural order of
their names (``img2 < img10``); frame ``i`` of every view is the i-th image.

Damaged input: a video that cannot be opened, or whose first frame cannot be
decoded, raises InputError. A video that is shorter than its header says (cut
off while copying) raises InputError too, when opening with ``check_end=True``
or else when reading reaches the missing part, unless ``allow_truncate`` is
set (then its decodable length counts, or its missing frames are ``None``). A
single frame that fails to decode in the middle yields ``None`` for that view
with a logged warning; the frames after it are read normally.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from closecap.errors import InputError
from closecap.io.naming import match_names, natural_sorted

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")
_MAX_GRAB_GAP = 64  # frames decoded and dropped instead of seeking (seeks restart at a keyframe)


def _cv2():
    return cv2


class _VideoView:
    """One video file read with cv2.VideoCapture."""

    kind = "video"

    def __init__(self, path: Path, allow_truncate: bool, check_end: bool):
        cv2 = _cv2()
        self.path = path
        if not path.is_file():
            raise InputError("video file not found", path=path, fix="check the path")
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise InputError(
                "cannot open video (unreadable, truncated or an unsupported codec)",
                path=path,
                fix="check the file plays in a video player; re-encode it, e.g. "
                "ffmpeg -i IN -c:v libx264 OUT.mp4",
            )
        self._cap = cap
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else None
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if count <= 0:  # some containers do not store it: count by decoding packets
            count = 0
            while cap.grab():
                count += 1
        self.allow_truncate = allow_truncate
        self._ended_at: int | None = None
        if check_end and count > 1 and not self._can_read(count - 1):
            last = self._decodable_count() - 1
            # Headers are sometimes off by a frame or two (estimated from the duration): not an
            # error. A real cut-off loses far more.
            slack = count - (last + 1) <= max(2, count // 200)
            if not (allow_truncate or slack):
                raise InputError(
                    f"video is truncated or damaged: its header says {count} frames but only "
                    f"about {last + 1} decode",
                    path=path,
                    fix="copy or re-encode the file again, or allow truncation "
                    "(allow_truncate=True / --allow-truncate) to use the frames that decode",
                )
            log.warning(
                "%s: header says %d frames, only %d decode; using %d",
                path,
                count,
                last + 1,
                last + 1,
            )
            count = last + 1
        self.num_frames = count
        self._seek(0)
        ok, first = cap.read()
        if not ok or first is None:
            raise InputError(
                "cannot decode the first frame of the video",
                path=path,
                fix="re-encode it, e.g. ffmpeg -i IN -c:v libx264 OUT.mp4",
            )
        self._next = 1
        self._cached: tuple[int, np.ndarray] | None = (0, first)
        self.size = (int(first.shape[1]), int(first.shape[0]))

    def _seek(self, index: int) -> None:
        self._cap.set(_cv2().CAP_PROP_POS_FRAMES, int(index))
        self._next = int(index)

    def _can_read(self, index: int) -> bool:
        self._seek(index)
        ok, img = self._cap.read()
        return bool(ok) and img is not None

    def _decodable_count(self) -> int:
        """Frames that decode when read from the start (seeking is unreliable in damaged files)."""
        self._seek(0)
        n = 0
        while self._cap.grab():
            n += 1
        return n

    def read(self, index: int) -> np.ndarray | None:
        """Frame ``index`` (H, W, 3) BGR uint8, or None (with a warning) if it fails to decode."""
        if self._cached is not None and self._cached[0] == index:
            img = self._cached[1]
            self._cached = None
            return img
        self._cached = None
        if self._ended_at is not None and index >= self._ended_at:
            return None
        if not (self._next <= index <= self._next + _MAX_GRAB_GAP):
            self._seek(index)
        while self._next < index:
            self._cap.grab()
            self._next += 1
        ok, img = self._cap.read()
        # A failed read still consumes the damaged packet (FFmpeg), so the next read is index + 1.
        self._next = index + 1
        if ok and img is not None:
            return img
        if index + 1 < self.num_frames:
            ok, img = self._cap.read()  # probe: a damaged frame is followed by good ones
            if ok and img is not None:
                self._next = index + 2
                self._cached = (index + 1, img)
                log.warning(
                    "%s: frame %d could not be decoded; that view is skipped for it",
                    self.path,
                    index,
                )
                return None
        self._ended_at = index
        if not self.allow_truncate and index + 1 < self.num_frames:
            raise InputError(
                f"video ends after {index} frames but its header says {self.num_frames} "
                "(truncated or damaged)",
                path=self.path,
                fix="copy or re-encode the file again, or allow truncation "
                "(allow_truncate=True / --allow-truncate) to treat the missing frames as empty",
            )
        log.warning(
            "%s: no frames decode from frame %d on; that view is empty from there", self.path, index
        )
        return None

    def close(self) -> None:
        self._cap.release()


class _ImageFolderView:
    """One folder of images, natural order."""

    kind = "images"
    fps = None

    def __init__(self, path: Path):
        self.path = path
        self.files = natural_sorted(
            (p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
            key=lambda p: p.name,
        )
        if not self.files:
            raise InputError(
                f"image folder holds no images ({', '.join(IMAGE_SUFFIXES)})",
                path=path,
                fix="point to the folder of this view's frames",
            )
        self.num_frames = len(self.files)
        first = None
        for f in self.files[:10]:
            first = _cv2().imread(str(f), _cv2().IMREAD_COLOR)
            if first is not None:
                break
        if first is None:
            raise InputError(
                "cannot decode the first images of this folder",
                path=path,
                fix="check the images are valid JPEG/PNG files",
            )
        self.size = (int(first.shape[1]), int(first.shape[0]))

    def read(self, index: int) -> np.ndarray | None:
        path = self.files[index]
        img = _cv2().imread(str(path), _cv2().IMREAD_COLOR)
        if img is None:
            log.warning(
                "%s: image could not be decoded; that view is skipped for frame %d", path, index
            )
        return img

    def close(self) -> None:
        pass


class MultiViewReader:
    """Frames of several synchronized views, read one frame index at a time.

    names: view names; paths: their files/folders; num_frames: frames usable in
    every view; frame_counts: per view; fps: common frame rate of the videos (or
    the ``fps`` given for image folders, else None); sizes: per view (width, height).

    ``for i, images in reader`` yields ``(frame_index, [BGR (H, W, 3) uint8 or None per view])``;
    ``reader[i]`` reads one frame index (random access, seeking where needed).
    """

    def __init__(self, names: Sequence[str], views: Sequence, num_frames: int, fps: float | None):
        self.names: tuple[str, ...] = tuple(names)
        self._views = list(views)
        self.paths: tuple[Path, ...] = tuple(v.path for v in self._views)
        self.kinds: tuple[str, ...] = tuple(v.kind for v in self._views)
        self.frame_counts: tuple[int, ...] = tuple(v.num_frames for v in self._views)
        self.sizes: tuple[tuple[int, int], ...] = tuple(v.size for v in self._views)
        self.num_frames = int(num_frames)
        self.fps = fps

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, frame: int) -> list[np.ndarray | None]:
        frame = int(frame)
        if frame < 0:
            frame += self.num_frames
        if not 0 <= frame < self.num_frames:
            raise IndexError(f"frame {frame} out of range 0..{self.num_frames - 1}")
        return [v.read(frame) for v in self._views]

    def frames(
        self, start: int = 0, stop: int | None = None, step: int = 1
    ) -> Iterator[tuple[int, list[np.ndarray | None]]]:
        """Yield ``(i, images)`` for i in range(start, stop, step), one frame at a time."""
        stop = self.num_frames if stop is None else min(int(stop), self.num_frames)
        for i in range(int(start), stop, int(step)):
            yield i, self[i]

    def __iter__(self) -> Iterator[tuple[int, list[np.ndarray | None]]]:
        return self.frames()

    def close(self) -> None:
        for v in self._views:
            v.close()

    def __enter__(self) -> MultiViewReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_views(
    paths: Sequence[str | Path],
    names: Sequence[str] | None = None,
    allow_truncate: bool = False,
    allow_fps_mismatch: bool = False,
    fps: float | None = None,
    check_end: bool = False,
) -> MultiViewReader:
    """Open one video file or image folder per view.

    paths: per view, a video file or a folder of images. names: view names
        (default: the file stem or folder name).
    allow_truncate: when views have different frame counts (or a video is cut
        off), use the shortest instead of raising InputError.
    allow_fps_mismatch: accept videos whose frame rates differ by more than 0.1%.
    fps: frame rate of image folders (videos use their own).
    check_end: decode each video's last frame when opening, to catch a cut-off
        video before any work is done (costs up to a full decode of a video with
        few keyframes). Without it, a cut-off video
        raises InputError when reading reaches the missing part.
    """
    if not paths:
        raise InputError("no input views given", fix="pass one video or image folder per view")
    view_paths: list[Path] = [Path(p) for p in paths]
    if names is None:
        names = [p.stem if p.is_file() else p.name for p in view_paths]
    elif len(names) != len(paths):
        raise ValueError(f"{len(names)} names for {len(paths)} views")
    views: list[_ImageFolderView | _VideoView] = []
    try:
        for p in view_paths:
            if p.is_dir():
                views.append(_ImageFolderView(p))
            elif not p.exists():
                raise InputError("input view not found", path=p, fix="check the path")
            else:
                views.append(_VideoView(p, allow_truncate, check_end))
        counts = [v.num_frames for v in views]
        if len(set(counts)) > 1:
            listing = ", ".join(f"{n}: {c}" for n, c in zip(names, counts, strict=True))
            if not allow_truncate:
                raise InputError(
                    f"views have different frame counts ({listing})",
                    path=view_paths[0].parent,
                    fix="trim the inputs to the same frames, or allow truncation "
                    "(allow_truncate=True / --allow-truncate) to stop at the shortest view",
                )
            log.warning(
                "views have different frame counts (%s); using the first %d", listing, min(counts)
            )
        rates = [(n, float(v.fps)) for n, v in zip(names, views, strict=True) if v.fps is not None]
        if rates:
            lo, hi = min(r for _, r in rates), max(r for _, r in rates)
            if hi - lo > 1e-3 * hi and not allow_fps_mismatch:
                listing = ", ".join(f"{n}: {r:g}" for n, r in rates)
                raise InputError(
                    f"videos have different frame rates ({listing})",
                    path=view_paths[0].parent,
                    fix="resample them to one rate, or pass allow_fps_mismatch=True "
                    "(--allow-fps-mismatch) if they are frame-synchronized anyway",
                )
            common: float | None = float(np.median([r for _, r in rates]))
        else:
            common = None if fps is None else float(fps)
    except BaseException:
        for v in views:
            v.close()
        raise
    return MultiViewReader(names, views, min(counts), common)


def find_view_paths(
    root: str | Path, camera_names: Sequence[str] | None = None
) -> tuple[list[str], list[Path]]:
    """The per-view videos or image folders in ``root``, in camera order.

    Entries are video files (by suffix) and sub-folders holding images; they are
    matched to ``camera_names`` like keypoint folders (``cam01`` = ``cam01.mp4`` =
    ``1``). Returns (names, paths).
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("input folder not found", path=root, fix="check the path")
    entries: dict[str, Path] = {}
    for p in natural_sorted(root.iterdir(), key=lambda p: p.name):
        if p.name.startswith("."):
            continue
        if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES:
            entries[p.stem] = p
        elif p.is_dir() and any(q.suffix.lower() in IMAGE_SUFFIXES for q in p.iterdir()):
            entries[p.name] = p
    if not entries:
        raise InputError(
            "no videos or image folders found",
            path=root,
            fix="put one video (or one folder of images) per camera in this folder",
        )
    if camera_names is None:
        return list(entries), list(entries.values())
    mapping = match_names(list(camera_names), list(entries), root, what="video or image folder")
    return list(camera_names), [entries[mapping[c]] for c in camera_names]
