"""INT8 versions of the pose graph: onnxruntime's static quantization, calibrated on real frames.

Two steps, so that a graph of any input size (the full pass's, the windows' and the
crops', :mod:`closecap.detect.stream`) gets its int8 version in seconds:

- :func:`calibrate_ranges` runs a float graph over letterboxed calibration frames and
  records each activation tensor's range (MinMax, or a percentile of its histogram);
  the builder names tensors the same at every input size, so ranges recorded at the
  default sizes (:func:`merge_ranges` of the portrait and landscape graphs) serve them
  all. The export keeps them in the cache next to the graphs.
- :func:`quantize_pose_onnx` turns a float graph into a QDQ graph (int8 or uint8
  weights per output channel, uint8 activations) with those ranges, no inference.

What stays float (:func:`float_nodes`): the decoding at the end of the Pose head (DFL
softmax, anchors, strides, sigmoids) and the head's box/score/keypoint branches (their
outputs are offsets the decoding multiplies by the stride: one uint8 step would be
several pixels); the stem (the first convolution, whose input is the raw 0-255
pixels: on CPUs without VNNI the int8 dot products saturate there); and the attention
block (C2PSA: the matrix products and the softmax). Measured: docs/detection.md.

Calibration frames come from videos or image folders the caller names
(:func:`calibration_images`), or from the demo videos bundled with a source
checkout (``examples/demo/videos``).
"""

from __future__ import annotations

import inspect
import logging
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from closecap.detect.geometry import PAD_VALUE, letterbox_geometry, letterbox_image
from closecap.errors import InputError, MissingExtraError
from closecap.io.frames import IMAGE_SUFFIXES, VIDEO_SUFFIXES

log = logging.getLogger(__name__)

# What of the Pose head stays float: "branches" = the box/score/keypoint branches after
# the neck (every node with at most 3 convolutions to the output) and the decoding,
# "head" = the decoding and the last convolutions, "decode" = only the decoding,
# "none" = nothing (everything onnxruntime can quantize).
KEEP_FLOAT = ("branches", "head", "decode", "none")
_LEVELS = {"none": -1, "decode": 0, "head": 1, "branches": 3}
DEFAULT_CALIBRATION_FRAMES = 64
METHODS = ("minmax", "percentile")
WEIGHT_TYPES = ("int8", "uint8")
_CONV_OPS = ("Conv", "ConvTranspose")

Ranges = dict[str, tuple[float, float]]


@dataclass(frozen=True)
class Int8Recipe:
    """How a float pose graph is quantized (see the module docstring).

    keep_float: the head's float part (``KEEP_FLOAT``, or an int k: every node with at
    most k convolutions to the output). stem: keep the first this many convolutions
    float; attention: the attention block. weights: "int8" (onnxruntime's default, u8s8 products)
    or "uint8" (u8u8). method: activation ranges "minmax" or "percentile" (99.999 %).
    reduce_range: 7-bit weights.
    """

    keep_float: str | int = "branches"
    stem: int = 1
    attention: bool = True
    weights: str = "int8"
    method: str = "minmax"
    reduce_range: bool = False

    def __post_init__(self):
        if isinstance(self.keep_float, str) and self.keep_float not in KEEP_FLOAT:
            raise ValueError(f"keep_float must be one of {KEEP_FLOAT}, got {self.keep_float!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.weights not in WEIGHT_TYPES:
            raise ValueError(f"weights must be one of {WEIGHT_TYPES}, got {self.weights!r}")

    @property
    def tag(self) -> str:
        """A short text naming the recipe (stored in the graph's metadata)."""
        parts = [f"head={self.keep_float}", f"w={self.weights}", self.method]
        parts += [f"stem={self.stem}"] + (["attention"] if self.attention else [])
        return ",".join(parts + (["reduce_range"] if self.reduce_range else []))


DEFAULT_RECIPE = Int8Recipe(keep_float=6)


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


def head_nodes(model, keep_float: str | int) -> list[str]:
    """Names of the Pose head's nodes left float for ``keep_float`` (see ``KEEP_FLOAT``;
    an int k: the decoding and every node with at most k convolutions from it to the
    output)."""
    depth = conv_depths(model)
    k = _LEVELS[keep_float] if isinstance(keep_float, str) else int(keep_float)
    return [name for name, d in depth.items() if d <= k]


def stem_nodes(model, convs: int = 1) -> list[str]:
    """Names of the nodes before the ``convs + 1``-th convolution (in the graph's
    topological order): the input's cast and transpose, the first ``convs``
    convolutions and their activations."""
    out, seen = [], 0
    for node in model.graph.node:
        if node.op_type in _CONV_OPS:
            seen += 1
            if seen > convs:
                break
        out.append(node.name)
    return out if convs > 0 else []


def attention_nodes(model) -> list[str]:
    """Names of the nodes of each attention block (YOLO11's C2PSA): from the Split that
    divides the block's input to the Concat that joins its two halves again, for every
    MatMul outside the decoding tail. Nodes must be named."""
    nodes = list(model.graph.node)
    index = {n.name: i for i, n in enumerate(nodes)}
    producer = {o: n for n in nodes for o in n.output}
    consumers: dict[str, list] = {}
    for n in nodes:
        for name in n.input:
            consumers.setdefault(name, []).append(n)

    def closure(start, step) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            n = todo.pop()
            if n.name in seen:
                continue
            seen.add(n.name)
            todo.extend(step(n))
        return seen

    def up(n):
        return [producer[i] for i in n.input if i in producer]

    def down(n):
        return [c for o in n.output for c in consumers.get(o, ())]

    depth = conv_depths(model)
    out: set[str] = set()
    for mm in nodes:
        if mm.op_type != "MatMul" or depth[mm.name] == 0:
            continue
        before, after = closure(mm, up), closure(mm, down)
        splits = sorted(index[n] for n in before if nodes[index[n]].op_type == "Split")
        for i in reversed(splits):  # the nearest Split whose other half bypasses to a Concat
            split = nodes[i]
            joins = [
                c
                for o in split.output
                for c in consumers.get(o, ())
                if c.op_type == "Concat" and c.name in after
            ]
            if joins:
                end = min(joins, key=lambda c: index[c.name])
                inside = closure(split, down) & closure(end, up)
                out |= inside
                break
    return [n.name for n in nodes if n.name in out]


def float_nodes(model, recipe: Int8Recipe | str | int = DEFAULT_RECIPE) -> list[str]:
    """Names of the nodes ``recipe`` leaves float (a ``KEEP_FLOAT`` level or int alone:
    that part of the head only). Nodes must be named (:func:`name_nodes`)."""
    if not isinstance(recipe, Int8Recipe):
        recipe = Int8Recipe(keep_float=recipe, stem=0, attention=False)
    keep = set(head_nodes(model, recipe.keep_float))
    keep |= set(stem_nodes(model, int(recipe.stem)))
    if recipe.attention:
        keep |= set(attention_nodes(model))
    return [n.name for n in model.graph.node if n.name in keep]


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


def _preprocessed(onnx, q, model_bytes: bytes, tmp: Path):
    """``model_bytes`` with named nodes after onnxruntime's quantization pre-processing
    (shape inference and graph clean-up; skipped when it fails), as a ModelProto and path."""
    model = onnx.load_from_string(model_bytes)
    name_nodes(model)
    src, pre = tmp / "float.onnx", tmp / "pre.onnx"
    onnx.save(model, str(src))
    try:
        q.quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
    except Exception as err:  # noqa: BLE001 - pre-processing is an optimisation only
        log.info("quantization pre-processing skipped (%s)", err)
        pre = src
    return onnx.load(str(pre)), pre


def calibrate_ranges(model_bytes: bytes, images: np.ndarray, method: str = "minmax") -> Ranges:
    """Per activation tensor of a float pose graph, its (low, high) range over
    ``images`` ((N, h, w, 3) inputs in the graph's layout, :func:`calibration_images`):
    the extremes ("minmax") or the 99.999 % percentile of its histogram ("percentile").
    """
    onnx, q = _quant()  # the optional extra, checked; then its submodules
    from onnxruntime.quantization.calibrate import CalibrationMethod, create_calibrator

    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "minmax":
        # No "max_intermediate_outputs": onnxruntime 1.32 drops the frames it holds when
        # that many are reached instead of folding them into the ranges.
        how, opts = CalibrationMethod.MinMax, {"symmetric": False}
    else:
        how, opts = CalibrationMethod.Percentile, {"symmetric": False, "percentile": 99.999}
    with tempfile.TemporaryDirectory(prefix="closecap-int8-") as tmp:
        model, pre = _preprocessed(onnx, q, model_bytes, Path(tmp))
        calibrator = create_calibrator(
            Path(pre),
            None,
            augmented_model_path=str(Path(tmp) / "augmented.onnx"),
            calibrate_method=how,
            providers=["CPUExecutionProvider"],
            extra_options=opts,
        )
        reader = _FrameReader(model.graph.input[0].name, np.asarray(images, dtype=np.uint8))
        calibrator.collect_data(reader)
        data = calibrator.compute_data()
    items = data.data.items() if hasattr(data, "data") else data.items()
    out: Ranges = {}
    for name, value in items:
        lo, hi = value.range_value if hasattr(value, "range_value") else value
        out[str(name)] = (float(np.min(lo)), float(np.max(hi)))
    return out


def merge_ranges(*ranges: Mapping[str, Sequence[float]]) -> Ranges:
    """The union of tensor ranges (per tensor the lowest low and the highest high)."""
    out: Ranges = {}
    for r in ranges:
        for name, (lo, hi) in r.items():
            a, b = out.get(name, (float(lo), float(hi)))
            out[name] = (min(a, float(lo)), max(b, float(hi)))
    return out


def _qdq_quantizer(q, model, recipe: Int8Recipe, ranges: Ranges, exclude: list[str]):
    """onnxruntime's QDQ quantizer over ``model`` with fixed tensor ranges (the
    constructor's arguments changed across onnxruntime versions)."""
    # the optional extra (detect), present: _quant() was called first
    from onnxruntime.quantization.calibrate import CalibrationMethod, TensorsData
    from onnxruntime.quantization.qdq_quantizer import QDQQuantizer
    from onnxruntime.quantization.registry import QDQRegistry, QLinearOpsRegistry

    data = TensorsData(
        CalibrationMethod.MinMax,
        {k: (np.float32(lo), np.float32(hi)) for k, (lo, hi) in ranges.items()},
    )
    weight = q.QuantType.QUInt8 if recipe.weights == "uint8" else q.QuantType.QInt8
    kwargs = {
        "per_channel": True,
        "reduce_range": recipe.reduce_range,
        "weight_qType": weight,
        "activation_qType": q.QuantType.QUInt8,
        "tensors_range": data,
        "nodes_to_quantize": [],
        "nodes_to_exclude": exclude,
        "op_types_to_quantize": sorted(set(QDQRegistry) | set(QLinearOpsRegistry)),
        "extra_options": {"ActivationSymmetric": False, "WeightSymmetric": True},
    }
    params = inspect.signature(QDQQuantizer.__init__).parameters
    if "mode" in params:  # onnxruntime < 1.18
        kwargs.update(mode=q.QuantizationMode.QLinearOps, static=True)
    return QDQQuantizer(model, **{k: v for k, v in kwargs.items() if k in params})


def quantize_pose_onnx(
    model_bytes: bytes,
    ranges: Mapping[str, Sequence[float]] | np.ndarray,
    recipe: Int8Recipe | None = None,
    **options,
) -> bytes:
    """INT8 (QDQ) version of a float pose graph.

    model_bytes: serialized float ONNX graph with one input whose batch may be
        dynamic (closecap's export: BGR uint8 NHWC, any graph works).
    ranges: activation ranges from :func:`calibrate_ranges` (of this graph or of the
        same network at another input size), or calibration inputs (N, h, w, 3) in
        the graph's input layout, calibrated here.
    recipe: what stays float and how weights are stored (default ``DEFAULT_RECIPE``);
        ``options`` override its fields (``keep_float="head"``, ``stem=0``, ...).
    Returns the serialized quantized graph (metadata ``precision`` = "int8",
    ``int8_recipe`` = the recipe's tag). Tensors without a range stay float.
    """
    onnx, q = _quant()
    recipe = Int8Recipe(**{**(recipe or DEFAULT_RECIPE).__dict__, **options})
    if isinstance(ranges, np.ndarray):
        ranges = calibrate_ranges(model_bytes, ranges, recipe.method)
    with tempfile.TemporaryDirectory(prefix="closecap-int8-") as tmp:
        model, _ = _preprocessed(onnx, q, model_bytes, Path(tmp))
        known = {t: (float(lo), float(hi)) for t, (lo, hi) in ranges.items()}
        missing = _tensors_without_range(model, known)
        exclude = set(float_nodes(model, recipe)) | missing
        quantizer = _qdq_quantizer(q, model, recipe, known, sorted(exclude))
        quantizer.quantize_model()
        out = quantizer.model.model
    for key, value in (
        ("precision", "int8"),
        ("int8_recipe", recipe.tag),
        ("int8_keep_float", str(recipe.keep_float)),
    ):
        entry = out.metadata_props.add()
        entry.key, entry.value = key, value
    return out.SerializeToString()


def _tensors_without_range(model, ranges: Ranges) -> set[str]:
    """Names of the nodes with a float activation input or output that has no range
    (left float rather than guessed)."""
    inits = {t.name for t in model.graph.initializer}
    typed = {v.name: v.type.tensor_type.elem_type for v in model.graph.value_info}
    typed.update({v.name: v.type.tensor_type.elem_type for v in model.graph.input})
    typed.update({v.name: v.type.tensor_type.elem_type for v in model.graph.output})
    out = set()
    for node in model.graph.node:
        for t in list(node.input) + list(node.output):
            if t and t not in inits and typed.get(t) == 1 and t not in ranges:  # 1 = FLOAT
                out.add(node.name)
    return out
