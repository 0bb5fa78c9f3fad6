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


def fit_masks(cfg: RunConfig, cams, out: Path) -> dict:
    """SequenceFitter's mask arguments (none when silhouettes do not refine the shape)."""
    found = mask_source(cfg, cams) if cfg.silhouettes.mode == "shape" else None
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
