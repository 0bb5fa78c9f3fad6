"""Rotation vectors <-> matrices and their derivatives, against scipy and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from closecap.body.rotation import (
    rotmat_and_left_jacobian_cf,
    rotmat_to_rotvec,
    rotvec_to_rotmat,
    rotvec_to_rotmat_and_left_jacobian,
    rotvec_to_rotmat_jacobian,
    skew,
    so3_left_jacobian,
)

SCALES = [0.0, 1e-9, 1e-4, 0.0999, 0.1001, 0.5, 2.0, np.pi - 1e-6]


def _vectors(scale, n=40, seed=0):
    rng = np.random.default_rng(seed)
    r = rng.normal(size=(n, 3))
    return r / np.linalg.norm(r, axis=1, keepdims=True) * scale * rng.uniform(0.5, 1, (n, 1))


@pytest.mark.parametrize("scale", SCALES)
def test_rotmat_matches_scipy_and_round_trips(scale):
    r = _vectors(scale)
    rot = rotvec_to_rotmat(r)
    np.testing.assert_allclose(rot, Rotation.from_rotvec(r).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(rotmat_to_rotvec(rot), r, atol=1e-9 if scale > 3 else 1e-13)
    rot2, jl = rotvec_to_rotmat_and_left_jacobian(r)
    np.testing.assert_allclose(rot2, rot, atol=1e-15)
    np.testing.assert_allclose(jl, so3_left_jacobian(r), atol=1e-13)
    # the components-first kernel (large batches): (3, N, B) in, (3, 3, N, B) out
    rot3, jl3 = rotmat_and_left_jacobian_cf(r.reshape(4, 10, 3).transpose(2, 0, 1))
    np.testing.assert_allclose(rot3.transpose(2, 3, 0, 1).reshape(-1, 3, 3), rot, atol=1e-15)
    np.testing.assert_allclose(jl3.transpose(2, 3, 0, 1).reshape(-1, 3, 3), jl, atol=1e-15)


@pytest.mark.parametrize("scale", SCALES)
def test_derivative_matches_finite_differences(scale):
    r = _vectors(scale, n=10, seed=1)
    rot, d = rotvec_to_rotmat_jacobian(r)
    np.testing.assert_allclose(rot, rotvec_to_rotmat(r), atol=1e-15)
    h = 1e-6
    fd = np.stack(
        [(rotvec_to_rotmat(r + h * e) - rotvec_to_rotmat(r - h * e)) / (2 * h) for e in np.eye(3)],
        axis=-1,
    )
    np.testing.assert_allclose(d, fd, atol=1e-9)


@pytest.mark.parametrize("scale", SCALES)
def test_left_jacobian_is_the_world_angular_velocity(scale):
    """dR/dr_a R^T = [Jl e_a]x."""
    r = _vectors(scale, n=10, seed=2)
    rot, d = rotvec_to_rotmat_jacobian(r)
    w = np.einsum("nija,nkj->naik", d, rot)
    np.testing.assert_allclose(w, skew(np.swapaxes(so3_left_jacobian(r), 1, 2)), atol=1e-13)


def test_shapes_and_dtypes():
    r = np.zeros((2, 5, 3), dtype=np.float32)
    assert rotvec_to_rotmat(r).shape == (2, 5, 3, 3)
    assert rotvec_to_rotmat_jacobian(r)[1].shape == (2, 5, 3, 3, 3)
    assert rotmat_to_rotvec(np.broadcast_to(np.eye(3), (4, 3, 3))).shape == (4, 3)
    np.testing.assert_allclose(
        skew([1.0, 2.0, 3.0]) @ [4.0, 5.0, 6.0], np.cross([1, 2, 3], [4, 5, 6])
    )


def test_half_turns_recover_the_axis():
    axes = np.eye(3) * np.pi
    out = rotmat_to_rotvec(rotvec_to_rotmat(axes))
    np.testing.assert_allclose(np.abs(out), np.abs(axes), atol=1e-12)
