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
with ``encoding="latin1"`` through an Unpickler whose ``find_class`` allows only
NumPy, scipy.sparse, a few builtins and stand-ins for those chumpy classes, so
chumpy is not needed and the file cannot run other code.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from closecap.errors import InputError

SMPL_KEYS = ("v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f")
SPARSE_SUFFIXES = ("_data", "_indices", "_indptr", "_shape")


class _ChumpyStandIn:
    """Receives a pickled chumpy object's state (any attributes) without chumpy."""

    def __new__(cls, *args, **kwargs):  # noqa: ARG003 - pickle may pass constructor args
        return object.__new__(cls)

    def __setstate__(self, state):
        if isinstance(state, tuple):  # (dict state, slot state)
            for part in state:
                if isinstance(part, dict):
                    self.__dict__.update(part)
        elif isinstance(state, dict):
            self.__dict__.update(state)


class _Ch(_ChumpyStandIn):
    """chumpy.Ch: the value is the array in attribute ``x``."""


class _Select(_ChumpyStandIn):
    """chumpy.reordering.Select: ``a.ravel()[idxs].reshape(preferred_shape)``."""


class _OtherChumpy(_ChumpyStandIn):
    """Any other chumpy class: resolved through an ``x`` or ``a`` attribute if present."""


def _to_array(obj, path: Path, depth: int = 0):
    """Turn chumpy stand-ins (recursively) into arrays; other objects pass through."""
    if depth > 20:
        raise InputError(
            "chumpy objects nest too deeply",
            path=path,
            fix="convert the model to .npz with plain arrays",
        )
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


class _SafeUnpickler(pickle.Unpickler):
    _ALLOWED_BUILTINS = {
        ("copyreg", "_reconstructor"),
        ("builtins", "object"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "slice"),
        ("builtins", "complex"),
        ("collections", "OrderedDict"),
        ("_codecs", "encode"),
    }

    def find_class(self, module: str, name: str):
        if module.startswith("chumpy"):
            if name == "Ch":
                return _Ch
            if name == "Select":
                return _Select
            return _OtherChumpy
        if module.startswith("scipy.sparse"):
            cls = getattr(sp, name, None)
            if cls is None:
                raise pickle.UnpicklingError(f"unknown scipy.sparse class {name}")
            return cls
        if module.startswith("numpy"):
            if module.startswith("numpy.core"):
                module = "numpy._core" + module[len("numpy.core") :]
            allowed = {"_reconstruct", "ndarray", "dtype", "scalar", "_frombuffer"}
            if name in allowed:
                return super().find_class(module, name)
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}")
        mapped = {"copy_reg": "copyreg", "__builtin__": "builtins"}.get(module, module)
        if (mapped, name) in self._ALLOWED_BUILTINS:
            return super().find_class(mapped, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")


def read_smpl_pkl(path: str | Path) -> dict[str, np.ndarray | sp.spmatrix]:
    """Read an official SMPL ``.pkl`` without chumpy; values are arrays or scipy sparse."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = _SafeUnpickler(fh, encoding="latin1").load()
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ValueError) as err:
        raise InputError(
            f"cannot read SMPL pickle: {err}",
            path=path,
            fix="pass an official SMPL .pkl or an .npz with SMPL keys",
        ) from err
    if not isinstance(raw, dict):
        raise InputError(
            "SMPL pickle does not hold a dict",
            path=path,
            fix="pass an official SMPL .pkl or an .npz with SMPL keys",
        )
    out = {}
    for key, val in raw.items():
        key = key.decode("latin1") if isinstance(key, bytes) else str(key)
        val = _to_array(val, path)
        if isinstance(val, (np.ndarray, sp.spmatrix)) or sp.issparse(val):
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
