"""YOLO pose on onnxruntime: the default CPU back-end (no torch).

Weights are either an ultralytics ``.pt`` (exported to ONNX per input size on
first use and cached, see :mod:`closecap.detect.export`) or an ``.onnx`` file
with a fixed input: closecap's own export (BGR uint8 NHWC, input
``images_bgr``) or ultralytics' (``images``, RGB float NCHW in [0, 1]).
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np

from closecap.detect.base import DetectConfig, decode_pose_output
from closecap.detect.geometry import PAD_VALUE, input_size_for, letterbox_geometry, letterbox_image
from closecap.detect.weights import find_weights, onnx_path
from closecap.errors import InputError, MissingExtraError
from closecap.types import Person2D

log = logging.getLogger(__name__)


def _ort():
    try:
        import onnxruntime
    except ImportError as err:
        raise MissingExtraError("onnxruntime", "detect") from err
    return onnxruntime


class _Model:
    """One inference session with a fixed input size."""

    def __init__(self, session, path: str):
        self.session = session
        inp = session.get_inputs()[0]
        self.input_name = inp.name
        self.path = path
        shape = list(inp.shape)
        self.bgr_uint8 = inp.type == "tensor(uint8)"
        if self.bgr_uint8:  # (1, H, W, 3)
            h, w = shape[1], shape[2]
        else:  # (1, 3, H, W)
            h, w = shape[2], shape[3]
        if not (isinstance(h, int) and isinstance(w, int)):
            raise InputError(
                "the ONNX model has a dynamic input size; export a fixed one",
                path=path,
                fix="closecap detect export --imgsz H W",
            )
        self.size = (int(w), int(h))
        out = session.get_outputs()[0].shape
        channels = out[1] if len(out) == 3 and isinstance(out[1], int) else 56
        self.num_keypoints = (int(channels) - 5) // 3
        self.buffer = np.full((h, w, 3), PAD_VALUE, dtype=np.uint8)
        self.last_box = None

    def run(self, letterboxed: np.ndarray) -> np.ndarray:
        if self.bgr_uint8:
            x = letterboxed[None]
        else:
            x = np.ascontiguousarray(letterboxed[..., ::-1].transpose(2, 0, 1))[None]
            x = x.astype(np.float32) / 255.0
        return self.session.run(None, {self.input_name: x})[0][0]


class YoloOnnxDetector:
    """Multi-person 2D pose with a YOLO pose model on onnxruntime.

    weights: ``.pt`` or ``.onnx`` path; None finds the default YOLO11n-pose
        (:func:`closecap.detect.weights.find_weights`).
    config: thresholds and input size. threads: onnxruntime intra-op threads
        (default: all cores). cache: cache folder override.

    ``detect(image)`` -> list[Person2D] (COCO23). ``timings`` collects
    per-image (pre, infer, post) seconds.
    """

    name = "yolo-onnx"

    def __init__(
        self,
        weights: str | Path | None = None,
        config: DetectConfig | None = None,
        threads: int | None = None,
        cache: str | Path | None = None,
    ):
        self._ort = _ort()
        self.config = config or DetectConfig()
        self.cache = cache
        self.threads = int(threads) if threads else (os.cpu_count() or 1)
        self.weights = find_weights(weights, cache)
        self._models: dict[tuple[int, int], _Model] = {}
        self._fixed: _Model | None = None
        self.timings: list[tuple[float, float, float]] = []
        if self.weights.suffix.lower() == ".onnx":
            self._fixed = self._load(self.weights.read_bytes(), str(self.weights))

    def _options(self):
        so = self._ort.SessionOptions()
        so.intra_op_num_threads = self.threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = self._ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        # No busy-waiting between ops: on a shared 2-core machine spinning threads steal the
        # cores other processes (and video decoding) need; measured no slower here.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        return so

    def _load(self, model: bytes, label: str) -> _Model:
        providers = [
            p
            for p in self._ort.get_available_providers()
            if p in ("CUDAExecutionProvider", "CPUExecutionProvider")
        ]
        try:
            sess = self._ort.InferenceSession(model, self._options(), providers=providers)
        except Exception as err:  # noqa: BLE001 - onnxruntime raises its own untyped errors
            raise InputError(
                f"onnxruntime cannot load the model ({err})",
                path=label,
                fix="re-export it: closecap detect export --force",
            ) from None
        return _Model(sess, label)

    def model_for(self, image_size: tuple[int, int]) -> _Model:
        """The session for an image of ``image_size`` (w, h), exported on first use."""
        if self._fixed is not None:
            return self._fixed
        size = input_size_for(image_size, self.config.long_side)
        if size not in self._models:
            path = onnx_path(self.weights, size, self.cache)
            if not path.is_file():
                from closecap.detect.export import export_onnx

                log.info(
                    "exporting %s to ONNX for input width %d, height %d (once)",
                    self.weights.name,
                    *size,
                )
                export_onnx(self.weights, [size], self.cache)
            self._models[size] = self._load(path.read_bytes(), str(path))
        return self._models[size]

    def detect(self, image: np.ndarray) -> list[Person2D]:
        """People in ``image`` (H, W, 3) BGR uint8; see :class:`closecap.detect.base.Detector`."""
        if image is None or image.ndim != 3 or image.shape[2] != 3:
            shape = getattr(image, "shape", None)
            raise ValueError(f"expected an (H, W, 3) BGR image, got shape {shape}")
        t0 = time.perf_counter()
        model = self.model_for((image.shape[1], image.shape[0]))
        box = letterbox_geometry((image.shape[1], image.shape[0]), model.size)
        if box != model.last_box:  # another image size: the padding area changes
            model.buffer.fill(PAD_VALUE)
            model.last_box = box
        x = letterbox_image(image, box, model.buffer)
        t1 = time.perf_counter()
        raw = model.run(x)
        t2 = time.perf_counter()
        people = decode_pose_output(raw, box, self.config, model.num_keypoints)
        t3 = time.perf_counter()
        self.timings.append((t1 - t0, t2 - t1, t3 - t2))
        return people
