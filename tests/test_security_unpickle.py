"""Hostile pickles in user files are refused before they run anything (issue #20).

Each attack would create a marker file if the reader executed it; every test asserts
the one-line InputError (CLI: exit 2) and that the marker is absent. The pickles are
written with raw opcodes (``_Op``) so they name exactly the globals an attacker would.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import struct
import sys
import types
import zipfile

import numpy as np
import pytest
import scipy.sparse as sp

from closecap import cli
from closecap.body.prior import GMMPosePrior
from closecap.body.smpl_io import read_smpl_pkl
from closecap.detect.torchzip import load_torch_zip
from closecap.errors import InputError


class _Op:
    """Pickle opcodes by hand (protocol 2 framing; the unpickler reads any opcode)."""

    @staticmethod
    def glob(module: str, name: str) -> bytes:
        return b"c" + f"{module}\n{name}\n".encode()

    @staticmethod
    def text(s: str) -> bytes:
        b = s.encode()
        return b"X" + struct.pack("<I", len(b)) + b

    @staticmethod
    def raw(b: bytes) -> bytes:
        return b"B" + struct.pack("<I", len(b)) + b

    @staticmethod
    def int(i: int) -> bytes:
        return b"J" + struct.pack("<i", i)

    @staticmethod
    def list(*items: bytes) -> bytes:
        return b"](" + b"".join(items) + b"e"

    @staticmethod
    def call(fn: bytes, *args: bytes) -> bytes:
        return fn + b"(" + b"".join(args) + b"tR"

    @staticmethod
    def dict1(key: str, value: bytes) -> bytes:
        return b"}" + _Op.text(key) + value + b"s"

    @staticmethod
    def program(body: bytes) -> bytes:
        return b"\x80\x02" + body + b"."


class _Reduce:
    """Pickles as ``fn(*args)`` (the classic malicious pickle)."""

    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


def _touch_cmd(marker) -> str:
    return f"touch '{marker}'"


def _eval_src(marker) -> str:
    return f"open({str(marker)!r}, 'w').close()"


def _classic_attacks(marker):
    """(label, pickle bytes) that call os.system / builtins.eval / builtins.exec."""
    return [
        ("os.system", pickle.dumps({"v": _Reduce(os.system, _touch_cmd(marker))}, protocol=2)),
        ("eval", pickle.dumps({"v": _Reduce(eval, _eval_src(marker))}, protocol=2)),
        ("exec", pickle.dumps({"v": _Reduce(exec, _eval_src(marker))}, protocol=4)),
        (
            "eval by opcodes",
            _Op.program(_Op.call(_Op.glob("builtins", "eval"), _Op.text(_eval_src(marker)))),
        ),
        (
            "py2 eval",
            _Op.program(_Op.call(_Op.glob("__builtin__", "eval"), _Op.text(_eval_src(marker)))),
        ),
    ]


def _one_line_refusal(err: InputError, path) -> None:
    msg = str(err)
    assert "\n" not in msg and str(path) in msg


# ---- SMPL .pkl ---------------------------------------------------------------------------------


@pytest.mark.parametrize("index", range(5))
def test_smpl_pickle_refuses_code(tmp_path, index):
    marker = tmp_path / "MARKER"
    label, data = _classic_attacks(marker)[index]
    path = tmp_path / "evil.pkl"
    path.write_bytes(data)
    with pytest.raises(InputError, match="refusing") as info:
        read_smpl_pkl(path)
    _one_line_refusal(info.value, path)
    assert not marker.exists(), label


def test_smpl_pickle_refuses_scipy_save_npz(tmp_path):
    marker = tmp_path / "MARKER.npz"
    matrix = _Op.call(_Op.glob("scipy.sparse", "identity"), _Op.int(2))
    body = _Op.call(_Op.glob("scipy.sparse", "save_npz"), _Op.text(str(marker)), matrix)
    path = tmp_path / "save.pkl"
    path.write_bytes(_Op.program(_Op.dict1("J_regressor", body)))
    with pytest.raises(InputError, match="refusing to load global scipy.sparse"):
        read_smpl_pkl(path)
    assert not marker.exists()


def test_smpl_pickle_refuses_scipy_test_runner(tmp_path):
    """``scipy.sparse.test(..., tests=[folder])`` would run pytest on the named folder."""
    marker = tmp_path / "MARKER"
    folder = tmp_path / "payload"
    folder.mkdir()
    (folder / "test_payload.py").write_text(
        f"def test_x():\n    open({str(marker)!r}, 'w').close()\n"
    )
    body = _Op.call(
        _Op.glob("scipy.sparse", "test"),
        _Op.text("full"),
        _Op.int(1),
        _Op.list(_Op.text("-p"), _Op.text("no:cacheprovider")),
        b"\x89\x89",  # doctests=False, coverage=False
        _Op.int(-1),
        _Op.list(_Op.text(str(folder))),
    )
    path = tmp_path / "test.pkl"
    path.write_bytes(_Op.program(_Op.dict1("f", body)))
    with pytest.raises(InputError, match="refusing"):
        read_smpl_pkl(path)
    assert not marker.exists()


@pytest.mark.parametrize(
    "module, name",
    [
        ("scipy.sparse", "random"),
        ("scipy.sparse", "load_npz"),
        ("scipy.sparse._csc", "csc_matrix.__init__"),
        ("scipy.sparse.linalg", "spsolve"),
        ("scipy.sparsefake", "csc_matrix"),
        ("numpy", "load"),
        ("numpy.core.multiarray", "frombuffer"),
        ("chumpyx", "Ch"),
    ],
)
def test_smpl_pickle_allows_exact_pairs_only(tmp_path, module, name):
    body = _Op.call(_Op.glob(module, name), _Op.int(3), _Op.int(3))
    path = tmp_path / "pair.pkl"
    path.write_bytes(_Op.program(_Op.dict1("v_template", body)))
    with pytest.raises(InputError, match="refusing"):
        read_smpl_pkl(path)


@pytest.mark.parametrize("module", ["numpyevil", "numpy_fake"])
def test_smpl_pickle_never_imports_lookalike_numpy_modules(tmp_path, monkeypatch, module):
    marker = tmp_path / "MARKER"
    (tmp_path / f"{module}.py").write_text(
        f"open({str(marker)!r}, 'w').close()\n_reconstruct = ndarray = dtype = print\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    body = _Op.call(_Op.glob(module, "_reconstruct"), _Op.glob(module, "ndarray"))
    path = tmp_path / "np.pkl"
    path.write_bytes(_Op.program(_Op.dict1("v_template", body)))
    with pytest.raises(InputError, match=f"refusing to load global {module}"):
        read_smpl_pkl(path)
    assert not marker.exists() and module not in sys.modules


def test_smpl_pickle_numpy_ndarray_is_not_callable(tmp_path):
    """``numpy.ndarray`` resolves to a marker: a pickle cannot allocate a huge array."""
    body = _Op.call(_Op.glob("numpy", "ndarray"), b"(" + _Op.int(1 << 30) + _Op.int(64) + b"t")
    path = tmp_path / "big.pkl"
    path.write_bytes(_Op.program(_Op.dict1("v_template", body)))
    with pytest.raises(InputError, match="SMPL pickle"):
        read_smpl_pkl(path)


def test_smpl_cli_refusal_is_one_line(tmp_path, capsys):
    marker = tmp_path / "MARKER"
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    path.write_bytes(pickle.dumps({"v": _Reduce(os.system, _touch_cmd(marker))}, protocol=2))
    assert cli.main(["body", "info", "--model", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "refusing" in err and str(path) in err
    assert "Traceback" not in err and not marker.exists()


def _chumpy_like(nv=6, nj=3, nb=2, seed=0):
    """Arrays and a pickle-able SMPL-layout dict with fake chumpy objects."""
    rng = np.random.default_rng(seed)
    arrays = {
        "v_template": rng.normal(size=(nv, 3)),
        "shapedirs": rng.normal(size=(nv, 3, nb)),
        "J_regressor": np.abs(rng.normal(size=(nj, nv))),
        "weights": np.full((nv, nj), 1.0 / nj),
        "kintree_table": np.array([[2**32 - 1, 0, 1], [0, 1, 2]], dtype=np.int64),
        "f": np.array([[0, 1, 2], [3, 4, 5]], dtype=np.uint32),
    }
    ch_mod, re_mod = types.ModuleType("chumpy.ch"), types.ModuleType("chumpy.reordering")
    Ch = type("Ch", (), {"__module__": "chumpy.ch"})
    Select = type("Select", (), {"__module__": "chumpy.reordering"})
    ch_mod.Ch, re_mod.Select = Ch, Select

    def ch(x):
        obj = Ch()
        obj.x = x
        return obj

    sel = Select()
    sd = arrays["shapedirs"]
    sel.a, sel.idxs, sel.preferred_shape = ch(sd.ravel()), np.arange(sd.size), sd.shape
    obj = {
        "v_template": ch(arrays["v_template"]),
        "shapedirs": sel,
        "J_regressor": sp.csc_matrix(arrays["J_regressor"]),
        "weights": ch(arrays["weights"]),
        "kintree_table": arrays["kintree_table"],
        "f": arrays["f"],
        "bs_style": "lbs",
        "scale": np.float64(1.0),
    }
    modules = {"chumpy": types.ModuleType("chumpy"), "chumpy.ch": ch_mod}
    modules["chumpy.reordering"] = re_mod
    return arrays, obj, modules


@pytest.mark.parametrize("protocol", [0, 1, 2, 4, 5])
def test_smpl_pickle_legitimate_layouts_still_load(tmp_path, monkeypatch, protocol):
    arrays, obj, modules = _chumpy_like()
    for name, mod in modules.items():
        monkeypatch.setitem(sys.modules, name, mod)
    data = pickle.dumps(obj, protocol=protocol)
    for name in modules:
        monkeypatch.delitem(sys.modules, name)
    path = tmp_path / f"p{protocol}.pkl"
    path.write_bytes(data)
    raw = read_smpl_pkl(path)
    for key in ("v_template", "shapedirs", "weights", "kintree_table", "f"):
        np.testing.assert_array_equal(raw[key], arrays[key], err_msg=key)
    assert isinstance(raw["J_regressor"], sp.csc_matrix)
    np.testing.assert_array_equal(raw["J_regressor"].toarray(), arrays["J_regressor"])


def test_smpl_pickle_python2_module_names_still_load(tmp_path, monkeypatch):
    """numpy.core.multiarray and scipy.sparse.csc, as Python 2 / NumPy 1 wrote them."""
    arrays, obj, modules = _chumpy_like(seed=1)
    for name, mod in modules.items():
        monkeypatch.setitem(sys.modules, name, mod)
    data = pickle.dumps(obj, protocol=2)
    for name in modules:
        monkeypatch.delitem(sys.modules, name)
    data = data.replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n")
    data = data.replace(b"cscipy.sparse._csc\n", b"cscipy.sparse.csc\n")
    assert b"numpy.core.multiarray" in data and b"scipy.sparse.csc\n" in data
    path = tmp_path / "py2.pkl"
    path.write_bytes(data)
    raw = read_smpl_pkl(path)
    np.testing.assert_array_equal(raw["J_regressor"].toarray(), arrays["J_regressor"])
    np.testing.assert_array_equal(raw["shapedirs"], arrays["shapedirs"])


def test_smpl_pickle_malformed_sparse_matrix_is_refused(tmp_path):
    m = sp.csc_matrix(np.eye(3))
    m.indices = np.array([0, 1, 7], dtype=m.indices.dtype)  # row 7 of a 3-row matrix
    path = tmp_path / "sparse.pkl"
    path.write_bytes(pickle.dumps({"J_regressor": m}, protocol=2))
    with pytest.raises(InputError, match="malformed sparse"):
        read_smpl_pkl(path)


# ---- GMM pose prior ----------------------------------------------------------------------------


@pytest.mark.parametrize("index", range(5))
def test_gmm_prior_pickle_refuses_code(tmp_path, index):
    marker = tmp_path / "MARKER"
    label, data = _classic_attacks(marker)[index]
    path = tmp_path / "gmm_08.pkl"
    path.write_bytes(data)
    with pytest.raises(InputError, match="refusing") as info:
        GMMPosePrior.load(path)
    _one_line_refusal(info.value, path)
    assert not marker.exists(), label


def test_gmm_prior_pickle_admits_arrays_only(tmp_path):
    """A chumpy or sparse object is not part of a GMM file (the SMPL list is not reused)."""
    path = tmp_path / "gmm.pkl"
    m = sp.csc_matrix(np.eye(2))
    path.write_bytes(pickle.dumps({"means": m, "covars": m, "weights": m}, protocol=2))
    with pytest.raises(InputError, match="refusing to load global scipy.sparse"):
        GMMPosePrior.load(path)


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_gmm_prior_pickle_still_loads(tmp_path, protocol):
    rng = np.random.default_rng(0)
    K, D = 3, 6
    a = rng.normal(size=(K, D, D))
    cov = a @ np.swapaxes(a, 1, 2) + D * np.eye(D)
    means = rng.normal(size=(K, D))
    path = tmp_path / "gmm.pkl"
    blob = {"means": means, "covars": cov, "weights": np.array([1.0, 2.0, 1.0])}
    path.write_bytes(pickle.dumps(blob, protocol=protocol))
    prior = GMMPosePrior.load(path)
    ref = GMMPosePrior.from_covariances(blob["weights"], means, cov)
    x = rng.normal(size=(4, D))
    np.testing.assert_allclose(prior.energy(x), ref.energy(x))
    bad = dict(blob, weights=np.ones(K + 1))
    path.write_bytes(pickle.dumps(bad, protocol=protocol))
    with pytest.raises(InputError, match="do not agree"):
        GMMPosePrior.load(path)


def test_gmm_prior_from_fit_cli_is_refused(tmp_path, capsys):
    from test_fit_cli import _setup

    _setup(tmp_path)
    marker = tmp_path / "MARKER"
    prior = tmp_path / "gmm_08.pkl"
    prior.write_bytes(pickle.dumps({"v": _Reduce(os.system, _touch_cmd(marker))}, protocol=2))
    args = ["fit", "--tracks", str(tmp_path / "tracks"), "--calib", str(tmp_path / "calib")]
    args += ["--out", str(tmp_path / "fit"), "--model", str(tmp_path / "stick.npz")]
    assert cli.main([*args, "--prior", str(prior)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "refusing" in err and not marker.exists()


# ---- torch zip checkpoints ---------------------------------------------------------------------


def _torch_zip(path, data_pkl: bytes, storages=()):
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", data_pkl)
        zf.writestr("archive/version", "3\n")
        for key, raw in storages:
            zf.writestr(f"archive/data/{key}", raw)
    return path


def _globals_walk(start: bytes, getattr_module: str, inner: bytes) -> bytes:
    """getattr(start, "__globals__").get("pickle") -> getattr(., "loads")(inner)."""
    ga = _Op.glob(getattr_module, "getattr")
    glb = _Op.call(ga, start, _Op.text("__globals__"))
    module = _Op.call(_Op.call(ga, glb, _Op.text("get")), _Op.text("pickle"))
    loads = _Op.call(ga, module, _Op.text("loads"))
    return _Op.program(_Op.dict1("model", _Op.call(loads, _Op.raw(inner))))


@pytest.mark.parametrize(
    "start",
    [
        _Op.glob("torch._utils", "_rebuild_tensor_v2"),
        _Op.glob("torch._utils", "_rebuild_parameter"),
        _Op.glob("builtins", "getattr"),
        # a bound method of a Stub instance: getattr(obj, "children").__func__.__globals__
        _Op.call(
            _Op.glob("builtins", "getattr"),
            _Op.call(
                _Op.glob("builtins", "getattr"),
                _Op.call(_Op.glob("torch.nn.modules.conv", "Conv2d")),
                _Op.text("children"),
            ),
            _Op.text("__func__"),
        ),
    ],
    ids=["rebuild_tensor", "rebuild_parameter", "getattr-itself", "stub-method"],
)
@pytest.mark.parametrize("getattr_module", ["builtins", "__builtin__"])
def test_torchzip_getattr_cannot_reach_globals(tmp_path, start, getattr_module):
    marker = tmp_path / "MARKER"
    inner = pickle.dumps(_Reduce(os.system, _touch_cmd(marker)))
    path = _torch_zip(tmp_path / "evil.pt", _globals_walk(start, getattr_module, inner))
    with pytest.raises(InputError, match="refusing getattr") as info:
        load_torch_zip(path)
    _one_line_refusal(info.value, path)
    assert not marker.exists()


@pytest.mark.parametrize("index", range(5))
def test_torchzip_refuses_code(tmp_path, index):
    marker = tmp_path / "MARKER"
    label, data = _classic_attacks(marker)[index]
    path = _torch_zip(tmp_path / "evil.pt", data)
    with pytest.raises(InputError, match="refusing"):
        load_torch_zip(path)
    assert not marker.exists(), label


def test_torchzip_getattr_answers_names_only(tmp_path):
    """ultralytics' ``getattr(Detect, "forward")`` still reads, as a dotted name."""
    ga = _Op.glob("__builtin__", "getattr")
    detect = _Op.glob("ultralytics.nn.modules.head", "Detect")
    body = b"}(" + _Op.text("fwd") + _Op.call(ga, detect, _Op.text("forward"))
    body += _Op.text("dtype") + _Op.glob("torch", "float16") + b"u"  # SETITEMS
    ck = load_torch_zip(_torch_zip(tmp_path / "ok.pt", _Op.program(body)))
    assert ck["fwd"] == "ultralytics.nn.modules.head.Detect.forward"
    assert repr(ck["dtype"]) == "torch.float16"


def test_torchzip_tensor_outside_its_storage_is_refused(tmp_path):
    """A strided view past the storage's end would read other memory."""
    storage = np.arange(4, dtype="<f4")
    pid = b"(" + _Op.text("storage") + _Op.glob("torch", "FloatStorage") + _Op.text("0")
    pid += _Op.text("cpu") + _Op.int(4) + b"tQ"  # BINPERSID
    tensor = _Op.call(
        _Op.glob("torch._utils", "_rebuild_tensor_v2"),
        pid,
        _Op.int(0),
        b"(" + _Op.int(1000) + b"t",
        b"(" + _Op.int(1000) + b"t",
        b"\x89",
        _Op.call(_Op.glob("collections", "OrderedDict")),
    )
    path = _torch_zip(
        tmp_path / "oob.pt", _Op.program(_Op.dict1("w", tensor)), [("0", storage.tobytes())]
    )
    with pytest.raises(InputError, match="exceeds its storage"):
        load_torch_zip(path)


def test_detect_export_cli_refusal_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CLOSECAP_CACHE", str(tmp_path / "cache"))
    marker = tmp_path / "MARKER"
    inner = pickle.dumps(_Reduce(os.system, _touch_cmd(marker)))
    start = _Op.glob("torch._utils", "_rebuild_tensor_v2")
    path = _torch_zip(tmp_path / "evil.pt", _globals_walk(start, "__builtin__", inner))
    assert cli.main(["detect", "export", "--weights", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "refusing getattr" in err and str(path) in err
    assert not marker.exists()


def test_opcode_helper_builds_valid_pickles():
    """The hand-written opcodes mean what the tests say (checked with plain pickle)."""
    data = _Op.program(
        b"}" + _Op.text("a") + _Op.call(_Op.glob("collections", "OrderedDict")) + b"s"
    )
    assert pickle.load(io.BytesIO(data)) == {"a": collections.OrderedDict()}
    assert pickle.loads(_Op.program(_Op.list(_Op.int(-1), _Op.raw(b"x")))) == [-1, b"x"]


# ---- mutated real-layout files: a clean refusal or a load, never another exception -----------


def _mutants(data: bytes, seed: int, count: int):
    from fuzz.mutate import mutations

    return list(mutations(data, seed=seed, count=count))


def test_mutated_smpl_and_gmm_pickles_fail_cleanly(tmp_path, monkeypatch):
    _, obj, modules = _chumpy_like(seed=2)
    for name, mod in modules.items():
        monkeypatch.setitem(sys.modules, name, mod)
    smpl = pickle.dumps(obj, protocol=2)
    for name in modules:
        monkeypatch.delitem(sys.modules, name)
    cov = np.stack([np.eye(3)] * 2)
    gmm = pickle.dumps({"means": np.zeros((2, 3)), "covars": cov, "weights": np.ones(2)})
    path = tmp_path / "m.pkl"
    for reader, data, seed in ((read_smpl_pkl, smpl, 11), (GMMPosePrior.load, gmm, 12)):
        for label, mutant in _mutants(data, seed, 150):
            path.write_bytes(mutant)
            try:
                reader(path)
            except InputError as err:
                assert "\n" not in str(err), label


def test_mutated_checkpoints_fail_cleanly(tmp_path):
    storage = np.arange(6, dtype="<f4")
    pid = b"(" + _Op.text("storage") + _Op.glob("torch", "FloatStorage") + _Op.text("0")
    pid += _Op.text("cpu") + _Op.int(6) + b"tQ"
    size = b"(" + _Op.int(2) + _Op.int(3) + b"t"
    tensor = _Op.call(
        _Op.glob("torch._utils", "_rebuild_tensor_v2"),
        pid,
        _Op.int(0),
        size,
        b"(" + _Op.int(3) + _Op.int(1) + b"t",
        b"\x89",
        _Op.call(_Op.glob("collections", "OrderedDict")),
    )
    data = _Op.program(_Op.dict1("w", tensor))
    ok = load_torch_zip(_torch_zip(tmp_path / "ok.pt", data, [("0", storage.tobytes())]))
    np.testing.assert_array_equal(ok["w"], storage.reshape(2, 3))
    for label, mutant in _mutants(data, 13, 200):
        path = _torch_zip(tmp_path / "m.pt", mutant, [("0", storage.tobytes())])
        try:
            load_torch_zip(path)
        except InputError as err:
            assert "\n" not in str(err), label


@pytest.mark.parametrize("reader", ["smpl", "gmm", "torch"])
def test_huge_memo_index_is_refused_before_allocating(tmp_path, reader):
    """``LONG_BINPUT 2**31`` in a tiny file would make the C unpickler clear 16 GiB."""
    data = _Op.program(b"}" + b"r" + struct.pack("<I", 2**31))
    path = tmp_path / ("m.pt" if reader == "torch" else "m.pkl")
    if reader == "torch":
        _torch_zip(path, data)
    else:
        path.write_bytes(data)
    load = {"smpl": read_smpl_pkl, "gmm": GMMPosePrior.load, "torch": load_torch_zip}[reader]
    with pytest.raises(InputError, match="memo index"):
        load(path)


# ---- checkpoints handed to ultralytics (torch.load resolves globals for real) ------------------


class _Module:
    """Stands for torch.nn.Module in the resolver below (torch is not installed here)."""


def _detect_forward(self, x):
    return x


_detect_forward.__module__ = "ultralytics.nn.modules.head"


def _resolver(extra=None):
    """resolve(module, name) for check_for_torch_load: nn.Module subclasses by name."""
    extra = extra or {}
    table = {("torch.nn.modules.module", "Module"): _Module}

    def resolve(module, name):
        if (module, name) in extra:
            return extra[(module, name)]
        if (module, name) in table:
            return table[(module, name)]
        if module.startswith(("torch.nn.modules.", "ultralytics.nn.")):
            return type(name, (_Module,), {"forward": _detect_forward})
        raise KeyError(f"{module}.{name}")

    return resolve


def _head_checkpoint(extra: bytes = b"") -> bytes:
    """{"model": Pose() with .detect = getattr(Detect, "forward")} via NEWOBJ + BUILD."""
    ga = _Op.glob("__builtin__", "getattr")
    detect = _Op.glob("ultralytics.nn.modules.head", "Detect")
    pose = _Op.glob("ultralytics.nn.modules.head", "Pose") + b")\x81"  # EMPTY_TUPLE NEWOBJ
    state = b"}" + _Op.text("detect") + _Op.call(ga, detect, _Op.text("forward")) + b"s"
    body = b"}(" + _Op.text("model") + pose + state + b"b" + extra + b"u"  # BUILD, SETITEMS
    return _Op.program(body)


def test_torch_load_check_passes_ultralytics_layout(tmp_path):
    from closecap.detect.torchzip import check_for_torch_load

    path = _torch_zip(tmp_path / "ok.pt", _head_checkpoint())
    check_for_torch_load(path, resolve=_resolver())
    assert load_torch_zip(path)["model"].detect == "ultralytics.nn.modules.head.Detect.forward"


def test_torch_load_check_passes_the_real_weights(tmp_path):
    from closecap.detect.torchzip import check_for_torch_load
    from closecap.detect.weights import find_weights

    try:
        weights = find_weights()
    except InputError:
        pytest.skip("YOLO11n-pose weights not installed (closecap detect export)")
    check_for_torch_load(weights, resolve=_resolver())


@pytest.mark.parametrize(
    "extra, match",
    [
        # PoseModel("x.yaml"): calling a module class runs its __init__ under torch.load
        (
            _Op.text("m")
            + _Op.call(_Op.glob("ultralytics.nn.tasks", "PoseModel"), _Op.text("x.yaml")),
            "refusing to call ultralytics.nn.tasks.PoseModel",
        ),
        # torch's own rebuild helper calls any function it is given
        (
            _Op.text("t")
            + _Op.call(_Op.glob("torch._tensor", "_rebuild_from_type_v2"), _Op.int(0)),
            "refusing torch._tensor._rebuild_from_type_v2",
        ),
        (
            _Op.text("c")
            + _Op.call(_Op.glob("ultralytics.utils.checks", "check_requirements"), _Op.text("x")),
            "refusing ultralytics.utils.checks.check_requirements",
        ),
        # a method looked up on a class is a real function under torch.load: never called
        (
            _Op.text("f")
            + _Op.call(
                _Op.call(
                    _Op.glob("builtins", "getattr"),
                    _Op.glob("ultralytics.nn.tasks", "PoseModel"),
                    _Op.text("load"),
                ),
                _Op.text("other.pt"),
            ),
            "not callable",
        ),
        (
            _Op.text("g")
            + _Op.call(
                _Op.glob("builtins", "getattr"),
                _Op.glob("ultralytics.nn.tasks", "PoseModel"),
                _Op.text("__init__"),
            ),
            "refusing getattr",
        ),
    ],
    ids=["call-class", "rebuild_from_type", "outside-nn", "call-method", "private-attr"],
)
def test_torch_load_check_refuses(tmp_path, extra, match):
    from closecap.detect.torchzip import check_for_torch_load

    path = _torch_zip(tmp_path / "evil.pt", _head_checkpoint(extra))
    with pytest.raises(InputError, match=match) as info:
        check_for_torch_load(path, resolve=_resolver())
    _one_line_refusal(info.value, path)


def test_torch_load_check_resolves_classes_and_methods(tmp_path):
    from closecap.detect.torchzip import check_for_torch_load

    path = _torch_zip(tmp_path / "m.pt", _head_checkpoint())
    not_module = _resolver({("ultralytics.nn.modules.head", "Pose"): print})
    with pytest.raises(InputError, match="Pose is not an nn.Module"):
        check_for_torch_load(path, resolve=not_module)
    foreign = type("Detect", (_Module,), {"forward": os.system})
    with pytest.raises(InputError, match="is not a method"):
        check_for_torch_load(
            path, resolve=_resolver({("ultralytics.nn.modules.head", "Detect"): foreign})
        )


def test_torch_backend_checks_before_ultralytics_loads(tmp_path, monkeypatch):
    from closecap.detect import yolo_torch

    def never(*args, **kwargs):
        raise AssertionError("ultralytics must not see this file")

    monkeypatch.setattr(yolo_torch, "_yolo_class", lambda: never)
    marker = tmp_path / "MARKER"
    inner = pickle.dumps(_Reduce(os.system, _touch_cmd(marker)))
    start = _Op.glob("torch._utils", "_rebuild_tensor_v2")
    path = _torch_zip(tmp_path / "evil.pt", _globals_walk(start, "builtins", inner))
    with pytest.raises(InputError, match="refusing getattr"):
        yolo_torch.YoloTorchDetector(path)
    assert not marker.exists()
