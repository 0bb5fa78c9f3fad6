"""BVH export read back by the project's own BVH reader equals the body model's joints."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from closecap.eval.toybody import toy_body_model
from closecap.export import write_bvh
from closecap.export.rotations import rotation_between
from closecap.mocap.bvh import bvh_forward, parse_bvh


def _write(tmp_path, model, poses, betas, Rh, Th, W, fps=30.0, names=None):
    J = model.num_joints
    rest = model.forward(
        np.zeros((1, J * 3)), betas[None], np.zeros((1, 3)), np.zeros((1, 3)), vertices=False
    )
    path = tmp_path / "p.bvh"
    write_bvh(
        path,
        rest.joints[0],
        np.asarray(model.parents),
        poses.reshape(len(poses), J, 3),
        Rh,
        Th,
        fps,
        names if names is not None else tuple(model.joint_names),
        world_to_bvh=W,
    )
    return path


@pytest.mark.parametrize("up", ["z", "y", "tilted"])
def test_bvh_round_trip_equals_model_joints(tmp_path, up):
    model = toy_body_model()
    J, T = model.num_joints, 12
    rng = np.random.default_rng(3)
    poses = rng.normal(scale=0.7, size=(T, J * 3))
    # gimbal lock of the Z X Y order: the middle (X) angle at +-90 degrees
    poses[0, 3 * 5 : 3 * 5 + 3] = [np.pi / 2, 0, 0]
    poses[1, 3 * 8 : 3 * 8 + 3] = [-np.pi / 2, 0, 0]
    Rh = rng.normal(scale=1.0, size=(T, 3))
    Rh[2] = [np.pi / 2, 0, 0]
    Th = rng.normal(scale=2.0, size=(T, 3))
    betas = np.array([0.4, -0.3])
    W = {
        "z": rotation_between(np.array([0.0, 0, 1]), np.array([0.0, 1, 0])),
        "y": np.eye(3),
        "tilted": Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix(),
    }[up]
    path = _write(tmp_path, model, poses, betas, Rh, Th, W, fps=25.0)

    skel, motion, frame_time = parse_bvh(path)
    assert frame_time == pytest.approx(1 / 25.0)
    assert motion.shape[0] == T
    pos, _ = bvh_forward(skel, motion)  # (T, J', 3) file units = metres, BVH frame
    ref = model.forward(poses, np.repeat(betas[None], T, 0), Rh, Th, vertices=False).joints
    ref = ref @ W.T
    idx = [skel.names.index(n) for n in model.joint_names]
    err = np.linalg.norm(pos[:, idx] - ref, axis=-1)
    assert err.max() < 1e-4  # 0.1 mm (5 decimals in the file); the brief asks < 1 mm
    # the comparison is not vacuous: the bodies move and turn between frames
    assert np.linalg.norm(ref[1:] - ref[:-1], axis=-1).max() > 0.5


def test_bvh_header_layout(tmp_path):
    model = toy_body_model()
    J = model.num_joints
    T = 3
    z = np.zeros((T, 3))
    path = _write(tmp_path, model, np.zeros((T, J * 3)), np.zeros(2), z, z, np.eye(3), 50.0)
    text = path.read_text()
    skel, motion, frame_time = parse_bvh(path)
    assert text.startswith("HIERARCHY\nROOT pelvis")
    assert skel.channels[0] == (
        "Xposition",
        "Yposition",
        "Zposition",
        "Zrotation",
        "Xrotation",
        "Yrotation",
    )
    assert all(
        c == ("Zrotation", "Xrotation", "Yrotation")
        for n, c in zip(skel.names, skel.channels, strict=True)
        if n != "pelvis" and not n.endswith("_end")
    )
    assert motion.shape == (T, 6 + 3 * (J - 1))
    # zero pose: the rest skeleton, root placed at its rest joint
    pos, _ = bvh_forward(skel, motion)
    rest = model.forward(
        np.zeros((1, J * 3)), np.zeros((1, 2)), np.zeros((1, 3)), np.zeros((1, 3)), vertices=False
    ).joints[0]
    idx = [skel.names.index(n) for n in model.joint_names]
    np.testing.assert_allclose(pos[0, idx], rest, atol=1e-6)
    # end sites continue their bone (the head's points up, the wrist's outwards)
    for leaf, parent in (("head", "neck"), ("left_wrist", "left_elbow")):
        off = skel.offsets[skel.names.index(f"{leaf}_end")]
        bone = rest[model.joint_names.index(leaf)] - rest[model.joint_names.index(parent)]
        assert off @ bone / (np.linalg.norm(off) * np.linalg.norm(bone)) > 0.999
        assert 0.02 <= np.linalg.norm(off) <= 0.1


def test_bvh_names_are_single_tokens_and_unique(tmp_path):
    model = toy_body_model()
    J = model.num_joints
    names = ["left arm"] * J  # spaces and duplicates would break every BVH parser
    z = np.zeros((2, 3))
    path = _write(tmp_path, model, np.zeros((2, J * 3)), np.zeros(2), z, z, np.eye(3), names=names)
    skel, _, _ = parse_bvh(path)
    joints = [n for n in skel.names if not n.endswith("_end")]
    assert len(set(joints)) == J and all(" " not in n for n in joints)
