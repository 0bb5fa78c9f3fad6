"""The run's foreground masks (:mod:`closecap.detect.masks`) for the fit and the report."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from closecap.detect.masks import open_mask_source, write_masks
from closecap.detect.segment import keypoint_box
from closecap.io.frames import open_views
from closecap.pipeline.config import RunConfig
from closecap.pipeline.inputs import view_paths
from closecap.track.records import read_tracks_frame, track_file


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
    with :meth:`close`."""

    def __init__(self, cfg: RunConfig, cams):
        self.cfg, self.cams = cfg, cams
        self._opened = False
        self._found = None

    def get(self):
        """:func:`mask_source` of the run, computed once."""
        if not self._opened:
            self._found = mask_source(self.cfg, self.cams)
            self._opened = True
        return self._found

    def close(self) -> None:
        if self._found is not None and self._found[1] is not None:
            self._found[1].close()
        self._found, self._opened = None, False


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
