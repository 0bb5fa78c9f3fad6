"""The torch-free ONNX graph builder against an independent NumPy forward pass.

A tiny YOLO-pose-like module tree (Conv, C3k2 with Bottleneck and C3k, SPPF, C2PSA with
attention, Upsample, Concat, Pose head with DFL) with random float16 weights and
un-folded BatchNorm is built here as the reader would return it; the ONNX graph (BN folded,
BGR uint8 input) must give the same raw output as the NumPy reference. Needs onnx and
onnxruntime (the ``detect`` extra), no weights, no torch.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import pytest

pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from closecap.detect.torchzip import Stub  # noqa: E402
from closecap.detect.yolo_graph import build_pose_onnx, model_info  # noqa: E402

RNG = np.random.default_rng(7)


def _stub(name: str, children=None, params=None, **attrs) -> Stub:
    cls = type(name, (Stub,), {"cls": f"fake.{name}"})
    s = cls()
    s.__dict__.update(
        {
            "_modules": OrderedDict(children or {}),
            "_parameters": OrderedDict(params or {}),
            "_buffers": OrderedDict(),
        }
    )
    s.__dict__.update(attrs)
    return s


def _h(*shape, scale=1.0):
    return (RNG.standard_normal(shape) * scale).astype(np.float16)


def conv2d(c1, c2, k=1, s=1, g=1, bias=False):
    w = _h(c2, c1 // g, k, k, scale=1.5 / np.sqrt(c1 // g * k * k))
    params = {"weight": w}
    if bias:
        params["bias"] = _h(c2, scale=0.1)
    return _stub(
        "Conv2d",
        params=params,
        in_channels=c1,
        out_channels=c2,
        kernel_size=(k, k),
        stride=(s, s),
        padding=(k // 2, k // 2),
        dilation=(1, 1),
        groups=g,
    )


def conv(c1, c2, k=1, s=1, g=1, act=True, kind="Conv"):
    bn = _stub("BatchNorm2d", eps=1e-3)
    bn._buffers.update(
        running_mean=_h(c2, scale=0.2), running_var=(RNG.uniform(0.5, 2.0, c2)).astype(np.float16)
    )
    bn._parameters.update(
        weight=RNG.uniform(0.5, 1.5, c2).astype(np.float16), bias=_h(c2, scale=0.1)
    )
    return _stub(
        kind,
        {"conv": conv2d(c1, c2, k, s, g), "bn": bn, "act": _stub("SiLU" if act else "Identity")},
    )


def bottleneck(c1, c2, shortcut=True, k=(3, 3), e=0.5):
    c_ = int(c2 * e)
    return _stub(
        "Bottleneck",
        {"cv1": conv(c1, c_, k[0]), "cv2": conv(c_, c2, k[1])},
        add=shortcut and c1 == c2,
    )


def c3k(c1, c2, n=1, e=0.5):
    c_ = int(c2 * e)
    blocks = {str(i): bottleneck(c_, c_, True, (3, 3), 1.0) for i in range(n)}
    return _stub(
        "C3k",
        {
            "cv1": conv(c1, c_),
            "cv2": conv(c1, c_),
            "cv3": conv(2 * c_, c2),
            "m": _stub("Sequential", blocks),
        },
    )


def c3k2(c1, c2, n=1, use_c3k=False, e=0.5):
    c = int(c2 * e)
    blocks = {str(i): c3k(c, c, 2) if use_c3k else bottleneck(c, c) for i in range(n)}
    return _stub(
        "C3k2",
        {"cv1": conv(c1, 2 * c), "cv2": conv((2 + n) * c, c2), "m": _stub("ModuleList", blocks)},
        c=c,
    )


def sppf(c1, c2, k=5):
    c_ = c1 // 2
    return _stub(
        "SPPF",
        {
            "cv1": conv(c1, c_),
            "cv2": conv(c_ * 4, c2),
            "m": _stub("MaxPool2d", kernel_size=k, stride=1, padding=k // 2),
        },
    )


def c2psa(c1, heads=1):
    c = c1 // 2
    key_dim = c // heads // 2
    head_dim = c // heads
    attn = _stub(
        "Attention",
        {
            "qkv": conv(c, c + 2 * key_dim * heads, act=False),
            "proj": conv(c, c, act=False),
            "pe": conv(c, c, 3, 1, g=c, act=False),
        },
        num_heads=heads,
        key_dim=key_dim,
        head_dim=head_dim,
        scale=key_dim**-0.5,
    )
    ffn = _stub("Sequential", {"0": conv(c, 2 * c), "1": conv(2 * c, c, act=False)})
    block = _stub("PSABlock", {"attn": attn, "ffn": ffn}, add=True)
    return _stub(
        "C2PSA",
        {"cv1": conv(c1, 2 * c), "cv2": conv(2 * c, c1), "m": _stub("Sequential", {"0": block})},
        c=c,
    )


def pose_head(chs, strides, nk=(17, 3), reg=16):
    c2, c3, c4 = max(16, chs[0] // 4, reg * 4), max(chs[0], 1), max(chs[0] // 4, nk[0] * nk[1])
    cv2 = {
        str(i): _stub(
            "Sequential",
            {"0": conv(x, c2, 3), "1": conv(c2, c2, 3), "2": conv2d(c2, 4 * reg, bias=True)},
        )
        for i, x in enumerate(chs)
    }
    cv3 = {
        str(i): _stub(
            "Sequential",
            {
                "0": _stub(
                    "Sequential", {"0": conv(x, x, 3, g=x, kind="DWConv"), "1": conv(x, c3)}
                ),
                "1": _stub(
                    "Sequential", {"0": conv(c3, c3, 3, g=c3, kind="DWConv"), "1": conv(c3, c3)}
                ),
                "2": conv2d(c3, 1, bias=True),
            },
        )
        for i, x in enumerate(chs)
    }
    cv4 = {
        str(i): _stub(
            "Sequential",
            {"0": conv(x, c4, 3), "1": conv(c4, c4, 3), "2": conv2d(c4, nk[0] * nk[1], bias=True)},
        )
        for i, x in enumerate(chs)
    }
    dfl = _stub(
        "DFL",
        {
            "conv": _stub(
                "Conv2d", params={"weight": np.arange(reg, dtype=np.float16).reshape(1, reg, 1, 1)}
            )
        },
    )
    return _stub(
        "Pose",
        {
            "cv2": _stub("ModuleList", cv2),
            "cv3": _stub("ModuleList", cv3),
            "cv4": _stub("ModuleList", cv4),
            "dfl": dfl,
        },
        nc=1,
        nl=len(chs),
        reg_max=reg,
        kpt_shape=list(nk),
        stride=np.array(strides, np.float16),
    )


def tiny_model() -> Stub:
    layers = [
        (conv(3, 8, 3, 2), -1),
        (conv(8, 16, 3, 2), -1),
        (c3k2(16, 16), -1),
        (conv(16, 32, 3, 2), -1),
        (c3k2(32, 32, use_c3k=True), -1),  # 4: stride 8
        (conv(32, 64, 3, 2), -1),
        (sppf(64, 64), -1),
        (c2psa(64), -1),  # 7: stride 16
        (_stub("Upsample", scale_factor=2.0, mode="nearest"), -1),
        (_stub("Concat", d=1), [-1, 4]),
        (c3k2(96, 32), -1),  # 10: P3 out
        (conv(32, 32, 3, 2), -1),
        (_stub("Concat", d=1), [-1, 7]),
        (c3k2(96, 64), -1),  # 13: P4 out
        (pose_head([32, 64], [8, 16]), [10, 13]),
    ]
    seq = OrderedDict()
    for i, (m, f) in enumerate(layers):
        m.__dict__.update(i=i, f=f)
        seq[str(i)] = m
    return _stub(
        "PoseModel",
        {"model": _stub("Sequential", seq)},
        save=[4, 7, 10, 13],
        kpt_shape=[17, 3],
        names={0: "person"},
    )


# ---- independent NumPy forward (float64, BatchNorm applied explicitly) -------------------------
def np_conv2d(x, m):
    w = m.param("weight").astype(np.float64)
    b = m.param("bias")
    s, p, g = m.stride[0], m.padding[0], m.groups
    xp = np.pad(x, ((0, 0), (p, p), (p, p)))
    k = w.shape[2]
    win = np.lib.stride_tricks.sliding_window_view(xp, (k, k), axis=(1, 2))[:, ::s, ::s]
    cin = x.shape[0] // g
    cout = w.shape[0] // g
    out = np.concatenate(
        [
            np.einsum(
                "chwij,ocij->ohw", win[gi * cin : (gi + 1) * cin], w[gi * cout : (gi + 1) * cout]
            )
            for gi in range(g)
        ]
    )
    return out if b is None else out + b.astype(np.float64)[:, None, None]


def np_conv(x, m):
    y = np_conv2d(x, m.child("conv"))
    bn = m.child("bn")
    f = lambda n: bn.param(n).astype(np.float64)[:, None, None]  # noqa: E731
    y = (y - f("running_mean")) / np.sqrt(f("running_var") + bn.eps) * f("weight") + f("bias")
    return y / (1 + np.exp(-y)) if m.child("act").type_name == "SiLU" else y


def np_forward(m, x):
    t = m.type_name
    if t in ("Conv", "DWConv"):
        return np_conv(x, m)
    if t == "Conv2d":
        return np_conv2d(x, m)
    if t == "Sequential":
        for _, c in m.children():
            x = np_forward(c, x)
        return x
    if t == "Bottleneck":
        y = np_forward(m.child("cv2"), np_forward(m.child("cv1"), x))
        return x + y if m.add else y
    if t == "C3k2":
        y = np_forward(m.child("cv1"), x)
        ys = [y[: m.c], y[m.c :]]
        for _, b in m.child("m").children():
            ys.append(np_forward(b, ys[-1]))
        return np_forward(m.child("cv2"), np.concatenate(ys))
    if t == "C3k":
        a = np_forward(m.child("m"), np_forward(m.child("cv1"), x))
        return np_forward(m.child("cv3"), np.concatenate([a, np_forward(m.child("cv2"), x)]))
    if t == "SPPF":
        ys = [np_forward(m.child("cv1"), x)]
        k = m.child("m").kernel_size
        for _ in range(3):
            yp = np.pad(
                ys[-1], ((0, 0), (k // 2, k // 2), (k // 2, k // 2)), constant_values=-np.inf
            )
            ys.append(np.lib.stride_tricks.sliding_window_view(yp, (k, k), (1, 2)).max((3, 4)))
        return np_forward(m.child("cv2"), np.concatenate(ys))
    if t == "C2PSA":
        y = np_forward(m.child("cv1"), x)
        return np_forward(
            m.child("cv2"), np.concatenate([y[: m.c], np_forward(m.child("m"), y[m.c :])])
        )
    if t == "PSABlock":
        x = x + np_forward(m.child("attn"), x)
        return x + np_forward(m.child("ffn"), x)
    if t == "Attention":
        c, h, w = x.shape
        nh, kd, hd = m.num_heads, m.key_dim, m.head_dim
        qkv = np_forward(m.child("qkv"), x).reshape(nh, 2 * kd + hd, h * w)
        q, k, v = qkv[:, :kd], qkv[:, kd : 2 * kd], qkv[:, 2 * kd :]
        a = np.einsum("hdn,hdm->hnm", q, k) * m.scale
        a = np.exp(a - a.max(-1, keepdims=True))
        a /= a.sum(-1, keepdims=True)
        y = np.einsum("hdm,hnm->hdn", v, a).reshape(c, h, w)
        y = y + np_forward(m.child("pe"), v.reshape(c, h, w))
        return np_forward(m.child("proj"), y)
    raise AssertionError(t)


def np_model(model, img_rgb01):
    y, outs = [], None
    x = img_rgb01
    for _, m in model.child("model").children():
        if m.f != -1:
            x = y[m.f] if isinstance(m.f, int) else [x if j == -1 else y[j] for j in m.f]
        if m.type_name == "Upsample":
            x = x.repeat(2, 1).repeat(2, 2)
        elif m.type_name == "Concat":
            x = np.concatenate(x)
        elif m.type_name == "Pose":
            outs = x
            break
        else:
            x = np_forward(m, x)
        y.append(x)
    head = model.child("model").children()[-1][1]
    boxes, scores, kpts, anchors, strides = [], [], [], [], []
    for i, xi in enumerate(outs):
        _, h, w = xi.shape
        b = np_forward(head.child("cv2").children()[i][1], xi).reshape(4, 16, h * w)
        p = np.exp(b - b.max(1, keepdims=True))
        p /= p.sum(1, keepdims=True)
        boxes.append((p * np.arange(16)[None, :, None]).sum(1))
        scores.append(np_forward(head.child("cv3").children()[i][1], xi).reshape(1, h * w))
        kpts.append(np_forward(head.child("cv4").children()[i][1], xi).reshape(17, 3, h * w))
        gy, gx = np.mgrid[0:h, 0:w] + 0.5
        anchors.append(np.stack([gx.ravel(), gy.ravel()]))
        strides.append(np.full(h * w, float(head.stride[i])))
    d, anc, st = np.concatenate(boxes, 1), np.concatenate(anchors, 1), np.concatenate(strides)
    x0, x1 = anc - d[:2], anc + d[2:]
    box = np.concatenate([(x0 + x1) / 2, x1 - x0]) * st
    score = 1 / (1 + np.exp(-np.concatenate(scores, 1)))
    k = np.concatenate(kpts, 2)
    kxy = (k[:, :2] * 2 + (anc - 0.5)) * st
    kv = 1 / (1 + np.exp(-k[:, 2:]))
    return np.concatenate([box, score, np.concatenate([kxy, kv], 1).reshape(51, -1)])


def test_graph_equals_numpy_reference():
    model = tiny_model()
    info = model_info(model)
    assert info.strides == (8.0, 16.0) and info.kpt_shape == (17, 3)
    h, w = 64, 96  # landscape, multiples of the largest stride
    img = RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)
    sess = ort.InferenceSession(build_pose_onnx(model, h, w), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"images_bgr": img[None]})[0][0].astype(np.float64)
    want = np_model(model, img[..., ::-1].transpose(2, 0, 1).astype(np.float64) / 255.0)
    assert got.shape == want.shape == (56, (h // 8) * (w // 8) + (h // 16) * (w // 16))
    assert np.ptp(want[4]) > 0.05 and np.ptp(want[5]) > 1.0  # not a degenerate output
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-3)


def test_sizes_must_be_multiples_of_the_stride():
    from closecap.errors import InputError

    with pytest.raises(InputError, match="multiples of 16"):
        build_pose_onnx(tiny_model(), 64, 90)
