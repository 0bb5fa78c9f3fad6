"""Read a PyTorch ``torch.save`` zip checkpoint without torch.

A ``.pt`` file saved by ``torch.save`` (since torch 1.6) is a zip archive:
``<name>/data.pkl`` is a pickle whose tensors refer, through ``persistent_load``,
to raw little-endian storages ``<name>/data/<key>``. This module unpickles it
with a restricted :class:`pickle.Unpickler` that

- rebuilds tensors (``torch._utils._rebuild_tensor_v2``) as NumPy arrays with the
  stored size, stride and offset;
- maps every other ``torch.*`` / ``ultralytics.*`` class to :class:`Stub`, a
  generic attribute holder that records its class path and pickled state;
- answers ``builtins.getattr`` with a stand-in that returns dotted names for
  lookups on those stubs and refuses every other lookup (never a real ``getattr``);
- refuses any other global, so a checkpoint cannot run code while it is read
  (the exact list is in ``docs/security.md``).

:func:`check_for_torch_load` applies stricter rules before a file goes to
ultralytics, whose ``torch.load`` resolves every global for real.

The result is plain data: nested dicts, lists, NumPy arrays and :class:`Stub`
objects, enough to rebuild a network elsewhere (see :mod:`closecap.detect.yolo_graph`).
"""

from __future__ import annotations

import collections
import importlib
import inspect
import io
import pickle
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from closecap.errors import InputError
from closecap.safe_pickle import check_memo_indices

# torch storage class name -> NumPy dtype of its raw bytes (little-endian).
_STORAGE_DTYPES: dict[str, np.dtype] = {
    "DoubleStorage": np.dtype("<f8"),
    "FloatStorage": np.dtype("<f4"),
    "HalfStorage": np.dtype("<f2"),
    "BFloat16Storage": np.dtype("<u2"),  # raw bits; widened by _bf16_to_f32
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
}

# Modules whose globals are allowed and become Stub classes.
_STUB_PREFIXES = ("torch.", "ultralytics.")
_SAFE_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("builtins", "set"): set,
    ("__builtin__", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "slice"): slice,
    ("builtins", "tuple"): tuple,
    ("builtins", "list"): list,
    ("builtins", "dict"): dict,
    ("builtins", "float"): float,
    ("builtins", "int"): int,
    ("builtins", "complex"): complex,
}


class Stub:
    """Generic stand-in for a pickled class instance (e.g. an ``nn.Module``).

    ``cls`` is the dotted class path; ``args`` the constructor arguments from
    the pickle; the pickled state (``__dict__``) becomes attributes.
    """

    cls: str = ""
    may_call: bool = True  # False: the pickle may create it (NEWOBJ) but not call it

    def __init__(self, *args: Any, **kwargs: Any):
        if not type(self).may_call:
            raise pickle.UnpicklingError(f"refusing to call {type(self).cls}")
        self.args = args
        self.kwargs = kwargs

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            state = {**(state[0] or {}), **(state[1] or {})}
        if isinstance(state, dict):
            self.__dict__.update(state)
        else:
            self.__dict__["_state"] = state

    @property
    def type_name(self) -> str:
        """The class name without its module, e.g. ``'Conv'``."""
        return self.cls.rsplit(".", 1)[-1]

    def children(self) -> list[tuple[str, Stub]]:
        """The sub-modules (``_modules``) in registration order."""
        mods = self.__dict__.get("_modules") or {}
        return [(k, v) for k, v in mods.items() if v is not None]

    def child(self, name: str) -> Stub:
        return self.__dict__["_modules"][name]

    def param(self, name: str) -> np.ndarray | None:
        """A parameter or buffer as an array, or None when absent."""
        for table in ("_parameters", "_buffers"):
            value = (self.__dict__.get(table) or {}).get(name)
            if value is not None:
                return value
        return None

    def __repr__(self) -> str:
        return f"Stub({self.cls})"


def _stub_class(module: str, name: str, may_call: bool = True) -> type:
    attrs = {"cls": f"{module}.{name}", "__module__": "closecap.detect.stub", "may_call": may_call}
    return type(name, (Stub,), attrs)


_TORCH_DTYPES = frozenset(
    "float64 float32 float16 bfloat16 int64 int32 int16 int8 uint8 bool complex64 "
    "complex128 double float half long int short cfloat cdouble".split()
)


class _TorchDtype:
    """Stand-in for ``torch.float16`` etc. (a torch dtype pickles as the global
    ``torch.float16``)."""

    def __init__(self, name: str):
        self.name = name

    def __repr__(self) -> str:
        return f"torch.{self.name}"


def _bf16_to_f32(bits: np.ndarray) -> np.ndarray:
    return (bits.astype(np.uint32) << 16).view(np.float32)


def _rebuild_tensor(storage: np.ndarray, offset: int, size: tuple, stride: tuple, *_: Any):
    """``torch._utils._rebuild_tensor_v2`` over a NumPy storage -> ndarray copy.

    The view must lie inside the storage (checked: a strided view is not bounds
    checked by NumPy, so a bad size, stride or offset would read other memory).
    """
    if not isinstance(storage, np.ndarray) or storage.ndim != 1:
        raise pickle.UnpicklingError("tensor without a storage")
    offset = int(offset)
    size = tuple(int(s) for s in size)
    stride = tuple(int(s) for s in stride)
    if len(size) != len(stride) or offset < 0 or min(size + stride, default=0) < 0:
        raise pickle.UnpicklingError(f"bad tensor size {size} / stride {stride}")
    if 0 in size:
        return np.empty(size, dtype=storage.dtype)
    last = offset + sum((n - 1) * st for n, st in zip(size, stride, strict=True))
    if last >= storage.size:
        raise pickle.UnpicklingError(
            f"tensor of size {size} at offset {offset} exceeds its storage ({storage.size})"
        )
    if not size:
        return storage[offset].copy()
    item = storage.itemsize
    view = np.lib.stride_tricks.as_strided(
        storage[offset:], shape=size, strides=tuple(st * item for st in stride)
    )
    return np.array(view)


def _rebuild_parameter(data: np.ndarray, *_: Any) -> np.ndarray:
    return data


class _Unpickler(pickle.Unpickler):
    def __init__(self, fh: io.BufferedIOBase, archive: zipfile.ZipFile, prefix: str, path: Path):
        super().__init__(fh, encoding="utf-8")
        self._zip = archive
        self._prefix = prefix
        self._path = path
        self._storages: dict[str, np.ndarray] = {}
        self._stubs: dict[tuple[str, str], type] = {}

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _SAFE_GLOBALS:
            return _SAFE_GLOBALS[(module, name)]
        if module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_tensor"):
            return _rebuild_tensor
        if module == "torch._utils" and name == "_rebuild_parameter":
            return _rebuild_parameter
        if module == "torch" and name == "Size":
            return tuple
        if module == "torch" and name.endswith("Storage"):
            return name  # a marker read by persistent_load
        if module == "torch" and name in _TORCH_DTYPES:
            return _TorchDtype(name)  # torch.dtype pickles as the global torch.<name>
        if module in ("builtins", "__builtin__") and name == "getattr":
            return self._getattr
        if module.startswith(_STUB_PREFIXES) or module == "torch":
            return self._stub(module, name)
        raise pickle.UnpicklingError(f"refusing to load global {module}.{name}")

    def _stub(self, module: str, name: str) -> type:
        key = (module, name)
        if key not in self._stubs:
            self._stubs[key] = _stub_class(module, name)
        return self._stubs[key]

    @staticmethod
    def _getattr(obj: Any, name: Any, *default: Any) -> Any:
        """Stand-in for ``builtins.getattr``: never a real attribute lookup.

        ultralytics checkpoints name methods as ``getattr(Detect, "forward")`` (and
        bound methods as ``getattr(instance, name)``); both come back as the dotted
        name, a string. Lookups on anything but a :class:`Stub` class or instance
        (a function, a dict, a string, ...) are refused, so a checkpoint cannot walk
        from a returned function to its ``__globals__``.
        """
        if not isinstance(name, str) or not name.isidentifier():
            raise pickle.UnpicklingError(f"refusing getattr with name {name!r}")
        if isinstance(obj, type) and issubclass(obj, Stub):
            return f"{obj.cls}.{name}"
        if isinstance(obj, Stub):
            return f"{type(obj).cls}.{name}"
        raise pickle.UnpicklingError(f"refusing getattr on {type(obj).__name__} object")

    def persistent_load(self, pid: Any) -> np.ndarray:
        if not (isinstance(pid, tuple) and pid and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")
        if len(pid) < 5 or not isinstance(pid[2], str):
            raise pickle.UnpicklingError(f"malformed storage id {pid!r}"[:200])
        _, storage_type, key, _location, _numel = pid[:5]
        type_name = (
            storage_type
            if isinstance(storage_type, str)
            else getattr(storage_type, "__name__", str(storage_type))
        )
        if type_name not in _STORAGE_DTYPES:
            raise InputError(f"unsupported tensor storage {type_name}", path=self._path)
        if key not in self._storages:
            raw = self._zip.read(f"{self._prefix}data/{key}")
            arr = np.frombuffer(raw, dtype=_STORAGE_DTYPES[type_name])
            if type_name == "BFloat16Storage":
                arr = _bf16_to_f32(arr)
            self._storages[key] = arr
        return self._storages[key]


# What torch.load may meet in a checkpoint closecap hands to ultralytics (the torch
# back-ends, which resolve every global for real): nn.Module classes of these
# packages, created but never called, and getattr(<such a class>, <public method>).
TORCH_LOAD_CLASS_PREFIXES = ("torch.nn.modules.", "ultralytics.nn.")
_TORCH_LOAD_CALLABLE = frozenset({("torch", "device")})


class _TorchLoadUnpickler(_Unpickler):
    """:class:`_Unpickler` that also enforces the torch.load rules above and records
    the classes and methods torch.load would resolve (checked by the caller)."""

    def __init__(self, *args: Any):
        super().__init__(*args)
        self.classes: set[tuple[str, str]] = set()
        self.methods: set[tuple[str, str, str]] = set()

    def find_class(self, module: str, name: str) -> Any:
        if module in ("builtins", "__builtin__") and name == "getattr":
            return self._method_ref
        return super().find_class(module, name)

    def _stub(self, module: str, name: str) -> type:
        key = (module, name)
        if key not in self._stubs:
            if key in _TORCH_LOAD_CALLABLE:
                self._stubs[key] = _stub_class(module, name)
            elif module.startswith(TORCH_LOAD_CLASS_PREFIXES) and name.isidentifier():
                self.classes.add(key)
                self._stubs[key] = _stub_class(module, name, may_call=False)
            else:
                raise pickle.UnpicklingError(
                    f"refusing {module}.{name}: torch.load may only meet nn.Module classes "
                    f"of {', '.join(p.rstrip('.') for p in TORCH_LOAD_CLASS_PREFIXES)}"
                )
        return self._stubs[key]

    def _method_ref(self, obj: Any, name: Any, *default: Any) -> str:
        if not (isinstance(obj, type) and issubclass(obj, Stub) and not obj.may_call):
            raise pickle.UnpicklingError(f"refusing getattr on {type(obj).__name__} object")
        if default or not isinstance(name, str) or not name.isidentifier() or name[0] == "_":
            raise pickle.UnpicklingError(f"refusing getattr({obj.cls}, {name!r})")
        module, cls_name = obj.cls.rsplit(".", 1)
        self.methods.add((module, cls_name, name))
        return f"{obj.cls}.{name}"


def _import_global(module: str, name: str) -> Any:
    """``module.name`` from the module's own namespace (imported; no attribute chains)."""
    return vars(importlib.import_module(module))[name]


def check_for_torch_load(path: str | Path, resolve: Any = None) -> None:
    """Refuse a checkpoint that ``torch.load`` (as ultralytics calls it, which runs the
    pickle for real) could turn into code, before closecap hands it to ultralytics.

    The file must read with :func:`load_torch_zip` (exact globals, see module
    docstring) and further: every ``torch.*`` / ``ultralytics.*`` global other than
    storages, dtypes, ``torch.Size`` and ``torch.device`` is a class under
    :data:`TORCH_LOAD_CLASS_PREFIXES` that the pickle never calls; ``getattr`` only
    names a public plain function of such a class. ``resolve(module, name)`` gives
    the real object (default: import it; torch must be installed) to check that each
    class is a ``torch.nn.Module`` and each method a function of those packages.
    Raises :class:`InputError`.
    """
    path = Path(path)
    unpickler = _read_checkpoint(path, _TorchLoadUnpickler)[1]
    resolve = resolve or _import_global
    fix = "use ultralytics pose weights you trust, or the default onnx back-end"
    try:
        module_base = resolve("torch.nn.modules.module", "Module")
        for module, name in sorted(unpickler.classes):
            obj = resolve(module, name)
            if not (isinstance(obj, type) and issubclass(obj, module_base)):
                raise InputError(f"{module}.{name} is not an nn.Module", path=path, fix=fix)
        for module, name, attr in sorted(unpickler.methods):
            fn = inspect.getattr_static(resolve(module, name), attr, None)
            if not (
                inspect.isfunction(fn) and str(fn.__module__).startswith(TORCH_LOAD_CLASS_PREFIXES)
            ):
                raise InputError(
                    f"{module}.{name}.{attr} is not a method of torch.nn / ultralytics.nn",
                    path=path,
                    fix=fix,
                )
    except (ImportError, KeyError) as err:
        raise InputError(
            f"checkpoint names an unknown global ({err})", path=path, fix=fix
        ) from None


def load_torch_zip(path: str | Path) -> Any:
    """Unpickle a ``torch.save`` zip file into plain data (see module docstring).

    Tensors come back as NumPy arrays in their stored dtype (float16 stays float16).
    Raises :class:`InputError` when the file is not a readable torch zip checkpoint.
    """
    return _read_checkpoint(Path(path), _Unpickler)[0]


def _read_checkpoint(path: Path, unpickler_cls: type) -> tuple[Any, _Unpickler]:
    """(the unpickled data, the unpickler that read it)."""
    if not path.is_file():
        raise InputError("weights file not found", path=path)
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as err:
        raise InputError(
            f"not a torch zip checkpoint ({err})",
            path=path,
            fix="pass a .pt file written by torch.save (torch >= 1.6)",
        ) from err
    with archive:
        pkl = [n for n in archive.namelist() if n.endswith("data.pkl")]
        if not pkl:
            raise InputError(
                "no data.pkl inside the archive",
                path=path,
                fix="pass a .pt file written by torch.save (torch >= 1.6)",
            )
        prefix = pkl[0][: -len("data.pkl")]
        try:
            data = archive.read(pkl[0])
        except (zipfile.BadZipFile, OSError, EOFError, zlib.error, NotImplementedError) as err:
            raise InputError(f"cannot read checkpoint: {err}", path=path) from None
        with io.BytesIO(data) as fh:
            try:
                check_memo_indices(data)
                unpickler = unpickler_cls(fh, archive, prefix, path)
                return unpickler.load(), unpickler
            except InputError:
                raise
            # A malformed or hostile pickle can raise nearly any exception type from
            # inside the unpickler (TypeError from a call, IndexError from the stack):
            # all of them mean the file is not a checkpoint we can read.
            except Exception as err:  # noqa: BLE001
                msg = str(err).splitlines()[0] if str(err) else type(err).__name__
                raise InputError(f"cannot read checkpoint: {msg}", path=path) from None
