"""Analytic keypoint/joint Jacobians against central finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from test_body_synth import make_model_arrays, make_smpl_arrays

from closecap.body import build_model, load_body_model


def _split(model, x):
    nj3, nb = model.num_joints * 3, model.num_betas
    return x[:, :nj3], x[:, nj3 : nj3 + nb], x[:, nj3 + nb : nj3 + nb + 3], x[:, -3:]


def finite_differences(model, x, h=1e-6):
    """Central differences of keypoints and joints w.r.t. x = [poses, betas, Rh, Th] (B, n)."""
    b, n = x.shape
    dk = np.zeros((b, 23, 3, n))
    dj = np.zeros((b, model.num_joints, 3, n))
    for i in range(n):
        xp, xm = x.copy(), x.copy()
        xp[:, i] += h
        xm[:, i] -= h
        op = model.forward(*_split(model, xp), vertices=False)
        om = model.forward(*_split(model, xm), vertices=False)
        dk[..., i] = (op.keypoints - om.keypoints) / (2 * h)
        dj[..., i] = (op.joints - om.joints) / (2 * h)
    return dk, dj


def _random_x(model, b, rng, pose_scale=0.7):
    return np.concatenate(
        [
            rng.normal(scale=pose_scale, size=(b, model.num_joints * 3)),
            rng.normal(size=(b, model.num_betas)),
            rng.normal(size=(b, 3)),
            rng.normal(size=(b, 3)),
        ],
        axis=1,
    )


@pytest.mark.parametrize("posedirs", [False, True])
def test_jacobian_matches_finite_differences(posedirs):
    model = build_model(make_model_arrays(nv=60, nj=8, nb=4, posedirs=posedirs, seed=11))
    rng = np.random.default_rng(0)
    x = _random_x(model, 3, rng)
    out = model.jacobian(*_split(model, x), joints=True)
    assert out.d_keypoints.shape == (3, 23, 3, model.num_params)
    assert out.d_joints.shape == (3, model.num_joints, 3, model.num_params)
    dk, dj = finite_differences(model, x)
    np.testing.assert_allclose(out.d_keypoints, dk, atol=1e-7)
    np.testing.assert_allclose(out.d_joints, dj, atol=1e-7)
    ref = model.forward(*_split(model, x))
    np.testing.assert_allclose(out.keypoints, ref.keypoints, atol=1e-12)
    np.testing.assert_allclose(out.joints, ref.joints, atol=1e-12)


def test_jacobian_at_zero_and_tiny_rotations():
    """Rotation vectors near 0 use a series: the Jacobian must stay exact there."""
    model = build_model(make_model_arrays(nv=40, nj=6, nb=3, posedirs=True, seed=12))
    rng = np.random.default_rng(1)
    x = _random_x(model, 2, rng, pose_scale=1e-3)
    x[0, : model.num_joints * 3] = 0.0
    x[0, -6:-3] = 0.0
    out = model.jacobian(*_split(model, x), joints=True)
    dk, dj = finite_differences(model, x)
    np.testing.assert_allclose(out.d_keypoints, dk, atol=1e-7)
    np.testing.assert_allclose(out.d_joints, dj, atol=1e-7)


def test_smpl_sized_jacobian_and_wrappers():
    model = build_model(make_smpl_arrays(seed=13, posedirs=True))
    rng = np.random.default_rng(2)
    x = _random_x(model, 1, rng, pose_scale=0.4)
    kp, d_kp = model.keypoints_jacobian(*_split(model, x))
    joints, d_j = model.joints_jacobian(*_split(model, x))
    dk, dj = finite_differences(model, x)
    np.testing.assert_allclose(d_kp, dk, atol=2e-7)
    np.testing.assert_allclose(d_j, dj, atol=2e-7)
    # a joint depends on its ancestors' rotations only: left wrist not on the right elbow
    names = model.joint_names
    lw, re_ = names.index("left_wrist"), names.index("right_elbow")
    assert np.all(d_j[0, lw, :, re_ * 3 : re_ * 3 + 3] == 0)
    assert np.abs(d_j[0, lw, :, names.index("left_elbow") * 3 :][:, :3]).max() > 0.01
    assert kp.shape == (1, 23, 3) and joints.shape == (1, 24, 3)


def test_large_batch_paths_agree_with_single_bodies():
    """Batches >= 12 go through the kernel's components-first layout (closecap.body.kernel); they
    must agree with the one-body (matrix) path, which the finite-difference tests check."""
    model = build_model(make_model_arrays(nv=50, nj=7, nb=3, posedirs=True, seed=14))
    rng = np.random.default_rng(3)
    x = _random_x(model, 40, rng)
    big = model.jacobian(*_split(model, x), joints=True)
    for b in (0, 17, 39):
        one = model.jacobian(*_split(model, x[b : b + 1]), joints=True)
        np.testing.assert_allclose(big.d_keypoints[b], one.d_keypoints[0], atol=1e-12)
        np.testing.assert_allclose(big.d_joints[b], one.d_joints[0], atol=1e-12)
        np.testing.assert_allclose(big.keypoints[b], one.keypoints[0], atol=1e-12)


def test_large_batch_default_model_agrees_with_single_bodies():
    """The default model's batched kernel (level-ordered joints, grouped shape products,
    gathered result) against one body at a time."""
    model = load_body_model("default")
    rng = np.random.default_rng(8)
    x = _random_x(model, 32, rng)
    big = model.jacobian(*_split(model, x), joints=True)
    for b in (0, 31):
        one = model.jacobian(*_split(model, x[b : b + 1]), joints=True)
        np.testing.assert_allclose(big.d_keypoints[b], one.d_keypoints[0], atol=1e-12)
        np.testing.assert_allclose(big.d_joints[b], one.d_joints[0], atol=1e-12)
        np.testing.assert_allclose(big.keypoints[b], one.keypoints[0], atol=1e-12)
        np.testing.assert_allclose(big.joints[b], one.joints[0], atol=1e-12)


@pytest.mark.parametrize("posedirs", [False, True])
def test_large_batch_keypoints_only_match_the_mesh(posedirs):
    """Keypoints without the mesh for batches >= 12 (closecap.body.kernel.points, components
    first) equal the regressor applied to the skinned mesh."""
    model = build_model(make_model_arrays(nv=50, nj=7, nb=3, posedirs=posedirs, seed=15))
    x = _random_x(model, 30, np.random.default_rng(4))
    fast = model.forward(*_split(model, x), vertices=False)
    full = model.forward(*_split(model, x))
    np.testing.assert_allclose(fast.keypoints, full.keypoints, atol=1e-12)
    np.testing.assert_allclose(fast.joints, full.joints, atol=1e-12)


@pytest.mark.parametrize("batch", [1, 20])
def test_joints_jacobian_alone_equals_the_joint_part_of_jacobian(batch):
    """joints_jacobian runs the joints' plan without the keypoints (both layouts)."""
    model = build_model(make_model_arrays(nv=50, nj=7, nb=3, posedirs=True, seed=16))
    x = _random_x(model, batch, np.random.default_rng(5))
    both = model.jacobian(*_split(model, x), joints=True)
    joints, d_j = model.joints_jacobian(*_split(model, x))
    np.testing.assert_array_equal(joints, both.joints)
    np.testing.assert_array_equal(d_j, both.d_joints)
