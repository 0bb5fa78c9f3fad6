"""Static mesh writers (OBJ, binary PLY)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from closecap.io.atomic import atomic_write_bytes


def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh as Wavefront OBJ.

    vertices: (V, 3) metres. faces: (F, 3) zero-based vertex indices.
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64) + 1
    lines = ["# closecap mesh, metres"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    lines += [f"f {a} {b} {c}" for a, b, c in f]
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())


def write_ply(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    color: tuple[int, int, int] | None = None,
) -> None:
    """Write a triangle mesh as binary little-endian PLY (optionally one vertex colour)."""
    v = np.asarray(vertices, dtype="<f4")
    f = np.asarray(faces, dtype="<i4")
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"element vertex {len(v)}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if color is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    head = ("\n".join(header) + "\n").encode()
    if color is None:
        vbytes = v.tobytes()
    else:
        rec = np.zeros(len(v), dtype=[("p", "<f4", 3), ("c", "u1", 3)])
        rec["p"] = v
        rec["c"] = np.asarray(color, dtype=np.uint8)
        vbytes = rec.tobytes()
    frec = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", 3)])
    frec["n"] = 3
    frec["i"] = f
    atomic_write_bytes(path, head + vbytes + frec.tobytes())
