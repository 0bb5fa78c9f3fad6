"""YOLO pose on onnxruntime: the default CPU back-end (no torch).

Weights are either an ultralytics ``.pt`` (exported to ONNX per input size on
first use and cached, see :mod:`closecap.detect.export`) or an ``.onnx`` file
with a fixed input: closecap's own export (BGR uint8 NHWC, input
``images_bgr``) or ultralytics' (``images``, RGB float NCHW in [0, 1]).

precision "int8" runs the statically quantized graph of the same weights
(:mod:`closecap.detect.quantize`, made on first use from the bundled demo frames
unless ``closecap detect export --precision int8`` made it first).
``detect_batch`` runs the images of one frame (all views) as one inference call
when the graph's batch is dynamic (closecap's exports are).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from closecap.detect.base import DetectConfig, ImageMap, decode_pose_output
from closecap.detect.crops import merge_flipped, unflip_raw
from closecap.detect.export import export_onnx
from closecap.detect.geometry import PAD_VALUE, input_size_for, letterbox_geometry, letterbox_image
from closecap.detect.weights import PRECISIONS, find_weights, onnx_path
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
    """The inference session(s) of one graph with a fixed input size.

    With several sessions (one per worker, each with its share of the threads), a
    batch is split into as many contiguous chunks, run concurrently (onnxruntime
    releases the GIL); a single image runs on one more session with all the threads,
    made on first use by ``make_single``.
    """

    def __init__(self, sessions: Sequence, path: str, make_single: Callable | None = None):
        self.sessions = list(sessions)
        self.session = self.sessions[0]
        self._make_single = make_single if len(self.sessions) > 1 else None
        self._single = None
        self._pool = (
            ThreadPoolExecutor(len(self.sessions) - 1, thread_name_prefix="closecap-ort")
            if len(self.sessions) > 1
            else None
        )
        inp = self.session.get_inputs()[0]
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
        self.dynamic_batch = not (isinstance(shape[0], int) and shape[0] == 1)
        out = self.session.get_outputs()[0].shape
        channels = out[1] if len(out) == 3 and isinstance(out[1], int) else 56
        self.num_keypoints = (int(channels) - 5) // 3
        self.buffer = np.full((h, w, 3), PAD_VALUE, dtype=np.uint8)
        self.last_box = None

    def run(self, letterboxed: np.ndarray) -> np.ndarray:
        """Raw output (C, A) of one letterboxed (h, w, 3) input."""
        return self.run_batch(letterboxed[None])[0]

    def run_batch(self, batch: np.ndarray) -> np.ndarray:
        """Raw outputs (N, C, A) of letterboxed inputs (N, h, w, 3): one call when the
        graph's batch is dynamic, else one per image."""
        n = len(batch)
        if n == 1 and self._make_single is not None:
            if self._single is None:
                self._single = self._make_single()
            return self._run(self._single, batch)
        if self._pool is None or n < 2:
            return self._run(self.session, batch)
        chunks = np.array_split(np.arange(n), min(n, len(self.sessions)))
        futures = [
            self._pool.submit(self._run, sess, batch[idx])
            for sess, idx in zip(self.sessions[1:], chunks[1:], strict=False)
        ]
        first = self._run(self.session, batch[chunks[0]])
        return np.concatenate([first] + [f.result() for f in futures])

    def _run(self, session, batch: np.ndarray) -> np.ndarray:
        if not self.dynamic_batch and len(batch) > 1:
            return np.concatenate([self._run(session, b[None]) for b in batch])
        if self.bgr_uint8:
            x = batch
        else:
            x = np.ascontiguousarray(batch[..., ::-1].transpose(0, 3, 1, 2))
            x = x.astype(np.float32) / 255.0
        return session.run(None, {self.input_name: x})[0]

    @property
    def precision(self) -> str:
        """ "int8" for a graph made by :mod:`closecap.detect.quantize`, else "fp32"."""
        meta = self.session.get_modelmeta().custom_metadata_map
        return meta.get("precision", "fp32")


class YoloOnnxDetector:
    """Multi-person 2D pose with a YOLO pose model on onnxruntime.

    weights: ``.pt`` or ``.onnx`` path; None finds the default YOLO11n-pose
        (:func:`closecap.detect.weights.find_weights`).
    config: thresholds and input size. threads: onnxruntime threads in all
        (default: all cores). sessions: sessions per graph sharing those threads
        (default 2 when threads >= 2: a batch of views is split between them, which
        costs less CPU than one session with 2 intra-op threads, see
        docs/detection.md; a single image gets a session with all the threads).
        cache: cache folder override. precision: "fp32" or "int8" (the quantized
        graph; needs ``.pt`` weights or a quantized ``.onnx``).

    ``detect(image)`` -> list[Person2D] (COCO23); ``detect_batch(images)`` the
    same for several images in one inference call. ``timings`` collects
    per-image (pre, infer, post) seconds (a batch's time shared evenly).
    """

    name = "yolo-onnx"

    def __init__(
        self,
        weights: str | Path | None = None,
        config: DetectConfig | None = None,
        threads: int | None = None,
        cache: str | Path | None = None,
        precision: str = "fp32",
        sessions: int | None = None,
    ):
        if precision not in PRECISIONS:
            raise InputError(
                f"unknown detector precision {precision!r}",
                fix=f"use one of {', '.join(PRECISIONS)}",
            )
        self._ort = _ort()
        self.config = config or DetectConfig()
        self.cache = cache
        self.precision = precision
        self.threads = int(threads) if threads else (os.cpu_count() or 1)
        self.sessions = max(1, min(int(sessions or (2 if self.threads >= 2 else 1)), self.threads))
        self.weights = find_weights(weights, cache)
        self._models: dict[tuple[int, int], _Model] = {}
        self._fixed: _Model | None = None
        self.timings: list[tuple[float, float, float]] = []
        if self.weights.suffix.lower() == ".onnx":
            self._fixed = self._load(self.weights.read_bytes(), str(self.weights))
            if self._fixed.precision != precision:
                raise InputError(
                    f"this .onnx is a {self._fixed.precision} graph, not {precision}",
                    path=self.weights,
                    fix="pass the .pt weights (closecap makes the int8 graph) or "
                    f"--detector-precision {self._fixed.precision}",
                )

    def _options(self, threads: int):
        so = self._ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = self._ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        # No busy-waiting between ops: on a shared 2-core machine spinning threads steal the
        # cores other processes (and video decoding) need (no slower: docs/detection.md).
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        return so

    def _load(self, model: bytes, label: str) -> _Model:
        providers = [
            p
            for p in self._ort.get_available_providers()
            if p in ("CUDAExecutionProvider", "CPUExecutionProvider")
        ]
        share = max(1, self.threads // self.sessions)

        def make(threads: int):
            return self._ort.InferenceSession(model, self._options(threads), providers=providers)

        try:
            sessions = [make(share) for _ in range(self.sessions)]
        except Exception as err:  # noqa: BLE001 - onnxruntime raises its own untyped errors
            raise InputError(
                f"onnxruntime cannot load the model ({err})",
                path=label,
                fix="re-export it: closecap detect export --force",
            ) from None
        return _Model(sessions, label, make_single=lambda: make(self.threads))

    @property
    def fixed_input(self) -> tuple[int, int] | None:
        """(w, h) of the one input of an ``.onnx`` weights file; None for ``.pt`` weights
        (a graph per input size, exported on first use)."""
        return None if self._fixed is None else self._fixed.size

    def model_for(self, image_size: tuple[int, int]) -> _Model:
        """The session for a whole image of ``image_size`` (w, h) at ``config.long_side``."""
        if self._fixed is not None:
            return self._fixed
        return self.model_at(input_size_for(image_size, self.config.long_side))

    def model_at(self, size: tuple[int, int]) -> _Model:
        """The session for model input ``size`` (w, h; multiples of 32), exported on first
        use (a fixed ``.onnx`` has only its own size)."""
        if self._fixed is not None:
            return self._fixed
        size = (int(size[0]), int(size[1]))
        if size not in self._models:
            path = onnx_path(self.weights, size, self.cache, self.precision)
            if not path.is_file():
                log.info(
                    "exporting %s to ONNX (%s) for input width %d, height %d (once)",
                    self.weights.name,
                    self.precision,
                    *size,
                )
                export_onnx(self.weights, [size], self.cache, precision=self.precision)
            self._models[size] = self._load(path.read_bytes(), str(path))
        return self._models[size]

    def infer(
        self, model: _Model, batch: np.ndarray, maps: Sequence[ImageMap], flip: bool = False
    ) -> list[list[Person2D]]:
        """People in each prepared input of ``batch`` (N, h, w, 3) BGR uint8, mapped back
        to image pixels by ``maps[j]`` (a letterbox or a crop), in one inference call.

        flip: also run the mirrored inputs (in the same call) and average each person's
        keypoints with its mirrored detection (:func:`closecap.detect.crops.merge_flipped`).
        """
        return self._decode(model, self._raw(model, batch, flip), maps, flip)

    @staticmethod
    def _raw(model: _Model, batch: np.ndarray, flip: bool) -> np.ndarray:
        """Raw outputs of ``batch`` (N, h, w, 3), then of its mirror images when ``flip``."""
        x = np.concatenate([batch, batch[:, :, ::-1]]) if flip else batch
        return model.run_batch(np.ascontiguousarray(x))

    def _decode(
        self, model: _Model, raw: np.ndarray, maps: Sequence[ImageMap], flip: bool
    ) -> list[list[Person2D]]:
        n = len(maps)
        out = []
        for j in range(n):
            people = decode_pose_output(raw[j], maps[j], self.config, model.num_keypoints)
            if flip:
                mirrored = unflip_raw(raw[n + j], model.size[0], model.num_keypoints)
                people = merge_flipped(
                    people,
                    decode_pose_output(mirrored, maps[j], self.config, model.num_keypoints),
                )
            out.append(people)
        return out

    def detect_batch(
        self, images: Sequence[np.ndarray], flip: bool = False
    ) -> list[list[Person2D]]:
        """People in each of ``images`` ((H, W, 3) BGR uint8 each, sizes may differ), the
        images of one input size run as one inference call; equals ``[detect(i) for i in
        images]`` up to float rounding. flip: see :meth:`infer`."""
        for image in images:
            _check_image(image)
        out: list[list[Person2D] | None] = [None] * len(images)
        groups: dict[tuple[int, int], list[int]] = {}
        for k, image in enumerate(images):
            groups.setdefault((image.shape[1], image.shape[0]), []).append(k)
        for src_size, idx in groups.items():
            t0 = time.perf_counter()
            model = self.model_for(src_size)
            box = letterbox_geometry(src_size, model.size)
            w, h = model.size
            batch = np.full((len(idx), h, w, 3), PAD_VALUE, dtype=np.uint8)
            for j, k in enumerate(idx):
                letterbox_image(images[k], box, batch[j])
            t1 = time.perf_counter()
            raw = self._raw(model, batch, flip)
            t2 = time.perf_counter()
            found = self._decode(model, raw, [box] * len(idx), flip)
            t3 = time.perf_counter()
            for k, people in zip(idx, found, strict=True):
                out[k] = people
            n = len(idx)
            self.timings.extend([((t1 - t0) / n, (t2 - t1) / n, (t3 - t2) / n)] * n)
        return out  # type: ignore[return-value]

    def detect(self, image: np.ndarray) -> list[Person2D]:
        """People in ``image`` (H, W, 3) BGR uint8; see :class:`closecap.detect.base.Detector`."""
        _check_image(image)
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


def _check_image(image) -> None:
    if image is None or getattr(image, "ndim", 0) != 3 or image.shape[2] != 3:
        shape = getattr(image, "shape", None)
        raise ValueError(f"expected an (H, W, 3) BGR image, got shape {shape}")
