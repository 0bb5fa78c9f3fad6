"""A folder of 2D keypoints, one sub-folder (or results file) per view, read frame by frame.

Folder conventions accepted by :func:`read_keypoints_dir`::

    keypoints/                     keypoints/                  keypoints/
      cam01/                         cam01_json/                 cam01.json   (AlphaPose or
        cam01_000000000000_keypoints.json   alphapose-results.json   cam02.json    COCO results)
        cam01_000000000001_keypoints.json
      cam02/ ...                     cam02_json/ ...

A view sub-folder holds either OpenPose files (one per frame, ``*.json``,
ordered by natural sort of the file name) or exactly one AlphaPose / COCO
results file. Views are matched to the calibration's camera names
(:func:`closecap.io.naming.match_names`) and come out in camera order; frame
``i`` of every view is the i-th file (or image id) of that view.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from closecap.errors import InputError
from closecap.io.jsonfile import load_json
from closecap.io.naming import match_names, natural_key, natural_sorted
from closecap.io.openpose import OPENPOSE_SUFFIX, parse_openpose
from closecap.io.results import ResultsFile, is_results_document
from closecap.types import FrameDetections, Person2D

log = logging.getLogger(__name__)
_DIGITS = re.compile(r"\d+")


class _OpenPoseView:
    """One view's OpenPose files, one per frame. The file names are kept as one NumPy
    array of bytes (about 40 bytes a frame): a list of ``Path`` objects costs ~450 bytes
    a frame, 290 MB for a 30-minute 12-view take."""

    format = "openpose"

    def __init__(self, folder: Path, names: Sequence[str], layout: str | None):
        self.path = folder
        self.names = np.array([os.fsencode(n) for n in names], dtype=bytes)
        self.layout = layout
        self.layouts_found: set[str] = set()

    def __len__(self) -> int:
        return len(self.names)

    def file(self, index: int) -> Path:
        """The file of the ``index``-th frame."""
        return self.path / os.fsdecode(self.names[index])

    def frame(self, index: int) -> tuple[Person2D, ...]:
        path = self.file(index)
        people, found = parse_openpose(load_json(path, allow_nan=True), path, self.layout)
        self.layouts_found |= found
        return people

    def numbers(self) -> list[int | None]:
        out = []
        for raw in self.names:
            name = os.fsdecode(raw)
            cut = len(OPENPOSE_SUFFIX) if name.endswith(OPENPOSE_SUFFIX) else len(name)
            out.append(_last_number(name[:-cut] if cut < len(name) else os.path.splitext(name)[0]))
        return out


class _ResultsView:
    format = "results"

    def __init__(self, path: Path, layout: str | None, data=None):
        self.path = path
        self.results = ResultsFile(path, layout, data=data)
        self.format = self.results.style

    @property
    def layouts_found(self) -> set[str]:
        return self.results.layouts_found

    def __len__(self) -> int:
        return len(self.results)

    def frame(self, index: int) -> tuple[Person2D, ...]:
        return self.results.frame(index)

    def numbers(self) -> list[int | None]:
        return [_last_number(str(i)) for i in self.results.image_ids]


def _last_number(name: str) -> int | None:
    """The last run of digits in ``name`` as a frame number; None without one (or when it
    is too long to be one: an image id of thousands of digits)."""
    nums = _DIGITS.findall(name)
    return int(nums[-1]) if nums and len(nums[-1]) <= 18 else None


def _listdir(path: Path) -> list[Path]:
    """The entries of folder ``path``; InputError naming it when it cannot be listed."""
    try:
        return list(path.iterdir())
    except OSError as err:
        raise InputError(
            f"cannot list folder ({err.__class__.__name__}: {err.strerror or err})",
            path=path,
            fix="check the path and the folder's permissions",
        ) from None


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except OSError:  # a name too long, a loop of links: not a keypoint file
        return False


def _holds_json(path: Path) -> bool:
    return path.is_dir() and any(q.suffix.lower() == ".json" for q in _listdir(path))


def _json_names(path: Path) -> list[str]:
    """Names of the visible ``*.json`` files in folder ``path`` (one ``scandir``, no
    ``Path`` per file); InputError naming it when it cannot be listed."""
    try:
        with os.scandir(path) as entries:
            return [
                e.name
                for e in entries
                if not e.name.startswith(".")
                and os.path.splitext(e.name)[1].lower() == ".json"
                and _entry_is_file(e)
            ]
    except OSError as err:
        raise InputError(
            f"cannot list folder ({err.__class__.__name__}: {err.strerror or err})",
            path=path,
            fix="check the path and the folder's permissions",
        ) from None


def _entry_is_file(entry: os.DirEntry) -> bool:
    try:
        return entry.is_file()
    except OSError:  # a name too long, a loop of links: not a keypoint file
        return False


def _open_view(path: Path, layout: str | None):
    """A view reader for a sub-folder of OpenPose files / one results file, or a results file."""
    if _is_file(path):
        return _ResultsView(path, layout)
    files = _json_names(path)
    if not files:
        raise InputError(
            "view folder holds no .json keypoint files",
            path=path,
            fix="run the 2D detector for this view, or remove the folder",
        )
    own = [n for n in files if n.endswith(OPENPOSE_SUFFIX)]
    if own and len(own) < len(files):  # OpenPose files beside other JSON (notes, settings)
        log.debug(
            "%s: using the %d *%s files, ignoring %d other .json",
            path,
            len(own),
            OPENPOSE_SUFFIX,
            len(files) - len(own),
        )
        files = own
    if len(files) == 1 and not files[0].endswith(OPENPOSE_SUFFIX):
        data = load_json(path / files[0], allow_nan=True)
        if is_results_document(data):
            return _ResultsView(path / files[0], layout, data=data)
    files.sort(key=natural_key)
    return _OpenPoseView(path, files, layout)


def _view_entries(root: Path) -> dict[str, Path]:
    """Candidate views under ``root``: sub-folders holding JSON, else results files."""
    folders: dict[str, Path] = {}
    files: dict[str, Path] = {}
    for p in natural_sorted(_listdir(root), key=lambda p: p.name):
        if p.name.startswith((".", "_")):
            continue
        if _holds_json(p):
            folders[p.name] = p
        elif _is_file(p) and p.suffix.lower() == ".json" and not p.name.endswith(OPENPOSE_SUFFIX):
            files[p.stem] = p
    # Sub-folders are the views when there are any (a stray JSON beside them is not a view).
    return folders or files


@dataclass(frozen=True)
class ViewInfo:
    """Summary of one view of a :class:`KeypointSource`."""

    name: str
    path: Path
    format: str  # "openpose", "alphapose" or "coco"
    num_frames: int


class KeypointSource:
    """Multi-view 2D keypoints, read one frame at a time (never all files at once).

    ``source[i]`` -> :class:`FrameDetections` of frame i, keypoints (23, 3) COCO23
    in pixels, views in camera order; iterating yields frames 0, 1, ...
    Results files (AlphaPose/COCO) are parsed once per view when opened (it is
    one JSON document); their people are converted lazily per frame.
    """

    def __init__(self, root: Path, names: Sequence[str], views: Sequence, allow_uneven: bool):
        self.root = root
        self.view_names: tuple[str, ...] = tuple(names)
        self._views = list(views)
        self.frame_counts: tuple[int, ...] = tuple(len(v) for v in self._views)
        self.allow_uneven = allow_uneven
        # _rows[v][i]: position in view v of frame i, or -1 where that view lacks the frame.
        self._rows: list[list[int]] | None = None
        self.frame_numbers: tuple[int | None, ...] | None = None
        self.num_frames = min(self.frame_counts)
        if len(set(self.frame_counts)) > 1 and allow_uneven:
            self._align_uneven()

    def _align_uneven(self) -> None:
        """Views of different lengths: align frames by the number in their names if all have
        one (a view that skipped frame 10 then lacks exactly frame 10), else pad at the end."""
        numbers = [v.numbers() for v in self._views]
        flat = [n for ns in numbers for n in ns]
        if all(n is not None for n in flat) and all(len(set(ns)) == len(ns) for ns in numbers):
            union = sorted(set(flat))
            self._rows = []
            for ns in numbers:
                where = {n: i for i, n in enumerate(ns)}
                self._rows.append([where.get(n, -1) for n in union])
            self.frame_numbers = tuple(union)
            self.num_frames = len(union)
            log.info(
                "views differ in length %s; frames aligned by the numbers in their names "
                "(%d frames)",
                self.frame_counts,
                self.num_frames,
            )
        else:
            self.num_frames = max(self.frame_counts)
            log.info(
                "views differ in length %s; shorter views are empty at the end", self.frame_counts
            )

    @property
    def views(self) -> tuple[ViewInfo, ...]:
        return tuple(
            ViewInfo(n, v.path, v.format, len(v))
            for n, v in zip(self.view_names, self._views, strict=True)
        )

    @property
    def layouts_found(self) -> tuple[set[str], ...]:
        """Per view, the layouts seen in the frames read so far."""
        return tuple(set(v.layouts_found) for v in self._views)

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, frame: int) -> FrameDetections:
        frame = int(frame)
        if frame < 0:
            frame += self.num_frames
        if not 0 <= frame < self.num_frames:
            raise IndexError(f"frame {frame} out of range 0..{self.num_frames - 1}")
        if self._rows is None:
            views = tuple(v.frame(frame) if frame < len(v) else () for v in self._views)
        else:
            views = tuple(
                v.frame(r[frame]) if r[frame] >= 0 else ()
                for v, r in zip(self._views, self._rows, strict=True)
            )
        return FrameDetections(frame=frame, views=views)

    def frames(
        self, start: int = 0, stop: int | None = None, step: int = 1
    ) -> Iterator[FrameDetections]:
        """Yield frames ``range(start, stop, step)`` (clipped to the source), one at a time."""
        stop = self.num_frames if stop is None else min(int(stop), self.num_frames)
        for f in range(int(start), stop, int(step)):
            yield self[f]

    def __iter__(self) -> Iterator[FrameDetections]:
        return self.frames()


def read_keypoints_dir(
    root: str | Path,
    camera_names: Sequence[str] | None = None,
    layout: str | None = None,
    allow_uneven: bool = False,
) -> KeypointSource:
    """Open a folder of per-view 2D keypoints (see the module docstring for layouts).

    root: the folder, or a single AlphaPose / COCO results file (one view).

    camera_names: the calibration's camera names, which fix the view order; each
        must match one view entry (exact name first, then tolerant matching such
        as ``cam01`` = ``cam01_json`` = ``1``). None: every view, natural order.
    layout: force a keypoint layout (``body25``, ``coco17``, ...) instead of
        detecting it from each person's length.
    allow_uneven: accept views with different frame counts. When every file name
        (or image id) carries a frame number, frames are then aligned by that
        number (frame i = the i-th distinct number over all views; a view without
        it gives no people); otherwise the source has the longest count and a
        shorter view gives no people past its end. Without it, differing counts
        raise InputError listing them. Equal counts are always matched by position.
    """
    root = Path(root)
    if not root.exists():
        raise InputError("keypoint folder not found", path=root, fix="check the path")
    if _is_file(root):  # one AlphaPose / COCO results file: a single view
        if camera_names is not None and len(camera_names) != 1:
            raise InputError(
                f"one results file holds one view, but {len(camera_names)} cameras were given",
                path=root,
                fix="pass the folder holding one results file per view",
            )
        names = [root.stem] if camera_names is None else list(camera_names)
        return KeypointSource(root, names, [_ResultsView(root, layout)], allow_uneven)
    entries = _view_entries(root)
    if not entries:
        own = [p for p in _listdir(root) if p.name.endswith(OPENPOSE_SUFFIX)]
        if own:  # a single view's OpenPose files directly in root
            entries = {root.name: root}
        else:
            raise InputError(
                "no keypoint files found (expected one sub-folder of OpenPose *.json per view, "
                "or one AlphaPose/COCO results .json per view)",
                path=root,
                fix="point to the folder that holds the per-view keypoint folders",
            )
    if camera_names is None:
        names = list(entries)
        chosen = [entries[n] for n in names]
    else:
        names = list(camera_names)
        mapping = match_names(names, list(entries), root, what="view folder")
        chosen = [entries[mapping[n]] for n in names]
        for n in names:
            if mapping[n] != n:
                log.debug("view %s <- %s", n, mapping[n])
    views = [_open_view(p, layout) for p in chosen]
    counts = [len(v) for v in views]
    if len(set(counts)) > 1 and not allow_uneven:
        listing = ", ".join(f"{n}: {c}" for n, c in zip(names, counts, strict=True))
        raise InputError(
            f"views have different frame counts ({listing})",
            path=root,
            fix="give every view the same frames, or allow uneven views "
            "(allow_uneven=True / --allow-uneven) to treat missing frames as empty",
        )
    return KeypointSource(root, names, views, allow_uneven)
