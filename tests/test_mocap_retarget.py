"""Retargeting: joint FK/Jacobian, IK solvers, correspondence, cache (private stand-in model)."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from closecap.mocap.clip import MocapClip
from closecap.mocap.ik import solve_ik_batch, solve_ik_scipy
from closecap.mocap.kinematics import joints_forward, rig_from_model
from closecap.mocap.retarget import (
    load_motion,
    mocap_targets,
    resolve_correspondence,
    retarget,
)

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "mocap"

NAMES = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
)
PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
)
# x = the person's left, -y = forward (the person faces -y), z = up (metres)
_LEFT = {
    "hip": (0.08, 0, 0.86),
    "knee": (0.09, 0.0, 0.48),
    "ankle": (0.09, 0.02, 0.08),
    "foot": (0.10, -0.11, 0.02),
    "collar": (0.07, 0, 1.38),
    "shoulder": (0.18, 0, 1.38),
    "elbow": (0.44, 0, 1.38),
    "wrist": (0.69, 0, 1.38),
    "hand": (0.77, 0, 1.38),
}
_MID = {
    "pelvis": (0, 0, 0.93),
    "spine1": (0, 0, 1.03),
    "spine2": (0, 0, 1.15),
    "spine3": (0, 0, 1.22),
    "neck": (0, 0, 1.45),
    "head": (0, -0.02, 1.55),
}


def _rest():
    J = np.zeros((24, 3))
    for j, n in enumerate(NAMES):
        if n in _MID:
            J[j] = _MID[n]
        else:
            side, part = n.split("_")
            x, y, z = _LEFT[part]
            J[j] = (x if side == "left" else -x, y, z)
    return J


class StandInModel:
    """forward(poses, betas, Rh, Th) -> joints by FK; Rh turns about the origin (EasyMocap)."""

    num_joints = 24
    num_betas = 4
    joint_names = NAMES
    parents = PARENTS

    def __init__(self):
        J0 = _rest()
        dirs = np.zeros((24, 3, 4))
        dirs[:, 2, 0] = 0.05 * J0[:, 2]  # overall height
        legs = np.isin(np.arange(24), [1, 2, 4, 5, 7, 8, 10, 11])
        dirs[legs, 2, 1] = 0.04 * (J0[legs, 2] - 0.86)  # leg length
        dirs[:, 2, 1] += np.where(legs, 0, 0.0)
        arms = np.isin(np.arange(24), [16, 17, 18, 19, 20, 21, 22, 23])
        dirs[arms, 0, 2] = 0.04 * J0[arms, 0]  # arm span
        dirs[:, 0, 3] = 0.03 * J0[:, 0]  # width
        self.J0, self.dirs = J0, dirs

    def forward(self, poses, betas, Rh, Th):
        poses, betas = np.atleast_2d(poses), np.atleast_2d(betas)
        B = poses.shape[0]
        rest = self.J0[None] + np.einsum("jcn,bn->bjc", self.dirs, betas)
        R = Rotation.from_rotvec(poses.reshape(-1, 3)).as_matrix().reshape(B, 24, 3, 3)
        A = np.zeros((B, 24, 3, 3))
        q = np.zeros((B, 24, 3))
        for j in range(24):
            p = PARENTS[j]
            if p < 0:
                A[:, j], q[:, j] = R[:, j], rest[:, j]
            else:
                A[:, j] = A[:, p] @ R[:, j]
                q[:, j] = q[:, p] + np.einsum("bcd,bd->bc", A[:, p], rest[:, j] - rest[:, p])
        G = Rotation.from_rotvec(np.atleast_2d(Rh)).as_matrix()
        joints = np.einsum("bcd,bjd->bjc", G, q) + np.atleast_2d(Th)[:, None]
        return SimpleNamespace(joints=joints, vertices=joints, keypoints=None)


class AboutRootModel(StandInModel):
    """Same tree, but Rh turns about the rest root joint."""

    def forward(self, poses, betas, Rh, Th):
        out = super().forward(poses, betas, np.zeros_like(np.atleast_2d(Rh)), np.zeros((1, 3)))
        rest = self.J0[None] + np.einsum("jcn,bn->bjc", self.dirs, np.atleast_2d(betas))
        c = rest[:, :1]
        G = Rotation.from_rotvec(np.atleast_2d(Rh)).as_matrix()
        j = np.einsum("bcd,bjd->bjc", G, out.joints - c) + c + np.atleast_2d(Th)[:, None]
        return SimpleNamespace(joints=j, vertices=j, keypoints=None)


# CMU ASF joint names placed at the stand-in's joints (so the fit can be exact).
_AS_CMU = {
    "root": "pelvis",
    "lfemur": "left_hip",
    "rfemur": "right_hip",
    "ltibia": "left_knee",
    "rtibia": "right_knee",
    "lfoot": "left_ankle",
    "rfoot": "right_ankle",
    "ltoes": "left_foot",
    "rtoes": "right_foot",
    "lowerneck": "neck",
    "head": "head",
    "lhumerus": "left_shoulder",
    "rhumerus": "right_shoulder",
    "lradius": "left_elbow",
    "rradius": "right_elbow",
    "lwrist": "left_wrist",
    "rwrist": "right_wrist",
    "lfingers": "left_hand",
    "rfingers": "right_hand",
}


def synthetic_clip(model, frames=24, seed=0, betas=None):
    """A smooth random motion of the model, as a 'CMU' clip; returns (clip, poses, betas)."""
    rng = np.random.default_rng(seed)
    betas = rng.normal(size=model.num_betas) if betas is None else betas
    t = np.linspace(0, 1, frames)[:, None]
    a, b = rng.normal(size=(2, 72)) * 0.25
    poses = a + np.sin(2 * np.pi * t) * b
    poses[:, :3] = 0
    Rh = np.c_[0.1 * t, 0.2 * t, 1.5 + t]
    Th = np.c_[t, 0.5 * t, 0 * t]
    joints = model.forward(poses, np.tile(betas, (frames, 1)), Rh, Th).joints
    names = tuple(_AS_CMU)
    pos = joints[:, [NAMES.index(_AS_CMU[n]) for n in names]]
    # the table's hand row is a direction from the wrist to "lfingers": keep it on the bone
    clip = MocapClip("synthetic", names, np.full(len(names), -1), pos, 30.0)
    return clip, poses, betas


def test_rig_reads_tree_shape_and_rotation_centre():
    for cls, about_root in ((StandInModel, False), (AboutRootModel, True)):
        m = cls()
        rig = rig_from_model(m)
        assert rig.rotate_about_root is about_root
        b = np.array([0.5, -1.0, 0.3, 2.0])
        assert np.allclose(rig.rest_joints(b), m.J0 + m.dirs @ b)


@pytest.mark.parametrize("cls", [StandInModel, AboutRootModel])
def test_joints_forward_matches_model_and_finite_differences(cls):
    m = cls()
    rig = rig_from_model(m)
    rng = np.random.default_rng(3)
    B = 2
    pose = rng.normal(size=(B, 24, 3)) * 0.5
    pose[:, 0] = 0
    Rh, Th, b = rng.normal(size=(B, 3)), rng.normal(size=(B, 3)), rng.normal(size=4)
    rest = rig.rest_joints(b)
    rows = np.array([0, 4, 7, 15, 20, 23])
    p, jac = joints_forward(rig, rest, pose, Rh, Th, rows=rows)
    ref = m.forward(pose.reshape(B, -1), np.tile(b, (B, 1)), Rh, Th).joints
    assert np.allclose(p, ref, atol=1e-12)
    x = np.concatenate([pose[:, 1:].reshape(B, -1), Rh, Th], 1)

    def f(x):
        pz = np.concatenate([np.zeros((B, 1, 3)), x[:, :69].reshape(B, -1, 3)], 1)
        return joints_forward(rig, rest, pz, x[:, 69:72], x[:, 72:], with_jacobian=False)[0]

    num = np.zeros_like(jac)
    for i in range(x.shape[1]):
        d = np.zeros_like(x)
        d[:, i] = 1e-6
        num[..., i] = (f(x + d) - f(x - d))[:, rows] / 2e-6
    assert np.abs(num - jac).max() < 1e-7


def test_batch_and_scipy_ik_agree_and_recover_the_pose():
    m = StandInModel()
    rig = rig_from_model(m)
    clip, poses, betas = synthetic_clip(m, frames=3, seed=5)
    corr = resolve_correspondence(clip, rig)
    rest = rig.rest_joints(betas)
    tg = mocap_targets(clip, corr, rig, rest)
    x_true = np.c_[poses[:, 3:], np.zeros((3, 6))]
    x_true[:, -6:-3] = [[0, 0, 1.5], [0.05, 0.1, 2.0], [0.1, 0.2, 2.5]]
    x_true[:, -3:] = [[0, 0, 0], [0.5, 0.25, 0], [1, 0.5, 0]]
    # start near the truth (IK from joint positions is exact up to unseen rotations)
    x0 = x_true + np.random.default_rng(0).normal(size=x_true.shape) * 0.05
    xb, cb = solve_ik_batch(
        rig, rest, x0, corr.model_index, corr.weight, tg, pose_reg=1e-4, max_iter=100
    )
    for f in range(3):
        xs, cs = solve_ik_scipy(
            rig, rest, x0[f], corr.model_index, corr.weight, tg[f], pose_reg=1e-4
        )
        assert abs(cs - cb[f]) < 1e-7  # both near zero (flat directions converge slowly)
        assert np.abs(xs[-6:] - xb[f, -6:]).max() < 1e-3
    n = 69
    pose = np.concatenate([np.zeros((3, 1, 3)), xb[:, :n].reshape(3, -1, 3)], 1)
    p, _ = joints_forward(rig, rest, pose, xb[:, n : n + 3], xb[:, n + 3 :], with_jacobian=False)
    assert np.abs(p[:, corr.model_index] - tg).max() < 2e-3  # metres


def test_retarget_synthetic_clip_and_cache(tmp_path):
    m = StandInModel()
    clip, poses, betas = synthetic_clip(m, frames=20, seed=2)
    motion = retarget(clip, m, cache_dir=tmp_path, shape_reg=1e-4, spine_reg=None)
    assert motion.poses.shape == (20, 72) and motion.betas.shape == (4,)
    assert np.all(motion.poses[:, :3] == 0)
    # bone lengths are matched by the betas fit, joints by the per-frame fit
    rest_fit, rest_true = m.J0 + m.dirs @ motion.betas, m.J0 + m.dirs @ betas
    bone = lambda r: np.linalg.norm(r[1:] - r[PARENTS[1:]], axis=1)  # noqa: E731
    assert np.abs(bone(rest_fit) - bone(rest_true)).max() < 5e-3
    assert motion.residual_mm.max() < 5.0
    j = m.forward(motion.poses, np.tile(motion.betas, (20, 1)), motion.Rh, motion.Th).joints
    true = m.forward(poses, np.tile(betas, (20, 1)), *_global(20)).joints
    assert np.linalg.norm(j - true, axis=-1)[:, :22].mean() < 0.01
    files = list(tmp_path.glob("synthetic-*.npz"))
    assert len(files) == 1
    again = retarget(clip, m, cache_dir=tmp_path, shape_reg=1e-4, spine_reg=None)
    assert np.array_equal(again.poses, motion.poses)
    assert np.array_equal(load_motion(files[0]).Th, motion.Th)
    # different options -> different cache entry
    retarget(clip.frames(0, 5), m, cache_dir=tmp_path, pose_reg=0.05, spine_reg=None)
    assert len(list(tmp_path.glob("synthetic-*.npz"))) == 2


def _global(frames):
    t = np.linspace(0, 1, frames)[:, None]
    return np.c_[0.1 * t, 0.2 * t, 1.5 + t], np.c_[t, 0.5 * t, 0 * t]


def test_scipy_method_matches_batch_on_joints():
    m = StandInModel()
    clip, _, betas = synthetic_clip(m, frames=6, seed=4)
    a = retarget(clip, m, betas=betas, spine_reg=None)
    b = retarget(clip, m, betas=betas, method="scipy", spine_reg=None)
    # the ridge and warm-start ties shrink the fit a little (millimetres), the same in both
    assert a.residual_mm.max() < 5 and np.abs(a.residual_mm - b.residual_mm).max() < 1.5
    ja = m.forward(a.poses, np.tile(betas, (6, 1)), a.Rh, a.Th).joints
    jb = m.forward(b.poses, np.tile(betas, (6, 1)), b.Rh, b.Th).joints
    matched = resolve_correspondence(clip, rig_from_model(m)).model_index
    assert np.abs(ja - jb)[:, matched].max() < 8e-3
    # unmatched joints (spine2/3, collars) are placed by the ties: centimetres apart
    assert np.abs(ja - jb).max() < 3e-2


@pytest.mark.needs_data
def test_retarget_real_asf_clip_residual():
    from closecap.mocap import load_asf_amc

    d = DATA / "cmu_asfamc_usc_csci520_samples"
    if not d.exists():
        pytest.skip("mocap data not available")
    clip = load_asf_amc(d / "07-walk.asf", d / "07_05-walk.amc").subsample(8)
    model = StandInModel()
    motion = retarget(clip, model)
    # the stand-in's proportions differ from the subject's: centimetres, not more
    assert motion.residual_mm.mean() < 45
    assert np.all(np.isfinite(motion.poses))
    # anatomy survives the retargeting: knees bend forwards (flexion > 0 about the
    # joint-limit prior's axis), by 20-60 degrees at their most in a walk
    from closecap.body.prior import JointLimitPrior

    limits = JointLimitPrior.from_model(model)
    flex = limits.flexion(motion.poses)
    knees = [i for i, n in enumerate(limits.names) if "knee" in n]
    assert np.percentile(flex[:, knees], 5) > -0.1
    assert 0.3 < np.percentile(flex[:, knees], 95) < 1.3


@pytest.mark.slow
@pytest.mark.needs_data
def test_load_salsa_pair_keeps_one_world(tmp_path):
    from closecap.mocap import load_salsa_pair, salsa_clips

    if not (DATA / "cmu_salsa_60_61").exists():
        pytest.skip("mocap data not available")
    model = StandInModel()
    lead, follow = load_salsa_pair(1, DATA.parent, model, cache_dir=tmp_path, step=40)
    assert lead.num_frames == follow.num_frames == 57 and lead.fps == follow.fps == 3.0
    assert not np.allclose(lead.betas, follow.betas)  # two subjects, two shapes
    jl = model.forward(lead.poses, np.tile(lead.betas, (57, 1)), lead.Rh, lead.Th).joints
    jf = model.forward(follow.poses, np.tile(follow.betas, (57, 1)), follow.Rh, follow.Th).joints
    cl, cf = (c.subsample(40) for c in salsa_clips(1, DATA))
    # the partners' relative placement survives: hip-centre distance as in the mocap
    hips = [NAMES.index("left_hip"), NAMES.index("right_hip")]
    mh = [cl.index("lThigh"), cl.index("rThigh")]
    d_model = np.linalg.norm(jl[:, hips].mean(1) - jf[:, hips].mean(1), axis=1)
    d_mocap = np.linalg.norm(cl.positions[:, mh].mean(1) - cf.positions[:, mh].mean(1), axis=1)
    assert np.abs(d_model - d_mocap).max() < 0.06
    assert len(list(tmp_path.glob("*.npz"))) == 2


def test_unknown_skeleton_is_a_user_error():
    from closecap.errors import InputError

    clip = MocapClip("odd", ("a", "b"), np.array([-1, 0]), np.zeros((2, 2, 3)), 30.0)
    with pytest.raises(InputError, match="unknown mocap skeleton"):
        retarget(clip, StandInModel())


def test_key_frames_are_unwrapped_before_interpolation():
    from closecap.mocap.retarget import _unwrap_rotvecs
    from closecap.mocap.so3 import rotvec_to_rotmat

    n = 3
    a = np.array([0, 0, 3.0])  # 3 rad about z ...
    b = a * (1 - 2 * np.pi / 3.0)  # ... the same rotation written the other way round
    x = np.zeros((2, n + 6))
    x[0, n : n + 3], x[1, n : n + 3] = a, b
    u = _unwrap_rotvecs(x, n)
    assert np.allclose(u[1, n : n + 3], a)
    assert np.allclose(rotvec_to_rotmat(u[1, n : n + 3]), rotvec_to_rotmat(b))


def test_works_with_closecap_body_models():
    """The stand-in's arrays as a real closecap BodyModel (vertices = joints)."""
    from closecap.body import build_model

    s = StandInModel()
    kt = np.zeros((2, 24), np.uint32)
    kt[0] = np.where(PARENTS < 0, 4294967295, PARENTS)
    kt[1] = np.arange(24)
    data = dict(
        v_template=s.J0,
        shapedirs=s.dirs,
        J_regressor=np.eye(24),
        weights=np.eye(24),
        kintree_table=kt,
        f=np.array([[0, 1, 2]]),
        joint_names=np.array(NAMES),
        keypoint_regressor=np.eye(24)[:23],
    )
    model = build_model(data)
    rig = rig_from_model(model)
    assert rig.rotate_about_root is False  # EasyMocap: Rh turns about the model origin
    clip, _, _ = synthetic_clip(s, frames=8, seed=7)
    motion = retarget(clip, model, spine_reg=None)  # random spines: no stiff-spine ridge
    assert motion.residual_mm.max() < 5
    j = model.forward(motion.poses, np.tile(motion.betas, (8, 1)), motion.Rh, motion.Th).joints
    ref = s.forward(motion.poses, np.tile(motion.betas, (8, 1)), motion.Rh, motion.Th).joints
    assert np.abs(j - ref).max() < 1e-9


@pytest.mark.needs_data
def test_default_model_retarget_real_walk():
    """The shipped body model on a real CMU walk: centimetre residuals, feet on the floor."""
    from closecap.body.model import DEFAULT_MODEL

    clip_path = (
        DATA / "cmu_expmap_li2018_chaneyddtt" / "cmu_mocap" / "test" / "walking" / "walking_1.txt"
    )
    if not (DEFAULT_MODEL.exists() and clip_path.exists()):
        pytest.skip("default model or mocap data not available")
    from closecap.body import load_body_model
    from closecap.mocap import load_clip_motion

    model = load_body_model("default")
    motion = load_clip_motion(clip_path, model, step=8)
    assert motion.residual_mm.mean() < 35
    assert np.abs(motion.betas).max() < 3.0  # a plausible adult, not an extreme shape
    # an upright walker: no zig-zag spine making up for the skeletons' torso lengths
    spine = motion.poses.reshape(motion.num_frames, -1, 3)[:, [3, 6, 9, 12]]
    assert np.abs(spine.mean(0)).max() < 0.15
    out = model.forward(
        motion.poses, np.tile(motion.betas, (motion.num_frames, 1)), motion.Rh, motion.Th
    )
    lowest = out.vertices[..., 2].min(1)
    assert -0.03 < np.median(lowest) < 0.06
