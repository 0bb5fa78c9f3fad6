"""YOLO pose through ultralytics on torch (extra ``detect-torch``); uses a GPU when present.

Accepts any ultralytics pose weights (``yolo11{n,s,m,l,x}-pose.pt``, YOLOv8 pose...).
The image is passed as BGR, which is what ultralytics expects from NumPy arrays.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from closecap.detect.base import DetectConfig
from closecap.detect.torchzip import check_for_torch_load
from closecap.detect.weights import find_weights
from closecap.errors import InputError, MissingExtraError
from closecap.keypoints import NUM_KEYPOINTS
from closecap.types import Person2D


def _yolo_class():
    try:
        from ultralytics import YOLO
    except ImportError as err:
        raise MissingExtraError("ultralytics", "detect-torch") from err
    return YOLO


class YoloTorchDetector:
    """Multi-person 2D pose with ultralytics ``YOLO(weights).predict``.

    device: ``"cpu"``, ``"cuda:0"``... (None: ultralytics picks, GPU first).
    ``timings`` collects per-image (0, infer+post, 0) seconds.
    """

    name = "yolo-torch"

    def __init__(
        self,
        weights: str | Path | None = None,
        config: DetectConfig | None = None,
        device: str | None = None,
        cache: str | Path | None = None,
    ):
        yolo = _yolo_class()
        self.weights = find_weights(weights, cache)
        self.config = config or DetectConfig()
        self.device = device
        if self.weights.suffix.lower() != ".onnx":  # ultralytics torch.loads it: check first
            check_for_torch_load(self.weights)
        try:
            self.model = yolo(str(self.weights), task="pose")
        except Exception as err:  # noqa: BLE001 - ultralytics raises many types
            raise InputError(
                f"ultralytics cannot load the weights ({err})",
                path=self.weights,
                fix="pass ultralytics pose weights (*-pose.pt)",
            ) from None
        self.timings: list[tuple[float, float, float]] = []

    def detect(self, image: np.ndarray) -> list[Person2D]:
        t0 = time.perf_counter()
        res = self.model.predict(
            image,
            imgsz=self.config.long_side,
            conf=self.config.conf,
            iou=self.config.iou,
            max_det=self.config.max_people,
            device=self.device,
            verbose=False,
        )[0]
        people = []
        if res.boxes is not None and len(res.boxes):
            boxes = res.boxes.xyxy.cpu().numpy().astype(float)
            scores = res.boxes.conf.cpu().numpy().astype(float)
            kps = res.keypoints.data.cpu().numpy().astype(float)  # (N, 17, 3)
            for b, s, k in zip(boxes, scores, kps, strict=True):
                out = np.zeros((NUM_KEYPOINTS, 3))
                n = min(k.shape[0], 17)
                out[:n, : k.shape[1]] = k[:n]
                people.append(Person2D(keypoints=out, box=b, score=float(s)))
        self.timings.append((0.0, time.perf_counter() - t0, 0.0))
        return people
