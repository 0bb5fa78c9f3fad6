"""Reading SMPL-layout files: .npz (dense and sparse), official-style .pkl without chumpy."""

from __future__ import annotations

import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse as sp
from test_body_synth import make_model_arrays, make_smpl_arrays

from closecap.body import build_model, load_body_model
from closecap.body.smpl_io import read_smpl_pkl, sparse_to_npz_dict
from closecap.body.smpl_keypoints import SMPL_COCO23_SOURCE
from closecap.errors import InputError
from closecap.keypoints import COCO23_FLIP, COCO23_NAMES


def _same_model(a, b):
    for key in ("v_template", "shapedirs", "J_regressor", "weights", "parents", "faces"):
        np.testing.assert_allclose(getattr(a, key), getattr(b, key), err_msg=key)
    np.testing.assert_allclose(a.keypoint_regressor.toarray(), b.keypoint_regressor.toarray())


def test_npz_round_trip(tmp_path):
    data = make_model_arrays(seed=1)
    path = tmp_path / "m.npz"
    np.savez(path, **data)
    loaded = load_body_model(path)
    _same_model(loaded, build_model(data))
    assert loaded.posedirs is not None and loaded.name == "m"


def test_npz_sparse_regressors(tmp_path):
    data = make_model_arrays(seed=2)
    arrays = {k: v for k, v in data.items() if k not in ("J_regressor", "keypoint_regressor")}
    arrays.update(sparse_to_npz_dict("J_regressor", sp.csr_matrix(data["J_regressor"])))
    arrays.update(sparse_to_npz_dict("keypoint_regressor", data["keypoint_regressor"]))
    path = tmp_path / "sparse.npz"
    np.savez(path, **arrays)
    _same_model(load_body_model(path), build_model(data))


def test_num_betas_truncates(tmp_path):
    data = make_model_arrays(nb=6, seed=3)
    path = tmp_path / "m.npz"
    np.savez(path, **data)
    model = load_body_model(path, num_betas=2)
    assert model.num_betas == 2
    np.testing.assert_allclose(model.shapedirs, data["shapedirs"][:, :, :2])
    with pytest.raises(InputError, match="betas"):
        load_body_model(path, num_betas=7)


def _fake_chumpy_pickle(data, path):
    """Pickle like SMPL's official file: chumpy Ch/Select objects, CSC J_regressor, protocol 2."""
    ch_mod = types.ModuleType("chumpy.ch")
    re_mod = types.ModuleType("chumpy.reordering")

    class Ch:  # chumpy.ch.Ch keeps its value in attribute x (and more internals)
        def __init__(self, x):
            self.x = x
            self._cache = {"unused": 1}

    class Select:  # chumpy.reordering.Select(a, idxs, preferred_shape)
        def __init__(self, a, idxs, preferred_shape):
            self.a, self.idxs, self.preferred_shape = a, idxs, preferred_shape

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    Select.__module__, Select.__qualname__ = "chumpy.reordering", "Select"
    ch_mod.Ch, re_mod.Select = Ch, Select
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch", "chumpy.reordering")}
    sys.modules.update(
        {"chumpy": types.ModuleType("chumpy"), "chumpy.ch": ch_mod, "chumpy.reordering": re_mod}
    )
    try:
        sd = data["shapedirs"]
        flat = Ch(np.concatenate([np.zeros(7), sd.ravel()]))
        obj = {
            "v_template": Ch(data["v_template"]),
            "shapedirs": Select(flat, np.arange(7, 7 + sd.size), sd.shape),
            "J_regressor": sp.csc_matrix(data["J_regressor"]),
            "weights": Ch(data["weights"]),
            "kintree_table": data["kintree_table"],
            "f": data["f"].astype(np.uint32),
            "bs_style": "lbs",
            **({"posedirs": Ch(data["posedirs"])} if "posedirs" in data else {}),
            "vert_sym_idxs": np.arange(3),
        }
        with open(path, "wb") as fh:
            pickle.dump(obj, fh, protocol=2, fix_imports=True)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def test_pkl_without_chumpy(tmp_path):
    data = make_smpl_arrays(seed=4, nb=10, posedirs=False)
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    _fake_chumpy_pickle(data, path)
    assert "chumpy" not in sys.modules
    raw = read_smpl_pkl(path)
    assert sp.issparse(raw["J_regressor"])
    np.testing.assert_array_equal(raw["shapedirs"], data["shapedirs"])
    model = load_body_model(path)
    _same_model(model, build_model(data))
    assert model.joint_names[16] == "left_shoulder"


def test_pkl_pose_correctives_come_through(tmp_path):
    data = make_model_arrays(nv=30, nj=4, nb=2, seed=7)
    path = tmp_path / "small.pkl"
    _fake_chumpy_pickle(data, path)
    raw = read_smpl_pkl(path)
    np.testing.assert_array_equal(raw["posedirs"], data["posedirs"])
    model = build_model(raw, keypoint_regressor=data["keypoint_regressor"])
    assert model.posedirs is not None and model.num_joints == 4


def test_pkl_refuses_other_classes(tmp_path):
    class Evil:
        def __reduce__(self):
            import os

            return (os.system, ("echo pwned",))

    path = tmp_path / "evil.pkl"
    with open(path, "wb") as fh:
        pickle.dump({"v_template": Evil()}, fh, protocol=2)
    with pytest.raises(InputError, match="refusing"):
        read_smpl_pkl(path)


def test_smpl_keypoint_regressor_rows():
    data = make_smpl_arrays(seed=5, posedirs=False)
    model = build_model(data)
    rng = np.random.default_rng(0)
    poses = rng.normal(scale=0.4, size=(1, 72))
    out = model.forward(poses, np.zeros((1, 10)), np.zeros((1, 3)), np.zeros((1, 3)))
    for k, name in enumerate(COCO23_NAMES):
        kind, idx = SMPL_COCO23_SOURCE[name]
        expect = (
            out.vertices[0, idx] if kind == "vertex" else data["J_regressor"][idx] @ out.vertices[0]
        )
        np.testing.assert_allclose(out.keypoints[0, k], expect, atol=1e-12, err_msg=name)


def test_smpl_sources_are_mirror_consistent():
    """Every left keypoint's source has a right partner of the same kind, and joints mirror."""
    smpl_mirror = {1: 2, 4: 5, 7: 8, 16: 17, 18: 19, 20: 21}
    smpl_mirror |= {v: k for k, v in smpl_mirror.items()}
    for k, name in enumerate(COCO23_NAMES):
        kind, idx = SMPL_COCO23_SOURCE[name]
        m_kind, m_idx = SMPL_COCO23_SOURCE[COCO23_NAMES[COCO23_FLIP[k]]]
        assert kind == m_kind
        if kind == "joint":
            assert smpl_mirror[idx] == m_idx
        elif name != "nose":
            assert idx != m_idx


def test_file_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_body_model(tmp_path / "missing.npz")
    bad = tmp_path / "m.obj"
    bad.write_text("v 0 0 0\n")
    with pytest.raises(InputError, match="format"):
        load_body_model(bad)
    data = make_model_arrays(seed=6)
    partial = tmp_path / "partial.npz"
    np.savez(partial, **{k: v for k, v in data.items() if k != "weights"})
    with pytest.raises(InputError, match="weights"):
        load_body_model(partial)
    junk = tmp_path / "junk.pkl"
    junk.write_bytes(b"not a pickle")
    with pytest.raises(InputError):
        load_body_model(junk)


def test_smplh_layout_gets_smpl_keypoints():
    from test_body_synth import SMPL_PARENTS

    parents = np.concatenate([SMPL_PARENTS[:22], np.where(np.arange(30) < 15, 20, 21)])
    data = make_model_arrays(
        nv=6890, nj=52, nb=4, posedirs=False, parents=parents, seed=8, keypoints=False
    )
    model = build_model(data)
    assert model.joint_names[21] == "right_wrist" and model.joint_names[51] == "hand_51"
    row = model.keypoint_regressor.toarray()[COCO23_NAMES.index("left_wrist")]
    np.testing.assert_allclose(row, data["J_regressor"][20])
