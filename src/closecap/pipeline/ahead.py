"""Work a run starts ahead, in threads, of the stage that needs it: the detector (its
inference sessions loaded while the views are probed) and the decision to make the report's
masks during the fit (:meth:`closecap.pipeline.masks.RunMasks.start_ahead`)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

from closecap import detect as detect_pkg  # detector chosen at call time (tests swap it)
from closecap.pipeline.config import RunConfig
from closecap.pipeline.manifest import Manifest
from closecap.pipeline.masks import fit_reads_masks
from closecap.pipeline.report_masks import wanted
from closecap.pipeline.timing import StageTime


def create_detector(cfg: RunConfig, size: tuple[int, int] | None = None):
    """The run's detector; with ``size`` (w, h of the views' images) its inference sessions
    for that size loaded too (onnx: they are otherwise loaded on the first image)."""
    detector = detect_pkg.create_detector(
        cfg.detect.backend,
        cfg.detect.weights,
        detect_pkg.DetectConfig(conf=cfg.detect.conf, long_side=cfg.detect.long_side),
        precision=cfg.detect.precision,
        stream=cfg.detect.stream() if cfg.detect.backend == "onnx" else None,
    )
    warm = getattr(detector, "model_for", None)  # the onnx back-ends' sessions per input size
    if size is not None and callable(warm):
        warm(size)
    return detector


class DetectorAhead:
    """The run's detector made in a thread (:func:`create_detector`: onnxruntime's sessions
    loaded) while this one reads the calibration and probes the views; :meth:`get` waits
    for it and raises what making it raised."""

    def __init__(self, cfg: RunConfig, size: tuple[int, int] | None):
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="detector")
        self._future = self._pool.submit(create_detector, cfg, size)
        self._pool.shutdown(wait=False)

    def get(self):
        return self._future.result()


def masks_ahead(
    cfg: RunConfig, stages, frames: range, manifest: Manifest, timings: list[StageTime]
) -> bool:
    """Whether the report's masks are made ahead, in a thread during the fit
    (:meth:`RunMasks.start_ahead`): the run exports a report with silhouettes from masks
    made here (:func:`closecap.pipeline.report_masks.wanted`), the fit does not read the
    masks itself, and there is work to do (frames tracked here or left to fit; a finished
    run's rerun redraws nothing)."""
    if "export" not in stages or not wanted(cfg) or fit_reads_masks(cfg):
        return False
    tracked = any(t.stage == "track" and t.frames for t in timings)
    return cfg.redo or tracked or not all(manifest.is_done("fit", f) for f in frames)
