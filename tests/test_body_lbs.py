"""Body model forward pass against an independent LBS implementation (test_body_synth)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_body_synth import make_model_arrays, make_smpl_arrays, reference_lbs

from closecap.body import build_model
from closecap.errors import InputError


def _params(model, b, rng, scale=0.6):
    return (
        rng.normal(scale=scale, size=(b, model.num_joints * 3)),
        rng.normal(size=(b, model.num_betas)),
        rng.normal(size=(b, 3)),
        rng.normal(size=(b, 3)),
    )


@pytest.mark.parametrize("posedirs", [True, False])
def test_matches_reference_tiny(posedirs):
    data = make_model_arrays(nv=40, nj=7, nb=3, posedirs=posedirs, seed=1)
    model = build_model(data)
    rng = np.random.default_rng(0)
    poses, betas, rh, th = _params(model, 4, rng)
    out = model.forward(poses, betas, rh, th)
    for b in range(4):
        v, j = reference_lbs(data, poses[b], betas[b], rh[b], th[b])
        np.testing.assert_allclose(out.vertices[b], v, atol=1e-12)
        np.testing.assert_allclose(out.joints[b], j, atol=1e-12)


def test_matches_reference_smpl_sized():
    data = make_smpl_arrays(seed=2)
    model = build_model(data)
    assert (model.num_vertices, model.num_joints, model.num_betas) == (6890, 24, 10)
    rng = np.random.default_rng(1)
    poses, betas, rh, th = _params(model, 2, rng)
    out = model.forward(poses, betas, rh, th)
    for b in range(2):
        v, j = reference_lbs(data, poses[b], betas[b], rh[b], th[b])
        np.testing.assert_allclose(out.vertices[b], v, atol=1e-11)
        np.testing.assert_allclose(out.joints[b], j, atol=1e-11)


def test_zero_pose_gives_shaped_mesh():
    data = make_model_arrays(seed=4)
    model = build_model(data)
    betas = np.array([[0.3, -2.0, 1.0, 0.5]])
    poses, _, rh, th = model.zero_params()
    out = model.forward(poses, betas, rh, th)
    shaped = data["v_template"] + data["shapedirs"] @ betas[0]
    np.testing.assert_allclose(out.vertices[0], shaped, atol=1e-13)
    np.testing.assert_allclose(out.joints[0], data["J_regressor"] @ shaped, atol=1e-13)
    np.testing.assert_allclose(model.rest_mesh(betas[0]), shaped, atol=1e-13)


def test_rh_th_rotate_about_model_origin_then_translate():
    """EasyMocap: vertices = R(Rh) @ v + Th, with v the model-space skinned mesh."""
    model = build_model(make_model_arrays(seed=5))
    rng = np.random.default_rng(2)
    poses, betas, rh, th = _params(model, 3, rng)
    local = model.forward(poses, betas, np.zeros((3, 3)), np.zeros((3, 3)))
    world = model.forward(poses, betas, rh, th)
    rot = Rotation.from_rotvec(rh).as_matrix()
    for name in ("vertices", "joints", "keypoints"):
        expect = np.einsum("bcd,bnd->bnc", rot, getattr(local, name)) + th[:, None]
        np.testing.assert_allclose(getattr(world, name), expect, atol=1e-12, err_msg=name)


def test_root_pose_turns_about_root_joint():
    data = make_model_arrays(seed=6)
    model = build_model(data)
    poses, betas, rh, th = model.zero_params()
    poses[0, :3] = [0.3, -1.2, 0.7]
    out = model.forward(poses, betas, rh, th)
    rot = Rotation.from_rotvec(poses[0, :3]).as_matrix()
    root = data["J_regressor"][0] @ data["v_template"]
    expect = (data["v_template"] - root) @ rot.T + root
    np.testing.assert_allclose(out.vertices[0], expect, atol=1e-12)
    np.testing.assert_allclose(out.joints[0, 0], root, atol=1e-13)


def test_fast_keypoints_equal_mesh_keypoints():
    data = make_model_arrays(nv=60, nj=6, nb=4, seed=7)
    model = build_model(data)
    rng = np.random.default_rng(3)
    poses, betas, rh, th = _params(model, 5, rng)
    out = model.forward(poses, betas, rh, th)
    np.testing.assert_allclose(
        out.keypoints,
        np.einsum("kv,bvc->bkc", data["keypoint_regressor"], out.vertices),
        atol=1e-12,
    )
    np.testing.assert_allclose(model.keypoints(poses, betas, rh, th), out.keypoints, atol=1e-12)
    fast = model.forward(poses, betas, rh, th, vertices=False)
    assert fast.vertices is None
    np.testing.assert_allclose(fast.joints, out.joints, atol=1e-13)


def test_batch_of_one_broadcasts_and_1d_inputs():
    model = build_model(make_model_arrays(seed=8))
    rng = np.random.default_rng(4)
    poses, betas, rh, th = _params(model, 3, rng)
    out = model.forward(poses, betas[:1], rh, th[:1])
    for b in range(3):
        one = model.forward(poses[b], betas[0], rh[b], th[0])
        np.testing.assert_allclose(out.vertices[b], one.vertices[0], atol=1e-13)


def test_wrong_shapes_fail_at_entry():
    model = build_model(make_model_arrays(seed=9))
    poses, betas, rh, th = model.zero_params(2)
    with pytest.raises(ValueError, match="poses"):
        model.forward(poses[:, :-3], betas, rh, th)
    with pytest.raises(ValueError, match="betas"):
        model.forward(poses, betas[:, :2], rh, th)
    with pytest.raises(ValueError, match="batch"):
        model.forward(poses, np.zeros((3, model.num_betas)), rh, th)


def test_invalid_models_raise_input_errors():
    data = make_model_arrays(seed=10)
    bad = dict(data, weights=data["weights"][:, :-1])
    with pytest.raises(InputError, match="weights"):
        build_model(bad)
    kt = data["kintree_table"].astype(np.int64).copy()
    kt[0, 2] = -1
    with pytest.raises(InputError, match="root"):
        build_model(dict(data, kintree_table=kt))
    nokp = {k: v for k, v in data.items() if k != "keypoint_regressor"}
    with pytest.raises(InputError, match="keypoint_regressor"):
        build_model(nokp)
    nan = dict(
        data,
        v_template=np.where(
            np.arange(data["v_template"].size).reshape(-1, 3) == 5, np.nan, data["v_template"]
        ),
    )
    with pytest.raises(InputError, match="NaN"):
        build_model(nan)
