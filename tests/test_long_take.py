"""Long takes in bounded memory (#16): what the driver holds does not grow with the take.

Measured with tracemalloc (Python and NumPy allocations), never with time:
- a keypoint folder's file names are held in a compact array, not one ``Path`` per file
  (290 MB for a 30-minute 12-view take before);
- BVH and TRC files are written a chunk of frames at a time, the bytes of the one-piece
  writers, without holding the whole text (tens of MB per person for a long take);
- scene.glb, the people's npz and the viewer's base64 copy of the scene are streamed to
  their files (the same bytes), without a second, joined copy in memory.
"""

from __future__ import annotations

import base64
import io
import json
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from closecap.export import bvh as bvh_module
from closecap.export import trc as trc_module
from closecap.export.gltf import PersonAnimation, build_glb, write_scene_glb
from closecap.export.trc import trc_markers, trc_rotation, trc_text
from closecap.io.atomic import atomic_write_npz
from closecap.io.keypoints import read_keypoints_dir
from closecap.viz import report as report_module


def _held(fn) -> tuple[object, int, int]:
    """(fn(), bytes still allocated after it, peak bytes during it)."""
    tracemalloc.start()
    try:
        out = fn()
        held, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return out, held, peak


def test_keypoint_file_names_are_held_compactly(tmp_path):
    frames, names = 3000, ("cam01", "cam02")
    doc = json.dumps({"version": 1.3, "people": []})
    for cam in names:
        (tmp_path / cam).mkdir()
        for f in range(frames):
            (tmp_path / cam / f"{cam}_{f:012d}_keypoints.json").write_text(doc)
    source, held, _ = _held(lambda: read_keypoints_dir(tmp_path, list(names)))
    assert len(source) == frames
    # About 40 bytes a file name; a list of Path objects held ~450.
    assert held / (frames * len(names)) < 120, held
    # The names still give the files, in natural order, and their frame numbers.
    view = source._views[0]
    assert view.file(frames - 1).name == f"cam01_{frames - 1:012d}_keypoints.json"
    assert view.numbers()[:3] == [0, 1, 2]
    assert source[frames - 1].frame == frames - 1


def _motion(T: int, J: int = 24, seed: int = 0):
    rng = np.random.default_rng(seed)
    rest = rng.normal(0, 0.2, (J, 3))
    parents = np.array([-1] + [max(0, (j - 1) // 2) for j in range(1, J)])
    return (
        rest,
        parents,
        rng.normal(0, 0.4, (T, J, 3)),
        rng.normal(0, 1, (T, 3)),
        rng.normal(0, 1, (T, 3)),
    )


def test_bvh_in_chunks_has_the_bytes_of_one_piece(tmp_path, monkeypatch):
    rest, parents, poses, Rh, Th = _motion(23)
    bvh_module.write_bvh(tmp_path / "one.bvh", rest, parents, poses, Rh, Th, 30.0)
    monkeypatch.setattr(bvh_module, "CHUNK", 5)  # 23 frames: 5 chunks, the last one short
    bvh_module.write_bvh(tmp_path / "chunks.bvh", rest, parents, poses, Rh, Th, 30.0)
    assert (tmp_path / "one.bvh").read_bytes() == (tmp_path / "chunks.bvh").read_bytes()
    assert not list(tmp_path.glob(".tmp-*"))


def test_trc_in_chunks_has_the_bytes_of_the_document(tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    kps = rng.normal(0, 1, (23, 23, 3))
    kps[4, 7] = np.nan  # a missing keypoint: an empty cell
    frames = np.arange(100, 123)
    R = trc_rotation(np.array([0.0, 0.0, 1.0]))
    names, markers = trc_markers(kps)
    doc = trc_text(frames, markers @ R.T, names, 30.0, "p.trc")
    monkeypatch.setattr(trc_module, "CHUNK", 5)
    trc_module.write_trc(tmp_path / "p.trc", frames, kps, 30.0)
    assert (tmp_path / "p.trc").read_text() == doc


@pytest.mark.parametrize("writer", ["bvh", "trc"])
def test_a_long_take_is_written_without_holding_its_text(tmp_path, writer):
    T = 12000  # 400 s at 30 fps: 8-12 MB of text
    if writer == "bvh":
        rest, parents, poses, Rh, Th = _motion(T)
        path = tmp_path / "p.bvh"

        def write():
            bvh_module.write_bvh(path, rest, parents, poses, Rh, Th, 30.0)

    else:
        kps = np.random.default_rng(2).normal(0, 1, (T, 23, 3))
        path = tmp_path / "p.trc"

        def write():
            trc_module.write_trc(path, np.arange(T), kps, 30.0)

    _, _, peak = _held(write)
    size = path.stat().st_size
    assert size > 8e6
    assert peak < size, (peak, size)  # one-piece writers: the text two to three times


@pytest.mark.parametrize("as_file", [False, True])
def test_viewer_scene_data_is_written_in_pieces_with_the_same_bytes(tmp_path, monkeypatch, as_file):
    glb = bytes(range(256)) * 7 + b"tail"  # 1796 bytes: not a multiple of 3
    payload = {"fps": 30.0, "frames": 3, "up": [0, 1, 0], "cameras": [{"name": "c/1"}]}
    expected = (
        "window.CLOSECAP_DATA = "
        + json.dumps({"scene_glb_b64": base64.b64encode(glb).decode(), **payload})
        + ";\n"
    )
    monkeypatch.setattr(report_module, "_B64_PIECE", 300)  # 6 pieces
    src: bytes | Path = glb
    if as_file:
        src = tmp_path / "scene.glb"
        src.write_bytes(glb)
    report_module._write_scene_data(tmp_path / "scene_data.js", src, payload)
    assert (tmp_path / "scene_data.js").read_text() == expected


def test_scene_glb_and_npz_are_streamed_with_the_bytes_of_one_piece(tmp_path):
    people = [_animation(T=40, seed=s, pid=s) for s in (0, 1)]
    write_scene_glb(tmp_path / "scene.glb", people, 30.0)
    assert (tmp_path / "scene.glb").read_bytes() == build_glb(people, 30.0)
    arrays = {"poses": np.random.default_rng(0).normal(size=(50, 72)), "fps": np.array(30.0)}
    atomic_write_npz(tmp_path / "p.npz", **arrays)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    assert (tmp_path / "p.npz").read_bytes() == buf.getvalue()


def _animation(T: int, seed: int, pid: int) -> PersonAnimation:
    rng = np.random.default_rng(seed)
    J, V = 14, 6  # rotations converted in groups of joints: 3 groups
    w = rng.uniform(0, 1, (V, J))
    return PersonAnimation(
        id=pid,
        rest_vertices=rng.normal(size=(V, 3)),
        rest_joints=rng.normal(size=(J, 3)),
        parents=np.array([-1, *range(J - 1)]),
        faces=np.array([[0, 1, 2], [3, 4, 5]]),
        weights=w / w.sum(1, keepdims=True),
        poses=rng.normal(0, 0.3, (T, J, 3)),
        Rh=rng.normal(0, 0.3, (T, 3)),
        Th=rng.normal(0, 1, (T, 3)),
        present=rng.uniform(size=T) > 0.2,
        color=(0.5, 0.2, 0.1),
    )
