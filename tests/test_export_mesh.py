"""OBJ and binary PLY meshes read back to the vertices and faces written."""

from __future__ import annotations

import numpy as np

from closecap.export import write_obj, write_ply


def _mesh(seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(40, 3)), rng.integers(0, 40, size=(30, 3))


def test_obj_round_trip(tmp_path):
    v, f = _mesh()
    path = tmp_path / "m.obj"
    write_obj(path, v, f)
    lines = path.read_text().splitlines()
    got_v = np.array([[float(x) for x in ln.split()[1:]] for ln in lines if ln.startswith("v ")])
    got_f = np.array([[int(x) for x in ln.split()[1:]] for ln in lines if ln.startswith("f ")])
    np.testing.assert_allclose(got_v, v, atol=5e-7)
    np.testing.assert_array_equal(got_f, f + 1)  # OBJ indices are 1-based


def _read_ply(path):
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    nv = int(next(h for h in header if h.startswith("element vertex")).split()[2])
    nf = int(next(h for h in header if h.startswith("element face")).split()[2])
    color = any(h.endswith("red") for h in header)
    vdt = [("p", "<f4", 3)] + ([("c", "u1", 3)] if color else [])
    verts = np.frombuffer(data, dtype=vdt, count=nv, offset=end)
    faces = np.frombuffer(
        data, dtype=[("n", "u1"), ("i", "<i4", 3)], count=nf, offset=end + verts.nbytes
    )
    assert end + verts.nbytes + faces.nbytes == len(data)
    return header, verts, faces


def test_ply_round_trip_with_and_without_colour(tmp_path):
    v, f = _mesh(1)
    for color in (None, (200, 10, 30)):
        path = tmp_path / "m.ply"
        write_ply(path, v, f, color)
        header, verts, faces = _read_ply(path)
        assert header[:2] == ["ply", "format binary_little_endian 1.0"]
        np.testing.assert_allclose(verts["p"], v, rtol=1e-6, atol=1e-6)
        assert (faces["n"] == 3).all()
        np.testing.assert_array_equal(faces["i"], f)
        if color is not None:
            assert (verts["c"] == color).all()
