"""Mocap readers: hand-made files with known answers, and the real CMU files."""

from pathlib import Path

import numpy as np
import pytest

from closecap.errors import InputError
from closecap.mocap import load_asf_amc, load_bvh, load_expmap
from closecap.mocap.bvh import bvh_scale, parse_bvh
from closecap.mocap.so3 import (
    euler_to_rotmat,
    rotmat_to_rotvec,
    rotvec_to_rotmat,
    so3_left_jacobian,
    so3_right_jacobian,
)

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "mocap"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not available")
    return path


# ---------------------------------------------------------------- rotations


def test_rotvec_round_trip_and_jacobians():
    rng = np.random.default_rng(1)
    r = rng.normal(size=(50, 3)) * 1.3
    r[0] = 0.0
    r[1] = [1e-9, 0, 0]
    R = rotvec_to_rotmat(r)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(rotvec_to_rotmat(rotmat_to_rotvec(R)), R, atol=1e-12)
    d = rng.normal(size=3) * 1e-7
    for x in r[:5]:
        Rr = rotvec_to_rotmat(x) @ rotvec_to_rotmat(so3_right_jacobian(x) @ d)
        Rl = rotvec_to_rotmat(so3_left_jacobian(x) @ d) @ rotvec_to_rotmat(x)
        assert np.allclose(rotvec_to_rotmat(x + d), Rr, atol=1e-12)
        assert np.allclose(rotvec_to_rotmat(x + d), Rl, atol=1e-12)


def test_euler_order_is_intrinsic_product():
    a = np.array([0.3, -0.7, 1.1])
    Rz = rotvec_to_rotmat([0, 0, a[0]])
    Rx = rotvec_to_rotmat([a[1], 0, 0])
    Ry = rotvec_to_rotmat([0, a[2], 0])
    assert np.allclose(euler_to_rotmat(a, "ZXY"), Rz @ Rx @ Ry)


# ---------------------------------------------------------------- BVH, hand-made

BVH = """HIERARCHY
ROOT hip
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT thigh
  {
    OFFSET 10 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
0 100 0 0 0 0 0 0 0
5 100 0 90 0 0 0 90 0
"""


def test_bvh_hand_made_positions(tmp_path):
    p = tmp_path / "tiny.bvh"
    p.write_text(BVH)
    clip = load_bvh(p, unit_m=0.01)
    assert clip.joint_names == ("hip", "thigh", "thigh_end")
    assert list(clip.parents) == [-1, 0, 1]
    assert clip.fps == 25.0
    # Frame 0: file (x, y, z) -> world (x, -z, y), centimetres -> metres.
    assert np.allclose(clip.positions[0], [[0, 0, 1.0], [0.1, 0, 1.0], [0.1, 0, 0.6]])
    # Frame 1: root moved 5 cm in x and turned 90 deg about file Z (= world -Y);
    # the thigh turns a further 90 deg about X: the end site then points along file +Z.
    R1 = rotvec_to_rotmat([0, 0, np.pi / 2])
    thigh = np.array([5.0, 100, 0]) + R1 @ [10, 0, 0]
    end = thigh + R1 @ rotvec_to_rotmat([np.pi / 2, 0, 0]) @ [0, -40, 0]
    to_world = lambda v: np.array([v[0], -v[2], v[1]]) * 0.01  # noqa: E731
    assert np.allclose(clip.positions[1, 1], to_world(thigh))
    assert np.allclose(clip.positions[1, 2], to_world(end))
    assert np.allclose(clip.bone_lengths()[:, 2], 0.4)


def test_bvh_height_scaling_and_errors(tmp_path):
    p = tmp_path / "tiny.bvh"
    p.write_text(BVH)
    clip = load_bvh(p, height_m=1.2)
    assert np.isclose(clip.positions[0, :, 2].max() - clip.positions[0, :, 2].min(), 1.2)
    bad = tmp_path / "bad.bvh"
    bad.write_text(BVH.replace("Frames: 2", "Frames: 3"))
    with pytest.raises(InputError, match="bad.bvh"):
        load_bvh(bad, unit_m=0.01)
    with pytest.raises(InputError):
        load_bvh(tmp_path / "missing.bvh")


# ---------------------------------------------------------------- ASF/AMC, hand-made

ASF = """:version 1.10
:name tiny
:units
  mass 1.0
  length 0.45
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name femur
     direction 1 0 0
     length 9
     axis 0 0 90  XYZ
    dof rx
  end
:hierarchy
  begin
    root femur
  end
"""

AMC = """:FULLY-SPECIFIED
:DEGREES
1
root 0 18 0 0 0 0
femur 0
2
root 0 18 0 0 0 0
femur 90
"""


def test_asf_amc_hand_made(tmp_path):
    (tmp_path / "t.asf").write_text(ASF)
    (tmp_path / "t.amc").write_text(AMC)
    clip = load_asf_amc(tmp_path / "t.asf", tmp_path / "t.amc")
    unit = 0.0254 / 0.45
    assert clip.joint_names == ("root", "femur", "femur_end")
    assert np.allclose(clip.positions[0, 2], [9 * unit, 0, 18 * unit])  # Z up
    # rx = 90 deg acts in the bone's frame C (90 deg about Z: local x = file y), so
    # L = C Rx C^-1 turns the bone about file Y: (1, 0, 0) -> (0, 0, -1).
    C = rotvec_to_rotmat([0, 0, np.pi / 2])
    L = C @ rotvec_to_rotmat([np.pi / 2, 0, 0]) @ C.T
    assert np.allclose(L @ [1, 0, 0], [0, 0, -1])
    assert np.allclose(clip.positions[1, 2], [0, 9 * unit, 18 * unit])


# ---------------------------------------------------------------- real files


def _knee_and_elbow_flexion(clip, hip, rhip, knee, ankle, shoulder, elbow, wrist):
    """Signed flexion angles (deg) about the body's left axis: knees +, elbows -."""
    P, i = clip.positions, clip.index
    up = np.array([0.0, 0.0, 1.0])
    fwd = np.cross(P[:, i(hip)] - P[:, i(rhip)], up)
    left = np.cross(up, fwd)
    left /= np.linalg.norm(left, axis=1, keepdims=True)

    def angle(a, b, c):
        u, v = P[:, i(b)] - P[:, i(a)], P[:, i(c)] - P[:, i(b)]
        s = np.einsum("fi,fi->f", np.cross(u, v), left)
        return np.degrees(np.arcsin(s / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1)))

    return np.median(angle(hip, knee, ankle)), np.median(angle(shoulder, elbow, wrist))


def _common_checks(clip, frames, feet):
    assert clip.num_frames == frames
    bl = clip.bone_lengths()
    assert np.abs(bl - bl[0]).max() < 1e-9  # rigid bones
    z = clip.positions[..., 2]
    lowest = np.min(z[:, [clip.index(f) for f in feet]], axis=1)
    assert -0.08 < np.median(lowest) < 0.12  # a foot on the floor (z = 0)
    assert 1.3 < np.median(z.max(1)) < 2.0  # head well above


@pytest.mark.needs_data
def test_real_bvh_131():
    clip = load_bvh(need(DATA / "cmu_bvh_131_bvh11" / "131_01.bvh"))
    _common_checks(clip, 994, ["LeftToe", "RightToe", "LeftAnkle", "RightAnkle"])
    knee, elbow = _knee_and_elbow_flexion(
        clip,
        "LeftHip",
        "RightHip",
        "LeftKnee",
        "LeftAnkle",
        "LeftShoulder",
        "LeftElbow",
        "LeftWrist",
    )
    assert knee > 10 and elbow < -10


@pytest.mark.needs_data
def test_real_asf_amc_walk():
    d = need(DATA / "cmu_asfamc_usc_csci520_samples")
    clip = load_asf_amc(d / "07-walk.asf", d / "07_05-walk.amc")
    _common_checks(clip, 517, ["ltoes", "rtoes", "lfoot", "rfoot"])
    knee, elbow = _knee_and_elbow_flexion(
        clip, "lfemur", "rfemur", "ltibia", "lfoot", "lhumerus", "lradius", "lwrist"
    )
    assert knee > 10 and elbow < -10
    speed = np.linalg.norm(np.diff(clip.positions[:, 0, :2], axis=0), axis=1).mean() * clip.fps
    assert 0.7 < speed < 1.8  # walking pace, m/s


@pytest.mark.needs_data
def test_real_expmap_walk():
    clip = load_expmap(
        need(
            DATA
            / "cmu_expmap_li2018_chaneyddtt"
            / "cmu_mocap"
            / "test"
            / "walking"
            / "walking_1.txt"
        )
    )
    _common_checks(clip, 359, ["ltoes", "rtoes", "lfoot", "rfoot"])
    knee, elbow = _knee_and_elbow_flexion(
        clip, "lfemur", "rfemur", "ltibia", "lfoot", "lhumerus", "lradius", "lwrist"
    )
    assert knee > 10 and elbow < -10


@pytest.mark.needs_data
def test_real_salsa_pair_one_world():
    d = need(DATA / "cmu_salsa_60_61")
    lead = load_bvh(d / "60" / "60_01_scaled.bvh", height_m=1.65)
    scale = bvh_scale(parse_bvh(d / "60" / "60_01_scaled.bvh")[0], None, 1.65)
    follow = load_bvh(d / "61" / "61_01_scaled.bvh", unit_m=scale)
    assert lead.num_frames == follow.num_frames == 2242
    hands = [lead.index("lHand"), lead.index("rHand")]
    dist = np.linalg.norm(
        lead.positions[:, hands, None] - follow.positions[:, None, hands], axis=-1
    ).min(axis=(1, 2))
    assert dist.min() < 0.15  # real contact: hands within a few centimetres
    _common_checks(lead, 2242, ["lFoot", "rFoot", "lFoot_end", "rFoot_end"])


def test_load_clip_dispatch(tmp_path):
    from closecap.mocap import load_clip

    (tmp_path / "tiny.bvh").write_text(BVH)
    assert load_clip(tmp_path / "tiny.bvh", unit_m=0.01).num_frames == 2
    (tmp_path / "7-walk.asf").write_text(ASF)
    (tmp_path / "7_01.amc").write_text(AMC)
    assert load_clip(tmp_path / "7_01.amc").joint_names[1] == "femur"  # finds 7-walk.asf
    with pytest.raises(InputError, match="unknown mocap format"):
        load_clip(tmp_path / "x.fbx")
    (tmp_path / "lone_01.amc").write_text(AMC)
    with pytest.raises(InputError, match="no ASF"):
        load_clip(tmp_path / "lone_01.amc")


@pytest.mark.needs_data
def test_expmap_thorax_restored():
    from closecap.mocap.expmap import load_expmap_skeleton, restore_thorax

    sk = load_expmap_skeleton(
        need(DATA / "cmu_expmap_li2018_chaneyddtt" / "skeleton_38_inferred.json")
    )
    fixed = restore_thorax(sk)
    ln, th = sk.names.index("lowerneck"), sk.names.index("thorax")
    assert np.all(sk.offsets[ln] == 0) and np.allclose(fixed.offsets[ln], sk.offsets[th])
    # root -> lowerneck now 3 bones of ~2 units, like the ASF files (5.9-6.6 units)
    rest = np.zeros((len(sk.names), 3))
    for j, p in enumerate(fixed.parents):
        rest[j] = fixed.offsets[j] + (rest[p] if p >= 0 else 0)
    assert 5.5 < np.linalg.norm(rest[ln] - rest[0]) < 6.7
    assert restore_thorax(fixed) is fixed  # idempotent
