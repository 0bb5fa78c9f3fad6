"""One-time conversion of ultralytics pose weights (``.pt``) into ONNX, without torch.

``export_onnx`` reads the checkpoint with :mod:`closecap.detect.torchzip`, builds
the graph with :mod:`closecap.detect.yolo_graph` (BatchNorm folded, BGR uint8
input) and writes it atomically into the cache, one file per input size. It
needs only ``onnx`` (part of the ``detect`` extra): no torch, no ultralytics.
``precision="int8"`` also writes the statically quantized graph of each size
(:mod:`closecap.detect.quantize`): the activation ranges are calibrated once, on the
frames given, at the default input sizes, and kept in the cache
(:func:`closecap.detect.weights.int8_ranges_path`); every size's int8 graph is made
from its float graph and those ranges in seconds.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

from closecap.detect.quantize import (
    DEFAULT_CALIBRATION_FRAMES,
    DEFAULT_RECIPE,
    Ranges,
    bundled_demo_videos,
    calibrate_ranges,
    calibration_images,
    merge_ranges,
    quantize_pose_onnx,
)
from closecap.detect.torchzip import check_for_torch_load, load_torch_zip
from closecap.detect.weights import PRECISIONS, int8_graphs, int8_ranges_path, onnx_path
from closecap.detect.yolo_graph import build_pose_onnx, pose_model_from_checkpoint
from closecap.detect.yolo_torch import _yolo_class
from closecap.errors import InputError
from closecap.io.atomic import atomic_write_bytes

log = logging.getLogger(__name__)

# (w, h) inputs exported by default: portrait and landscape at 640 px.
DEFAULT_INPUT_SIZES: tuple[tuple[int, int], ...] = ((384, 640), (640, 384))


def build_onnx_bytes(weights: str | Path, input_size: tuple[int, int]) -> bytes:
    """Serialized ONNX model of pose weights ``weights`` for input (w, h)."""
    model = pose_model_from_checkpoint(load_torch_zip(weights), path=str(weights))
    w, h = input_size
    return build_pose_onnx(model, height=int(h), width=int(w))


def export_onnx(
    weights: str | Path,
    input_sizes: Iterable[tuple[int, int]] = DEFAULT_INPUT_SIZES,
    cache: str | Path | None = None,
    out: str | Path | None = None,
    force: bool = False,
    via_ultralytics: bool = False,
    precision: str = "fp32",
    calib: Sequence[str | Path] | None = None,
    calib_frames: int | None = None,
) -> list[Path]:
    """Write the ONNX export of ``weights`` for each input size (w, h).

    Files go to the cache (:func:`closecap.detect.weights.onnx_path`), or into the
    folder ``out`` when given. Existing files are kept unless ``force``.
    via_ultralytics: use ultralytics' own exporter (needs the ``detect-torch``
    extra) instead of closecap's, e.g. for layers closecap's builder lacks.
    precision: "fp32", or "int8" for the quantized graphs (the float ones are
    written too, as their source). calib: videos / image folders to calibrate
    int8 on (default: the bundled demo videos of a source checkout);
    calib_frames: how many frames (default 64).
    Returns the paths written or found (the int8 ones for precision "int8").
    """
    if precision not in PRECISIONS:
        raise InputError(
            f"unknown precision {precision!r}", fix=f"use one of {', '.join(PRECISIONS)}"
        )
    sizes = [tuple(int(v) for v in size) for size in input_sizes]
    floats = _export_float(weights, sizes, cache, out, force, via_ultralytics)
    if precision == "fp32":
        return floats
    ranges: list[Ranges] = []  # read or calibrated on the first size that needs them
    return [
        _export_int8(weights, size, src, cache, out, force, calib, calib_frames, ranges)
        for size, src in zip(sizes, floats, strict=True)
    ]


def _export_int8(weights, size, src: Path, cache, out, force, calib, calib_frames, ranges) -> Path:
    path = onnx_path(weights, size, cache, "int8")
    if out is not None:
        path = Path(out) / path.name
    if path.is_file() and not force:
        log.info("kept %s", path)
        return path
    if not ranges:
        ranges.append(int8_ranges(weights, cache, force, calib, calib_frames))
    atomic_write_bytes(path, quantize_pose_onnx(src.read_bytes(), ranges[0], DEFAULT_RECIPE))
    log.info("wrote %s", path)
    return path


def int8_ranges(
    weights: str | Path,
    cache: str | Path | None = None,
    force: bool = False,
    calib: Sequence[str | Path] | None = None,
    calib_frames: int | None = None,
) -> Ranges:
    """The activation ranges of ``weights``' graphs for int8 (tensor name -> (low, high)),
    read from the cache, or calibrated (when missing, or ``force``) on ``calib_frames``
    frames (default 64) of ``calib`` (default: the bundled demo videos) at each default
    input size, merged, and written to the cache; the cached int8 graphs made with
    other ranges are then deleted (each is made again on first use)."""
    path = int8_ranges_path(weights, cache)
    if path.is_file() and not force:
        try:
            doc = json.loads(path.read_text())
            return {k: (float(lo), float(hi)) for k, (lo, hi) in doc["ranges"].items()}
        except (OSError, ValueError, KeyError, TypeError):
            log.warning("%s is unreadable: calibrating again", path)
    sources = list(calib or [])
    if not sources:
        demo = bundled_demo_videos()
        if demo is None:
            raise InputError(
                "int8 quantization needs calibration frames and no bundled demo videos exist",
                fix="give videos or image folders of your scenes: "
                "closecap detect export --precision int8 --calib PATH...",
            )
        sources = [demo]
    frames = calib_frames or DEFAULT_CALIBRATION_FRAMES
    floats = _export_float(weights, list(DEFAULT_INPUT_SIZES), cache, None, False, False)
    found = []
    for size, src in zip(DEFAULT_INPUT_SIZES, floats, strict=True):
        images = calibration_images(sources, size, frames)
        log.info("calibrating int8 ranges on %d frames at %dx%d (once)", len(images), *size)
        found.append(calibrate_ranges(src.read_bytes(), images, DEFAULT_RECIPE.method))
    ranges = merge_ranges(*found)
    for stale in int8_graphs(weights, cache):  # made with the old ranges: remade on use
        stale.unlink(missing_ok=True)
    doc = {
        "recipe": DEFAULT_RECIPE.tag,
        "calibration": {"sources": [str(s) for s in sources], "frames": frames},
        "sizes": [list(s) for s in DEFAULT_INPUT_SIZES],
        "ranges": {k: [lo, hi] for k, (lo, hi) in sorted(ranges.items())},
    }
    atomic_write_bytes(path, json.dumps(doc, indent=0).encode())
    log.info("wrote %s", path)
    return ranges


def _export_float(weights, input_sizes, cache, out, force, via_ultralytics) -> list[Path]:
    weights = Path(weights)
    model = None
    paths = []
    for size in input_sizes:
        w, h = (int(v) for v in size)
        path = onnx_path(weights, (w, h), cache)
        if out is not None:
            path = Path(out) / path.name
        if path.is_file() and not force:
            log.info("kept %s", path)
            paths.append(path)
            continue
        if via_ultralytics:
            atomic_write_bytes(path, _ultralytics_onnx(weights, h, w))
            log.info("wrote %s with ultralytics (input height %d, width %d)", path, h, w)
            paths.append(path)
            continue
        if model is None:
            model = pose_model_from_checkpoint(load_torch_zip(weights), path=str(weights))
        atomic_write_bytes(path, build_pose_onnx(model, height=h, width=w))
        log.info("wrote %s (input height %d, width %d)", path, h, w)
        paths.append(path)
    return paths


def _ultralytics_onnx(weights: Path, height: int, width: int) -> bytes:
    """ultralytics' ``YOLO(pt).export(format="onnx")`` for one size, as bytes."""

    yolo = _yolo_class()
    with tempfile.TemporaryDirectory(prefix="closecap-ulx-") as tmp:
        local = Path(tmp) / weights.name
        shutil.copyfile(weights, local)  # ultralytics writes next to the weights
        check_for_torch_load(local)  # ultralytics torch.loads it, running its pickle
        produced = yolo(str(local), task="pose").export(
            format="onnx", imgsz=[int(height), int(width)], simplify=True
        )
        return Path(produced).read_bytes()
