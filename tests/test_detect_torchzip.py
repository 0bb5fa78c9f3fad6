"""The torch-free ``.pt`` reader on tiny synthetic torch-format zip files built here."""

from __future__ import annotations

import collections
import io
import pickle
import sys
import types
import zipfile

import numpy as np
import pytest

from closecap.detect.torchzip import Stub, load_torch_zip
from closecap.errors import InputError


class _FakeStorage:
    def __init__(self, key, dtype_name, data):
        self.key, self.dtype_name, self.data = key, dtype_name, data


class _Tensor:
    """Pickles like a torch tensor: _rebuild_tensor_v2(storage, offset, size, stride, ...)."""

    def __init__(self, storage, offset, size, stride):
        self.args = (storage, offset, tuple(size), tuple(stride), False, collections.OrderedDict())

    def __reduce__(self):
        return (sys.modules["torch._utils"]._rebuild_tensor_v2, self.args)


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, _FakeStorage):
            cls = getattr(sys.modules["torch"], obj.dtype_name)
            return ("storage", cls, obj.key, "cpu", obj.data.size)
        return None


@pytest.fixture
def fake_torch(monkeypatch):
    """Stand-in modules so pickle can name torch / ultralytics globals."""
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")
    conv_mod = types.ModuleType("ultralytics.nn.modules.conv")

    def _rebuild_tensor_v2(*a):
        raise AssertionError("never called while pickling")

    _rebuild_tensor_v2.__module__ = "torch._utils"
    _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    for name in ("HalfStorage", "FloatStorage", "LongStorage"):
        setattr(torch, name, type(name, (), {"__module__": "torch"}))
    conv_cls = type("Conv", (), {"__module__": "ultralytics.nn.modules.conv"})
    conv_mod.Conv = conv_cls
    for name, mod in (
        ("torch", torch),
        ("torch._utils", utils),
        ("ultralytics", types.ModuleType("ultralytics")),
        ("ultralytics.nn", types.ModuleType("ultralytics.nn")),
        ("ultralytics.nn.modules", types.ModuleType("ultralytics.nn.modules")),
        ("ultralytics.nn.modules.conv", conv_mod),
    ):
        monkeypatch.setitem(sys.modules, name, mod)
    return conv_cls


def _write_zip(path, obj, storages):
    buf = io.BytesIO()
    _Pickler(buf, protocol=2).dump(obj)
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", buf.getvalue())
        zf.writestr("archive/version", "3\n")
        for s in storages:
            zf.writestr(f"archive/data/{s.key}", s.data.tobytes())
    return path


def test_reads_tensors_with_dtype_offset_and_stride(tmp_path, fake_torch):
    half = np.arange(12, dtype="<f2") * 0.5
    longs = np.array([7, -3, 2**40], dtype="<i8")
    s_half = _FakeStorage("0", "HalfStorage", half)
    s_long = _FakeStorage("1", "LongStorage", longs)
    module = fake_torch()
    module.__dict__.update(
        {
            "training": False,
            "_parameters": collections.OrderedDict(weight=_Tensor(s_half, 0, (3, 4), (4, 1))),
            "_buffers": collections.OrderedDict(counts=_Tensor(s_long, 0, (3,), (1,))),
            "_modules": collections.OrderedDict(),
            "stride": (2, 2),
        }
    )
    obj = {
        "model": module,
        "transposed": _Tensor(s_half, 0, (4, 3), (1, 4)),  # a .T view of the same storage
        "offset": _Tensor(s_half, 5, (2, 2), (2, 1)),
        "scalar": _Tensor(s_long, 2, (), ()),
        "meta": {"epoch": 3, "names": {0: "person"}},
    }
    path = _write_zip(tmp_path / "tiny.pt", obj, [s_half, s_long])
    ck = load_torch_zip(path)
    m = ck["model"]
    assert isinstance(m, Stub) and m.cls == "ultralytics.nn.modules.conv.Conv"
    assert m.type_name == "Conv" and m.stride == (2, 2)
    w = m.param("weight")
    assert w.dtype == np.float16 and w.shape == (3, 4)
    np.testing.assert_array_equal(w, half.reshape(3, 4))
    np.testing.assert_array_equal(m.param("counts"), longs)
    assert m.param("missing") is None
    np.testing.assert_array_equal(ck["transposed"], half.reshape(3, 4).T)
    np.testing.assert_array_equal(ck["offset"], half[5:9].reshape(2, 2))
    assert int(ck["scalar"]) == 2**40
    assert ck["meta"] == {"epoch": 3, "names": {0: "person"}}


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


def test_refuses_arbitrary_globals(tmp_path, fake_torch):
    path = _write_zip(tmp_path / "evil.pt", {"x": _Evil()}, [])
    with pytest.raises(InputError, match="refusing"):
        load_torch_zip(path)


def test_bad_files_raise_input_error(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_torch_zip(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a zip at all")
    with pytest.raises(InputError, match="torch zip"):
        load_torch_zip(tmp_path / "junk.pt")
    with zipfile.ZipFile(tmp_path / "empty.pt", "w") as zf:
        zf.writestr("a/other.txt", "x")
    with pytest.raises(InputError, match="data.pkl"):
        load_torch_zip(tmp_path / "empty.pt")
