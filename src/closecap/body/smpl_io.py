"""Reading SMPL-layout body model files: the official ``.pkl`` (without chumpy) and ``.npz``.

Both give one dict of plain NumPy arrays with SMPL's keys:

=================  =================  =============================================
key                shape              meaning
=================  =================  =============================================
``v_template``     (V, 3)             rest mesh of the mean shape, metres
``shapedirs``      (V, 3, nb)         shape blend shapes (per unit beta)
``posedirs``       (V, 3, (J-1)*9)    pose correctives over ``R_j - I``, j >= 1 (optional)
``J_regressor``    (J, V)             rest joints = J_regressor @ shaped rest vertices
``weights``        (V, J)             skinning weights, rows sum to 1
``kintree_table``  (2, J)             row 0: parent of each joint (root: -1 or 2**32-1)
``f``              (F, 3)             triangles (vertex indices)
=================  =================  =============================================

Optional closecap keys (written by ``tools/export_anny.py``): ``keypoint_regressor``
(23, V) mapping posed vertices to COCO23 keypoints, ``joint_names`` (J,) str,
``up_axis`` str. ``J_regressor`` and ``keypoint_regressor`` may be stored dense or
as a CSR/CSC triplet ``<key>_data``, ``<key>_indices``, ``<key>_indptr``, ``<key>_shape``
(and ``<key>_format``, default ``"csr"``).

The official pickle was written by Python 2 with ``chumpy`` objects (``Ch``,
holding its array in attribute ``x``; ``Select`` with ``a``, ``idxs``,
``preferred_shape``) and a scipy CSC matrix. :func:`read_smpl_pkl` unpickles it
with ``encoding="latin1"`` through :class:`closecap.safe_pickle.RestrictedUnpickler`,
which resolves only the exact ``(module, name)`` pairs of :data:`SMPL_PICKLE_GLOBALS`
(NumPy arrays, dtypes and scalars; scipy CSC/CSR matrices, rebuilt and checked from
their arrays; a few builtin containers) and maps chumpy classes to closecap's own
inert stand-ins, so chumpy is not needed and the file cannot run code
(``docs/security.md``).
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from closecap.errors import InputError
from closecap.safe_pickle import (
    BYTES_GLOBALS,
    NUMPY_GLOBALS,
    RECONSTRUCTOR_GLOBALS,
    StandIn,
    load_restricted,
)

SMPL_KEYS = ("v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f")
SPARSE_SUFFIXES = ("_data", "_indices", "_indptr", "_shape")


class _ChumpyStandIn(StandIn):
    """Receives a pickled chumpy object's state (any attributes) without chumpy."""


class _Ch(_ChumpyStandIn):
    """chumpy.Ch: the value is the array in attribute ``x``."""


class _Select(_ChumpyStandIn):
    """chumpy.reordering.Select: ``a.ravel()[idxs].reshape(preferred_shape)``."""


class _OtherChumpy(_ChumpyStandIn):
    """Any other chumpy class: resolved through an ``x`` or ``a`` attribute if present."""


class _SparseStandIn(StandIn):
    """A pickled scipy CSC/CSR matrix: its state (``data``, ``indices``, ``indptr``,
    ``_shape``) is rebuilt into a checked scipy matrix by :func:`_to_array`."""

    format = ""


class _CscStandIn(_SparseStandIn):
    format = "csc"


class _CsrStandIn(_SparseStandIn):
    format = "csr"


# Exact (module, name) pairs the SMPL reader admits (docs/security.md). scipy has
# moved its classes between modules (scipy.sparse.csc in the Python 2 era,
# scipy.sparse._csc since 1.8); every spelling maps to the same inert stand-in.
_SPARSE_GLOBALS: dict[tuple[str, str], type] = {
    **{
        (mod, name): _CscStandIn
        for mod in ("scipy.sparse.csc", "scipy.sparse._csc")
        for name in ("csc_matrix", "csc_array")
    },
    **{
        (mod, name): _CsrStandIn
        for mod in ("scipy.sparse.csr", "scipy.sparse._csr")
        for name in ("csr_matrix", "csr_array")
    },
}
SMPL_PICKLE_GLOBALS: dict[tuple[str, str], object] = {
    **NUMPY_GLOBALS,
    **BYTES_GLOBALS,
    **RECONSTRUCTOR_GLOBALS,
    **_SPARSE_GLOBALS,
    ("chumpy.ch", "Ch"): _Ch,
    ("chumpy", "Ch"): _Ch,
    ("chumpy.reordering", "Select"): _Select,
    ("collections", "OrderedDict"): collections.OrderedDict,
    **{
        (mod, name): obj
        for mod in ("builtins", "__builtin__")
        for name, obj in (
            ("set", set),
            ("frozenset", frozenset),
            ("slice", slice),
            ("complex", complex),
        )
    },
}


def _chumpy_fallback(module: str, name: str) -> type | None:
    """Other chumpy classes (an SMPL-family file may hold e.g. chumpy.ch_ops objects)
    become :class:`_OtherChumpy`, closecap's own inert class; chumpy is never imported."""
    if module == "chumpy" or module.startswith("chumpy."):
        return _OtherChumpy
    return None


def _sparse_from_state(obj: _SparseStandIn, path: Path):
    """A checked scipy matrix from a pickled CSC/CSR matrix's state."""
    state = obj.__dict__
    shape = state.get("_shape", state.get("shape"))
    try:
        parts = [np.asarray(state[k]) for k in ("data", "indices", "indptr")]
        if shape is None:
            raise ValueError("no shape")
        shape = tuple(int(s) for s in shape)
        if len(shape) != 2 or min(shape) < 0 or parts[0].dtype == object:
            raise ValueError(f"bad shape {shape}")
        cls = sp.csc_matrix if obj.format == "csc" else sp.csr_matrix
        mat = cls(tuple(parts), shape=shape)
        mat.check_format(full_check=True)
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(
            f"malformed sparse matrix in SMPL pickle ({err})",
            path=path,
            fix="pass an official SMPL .pkl or an .npz with SMPL keys",
        ) from None
    return mat


def _to_array(obj, path: Path, depth: int = 0):
    """Turn chumpy and sparse stand-ins (recursively) into arrays; others pass through."""
    if depth > 20:
        raise InputError(
            "chumpy objects nest too deeply",
            path=path,
            fix="convert the model to .npz with plain arrays",
        )
    if isinstance(obj, _SparseStandIn):
        return _sparse_from_state(obj, path)
    if isinstance(obj, _Select):
        a = np.asarray(_to_array(obj.__dict__.get("a"), path, depth + 1))
        idxs = np.asarray(obj.__dict__.get("idxs"), dtype=np.int64)
        out = a.ravel()[idxs]
        shape = obj.__dict__.get("preferred_shape")
        return out.reshape(shape) if shape is not None else out
    if isinstance(obj, _ChumpyStandIn):
        for attr in ("x", "a"):
            if attr in obj.__dict__:
                return _to_array(obj.__dict__[attr], path, depth + 1)
        raise InputError(
            f"cannot read chumpy object {type(obj).__name__}",
            path=path,
            fix="convert the model to .npz with plain arrays",
        )
    return obj


def read_smpl_pkl(path: str | Path) -> dict[str, np.ndarray | sp.spmatrix]:
    """Read an official SMPL ``.pkl`` without chumpy; values are arrays or scipy sparse.

    Only the globals of :data:`SMPL_PICKLE_GLOBALS` (and inert stand-ins for chumpy
    classes) are admitted; any other global is a one-line :class:`InputError`.
    """
    path = Path(path)
    fix = "pass an official SMPL .pkl or an .npz with SMPL keys"
    raw = load_restricted(path, SMPL_PICKLE_GLOBALS, "SMPL pickle", fix, _chumpy_fallback)
    if not isinstance(raw, dict):
        raise InputError("SMPL pickle does not hold a dict", path=path, fix=fix)
    out = {}
    for key, val in raw.items():
        key = key.decode("latin1") if isinstance(key, bytes) else str(key)
        try:
            val = _to_array(val, path)
        except (TypeError, ValueError, IndexError) as err:
            raise InputError(
                f"cannot read SMPL pickle key {key}: {err}", path=path, fix=fix
            ) from None
        if isinstance(val, np.ndarray) or sp.issparse(val):
            out[key] = val
    return out


def read_npz(path: str | Path) -> dict[str, np.ndarray | sp.spmatrix]:
    """Read an ``.npz`` with SMPL keys (no pickled objects); sparse triplets become scipy."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except ValueError as err:
        raise InputError(
            f"cannot read .npz ({err})",
            path=path,
            fix="save plain arrays; store sparse matrices as "
            "<key>_data/_indices/_indptr/_shape or dense",
        ) from err
    except OSError as err:
        raise InputError(
            f"cannot read .npz: {err}",
            path=path,
            fix="check the path and that the file is a NumPy .npz",
        ) from err
    out: dict = {}
    for key in list(raw):
        if key.endswith("_data"):
            base = key[: -len("_data")]
            parts = [base + s for s in SPARSE_SUFFIXES]
            if all(p in raw for p in parts):
                fmt = str(raw.get(base + "_format", "csr"))
                cls = sp.csc_matrix if fmt == "csc" else sp.csr_matrix
                shape = tuple(int(s) for s in raw[base + "_shape"])
                out[base] = cls(
                    (raw[base + "_data"], raw[base + "_indices"], raw[base + "_indptr"]),
                    shape=shape,
                )
    used = {b + s for b in out for s in SPARSE_SUFFIXES + ("_format",)}
    for key, val in raw.items():
        if key not in used:
            out[key] = val
    return out


def read_model_file(path: str | Path) -> dict:
    """Read a body model file by extension (``.pkl`` or ``.npz``) into a dict of arrays."""
    path = Path(path)
    if not path.is_file():
        raise InputError(
            "body model file not found",
            path=path,
            fix="pass --model with an SMPL .pkl/.npz, or 'default'",
        )
    suffix = path.suffix.lower()
    if suffix == ".pkl":
        data = read_smpl_pkl(path)
    elif suffix == ".npz":
        data = read_npz(path)
    else:
        raise InputError(
            f"unknown body model format '{suffix}'",
            path=path,
            fix="use an SMPL .pkl or an .npz with SMPL keys",
        )
    missing = [k for k in SMPL_KEYS if k not in data]
    if missing:
        raise InputError(
            f"body model lacks {', '.join(missing)}",
            path=path,
            fix="an SMPL-layout model needs " + ", ".join(SMPL_KEYS),
        )
    return data


def sparse_to_npz_dict(key: str, mat) -> dict[str, np.ndarray]:
    """A scipy sparse matrix as the ``<key>_data/_indices/_indptr/_shape`` keys of an npz."""
    m = sp.csr_matrix(mat)
    return {
        f"{key}_data": m.data,
        f"{key}_indices": m.indices.astype(np.int32),
        f"{key}_indptr": m.indptr.astype(np.int32),
        f"{key}_shape": np.asarray(m.shape),
    }
