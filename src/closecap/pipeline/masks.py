"""The run's foreground masks (:mod:`closecap.detect.masks`) for the fit and the report."""

from __future__ import annotations

from pathlib import Path

from closecap.detect.masks import open_mask_source, write_masks
from closecap.io.frames import open_views
from closecap.pipeline.config import RunConfig
from closecap.pipeline.inputs import view_paths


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
    return open_mask_source(names, sizes, reader, sil.masks, sil.background), reader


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


def fit_masks(run_masks: RunMasks, cfg: RunConfig, cams, out: Path) -> dict:
    """SequenceFitter's mask arguments (none when silhouettes do not refine the shape)."""
    found = run_masks.get() if cfg.silhouettes.mode == "shape" else None
    if found is None or not found[0].usable:
        return {}
    src, reader = found
    names = [c.name for c in cams]

    def masks(frame: int):
        fm = src.masks(frame, reader[frame] if reader is not None else None)
        if cfg.silhouettes.write:
            write_masks(out / "masks", fm, names)
        return fm

    return {"masks": masks, "silhouette_weight": cfg.silhouettes.weight}
