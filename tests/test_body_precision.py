"""A body model computing in float32 (``BodyModel.astype``): every output path keeps
float32 and stays within single-precision rounding of the float64 model."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from test_body_jacobian import _random_x, _split
from test_body_synth import make_model_arrays, make_smpl_arrays

from closecap.body import build_model, load_body_model

# float32 rounding of metre-sized values chained over ~10 joints: a few 1e-7 m; a wrong
# formula or a float64 table mixed in the wrong place is off by orders more (or keeps
# float64, which the dtype checks catch)
_TOL = 4e-6


@functools.cache
def _model(name: str):
    if name == "default":
        return load_body_model("default")
    if name == "smpl-like":
        return build_model(make_smpl_arrays(seed=21, posedirs=True))
    return build_model(make_model_arrays(nv=50, nj=7, nb=3, posedirs=True, seed=22))


@pytest.mark.parametrize("name", ["default", "smpl-like", "tiny"])
@pytest.mark.parametrize("batch", [1, 3, 40])
def test_float32_outputs_match_float64(name, batch):
    model = _model(name)
    m32 = model.astype("float32")
    x = _random_x(model, batch, np.random.default_rng(batch), pose_scale=0.5)
    x[0, : model.num_joints * 3 : 5] = 0.0  # zero and series-range angles too
    x[0, 1 : model.num_joints * 3 : 7] = 1e-3
    args = _split(model, x)
    ref, got = model.jacobian(*args, joints=True), m32.jacobian(*args, joints=True)
    scale = max(1.0, float(np.abs(ref.d_keypoints).max()))
    for field in ("keypoints", "d_keypoints", "joints", "d_joints"):
        a, b = getattr(ref, field), getattr(got, field)
        assert b.dtype == np.float32, field
        np.testing.assert_allclose(b, a, atol=_TOL * scale, err_msg=field)
    ref_f, got_f = model.forward(*args), m32.forward(*args)
    for field in ("vertices", "joints", "keypoints"):
        assert getattr(got_f, field).dtype == np.float32, field
        np.testing.assert_allclose(getattr(got_f, field), getattr(ref_f, field), atol=_TOL)
    kp = m32.keypoints(*args)
    assert kp.dtype == np.float32
    np.testing.assert_allclose(kp, ref.keypoints, atol=_TOL)


def test_float32_large_batch_agrees_with_its_single_bodies():
    """The float32 components-first kernel against the float32 one-body kernel."""
    m32 = load_body_model("default", dtype="float32")
    x = _random_x(m32, 24, np.random.default_rng(5))
    big = m32.jacobian(*_split(m32, x))
    for b in (0, 23):
        one = m32.jacobian(*_split(m32, x[b : b + 1]))
        np.testing.assert_allclose(big.d_keypoints[b], one.d_keypoints[0], atol=2e-6)
        np.testing.assert_allclose(big.keypoints[b], one.keypoints[0], atol=2e-6)


def test_precision_choice():
    model = load_body_model("default")
    assert model.dtype == np.float64
    assert model.astype("float64") is model
    m32 = model.astype(np.float32)
    assert m32.dtype == np.float32 and m32.astype("float32") is m32
    assert m32.num_joints == model.num_joints and m32.faces is model.faces
    with pytest.raises(ValueError, match="precision"):
        model.astype("float16")


@pytest.mark.needs_data
def test_float32_on_real_mocap_poses(tmp_path):
    """CMU salsa (two people, real mocap retargeted onto the default model), every frame
    in one batch: float32 keypoints, joints and Jacobians within 2e-6 of float64."""
    from closecap.mocap import load_salsa_pair

    data = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "mocap"
    if not (data / "cmu_salsa_60_61").exists():
        pytest.skip("mocap data not available")
    model = load_body_model("default")
    m32 = model.astype("float32")
    for motion in load_salsa_pair(1, data, model, cache_dir=tmp_path, step=40):
        n = motion.num_frames
        args = (motion.poses, np.tile(motion.betas, (n, 1)), motion.Rh, motion.Th)
        ref, got = model.jacobian(*args, joints=True), m32.jacobian(*args, joints=True)
        for field in ("keypoints", "d_keypoints", "joints", "d_joints"):
            assert getattr(got, field).dtype == np.float32
            np.testing.assert_allclose(
                getattr(got, field), getattr(ref, field), atol=2e-6, err_msg=field
            )


def test_astype_shares_the_float64_tables():
    model = load_body_model("default")
    model.jacobian(*model.zero_params(1))  # builds the folded regressor
    m32 = model.astype("float32")
    assert m32._folded is model._folded and m32._order is model._order
    assert m32._plans(1).points.pM.dtype == np.float32
    from closecap.body.model import _FLOAT64_TABLES, BodyModel

    assert all(
        isinstance(getattr(BodyModel, n), functools.cached_property) for n in _FLOAT64_TABLES
    )
