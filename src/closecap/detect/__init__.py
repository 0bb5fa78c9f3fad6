"""Pluggable 2D multi-person keypoint detectors (YOLO pose on onnxruntime or ultralytics).

``create_detector("onnx" | "torch", weights, config)`` returns an object with
``detect(image BGR) -> list[Person2D]`` (COCO23, foot rows at confidence 0);
the onnx one also has ``detect_batch(images)`` (the views of a frame in one call)
and runs float or int8 graphs (``precision``). ``detect_views`` runs one over
videos/image folders and writes OpenPose JSON.
"""

from __future__ import annotations

from pathlib import Path

from closecap.detect.base import DetectConfig, Detector, decode_pose_output
from closecap.detect.keyframes import KeyframeDetector
from closecap.detect.runner import detect_views as run
from closecap.detect.stream import StreamConfig, StreamDetector
from closecap.detect.weights import PRECISIONS
from closecap.detect.yolo_onnx import YoloOnnxDetector
from closecap.detect.yolo_torch import YoloTorchDetector
from closecap.errors import InputError

BACKENDS = ("onnx", "torch")
DEFAULT_PRECISION = "fp32"  # int8 misses the keypoint target (docs/detection.md): opt-in


def create_detector(
    backend: str = "onnx",
    weights: str | Path | None = None,
    config: DetectConfig | None = None,
    threads: int | None = None,
    cache: str | Path | None = None,
    device: str | None = None,
    precision: str = DEFAULT_PRECISION,
    stream: StreamConfig | None = None,
) -> Detector:
    """A detector for ``backend``: ``onnx`` (onnxruntime, default CPU path, extra
    ``detect``) or ``torch`` (ultralytics, uses a GPU when present, extra ``detect-torch``).

    weights: ``.pt`` (any ultralytics pose model) or, for ``onnx``, an ``.onnx``;
    None = the default YOLO11n-pose. precision: "fp32" or "int8" (onnx only).
    stream: where and how the onnx detector runs (full image every N frames, person
    crops, mirrored inputs; :mod:`closecap.detect.stream`; keyframes with the frames between
    interpolated: :mod:`closecap.detect.keyframes`); None or the plain config: the full
    image on every frame.
    Raises MissingExtraError / InputError.
    """
    if precision not in PRECISIONS:
        raise InputError(
            f"unknown detector precision {precision!r}", fix=f"use one of {', '.join(PRECISIONS)}"
        )
    plain = stream is None or stream.plain
    if backend == "onnx":
        det = YoloOnnxDetector(weights, config, threads=threads, cache=cache, precision=precision)
        if plain:
            return det
        assert stream is not None
        streamed = StreamDetector(det, stream)
        return KeyframeDetector(streamed) if stream.keyframes > 1 else streamed  # type: ignore[return-value]
    if not plain:
        raise InputError(
            "person crops, mirrored inputs and full passes every N frames need the onnx back-end",
            fix="drop --backend torch, or give --no-detector-crops --no-detector-flip "
            "--detect-every 1",
        )
    if precision != "fp32":
        raise InputError(
            f"precision {precision} needs the onnx back-end", fix="drop --backend torch"
        )
    if backend == "torch":
        return YoloTorchDetector(weights, config, device=device, cache=cache)
    raise ValueError(f"unknown detector back-end {backend!r}; use one of {BACKENDS}")


def detect_views(*args, **kwargs):
    """See :func:`closecap.detect.runner.detect_views`."""

    return run(*args, **kwargs)


__all__ = [
    "BACKENDS",
    "DEFAULT_PRECISION",
    "PRECISIONS",
    "DetectConfig",
    "KeyframeDetector",
    "StreamConfig",
    "StreamDetector",
    "Detector",
    "create_detector",
    "decode_pose_output",
    "detect_views",
]
