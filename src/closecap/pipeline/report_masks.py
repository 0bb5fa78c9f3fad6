"""The report's masks made ahead of the export (a distributed run: while the fits go on).

The report of a run scores the fitted bodies against the foreground masks of a few frames
(:func:`closecap.eval.quality.silhouette_picks`) and shows the masks of the middle frame
(:func:`closecap.pipeline.export.report_quality`). Those masks depend on the tracks (the
people's boxes, for the segmentation model) and the images, not on the fits, so a
distributed run (:mod:`closecap.pipeline.distributed`) makes them in one task as soon as
every chunk is tracked, on a worker that the chain of fits leaves free, and writes them
into ``OUT/.report-masks.npz`` (:func:`write_report_masks`). The export's report then
reads them back (:func:`cached_masks`: an object with :class:`RunMasks`'s ``get``),
instead of opening the mask source in the driver after the pictures; the same masks, so
the same report. The file holds a digest of what the masks depend on (the views, their
sizes, the silhouette options, the input paths, the track files of those frames): a file
of other tracks or settings is not used, and the export removes it at its end.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from closecap.cameras import Camera
from closecap.eval.quality import silhouette_picks
from closecap.io.atomic import atomic_write_npz
from closecap.pipeline.config import RunConfig
from closecap.pipeline.inputs import view_paths
from closecap.pipeline.masks import RunMasks
from closecap.track.records import track_file
from closecap.types import FrameMasks

log = logging.getLogger(__name__)

MASKS_FILE = ".report-masks.npz"


def masks_path(out: Path) -> Path:
    return Path(out) / MASKS_FILE


def wanted(cfg: RunConfig) -> bool:
    """Whether the export's report scores silhouettes from masks made here: a report, the
    silhouettes on, and not every frame's masks written (``--write-masks`` makes them all
    in the export)."""
    sil = cfg.silhouettes
    return cfg.export.report and sil.mode != "off" and not sil.write


def report_frames(frames: range) -> list[int]:
    """The run frames whose masks the report uses: the silhouette picks and the middle."""
    picks = {frames[t] for t in silhouette_picks(len(frames))}
    return sorted(picks | {frames[len(frames) // 2]})


def _key(cfg: RunConfig, cams: Sequence[Camera], out: Path, frames: range) -> str:
    """A digest of what the report's masks of ``frames`` depend on."""
    h = hashlib.sha1()
    names = [c.name for c in cams]
    paths = view_paths(cfg, names)
    sil = cfg.silhouettes
    head = [names, [(c.width, c.height) for c in cams], [str(p) for p in paths or []]]
    head += [sil.mode, str(sil.masks), str(sil.background), sil.source, frames.start, frames.stop]
    h.update(json.dumps(head).encode())
    for f in report_frames(frames):
        path = track_file(Path(out) / "tracks", f)
        h.update(path.read_bytes() if path.is_file() else b"-")
    return h.hexdigest()


def write_report_masks(cfg: RunConfig, cams: Sequence[Camera], out: Path, frames: range) -> None:
    """Make the report's masks of ``frames`` (the run's) from the run's tracks and images
    and write them into :func:`masks_path` (a task of a distributed run)."""
    arrays: dict[str, np.ndarray] = {"key": np.array(_key(cfg, cams, out, frames))}
    run_masks = RunMasks(cfg, cams)
    try:
        found = run_masks.get()
        arrays["opened"] = np.array(found is not None)
        if found is not None:
            src, reader = found
            arrays["refused"] = np.array(json.dumps(src.refused))
            arrays["scale"] = np.array(float(src.scale))
            if src.usable:
                for f in report_frames(frames):
                    fm = src.masks(f, reader[f] if reader is not None else None)
                    for v, m in enumerate(fm.views):
                        if m is not None:
                            arrays[f"f{f}_v{v}"] = np.asarray(m)
    finally:
        run_masks.close()
    atomic_write_npz(masks_path(out), True, False, **arrays)


class _CachedSource:
    """What :func:`closecap.pipeline.export.report_quality` asks of a mask source."""

    def __init__(self, arrays: dict[str, np.ndarray], names: Sequence[str]):
        self.names = tuple(names)
        self.refused: dict[str, str] = json.loads(str(arrays["refused"]))
        self.scale = float(arrays["scale"])
        self.arrays = arrays

    @property
    def usable(self) -> bool:
        return len(self.refused) < len(self.names)

    def masks(self, frame: int, images=None) -> FrameMasks:
        views = tuple(self.arrays.get(f"f{int(frame)}_v{v}") for v in range(len(self.names)))
        return FrameMasks(frame=int(frame), views=views, scale=self.scale)


class CachedMasks(RunMasks):
    """The masks :func:`write_report_masks` made, in the place of the run's
    :class:`RunMasks` (already opened: ``get`` gives them)."""

    def __init__(self, cfg: RunConfig, cams: Sequence[Camera], found):
        super().__init__(cfg, cams)
        self._found, self._opened = found, True


def cached_masks(
    cfg: RunConfig, cams: Sequence[Camera], out: Path, frames: range
) -> CachedMasks | None:
    """The report's masks of ``frames`` made ahead (:func:`write_report_masks`), None when
    there are none of these tracks and settings. Logs the views without masks, as
    opening the mask source does."""
    path = masks_path(out)
    if not wanted(cfg) or not path.is_file():
        return None
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError):
        return None
    if str(arrays.get("key")) != _key(cfg, cams, out, frames):
        return None
    if not bool(arrays["opened"]):
        return CachedMasks(cfg, cams, None)
    src = _CachedSource(arrays, [c.name for c in cams])
    for name, why in src.refused.items():
        log.warning("masks of view %s: none (%s)", name, why)
    return CachedMasks(cfg, cams, (src, None))


def measure_ahead(
    quality: Callable[[Callable | None], dict],
    masks: RunMasks | None,
    ahead: bool,
) -> Callable[[Callable | None], dict]:
    """The report's ``measure`` (masks_of -> its quality measures, ``quality``). With
    ``ahead`` (the masks made by a task, ``masks``, and the pictures on the workers), the
    measures start now in a thread of the driver, while the pictures' tasks run, on the
    masks that :func:`closecap.pipeline.export.report_quality` then asks for; otherwise
    they run when asked."""
    if not ahead or masks is None:
        return quality
    found = masks.get()  # as report_quality opens them
    masks_of = None
    if found is not None and found[0].usable:
        src, reader = found

        def masks_of(f):
            return src.masks(f, reader[f] if reader is not None else None).views

    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="closecap-quality")
    started = pool.submit(quality, masks_of)
    pool.shutdown(wait=False)  # the thread ends with the measures

    def measure(asked: Callable | None) -> dict:
        if (asked is None) == (masks_of is None):  # the same masks (or none)
            return started.result()
        return quality(asked)

    return measure
