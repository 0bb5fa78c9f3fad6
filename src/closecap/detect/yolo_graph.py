"""Build an ONNX graph of an ultralytics YOLO pose model from its checkpoint, without torch.

The module tree read by :func:`closecap.detect.torchzip.load_torch_zip` (``ckpt["model"]``,
an ``ultralytics.nn.tasks.PoseModel``) is walked in the order of its ``model``
``Sequential``; each module's ``f`` (inputs) and the model's ``save`` list wire
the graph exactly as ultralytics' own forward pass does. Supported blocks: Conv,
DWConv, Conv2d, Sequential, C2f, C3k2, C3, C3k, Bottleneck, SPPF, C2PSA,
PSABlock, Attention, Upsample, Concat and the Pose head (DFL box decoding and
keypoint decoding). That covers the YOLO11 and YOLOv8 pose families.

Numerical choices:

- BatchNorm is folded into the preceding convolution in float64, then stored as
  float32 (the checkpoint holds float16 weights; the fold is exact up to rounding).
- The input is the letterboxed **BGR uint8 image, NHWC** ``(N, H, W, 3)``: the
  RGB swap and the 1/255 scaling are folded into the first convolution's weights
  (a convolution is linear and zero padding stays zero), so no per-pixel NumPy
  work is needed before inference.
- Anchors are constants for the fixed input height and width; the batch size N
  is dynamic (every Reshape copies dimension 0), so the views of one frame run
  as one call. Nodes are named after their outputs (quantization excludes by name).

When this module changes what it builds, bump ``closecap.detect.weights.GRAPH_VERSION``
(it is part of the cached file names, so stale exports are not reused).

Output ``(N, 4 + nc + K*3, A)`` like ultralytics' ONNX export: box centre x, y,
width, height in input pixels, class scores (sigmoid), then per keypoint x, y
in input pixels and visibility (sigmoid). ``A`` = anchors over the 3 strides.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from closecap.detect.torchzip import Stub
from closecap.errors import InputError, MissingExtraError

OPSET = 17


@dataclass(frozen=True)
class PoseModelInfo:
    """Facts about a pose checkpoint needed to run it.

    strides: (L,) pixel stride of each head level. kpt_shape: (K, D) keypoints
    and values per keypoint (D = 3: x, y, visibility). num_classes: nc.
    """

    strides: tuple[float, ...]
    kpt_shape: tuple[int, int]
    num_classes: int
    names: dict


def _onnx():
    try:
        import onnx  # noqa: F401
        from onnx import helper, numpy_helper
    except ImportError as err:
        raise MissingExtraError("onnx", "detect") from err
    return onnx, helper, numpy_helper


def pose_model_from_checkpoint(ckpt: Any, path: str = "") -> Stub:
    """The model module of an ultralytics checkpoint (``ema`` when ``model`` is absent)."""
    model = None
    if isinstance(ckpt, dict):
        model = ckpt.get("model") or ckpt.get("ema")
    elif isinstance(ckpt, Stub):
        model = ckpt
    if not isinstance(model, Stub) or "_modules" not in model.__dict__:
        raise InputError("not an ultralytics model checkpoint (no 'model' module)", path=path)
    if model.type_name != "PoseModel" or getattr(model, "kpt_shape", None) is None:
        raise InputError(
            f"checkpoint holds a {model.type_name}, not a pose model",
            path=path,
            fix="pass ultralytics *-pose.pt weights (e.g. yolo11n-pose.pt)",
        )
    return model


def model_info(model: Stub) -> PoseModelInfo:
    head = model.child("model").children()[-1][1]
    return PoseModelInfo(
        strides=tuple(float(s) for s in np.asarray(head.stride).ravel()),
        kpt_shape=tuple(int(v) for v in head.kpt_shape),
        num_classes=int(head.nc),
        names=dict(getattr(model, "names", {}) or {}),
    )


class _Builder:
    """Accumulates ONNX nodes and initializers; each op returns its output name."""

    def __init__(self, helper, numpy_helper):
        self.h = helper
        self.nph = numpy_helper
        self.nodes: list = []
        self.inits: list = []
        self.n = 0
        self.first_conv = True

    def name(self, base: str) -> str:
        self.n += 1
        return f"{base}_{self.n}"

    def const(self, arr: np.ndarray, base: str = "c") -> str:
        name = self.name(base)
        self.inits.append(self.nph.from_array(np.ascontiguousarray(arr), name))
        return name

    def ints(self, values) -> str:
        return self.const(np.asarray(values, dtype=np.int64), "i")

    def op(self, op_type: str, inputs: list[str], **attrs) -> str:
        out = self.name(op_type.lower())
        self.nodes.append(self.h.make_node(op_type, inputs, [out], name=out, **attrs))
        return out

    def ops(self, op_type: str, inputs: list[str], n_out: int, **attrs) -> list[str]:
        outs = [self.name(op_type.lower()) for _ in range(n_out)]
        self.nodes.append(self.h.make_node(op_type, inputs, outs, name=outs[0], **attrs))
        return outs

    # -- layers ---------------------------------------------------------------
    def conv2d(self, conv: Stub, x: str, bn: Stub | None = None) -> str:
        w = np.asarray(conv.param("weight"), dtype=np.float64)
        b = conv.param("bias")
        b = np.zeros(w.shape[0]) if b is None else np.asarray(b, dtype=np.float64)
        if bn is not None:
            scale = np.asarray(bn.param("weight"), np.float64) / np.sqrt(
                np.asarray(bn.param("running_var"), np.float64) + float(bn.eps)
            )
            w = w * scale[:, None, None, None]
            b = (b - np.asarray(bn.param("running_mean"), np.float64)) * scale + np.asarray(
                bn.param("bias"), np.float64
            )
        if self.first_conv:
            # Input is BGR in [0, 255]; the model expects RGB in [0, 1].
            w = w[:, ::-1] / 255.0
            self.first_conv = False
        pad = tuple(int(p) for p in _pair(conv.padding))
        return self.op(
            "Conv",
            [x, self.const(w.astype(np.float32), "w"), self.const(b.astype(np.float32), "b")],
            kernel_shape=[int(k) for k in _pair(conv.kernel_size)],
            strides=[int(s) for s in _pair(conv.stride)],
            dilations=[int(d) for d in _pair(conv.dilation)],
            pads=[pad[0], pad[1], pad[0], pad[1]],
            group=int(conv.groups),
        )

    def act(self, act: Stub | None, x: str) -> str:
        kind = act.type_name if act is not None else "Identity"
        if kind == "Identity":
            return x
        if kind == "SiLU":
            return self.op("Mul", [x, self.op("Sigmoid", [x])])
        if kind == "ReLU":
            return self.op("Relu", [x])
        raise InputError(f"unsupported activation {act.cls}")

    def concat(self, xs: list[str], axis: int = 1) -> str:
        return self.op("Concat", xs, axis=axis)

    def split(self, x: str, sizes: list[int], axis: int = 1) -> list[str]:
        return self.ops("Split", [x, self.ints(sizes)], len(sizes), axis=axis)


def _pair(v) -> tuple:
    if isinstance(v, (tuple, list)):
        return tuple(v) if len(v) == 2 else (v[0], v[0])
    return (v, v)


class _Walker:
    """Emits each module type's forward pass (mirrors ultralytics' modules)."""

    def __init__(self, g: _Builder, shapes: dict[str, tuple[int, ...]]):
        self.g = g
        self.shapes = shapes  # static (C, H, W) of the head's input tensors
        self.hw = (0, 0)  # spatial size at the current top-level layer's input

    def forward(self, m: Stub, x: Any) -> Any:
        fn = getattr(self, f"m_{m.type_name}", None)
        if fn is None:
            raise InputError(
                f"unsupported layer {m.cls} in the checkpoint",
                fix="use --backend torch for this model",
            )
        return fn(m, x)

    # basic
    def m_Conv(self, m, x):
        bn = m.child("bn") if "bn" in m._modules else None
        y = self.g.conv2d(m.child("conv"), x, bn)
        return self.g.act(m._modules.get("act"), y)

    m_DWConv = m_Conv

    def m_Conv2d(self, m, x):
        return self.g.conv2d(m, x)

    def m_Sequential(self, m, x):
        for _, c in m.children():
            x = self.forward(c, x)
        return x

    def m_Identity(self, m, x):
        return x

    def m_Upsample(self, m, x):
        s = float(_pair(m.scale_factor)[0])
        scales = self.g.const(np.array([1, 1, s, s], np.float32), "scales")
        return self.g.op(
            "Resize",
            [x, "", scales],
            mode="nearest",
            coordinate_transformation_mode="asymmetric",
            nearest_mode="floor",
        )

    def m_Concat(self, m, xs):
        return self.g.concat(list(xs), axis=int(m.d))

    def m_MaxPool2d(self, m, x):
        k, s, p = (int(_pair(v)[0]) for v in (m.kernel_size, m.stride, m.padding))
        return self.g.op("MaxPool", [x], kernel_shape=[k, k], strides=[s, s], pads=[p, p, p, p])

    # blocks
    def m_Bottleneck(self, m, x):
        y = self.forward(m.child("cv2"), self.forward(m.child("cv1"), x))
        return self.g.op("Add", [x, y]) if bool(m.add) else y

    def m_C2f(self, m, x):
        y = self.forward(m.child("cv1"), x)
        c = int(m.c)
        ys = self.g.split(y, [c, c])
        for _, blk in m.child("m").children():
            ys.append(self.forward(blk, ys[-1]))
        return self.forward(m.child("cv2"), self.g.concat(ys))

    m_C3k2 = m_C2f

    def m_C3(self, m, x):
        a = self.forward(m.child("m"), self.forward(m.child("cv1"), x))
        b = self.forward(m.child("cv2"), x)
        return self.forward(m.child("cv3"), self.g.concat([a, b]))

    m_C3k = m_C3

    def m_SPPF(self, m, x):
        ys = [self.forward(m.child("cv1"), x)]
        for _ in range(3):
            ys.append(self.forward(m.child("m"), ys[-1]))
        return self.forward(m.child("cv2"), self.g.concat(ys))

    def m_C2PSA(self, m, x):
        c = int(m.c)
        a, b = self.g.split(self.forward(m.child("cv1"), x), [c, c])
        b = self.forward(m.child("m"), b)
        return self.forward(m.child("cv2"), self.g.concat([a, b]))

    def m_PSABlock(self, m, x):
        add = bool(m.add)
        y = self.forward(m.child("attn"), x)
        x = self.g.op("Add", [x, y]) if add else y
        y = self.forward(m.child("ffn"), x)
        return self.g.op("Add", [x, y]) if add else y

    def m_Attention(self, m, x):
        g = self.g
        c = int(m.child("proj").child("conv").out_channels)
        h, w = self.hw
        n = h * w
        nh, kd, hd = int(m.num_heads), int(m.key_dim), int(m.head_dim)
        qkv = self.forward(m.child("qkv"), x)
        qkv = g.op("Reshape", [qkv, g.ints([0, nh, 2 * kd + hd, n])])
        q, k, v = g.split(qkv, [kd, kd, hd], axis=2)
        attn = g.op("MatMul", [g.op("Transpose", [q], perm=[0, 1, 3, 2]), k])
        attn = g.op("Mul", [attn, g.const(np.array(float(m.scale), np.float32), "scale")])
        attn = g.op("Softmax", [attn], axis=-1)
        y = g.op("MatMul", [v, g.op("Transpose", [attn], perm=[0, 1, 3, 2])])
        y = g.op("Reshape", [y, g.ints([0, c, h, w])])
        v_img = g.op("Reshape", [v, g.ints([0, c, h, w])])
        y = g.op("Add", [y, self.forward(m.child("pe"), v_img)])
        return self.forward(m.child("proj"), y)

    def m_Pose(self, m, xs):
        g = self.g
        nc, reg = int(m.nc), int(m.reg_max)
        nk = int(m.kpt_shape[0]) * int(m.kpt_shape[1])
        strides = np.asarray(m.stride, dtype=np.float64).ravel()
        anchors, stride_row = [], []
        box_cls, kpts = [], []
        for i, x in enumerate(xs):
            _, h, w = self.shapes[x]
            box = self.forward(m.child("cv2").children()[i][1], x)
            cls = self.forward(m.child("cv3").children()[i][1], x)
            shape = g.ints([0, 4 * reg + nc, h * w])
            box_cls.append(g.op("Reshape", [g.concat([box, cls]), shape]))
            kp = self.forward(m.child("cv4").children()[i][1], x)
            kpts.append(g.op("Reshape", [kp, g.ints([0, nk, h * w])]))
            sy, sx = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
            anchors.append(np.stack([sx.ravel(), sy.ravel()]))
            stride_row.append(np.full(h * w, strides[i]))
        anc = np.concatenate(anchors, axis=1)  # (2, A) in grid units
        st = np.concatenate(stride_row)  # (A,)
        a = anc.shape[1]
        box, cls = g.split(g.concat(box_cls, axis=2), [4 * reg, nc], axis=1)
        # DFL: expectation over reg_max bins of a softmax, per box side.
        box = g.op("Softmax", [g.op("Reshape", [box, g.ints([0, 4, reg, a])])], axis=2)
        dfl_w = np.asarray(m.child("dfl").child("conv").param("weight"), np.float32).reshape(
            1, 1, reg, 1
        )
        dist = g.op(
            "ReduceSum", [g.op("Mul", [box, g.const(dfl_w, "dfl")]), g.ints([2])], keepdims=0
        )  # (1, 4, A): left, top, right, bottom
        lt, rb = g.split(dist, [2, 2], axis=1)
        anc_c = g.const(anc[None].astype(np.float32), "anchors")
        st_c = g.const(st[None, None].astype(np.float32), "strides")
        x1y1 = g.op("Sub", [anc_c, lt])
        x2y2 = g.op("Add", [anc_c, rb])
        cxy = g.op("Mul", [g.op("Add", [x1y1, x2y2]), g.const(np.array(0.5, np.float32), "half")])
        wh = g.op("Sub", [x2y2, x1y1])
        dbox = g.op("Mul", [g.concat([cxy, wh], axis=1), st_c])
        cls = g.op("Sigmoid", [cls])
        # Keypoints: xy = (raw * 2 + anchor - 0.5) * stride ; visibility = sigmoid.
        kk, kdim = int(m.kpt_shape[0]), int(m.kpt_shape[1])
        kp = g.op("Reshape", [g.concat(kpts, axis=2), g.ints([0, kk, kdim, a])])
        parts = g.split(kp, [2] + ([kdim - 2] if kdim > 2 else []), axis=2)
        xy = g.op("Mul", [parts[0], g.const(np.array(2.0, np.float32), "two")])
        xy = g.op("Add", [xy, g.const((anc - 0.5)[None, None].astype(np.float32), "anc_k")])
        xy = g.op("Mul", [xy, g.const(st[None, None, None].astype(np.float32), "st_k")])
        if kdim > 2:
            xy = g.concat([xy, g.op("Sigmoid", [parts[1]])], axis=2)
        kp = g.op("Reshape", [xy, g.ints([0, nk, a])])
        return g.concat([dbox, cls, kp], axis=1)


def _layer_out_shape(layer: Stub, in_shapes: list[tuple[int, int, int]]) -> tuple[int, int, int]:
    """Static (C, H, W) after one top-level layer, from its modules' attributes."""
    kind = layer.type_name
    c, h, w = in_shapes[0]
    if kind in ("Conv", "DWConv"):
        conv = layer.child("conv")
        s = int(_pair(conv.stride)[0])
        k = int(_pair(conv.kernel_size)[0])
        p = int(_pair(conv.padding)[0])
        return (int(conv.out_channels), (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1)
    if kind == "Upsample":
        s = int(float(_pair(layer.scale_factor)[0]))
        return (c, h * s, w * s)
    if kind == "Concat":
        return (sum(s[0] for s in in_shapes), h, w)
    # Blocks keep the spatial size; their channels come from the last conv.
    last = _last_conv(layer)
    return (int(last.out_channels), h, w)


def _last_conv(m: Stub) -> Stub:
    if m.type_name == "Conv2d":
        return m
    for _, c in reversed(m.children()):
        found = _last_conv(c)
        if found is not None:
            return found
    return None


def build_pose_onnx(model: Stub, height: int, width: int) -> bytes:
    """Serialized ONNX model of ``model`` for BGR uint8 input (N, height, width, 3), N dynamic.

    ``height`` and ``width`` must be multiples of the largest stride (32).
    Raises :class:`MissingExtraError` when the ``onnx`` package is absent.
    """
    onnx, helper, numpy_helper = _onnx()
    info = model_info(model)
    smax = int(max(info.strides))
    if height % smax or width % smax or height <= 0 or width <= 0:
        raise InputError(f"input size {width}x{height} must be positive multiples of {smax}")
    g = _Builder(helper, numpy_helper)
    walker = _Walker(g, {})
    x = g.op(
        "Transpose", [g.op("Cast", ["images_bgr"], to=onnx.TensorProto.FLOAT)], perm=[0, 3, 1, 2]
    )
    cur, cur_shape = x, (3, height, width)
    saved: dict[int, tuple[str, tuple[int, int, int]]] = {}
    save = set(int(s) for s in model.save)
    layers = model.child("model").children()
    out = None
    for idx, (_, layer) in enumerate(layers):
        f = layer.f
        if isinstance(f, int) and f == -1:
            inp, in_shapes = cur, [cur_shape]
        elif isinstance(f, int):
            inp, in_shapes = saved[f][0], [saved[f][1]]
        else:
            pairs = [(cur, cur_shape) if j == -1 else saved[j] for j in f]
            inp, in_shapes = [p[0] for p in pairs], [p[1] for p in pairs]
        if isinstance(inp, list):
            for name, shp in zip(inp, in_shapes, strict=True):
                walker.shapes[name] = shp
        else:
            walker.shapes[inp] = in_shapes[0]
        walker.hw = in_shapes[0][1:]
        if layer.type_name == "Pose":
            out = walker.forward(layer, inp)
            break
        cur = walker.forward(layer, inp)
        cur_shape = _layer_out_shape(layer, in_shapes)
        walker.shapes[cur] = cur_shape
        if idx in save or int(getattr(layer, "i", idx)) in save:
            saved[int(getattr(layer, "i", idx))] = (cur, cur_shape)
    if out is None:
        raise InputError("the checkpoint has no Pose head")
    g.nodes.append(helper.make_node("Identity", [out], ["output0"], name="output0"))
    n_out = 4 + info.num_classes + info.kpt_shape[0] * info.kpt_shape[1]
    n_anchors = sum((height // int(s)) * (width // int(s)) for s in info.strides)
    graph = helper.make_graph(
        g.nodes,
        "closecap_yolo_pose",
        [
            helper.make_tensor_value_info(
                "images_bgr", onnx.TensorProto.UINT8, ["batch", height, width, 3]
            )
        ],
        [
            helper.make_tensor_value_info(
                "output0", onnx.TensorProto.FLOAT, ["batch", n_out, n_anchors]
            )
        ],
        initializer=g.inits,
    )
    proto = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="closecap"
    )
    proto.ir_version = 8
    meta = {
        "strides": ",".join(str(s) for s in info.strides),
        "kpt_shape": ",".join(str(v) for v in info.kpt_shape),
        "imgsz": f"{height},{width}",
        "input": "bgr_uint8_nhwc",
    }
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    return proto.SerializeToString()
