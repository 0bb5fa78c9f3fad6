"""Restricted unpickling for the pickles closecap reads from user files.

A pickle names globals ``(module, name)`` that the unpickler resolves and may
call; a plain :func:`pickle.load` therefore runs whatever the file names
(``os.system``, ``builtins.eval``). :class:`RestrictedUnpickler` resolves a
global only when its exact ``(module, name)`` pair is a key of the table the
reader passes, and returns the value stored there: never a real ``getattr``,
never a module, never a prefix match. Anything else raises
:class:`pickle.UnpicklingError` before it is imported. :func:`check_memo_indices`
refuses, before unpickling, memo indices that would make the C unpickler allocate
far more memory than the file's size.

:data:`NUMPY_GLOBALS` is the table for NumPy arrays, dtypes and scalars as
NumPy 1.x / 2.x and Python 2 / 3 pickle them (``numpy.core.multiarray`` and
``numpy._core.multiarray``). Its ``_reconstruct`` is a wrapper that always
starts from an empty ``ndarray`` (the size and dtype come from the pickled
state, which NumPy checks against the stored bytes), and ``numpy.ndarray`` is a
marker that cannot be called, so a pickle cannot allocate an array larger than
the bytes it holds. :data:`BYTES_GLOBALS` rebuilds ``bytes`` that Python 3
pickles at protocol 2 as ``_codecs.encode(text, "latin1")``; no other codec is
accepted. The list of what each reader admits is in ``docs/security.md``.
"""

from __future__ import annotations

import io
import pickle
import pickletools
from collections.abc import Mapping
from pathlib import Path
from typing import Any, cast

import numpy as np

from closecap.errors import InputError

try:  # NumPy 2 moved numpy.core to numpy._core; the old name is a deprecated alias
    from numpy._core.multiarray import _reconstruct as _np_reconstruct
    from numpy._core.multiarray import scalar as _np_scalar
    from numpy._core.numeric import _frombuffer as _np_frombuffer  # type: ignore[attr-defined]
except ImportError:  # NumPy 1.x
    from numpy.core.multiarray import _reconstruct as _np_reconstruct  # type: ignore[no-redef]
    from numpy.core.multiarray import scalar as _np_scalar  # type: ignore[no-redef]
    from numpy.core.numeric import _frombuffer as _np_frombuffer  # type: ignore[no-redef]


class _NdarrayMarker:
    """What ``numpy.ndarray`` resolves to: an argument of ``_reconstruct``, not callable."""

    def __repr__(self) -> str:
        return "numpy.ndarray"


NDARRAY = _NdarrayMarker()


def _reconstruct(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:  # noqa: ARG001
    """``numpy.core.multiarray._reconstruct`` for plain arrays only, always empty.

    NumPy pickles ``_reconstruct(ndarray, (0,), b"b")`` followed by
    ``ndarray.__setstate__``, which sets the real shape, dtype and data.
    """
    if subtype is not NDARRAY:
        raise pickle.UnpicklingError("_reconstruct of something other than numpy.ndarray")
    return cast(np.ndarray, _np_reconstruct(np.ndarray, (0,), b"b"))


def _scalar(dtype: Any, *data: Any) -> Any:
    """``numpy.core.multiarray.scalar`` with a real ``np.dtype`` only."""
    if not isinstance(dtype, np.dtype):
        raise pickle.UnpicklingError("numpy scalar without a dtype")
    return _np_scalar(dtype, *data)


def _frombuffer(buf: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
    """``numpy.core.numeric._frombuffer`` (protocol 5) over bytes held in the pickle."""
    if not isinstance(buf, (bytes, bytearray, memoryview, pickle.PickleBuffer)):
        raise pickle.UnpicklingError("numpy buffer that is not bytes")
    if not isinstance(dtype, np.dtype):
        raise pickle.UnpicklingError("numpy buffer without a dtype")
    return _np_frombuffer(buf, dtype, shape, order)


def _latin1_bytes(text: Any, encoding: Any = "latin1") -> bytes:
    """``_codecs.encode(text, "latin1")``: how Python 3 pickles bytes at protocol < 3."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode other than str to latin1 bytes")
    return text.encode("latin1")


NUMPY_GLOBALS: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): NDARRAY,
    ("numpy", "dtype"): np.dtype,
    **{
        (f"numpy.{core}.multiarray", name): fn
        for core in ("core", "_core")
        for name, fn in (("_reconstruct", _reconstruct), ("scalar", _scalar))
    },
    ("numpy.core.numeric", "_frombuffer"): _frombuffer,
    ("numpy._core.numeric", "_frombuffer"): _frombuffer,
}

BYTES_GLOBALS: dict[tuple[str, str], Any] = {("_codecs", "encode"): _latin1_bytes}


class StandIn:
    """Base of closecap's inert stand-ins for pickled class instances: holds their state."""

    def __new__(cls, *args: Any, **kwargs: Any):  # noqa: ARG004 - pickle may pass arguments
        return object.__new__(cls)

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple):  # (dict state, slot state)
            for part in state:
                if isinstance(part, dict):
                    self.__dict__.update(part)
        elif isinstance(state, dict):
            self.__dict__.update(state)


def _reconstructor(cls: Any, base: Any, state: Any) -> StandIn:
    """``copyreg._reconstructor`` (protocol 0/1 instances) for stand-ins over ``object``."""
    if not (isinstance(cls, type) and issubclass(cls, StandIn)) or base is not object:
        raise pickle.UnpicklingError("copyreg._reconstructor of a class not allowed here")
    if state is not None:
        raise pickle.UnpicklingError("copyreg._reconstructor with a base state")
    return cls.__new__(cls)


RECONSTRUCTOR_GLOBALS: dict[tuple[str, str], Any] = {
    ("copy_reg", "_reconstructor"): _reconstructor,
    ("copyreg", "_reconstructor"): _reconstructor,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
}


_PUT_OPCODES = frozenset(("PUT", "BINPUT", "LONG_BINPUT"))


def check_memo_indices(data: bytes) -> None:
    """Refuse a pickle whose memo indices exceed its number of opcodes.

    The C unpickler grows its memo table to the largest index a ``PUT`` names, so a
    200-byte pickle with ``LONG_BINPUT 2**31`` would make it allocate and clear
    16 GiB. Picklers number memo entries 0, 1, 2, ...: a real index is always below
    the count of opcodes before it. Raises :class:`pickle.UnpicklingError`.
    """
    for count, (op, arg, _pos) in enumerate(pickletools.genops(data)):
        if op.name in _PUT_OPCODES and arg is not None and int(arg) > count:
            raise pickle.UnpicklingError(f"memo index {arg} out of range")


class RestrictedUnpickler(pickle.Unpickler):
    """An Unpickler that resolves exactly the ``(module, name)`` keys of ``allowed``.

    ``encoding="latin1"`` reads Python 2 pickles (NumPy's byte strings included).
    ``fallback(module, name)`` may return an inert stand-in class for a family of
    names (or None to refuse); it must never return an object it looked up by name.
    """

    def __init__(
        self,
        file: Any,
        allowed: Mapping[tuple[str, str], Any],
        fallback: Any = None,
        encoding: str = "latin1",
    ):
        super().__init__(file, encoding=encoding)
        self._allowed = allowed
        self._fallback = fallback

    def find_class(self, module: str, name: str) -> Any:
        key = (module, name)
        if key in self._allowed:
            return self._allowed[key]
        if self._fallback is not None:
            found = self._fallback(module, name)
            if found is not None:
                return found
        raise pickle.UnpicklingError(f"refusing to load global {module}.{name}")

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError("persistent ids are not allowed in this file")


def load_restricted(
    path: str | Path,
    allowed: Mapping[tuple[str, str], Any],
    what: str,
    fix: str,
    fallback: Any = None,
) -> Any:
    """Unpickle ``path`` with :class:`RestrictedUnpickler`; any failure is an InputError.

    ``what`` names the file kind in the message ("SMPL pickle"), ``fix`` is its fix.
    """
    path = Path(path)
    try:
        # From memory: a read past the end then returns the bytes that exist instead
        # of a buffer of whatever size the pickle declared.
        data = path.read_bytes()
        check_memo_indices(data)
        return RestrictedUnpickler(io.BytesIO(data), allowed, fallback).load()
    except InputError:
        raise
    except RecursionError:
        raise InputError(f"cannot read {what}: nested too deeply", path=path, fix=fix) from None
    except MemoryError:
        raise InputError(f"cannot read {what}: out of memory", path=path, fix=fix) from None
    # A malformed or hostile pickle can raise nearly any exception type from inside
    # the unpickler (TypeError from a call, IndexError from the stack, ...): all of
    # them mean "this file is not what it should be", so all become one line.
    except Exception as err:  # noqa: BLE001
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(f"cannot read {what}: {msg}", path=path, fix=fix) from None
