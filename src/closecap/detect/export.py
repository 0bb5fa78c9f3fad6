"""One-time conversion of ultralytics pose weights (``.pt``) into ONNX, without torch.

``export_onnx`` reads the checkpoint with :mod:`closecap.detect.torchzip`, builds
the graph with :mod:`closecap.detect.yolo_graph` (BatchNorm folded, BGR uint8
input) and writes it atomically into the cache, one file per input size. It
needs only ``onnx`` (part of the ``detect`` extra): no torch, no ultralytics.
``precision="int8"`` also writes the statically quantized graph of each size
(:mod:`closecap.detect.quantize`), calibrated on the frames given.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

from closecap.detect.quantize import (
    DEFAULT_CALIBRATION_FRAMES,
    bundled_demo_videos,
    calibration_images,
    quantize_pose_onnx,
)
from closecap.detect.torchzip import check_for_torch_load, load_torch_zip
from closecap.detect.weights import PRECISIONS, onnx_path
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
    return [
        _export_int8(weights, size, src, cache, out, force, calib, calib_frames)
        for size, src in zip(sizes, floats, strict=True)
    ]


def _export_int8(weights, size, src: Path, cache, out, force, calib, calib_frames) -> Path:
    path = onnx_path(weights, size, cache, "int8")
    if out is not None:
        path = Path(out) / path.name
    if path.is_file() and not force:
        log.info("kept %s", path)
        return path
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
    images = calibration_images(sources, size, calib_frames or DEFAULT_CALIBRATION_FRAMES)
    log.info("quantizing %s to int8 on %d calibration frames (about a minute)", src, len(images))
    atomic_write_bytes(path, quantize_pose_onnx(src.read_bytes(), images))
    log.info("wrote %s", path)
    return path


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
