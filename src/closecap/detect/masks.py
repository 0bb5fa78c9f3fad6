"""Foreground masks per view and frame: a detector of "a person is here" pixels.

Sources (:func:`open_mask_source`, in this order of preference):

- ``--masks DIR``: the user's masks, ``DIR/<view>/<frame:06d>.png`` (any non-zero pixel
  is foreground) at the camera's resolution; a file of another size is an InputError
  naming it and the expected size.
- ``--background DIR``: frames of the empty scene, ``DIR/<view>.png|.jpg`` or
  ``DIR/<view>/*.png|*.jpg`` (their median); each frame's mask is its difference to it.
- a person-segmentation model (:mod:`closecap.detect.segment`) run on a crop around each
  person, boxes from the frame's tracked 2D keypoints (``boxes_of``); used when it is
  installed (``closecap masks install``) or asked for (``source="segment"``); a view
  where the model misses one of the people has no mask for that frame.
- the take itself (static cameras): the per-pixel median of frames spread over the take.
  A view is refused, with the reason, when its camera moves (the frames differ from the
  median almost everywhere, or the image shifts between the take's start and end) and
  when the take is too short for the people to uncover the background (fewer than
  ``min_frames`` frames). A refused view has no masks; the run goes on without them.

Masks are uint8 images (1 = foreground) at ``scale`` times the camera resolution in the
distorted camera image (:class:`closecap.types.FrameMasks`), cleaned by a morphological
opening and closing and with components smaller than ``min_area`` of the image dropped.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from closecap.detect.segment import MIN_COVER, PersonSegmenter, available
from closecap.errors import InputError
from closecap.types import FrameMasks

log = logging.getLogger(__name__)

MASK_SCALE = 0.25  # masks at a quarter of the camera resolution (480 px for 1920)
MIN_FRAMES = 240  # a take shorter than this (4 s at 60 fps) is too short for a background
SAMPLES = 60  # frames spread over the take for its median background
CACHED = 256  # frames whose masks a source keeps (the fit and the report ask for the same)
SOURCES = ("auto", "segment", "take")  # the sources to choose from without user masks
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


def _small(image: np.ndarray, scale: float) -> np.ndarray:
    h, w = image.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def clean_mask(mask: np.ndarray, min_area: float = 1e-3) -> np.ndarray:
    """A binary mask (h, w) opened and closed (3x3), its holes smaller than
    ``min_area`` of the image filled and components smaller than that dropped; uint8 0/1."""
    m = (np.asarray(mask) > 0).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    smallest = min_area * m.size
    for value in (1, 0):  # drop small foreground blobs, then fill small holes
        n, lab, stats, _ = cv2.connectedComponentsWithStats((m == value).astype(np.uint8), 8)
        small = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] < smallest)
        small = small[small > 0]
        if small.size:
            m[np.isin(lab, small)] = 1 - value
    return m


def difference_mask(image: np.ndarray, background: np.ndarray, threshold: float = 25.0):
    """Foreground of a BGR image (h, w, 3) against a background of the same size: the
    largest channel difference above ``threshold`` (grey levels, raised to 4x the image's
    median difference where the noise is higher), cleaned (:func:`clean_mask`)."""
    d = np.abs(image.astype(np.int16) - background.astype(np.int16)).max(-1)
    thr = max(float(threshold), 4.0 * float(np.median(d)))
    return clean_mask(d > thr)


@dataclass
class ViewBackground:
    """One view's background (h, w, 3) BGR at the mask scale, or None with the reason."""

    name: str
    image: np.ndarray | None
    reason: str = ""


def take_background(
    reader, view: int, name: str, scale: float = MASK_SCALE, min_frames: int = MIN_FRAMES
) -> ViewBackground:
    """The median background of view ``view`` of a MultiViewReader over the take, or the
    reason it is refused (too short; moving camera). Reads ``SAMPLES`` frames."""
    n = len(reader)
    if n < min_frames:
        return ViewBackground(
            name, None, f"the take has {n} frames, too short for a background (needs {min_frames})"
        )
    idx = np.unique(np.linspace(0, n - 1, min(SAMPLES, n)).round().astype(int))
    frames = []
    for i in idx:
        img = reader[int(i)][view]
        if img is not None:
            frames.append(_small(img, scale))
    if len(frames) < 3:
        return ViewBackground(name, None, "fewer than 3 readable frames")
    stack = np.stack(frames)
    reason = moving_camera(stack)
    if reason:
        return ViewBackground(name, None, reason)
    return ViewBackground(name, np.median(stack, axis=0).astype(np.uint8))


def moving_camera(frames: np.ndarray, max_changed: float = 0.5, level: float = 20.0) -> str:
    """Why the camera of frames (T, h, w, 3) (spread over the take) moves, or "" if static:
    in a typical frame most pixels (more than ``max_changed``) differ from the take's
    per-pixel median by more than ``level`` grey levels, where a static camera's
    background stays put and only the people change."""
    grey = np.stack([cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames]).astype(np.float32)
    med = np.median(grey, axis=0)
    changed = float(np.median([(np.abs(g - med) > level).mean() for g in grey]))
    if changed > max_changed:
        return f"the camera moves or the light changes ({changed:.0%} of a frame's pixels change)"
    return ""


def folder_background(folder: Path, name: str, size: tuple[int, int], scale: float):
    """The background of view ``name`` from ``folder`` (see module docstring)."""
    files = [folder / f"{name}{s}" for s in _IMAGE_SUFFIXES if (folder / f"{name}{s}").is_file()]
    if not files and (folder / name).is_dir():
        files = sorted(p for p in (folder / name).iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
    if not files:
        raise InputError(
            f"no background image of view {name}",
            path=folder,
            fix=f"put {name}.png (or a folder {name}/ of frames without people) there",
        )
    imgs = []
    for f in files[:SAMPLES]:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError("cannot read the image", path=f, fix="give a PNG or JPEG file")
        _check_size(f, img, size)
        imgs.append(_small(img, scale))
    return ViewBackground(name, np.median(np.stack(imgs), axis=0).astype(np.uint8))


def _check_size(path: Path, img: np.ndarray, size: tuple[int, int]) -> None:
    w, h = size
    if img.shape[:2] != (h, w):
        raise InputError(
            f"image is {img.shape[1]}x{img.shape[0]}, the camera's is {w}x{h}",
            path=path,
            fix=f"give masks/backgrounds of {w}x{h} pixels",
        )


@dataclass
class MaskSource:
    """Foreground masks of a run's views (see module docstring).

    kind: "user", "background", "segment" or "take"; names/sizes: per view its name and
    (width, height); backgrounds: per view (kinds "background"/"take"); folder: user
    masks; segmenter and boxes_of (frame -> per view a list of person boxes (x0, y0, x1,
    y1) pixels): kind "segment"; refused: view name -> why it has no masks.
    """

    kind: str
    names: tuple[str, ...]
    sizes: tuple[tuple[int, int], ...]
    scale: float = MASK_SCALE
    backgrounds: list[ViewBackground] = field(default_factory=list)
    folder: Path | None = None
    refused: dict[str, str] = field(default_factory=dict)
    segmenter: PersonSegmenter | None = None
    boxes_of: Callable[[int], Sequence[Sequence[np.ndarray]]] | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def usable(self) -> bool:
        """Whether any view has masks."""
        return len(self.refused) < len(self.names)

    def masks(self, frame: int, images: Sequence[np.ndarray | None] | None) -> FrameMasks:
        """The masks of ``frame``; images: the frame's BGR images (kinds but "user")."""
        if self.kind == "segment":
            return self._segment(frame, images)
        views: list[np.ndarray | None] = []
        for v, name in enumerate(self.names):
            if name in self.refused:
                views.append(None)
            elif self.kind == "user":
                views.append(self._user_mask(v, frame))
            else:
                img = None if images is None else images[v]
                bg = self.backgrounds[v].image
                views.append(None if img is None else difference_mask(_small(img, self.scale), bg))
        return FrameMasks(frame=int(frame), views=tuple(views), scale=self.scale)

    def _segment(self, frame: int, images) -> FrameMasks:
        key = int(frame)
        if key not in self._cache:
            if len(self._cache) >= CACHED:
                self._cache.pop(next(iter(self._cache)))
            assert self.segmenter is not None and self.boxes_of is not None  # kind "segment"
            boxes = self.boxes_of(key)
            views: list[np.ndarray | None] = []
            for v, name in enumerate(self.names):
                img = None if images is None or name in self.refused else images[v]
                vb = boxes[v] if v < len(boxes) else []
                if img is None or not len(vb):  # no one to segment: no mask, not an empty one
                    views.append(None)
                    continue
                mask, cover = self.segmenter.segment_people(img, vb, self.scale)
                # a person the model missed would read as background: no mask, not a wrong one
                views.append(clean_mask(mask) if np.all(cover >= MIN_COVER) else None)
            self._cache[key] = FrameMasks(frame=key, views=tuple(views), scale=self.scale)
        return self._cache[key]

    def _user_mask(self, v: int, frame: int) -> np.ndarray | None:
        path = self.folder / self.names[v] / f"{frame:06d}.png"
        if not path.is_file():
            return None
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError("cannot read the mask", path=path, fix="give 8-bit PNG masks")
        _check_size(path, img, self.sizes[v])
        small = _small((img > 0).astype(np.float32), self.scale)
        return (small >= 0.5).astype(np.uint8)


def open_mask_source(
    names: Sequence[str],
    sizes: Sequence[tuple[int, int]],
    reader=None,
    masks_dir: str | Path | None = None,
    background_dir: str | Path | None = None,
    scale: float = MASK_SCALE,
    min_frames: int = MIN_FRAMES,
    boxes_of=None,
    source: str = "auto",
    segmenter: PersonSegmenter | None = None,
) -> MaskSource:
    """The run's mask source: the user's masks, else a background folder, else (with
    ``boxes_of``: frame -> per view the people's boxes) the segmentation model where
    installed (``source`` "auto") or asked for ("segment": a missing model is an error
    naming ``closecap masks install``), else the take's median background (needs
    ``reader``, a MultiViewReader). Views refused are logged."""
    names, sizes = tuple(names), tuple(tuple(s) for s in sizes)
    if source not in SOURCES:
        raise InputError(f"unknown mask source {source!r}", fix=f"use one of {', '.join(SOURCES)}")
    use_model = source == "segment" or (
        source == "auto" and boxes_of is not None and (segmenter is not None or available())
    )
    if masks_dir is not None:
        folder = Path(masks_dir)
        if not folder.is_dir():
            raise InputError("no such masks folder", path=folder, fix="give --masks DIR")
        src = MaskSource("user", names, sizes, scale, folder=folder)
        for v, name in enumerate(names):
            files = sorted((folder / name).glob("*.png")) if (folder / name).is_dir() else []
            if not files:
                src.refused[name] = f"no masks in {folder / name}"
                continue
            img = cv2.imread(str(files[0]), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError("cannot read the mask", path=files[0], fix="give 8-bit PNGs")
            _check_size(files[0], img, sizes[v])
    elif background_dir is not None:
        folder = Path(background_dir)
        bgs = [folder_background(folder, n, s, scale) for n, s in zip(names, sizes, strict=True)]
        src = MaskSource("background", names, sizes, scale, backgrounds=bgs)
    elif use_model:
        if reader is None:
            raise InputError("segmented masks need the take's images", fix="give --videos/--images")
        if boxes_of is None:
            raise InputError("segmented masks need the people's boxes", fix="track the take first")
        seg = segmenter if segmenter is not None else PersonSegmenter()
        src = MaskSource("segment", names, sizes, scale, segmenter=seg, boxes_of=boxes_of)
    else:
        if reader is None:
            raise InputError("masks from the take need its images", fix="give --videos/--images")
        bgs = [take_background(reader, v, n, scale, min_frames) for v, n in enumerate(names)]
        src = MaskSource("take", names, sizes, scale, backgrounds=bgs)
        src.refused = {b.name: b.reason for b in bgs if b.image is None}
    for name, why in src.refused.items():
        log.warning("masks of view %s: none (%s)", name, why)
    return src


def write_masks(out: Path, masks: FrameMasks, names: Sequence[str]) -> None:
    """Write ``out/<view>/<frame:06d>.png`` (0/255) for every view with a mask."""
    for name, m in zip(names, masks.views, strict=True):
        if m is None:
            continue
        d = Path(out) / name
        d.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(d / f"{masks.frame:06d}.png"), (m > 0).astype(np.uint8) * 255)
