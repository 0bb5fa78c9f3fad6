"""A ``.npz`` archive written array by array, each array in pieces along its first axis.

The bytes are those of :func:`numpy.savez_compressed` (or :func:`numpy.savez`) of the
whole arrays: the same zip entries (``NAME.npy``, dated 1980-01-01, zip64), the same
``.npy`` headers, the same data; deflate's output does not depend on how its input is cut.
A long take's per-person arrays are thus written from time chunks without being held whole.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterable
from typing import BinaryIO

import numpy as np


class NpzWriter:
    """Write arrays into the open binary file ``fh`` (closed by :meth:`close`, not ``fh``)."""

    def __init__(self, fh: BinaryIO, compressed: bool = True) -> None:
        mode = zipfile.ZIP_DEFLATED if compressed else zipfile.ZIP_STORED
        self.zip = zipfile.ZipFile(fh, mode="w", compression=mode, allowZip64=True)

    def add(self, name: str, array: np.ndarray) -> None:
        """One whole array, as ``np.savez`` writes it."""
        array = np.asanyarray(array)
        self.add_pieces(name, array.dtype, array.shape, [array])

    def add_pieces(
        self, name: str, dtype: np.dtype, shape: tuple[int, ...], pieces: Iterable[np.ndarray]
    ) -> None:
        """The array of ``shape`` and ``dtype`` whose consecutive slices along axis 0 are
        ``pieces`` (their lengths must add up to ``shape[0]``; a 0-d array: one piece)."""
        dtype = np.dtype(dtype)
        header = np.lib.format.header_data_from_array_1_0(np.empty((0,), dtype))
        header["shape"] = tuple(int(n) for n in shape)
        rows = 0
        with self.zip.open(name + ".npy", "w", force_zip64=True) as fid:
            np.lib.format.write_array_header_1_0(fid, header)
            for piece in pieces:
                piece = np.ascontiguousarray(piece, dtype=dtype)
                fid.write(piece.tobytes("C"))
                rows += piece.shape[0] if piece.ndim else 1
        assert rows == (shape[0] if shape else 1), (name, rows, shape)  # the caller's pieces

    def close(self) -> None:
        self.zip.close()
