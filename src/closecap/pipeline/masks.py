"""The run's foreground masks (:mod:`closecap.detect.masks`) for the fit and the report."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from closecap.detect.masks import open_mask_source, write_masks
from closecap.detect.segment import keypoint_box
from closecap.io.frames import open_views
from closecap.pipeline.config import RunConfig
from closecap.pipeline.inputs import view_paths
from closecap.track.records import read_tracks_frame, track_file
from closecap.types import FrameMasks


def track_boxes(tracks_dir: Path, num_views: int):
    """frame -> per view the boxes (x0, y0, x1, y1) pixels of the frame's tracked people
    (:func:`closecap.detect.segment.keypoint_box` of their 2D keypoints), read from the
    run's ``tracks/``; no boxes for a frame without a track file."""

    def boxes_of(frame: int) -> list[list[np.ndarray]]:
        out: list[list[np.ndarray]] = [[] for _ in range(num_views)]
        path = track_file(tracks_dir, frame)
        if not path.is_file():
            return out
        for p in read_tracks_frame(path).people:
            for v in range(min(num_views, len(p.keypoints2d))):
                box = keypoint_box(p.keypoints2d[v])
                if box is not None:
                    out[v].append(box)
        return out

    return boxes_of


def mask_source(cfg: RunConfig, cams):
    """The run's foreground masks: (MaskSource, MultiViewReader or None), or None when
    silhouettes are off or the run has neither images nor masks (:mod:`closecap.detect.masks`);
    a source whose views were all refused has ``usable`` False."""
    sil = cfg.silhouettes
    if sil.mode == "off":
        return None
    names = [c.name for c in cams]
    paths = view_paths(cfg, names)
    reader = open_views(paths, names, allow_truncate=True) if paths else None
    if reader is None and sil.masks is None:
        return None
    sizes = [(c.width, c.height) for c in cams]
    boxes = track_boxes(cfg.out / "tracks", len(cams)) if reader is not None else None
    src = open_mask_source(
        names, sizes, reader, sil.masks, sil.background, boxes_of=boxes, source=sil.source
    )
    return src, reader


class RunMasks:
    """The run's mask source, opened on first use and shared by the fit and the export
    stages: one median background, one log line per refused view, one video reader, closed
    with :meth:`close`.

    :meth:`start_ahead` makes the masks of some frames in a thread (the report's, while the
    fit and the pictures go on); :meth:`masks` gives them, or makes a frame's masks here."""

    def __init__(self, cfg: RunConfig, cams):
        self.cfg, self.cams = cfg, cams
        self._opened = False
        self._found = None
        self._error: BaseException | None = None
        self._lock = threading.Lock()
        self._ahead: dict[int, FrameMasks] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def get(self):
        """:func:`mask_source` of the run, computed once (what opening it raised, raised again)."""
        with self._lock:
            if not self._opened:
                try:
                    self._found = mask_source(self.cfg, self.cams)
                except BaseException as err:
                    self._error = err
                    raise
                finally:
                    self._opened = True
            if self._error is not None:
                raise self._error
            return self._found

    def masks(self, frame: int) -> FrameMasks:
        """The masks of ``frame`` (run frame number): those made ahead, else made now (the
        source must be usable: :meth:`get`)."""
        self.wait()
        if int(frame) in self._ahead:
            return self._ahead[int(frame)]
        found = self.get()
        assert found is not None  # asked only of a source that opened
        src, reader = found
        return src.masks(frame, reader[frame] if reader is not None else None)

    def start_ahead(self, frames: Sequence[int]) -> None:
        """Open the source and make the masks of ``frames`` in a thread (decoding and the
        segmentation model release the interpreter lock). Only while nothing else reads the
        source's images: the fit does not use the masks. What it raises is raised by
        :meth:`get` / :meth:`masks` / :meth:`wait`."""
        if self._thread is not None:
            return

        def work() -> None:
            try:
                found = self.get()
                if found is None or not found[0].usable:
                    return
                src, reader = found
                for f in frames:
                    if self._stop.is_set():
                        return
                    self._ahead[int(f)] = src.masks(f, reader[f] if reader is not None else None)
            except BaseException as err:  # noqa: BLE001 - raised again in the run's thread
                with self._lock:
                    self._error = self._error or err

        self._thread = threading.Thread(target=work, name="report-masks", daemon=True)
        self._thread.start()

    def wait(self) -> None:
        """Wait for the masks made ahead (:meth:`start_ahead`); raise what making them raised."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None
            if self._error is not None:
                raise self._error

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()  # it reads the source's images: done before they are closed
            self._thread = None
        if self._found is not None and self._found[1] is not None:
            self._found[1].close()
        self._found, self._opened, self._error = None, False, None
        self._ahead.clear()
        self._stop.clear()


def fit_reads_masks(cfg: RunConfig) -> bool:
    """Whether the fit may read the run's masks (they refine the shape): silhouettes in mode
    "shape", or "auto" with the user's masks or background frames (:data:`REFINE_KINDS`)."""
    sil = cfg.silhouettes
    return sil.mode == "shape" or (
        sil.mode == "auto" and (sil.masks is not None or sil.background is not None)
    )


REFINE_KINDS = ("user", "background")  # mask sources whose silhouettes refine in mode "auto"


def refines_shape(mode: str, kind: str) -> bool:
    """Whether masks of source ``kind`` refine the sequence shape in silhouette ``mode``."""
    return mode == "shape" or (mode == "auto" and kind in REFINE_KINDS)


def fit_masks(run_masks: RunMasks, cfg: RunConfig, cams, out: Path) -> dict:
    """SequenceFitter's mask arguments: the masks with the shape's silhouette weight (0
    where they do not refine the shape) and the limbs' (``SilhouetteOptions.limbs``); none
    when masks refine neither."""
    sil = cfg.silhouettes
    limbs = sil.limbs if sil.mode in ("shape", "auto") else 0.0
    found = run_masks.get() if sil.mode in ("shape", "auto") else None
    if found is None or not found[0].usable:
        return {}
    shape = refines_shape(sil.mode, found[0].kind)
    if not shape and limbs <= 0:
        return {}
    src, reader = found
    names = [c.name for c in cams]

    def masks(frame: int):
        fm = src.masks(frame, reader[frame] if reader is not None else None)
        if sil.write:
            write_masks(out / "masks", fm, names)
        return fm

    return {
        "masks": masks,
        "silhouette_weight": sil.weight if shape else 0.0,
        "frame_silhouette_weight": limbs,
    }
