"""INT8 versions of the pose graph: onnxruntime's static quantization, calibrated on real frames.

``quantize_pose_onnx`` turns a float ONNX pose graph (closecap's export, see
:mod:`closecap.detect.export`) into a QDQ graph with int8 per-channel weights and
uint8 activations whose ranges come from letterboxed calibration frames
(``onnxruntime.quantization.quantize_static``). The keypoint and box decoding at
the end of the Pose head (everything after the last convolutions: DFL softmax,
anchors, strides, sigmoids) stays float, and so do, by default, the head's
box/score/keypoint branches: their outputs are keypoint offsets that the
decoding multiplies by the stride, where one uint8 step would be several pixels.

Calibration frames come from videos or image folders the caller names
(:func:`calibration_images`), or from the demo videos bundled with a source
checkout (``examples/demo/videos``).
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from closecap.detect.geometry import PAD_VALUE, letterbox_geometry, letterbox_image
from closecap.errors import InputError, MissingExtraError
from closecap.io.frames import IMAGE_SUFFIXES, VIDEO_SUFFIXES

log = logging.getLogger(__name__)

# What stays float: "branches" = the Pose head's box/score/keypoint branches after the neck
# (every node with at most 3 convolutions to the output) and the decoding (default),
# "head" = the decoding and the last convolutions, "decode" = only the decoding,
# "none" = everything onnxruntime can quantize.
KEEP_FLOAT = ("branches", "head", "decode", "none")
_LEVELS = {"none": -1, "decode": 0, "head": 1, "branches": 3}
DEFAULT_CALIBRATION_FRAMES = 64
_CONV_OPS = ("Conv", "ConvTranspose")


def _quant():
    try:
        import onnx
        from onnxruntime import quantization
    except ImportError as err:
        raise MissingExtraError("onnxruntime.quantization", "detect") from err
    return onnx, quantization


def bundled_demo_videos() -> Path | None:
    """``examples/demo/videos`` of a source checkout, or None (an installed wheel has none)."""
    folder = Path(__file__).resolve().parents[3] / "examples" / "demo" / "videos"
    return folder if folder.is_dir() and any(folder.glob("*.mp4")) else None


def name_nodes(model) -> None:
    """Give every unnamed node of ``model`` (an onnx ModelProto) its first output's name."""
    used = {n.name for n in model.graph.node if n.name}
    for node in model.graph.node:
        if not node.name:
            base = node.output[0] if node.output else node.op_type
            name, k = base, 0
            while name in used:
                k += 1
                name = f"{base}_{k}"
            node.name = name
            used.add(name)


def conv_depths(model) -> dict[str, int]:
    """Per node name: the most convolutions on any path from that node to the outputs,
    the node itself included (0 for the decoding tail of a pose graph, 1 for the last
    convolutions, 3 for the whole box/keypoint branches of YOLO11's head). Nodes must
    be named (:func:`name_nodes`)."""
    consumers: dict[str, list] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    depth: dict[str, int] = {}
    for node in reversed(list(model.graph.node)):  # ONNX nodes are topologically sorted
        after = [depth[c.name] for out in node.output for c in consumers.get(out, ())]
        depth[node.name] = max(after, default=0) + (node.op_type in _CONV_OPS)
    return depth


def float_nodes(model, keep_float: str | int) -> list[str]:
    """Names of the nodes left in float for ``keep_float`` (see ``KEEP_FLOAT``; an int k
    keeps the decoding and every node with at most k convolutions from it to the output)."""
    depth = conv_depths(model)
    k = _LEVELS[keep_float] if isinstance(keep_float, str) else int(keep_float)
    return [name for name, d in depth.items() if d <= k]


def _read_frames(path: Path, limit: int) -> list[np.ndarray]:
    """Up to ``limit`` BGR frames spread evenly over a video, an image or an image folder."""
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
        pick = files[:: max(1, len(files) // max(1, limit))][:limit]
        return [img for img in (cv2.imread(str(p)) for p in pick) if img is not None]
    if path.suffix.lower() in IMAGE_SUFFIXES:
        img = cv2.imread(str(path))
        return [] if img is None else [img]
    cap = cv2.VideoCapture(str(path))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        want = set(np.linspace(0, max(n - 1, 0), num=min(limit, max(n, 1))).round().astype(int))
        frames, i = [], 0
        while i <= max(want, default=-1):
            ok, img = cap.read()
            if not ok:
                break
            if i in want:
                frames.append(img)
            i += 1
        return frames
    finally:
        cap.release()


def calibration_images(
    sources: Sequence[str | Path],
    input_size: tuple[int, int],
    limit: int = DEFAULT_CALIBRATION_FRAMES,
) -> np.ndarray:
    """Letterboxed calibration inputs (N, h, w, 3) BGR uint8 for a graph of ``input_size`` (w, h).

    sources: videos, images or folders (of images, or of videos one per view);
    about ``limit`` frames in all, spread evenly over the sources and over each
    video's length. Raises InputError when nothing decodes.
    """
    files: list[Path] = []
    for src in sources:
        p = Path(src)
        if not p.exists():
            raise InputError("calibration input not found", path=p, fix="check the path")
        videos = []
        if p.is_dir():
            videos = sorted(q for q in p.iterdir() if q.suffix.lower() in VIDEO_SUFFIXES)
        files.extend(videos or [p])
    per_file = max(1, -(-int(limit) // max(1, len(files))))
    out = []
    w, h = input_size
    for f in files:
        for img in _read_frames(f, per_file):
            if img.ndim != 3 or img.shape[2] != 3:
                continue
            box = letterbox_geometry((img.shape[1], img.shape[0]), (w, h))
            out.append(letterbox_image(img, box, np.full((h, w, 3), PAD_VALUE, np.uint8)))
    if not out:
        raise InputError(
            "no calibration frame could be read",
            path=", ".join(str(s) for s in sources),
            fix="pass videos or image folders with --calib PATH",
        )
    return np.stack(out)


class _FrameReader:
    """onnxruntime ``CalibrationDataReader`` over letterboxed frames, ``batch`` at a time."""

    def __init__(self, input_name: str, images: np.ndarray, batch: int = 1):
        self.input_name = input_name
        self.images = images
        self.batch = max(1, int(batch))
        self._it: Iterator | None = None

    def _batches(self) -> Iterator[dict]:
        for i in range(0, len(self.images), self.batch):
            yield {self.input_name: np.ascontiguousarray(self.images[i : i + self.batch])}

    def get_next(self) -> dict | None:
        if self._it is None:
            self._it = self._batches()
        return next(self._it, None)

    def rewind(self) -> None:
        self._it = None


def quantize_pose_onnx(
    model_bytes: bytes,
    images: np.ndarray,
    keep_float: str | int = "branches",
    method: str = "minmax",
    reduce_range: bool = False,
) -> bytes:
    """INT8 (QDQ) version of a float pose graph, calibrated on ``images``.

    model_bytes: serialized float ONNX graph with one input whose batch may be
        dynamic (closecap's export: BGR uint8 NHWC, any graph works).
    images: (N, h, w, 3) calibration inputs in the graph's input layout
        (:func:`calibration_images` for closecap's graphs).
    keep_float: see ``KEEP_FLOAT``. method: "minmax" or "percentile" (99.999 %)
        activation ranges. reduce_range: 7-bit weights (for CPUs whose int8 dot
        products saturate). Weights int8 per output channel, activations uint8.
    Returns the serialized quantized graph.
    """
    onnx, q = _quant()
    if isinstance(keep_float, str) and keep_float not in KEEP_FLOAT:
        raise ValueError(f"keep_float must be one of {KEEP_FLOAT}, got {keep_float!r}")
    methods = {"minmax": q.CalibrationMethod.MinMax, "percentile": q.CalibrationMethod.Percentile}
    if method not in methods:
        raise ValueError(f"method must be one of {sorted(methods)}, got {method!r}")
    model = onnx.load_from_string(model_bytes)
    name_nodes(model)
    exclude = float_nodes(model, keep_float)
    input_name = model.graph.input[0].name
    with tempfile.TemporaryDirectory(prefix="closecap-int8-") as tmp:
        src, pre, dst = (Path(tmp) / n for n in ("float.onnx", "pre.onnx", "int8.onnx"))
        onnx.save(model, str(src))
        try:
            q.quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        except Exception as err:  # noqa: BLE001 - pre-processing is an optimisation only
            log.info("quantization pre-processing skipped (%s)", err)
            pre = src
        extra = {"ActivationSymmetric": False, "WeightSymmetric": True}
        if method == "percentile":
            extra["CalibPercentile"] = 99.999
        q.quantize_static(
            str(pre),
            str(dst),
            _FrameReader(input_name, np.asarray(images, dtype=np.uint8)),
            quant_format=q.QuantFormat.QDQ,
            per_channel=True,
            reduce_range=reduce_range,
            activation_type=q.QuantType.QUInt8,
            weight_type=q.QuantType.QInt8,
            nodes_to_exclude=sorted(exclude),
            calibrate_method=methods[method],
            calibration_providers=["CPUExecutionProvider"],
            extra_options=extra,
        )
        out = onnx.load(str(dst))
    for key, value in (("precision", "int8"), ("int8_keep_float", str(keep_float))):
        entry = out.metadata_props.add()
        entry.key, entry.value = key, value
    return out.SerializeToString()
