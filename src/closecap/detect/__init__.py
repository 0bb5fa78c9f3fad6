"""Pluggable 2D multi-person keypoint detectors (YOLO pose on onnxruntime or ultralytics).

``create_detector("onnx" | "torch", weights, config)`` returns an object with
``detect(image BGR) -> list[Person2D]`` (COCO23, foot rows at confidence 0).
``detect_views`` runs one over videos/image folders and writes OpenPose JSON.
"""

from __future__ import annotations

from pathlib import Path

from closecap.detect.base import DetectConfig, Detector, decode_pose_output

BACKENDS = ("onnx", "torch")


def create_detector(
    backend: str = "onnx",
    weights: str | Path | None = None,
    config: DetectConfig | None = None,
    threads: int | None = None,
    cache: str | Path | None = None,
    device: str | None = None,
) -> Detector:
    """A detector for ``backend``: ``onnx`` (onnxruntime, default CPU path, extra
    ``detect``) or ``torch`` (ultralytics, uses a GPU when present, extra ``detect-torch``).

    weights: ``.pt`` (any ultralytics pose model) or, for ``onnx``, an ``.onnx``;
    None = the default YOLO11n-pose. Raises MissingExtraError / InputError.
    """
    if backend == "onnx":
        from closecap.detect.yolo_onnx import YoloOnnxDetector

        return YoloOnnxDetector(weights, config, threads=threads, cache=cache)
    if backend == "torch":
        from closecap.detect.yolo_torch import YoloTorchDetector

        return YoloTorchDetector(weights, config, device=device, cache=cache)
    raise ValueError(f"unknown detector back-end {backend!r}; use one of {BACKENDS}")


def detect_views(*args, **kwargs):
    """See :func:`closecap.detect.runner.detect_views`."""
    from closecap.detect.runner import detect_views as run

    return run(*args, **kwargs)


__all__ = [
    "BACKENDS",
    "DetectConfig",
    "Detector",
    "create_detector",
    "decode_pose_output",
    "detect_views",
]
