"""What the workers of a distributed run do: the Ray tasks of
:mod:`closecap.pipeline.distributed`, plain functions (made remote there) around the chunk
work of :mod:`closecap.pipeline.chunks`, each on one CPU."""

from __future__ import annotations

import os
import socket
import tempfile
from collections.abc import Sequence

import cv2

import closecap
from closecap.pipeline.chunks import (
    chunk_detector,
    detect_chunk,
    fit_chunk,
    relabel_chunk,
    track_chunk,
)
from closecap.pipeline.report_masks import write_report_masks


def check_node(paths: Sequence[str], out: str) -> dict:
    """On one node: its address, closecap version, and the first path it cannot see."""

    def unseen(p: str) -> bool:  # an input folder that is empty here: a missing mount
        return not os.path.exists(p) or (os.path.isdir(p) and not os.listdir(p))

    missing = next((p for p in paths if unseen(p)), None)
    if missing is None:
        try:
            with tempfile.NamedTemporaryFile(dir=out, prefix=".tmp-node-check-"):
                pass
        except OSError:
            missing = out
    return {"node": socket.gethostname(), "version": closecap.__version__, "missing": missing}


def one_core() -> None:
    """A task has one CPU: OpenCV's own thread pool (image resizing, colour conversion) on
    one thread too (onnxruntime runs on one thread, NumPy's BLAS on Ray's
    ``OMP_NUM_THREADS=1``)."""
    if cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)


def warm_task(cfg) -> None:
    """Start a worker: this module's imports and, for a run that detects, the detector."""
    one_core()
    if cfg.keypoints is None and "detect" in cfg.stage_range():
        chunk_detector(cfg)


def detect_task(cfg, cams, view, chunk, out, frames=None):
    one_core()
    return detect_chunk(cfg, cams, view, chunk, out, frames)


def track_task(cfg, cams, chunk, overlap, num_frames, out):
    one_core()
    return track_chunk(cfg, cams, chunk, overlap, num_frames, out)


def relabel_task(out, chunk, mapping, names):
    relabel_chunk(out, chunk, mapping, names)


def fit_task(cfg, cams, model, chunk, frames, starts, out, previous, state, end):
    one_core()
    return fit_chunk(cfg, cams, model, chunk, frames, starts, out, previous, state, end)


def masks_task(cfg, cams, out, frames):
    one_core()
    write_report_masks(cfg, cams, out, frames)


def export_task(fn, *args):
    """A task of the chunked export (:mod:`closecap.pipeline.export_tasks`): ``fn(*args)``."""
    one_core()
    return fn(*args)
