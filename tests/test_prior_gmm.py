"""Pose and joint-limit priors: exact values, residual forms, Jacobians, files, evidence."""

import pickle
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from closecap.body.prior import (
    DEFAULT_POSE_PRIOR,
    GMMPosePrior,
    JointLimitPrior,
)
from closecap.errors import InputError

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "mocap"


def random_gmm(K=3, D=6, seed=0):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(K, D, D)) * 0.3
    cov = A @ np.swapaxes(A, 1, 2) + 0.05 * np.eye(D)
    w = rng.uniform(0.2, 1.0, K)
    return GMMPosePrior.from_covariances(w, rng.normal(size=(K, D)) * 0.5, cov), cov


def test_energy_is_exact_mixture_nll():
    prior, cov = random_gmm()
    x = np.random.default_rng(1).normal(size=(7, 6))
    ref = np.log(
        sum(
            w * multivariate_normal(m, c).pdf(x)
            for w, m, c in zip(prior.weights, prior.means, cov, strict=True)
        )
    )
    assert np.allclose(prior.log_likelihood(x), ref, atol=1e-10)
    assert np.allclose(prior.energy(x), -ref, atol=1e-10)


def test_max_mixture_residual_matches_best_component_nll():
    prior, cov = random_gmm()
    x = np.random.default_rng(2).normal(size=(20, 6))
    r, J = prior.residuals_and_jacobian(x)
    assert r.shape == (20, 7) and J.shape == (20, 7, 6)
    per_comp = np.stack(
        [
            -np.log(w) - multivariate_normal(m, c).logpdf(x)
            for w, m, c in zip(prior.weights, prior.means, cov, strict=True)
        ],
        1,
    )
    best = per_comp.min(1)
    const = best - 0.5 * (r**2).sum(1)
    assert np.allclose(const, const[0], atol=1e-9)  # one global constant
    assert np.allclose(prior.max_mixture_energy(x), best, atol=1e-9)
    assert np.all(prior.best_component(x) == per_comp.argmin(1))
    assert np.all(r[:, -1] >= 0)


def test_max_mixture_jacobian_finite_differences():
    prior, _ = random_gmm(seed=3)
    x = np.random.default_rng(4).normal(size=(5, 6))
    _, J = prior.residuals_and_jacobian(x)
    k = prior.best_component(x)
    for i in range(6):
        d = np.zeros(6)
        d[i] = 1e-6
        rp, _ = prior.residuals_and_jacobian(x + d)
        rm, _ = prior.residuals_and_jacobian(x - d)
        same = (prior.best_component(x + d) == k) & (prior.best_component(x - d) == k)
        num = (rp - rm) / 2e-6
        assert np.allclose(num[same], J[same, :, i], atol=1e-6)


def test_npz_round_trip_and_smplify_pickle(tmp_path):
    prior, cov = random_gmm(K=8, D=69, seed=5)
    p = tmp_path / "prior.npz"
    GMMPosePrior(prior.weights, prior.means, prior.precisions_cholesky, {"a": 1}).save(p)
    back = GMMPosePrior.load(p)
    assert back.meta == {"a": 1} and back.num_components == 8 and back.dim == 69
    x = np.random.default_rng(6).normal(size=(4, 69)) * 0.3
    assert np.allclose(back.energy(x), prior.energy(x))
    # SMPLify's gmm_08.pkl layout: means (8, 69), covars (8, 69, 69), weights (8,)
    pkl = tmp_path / "gmm_08.pkl"
    with open(pkl, "wb") as fh:
        pickle.dump(
            {"means": prior.means, "covars": cov, "weights": prior.weights * 3}, fh, protocol=2
        )
    smplify = GMMPosePrior.load(pkl)
    assert np.allclose(smplify.energy(x), prior.energy(x), atol=1e-8)
    smplify.check_model(24)  # SMPL: 24 joints -> 69-D
    with pytest.raises(InputError, match="joints"):
        smplify.check_model(20)
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"not a pickle")
    with pytest.raises(InputError, match="bad.pkl"):
        GMMPosePrior.load(bad)
    with pytest.raises(InputError):
        GMMPosePrior.load(tmp_path / "missing.npz")
    with pytest.raises(ValueError):
        prior.energy(np.zeros((2, 5)))


SMPL_NAMES = (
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


def smpl_like_rest():
    """SMPL's own frame: Y up, the person faces +Z, their left is +X; T-pose."""
    J = np.zeros((24, 3))
    side = {
        "hip": (0.09, -0.1, 0),
        "knee": (0.09, -0.5, 0),
        "ankle": (0.09, -0.9, 0),
        "foot": (0.12, -0.95, 0.1),
        "collar": (0.07, 0.3, 0),
        "shoulder": (0.17, 0.33, 0),
        "elbow": (0.42, 0.33, 0),
        "wrist": (0.68, 0.33, 0),
        "hand": (0.76, 0.33, 0),
    }
    mid = {
        "pelvis": (0, 0, 0),
        "spine1": (0, 0.1, 0),
        "spine2": (0, 0.2, 0),
        "spine3": (0, 0.25, 0),
        "neck": (0, 0.45, 0),
        "head": (0, 0.55, 0.02),
    }
    for j, n in enumerate(SMPL_NAMES):
        if n in mid:
            J[j] = mid[n]
        else:
            s, part = n.split("_")
            x, y, z = side[part]
            J[j] = (x if s == "left" else -x, y, z)
    return J


def test_joint_limit_axes_match_smpl_convention_and_residuals():
    lim = JointLimitPrior.from_rest_joints(smpl_like_rest(), SMPL_NAMES, weight=2.0, margin=0)
    ax = dict(zip(lim.names, lim.axes, strict=True))
    # SMPL: knees flex about +X; the left elbow about -Y, the right about +Y (SMPLify's
    # angle prior penalises the same signs)
    assert np.allclose(ax["left_knee"], [1, 0, 0], atol=0.05)
    assert np.allclose(ax["right_knee"], [1, 0, 0], atol=0.05)
    assert np.allclose(ax["left_elbow"], [0, -1, 0], atol=0.05)
    assert np.allclose(ax["right_elbow"], [0, 1, 0], atol=0.05)
    poses = np.zeros((3, 72))
    poses[0, 3 * 4] = 1.0  # left knee bent forwards: fine
    poses[1, 3 * 4] = -0.5  # left knee bent backwards
    poses[2, 3 * 18 + 1] = 0.4  # left elbow bent backwards
    r, J = lim.residuals_and_jacobian(poses)
    assert np.allclose(r[0], 0)
    assert np.isclose(r[1, lim.names.index("left_knee")], -1.0, atol=0.01)
    assert np.isclose(r[2, lim.names.index("left_elbow")], -0.8, atol=0.01)
    # finite-difference check of the Jacobian away from the hinge's kink at s = 0
    smooth = np.abs(lim.flexion(poses) - lim.lower) > 1e-3
    for b in (1, 2):
        for i in range(72):
            d = np.zeros(72)
            d[i] = 1e-6
            num = (
                lim.residuals_and_jacobian(poses[b] + d)[0]
                - lim.residuals_and_jacobian(poses[b] - d)[0]
            ) / 2e-6
            assert np.allclose(num[0][smooth[b]], J[b, smooth[b], i], atol=1e-8)
    assert J[1, lim.names.index("left_knee")].any() and not J[0].any()


@pytest.mark.needs_data
def test_default_prior_evidence_heldout_vs_random_and_impossible():
    """Held-out CMU poses (a clip the prior never saw) score far better than random
    poses and than the same poses with the knees bent backwards."""
    if not DEFAULT_POSE_PRIOR.exists():
        pytest.skip("default pose prior not built yet")
    clip_path = (
        DATA / "cmu_expmap_li2018_chaneyddtt" / "cmu_mocap" / "test" / "walking" / "walking_1.txt"
    )
    if not clip_path.exists():
        pytest.skip("mocap data not available")
    from closecap.body import load_body_model
    from closecap.mocap import load_clip_motion

    prior = GMMPosePrior.load("default")
    assert "walking/walking_1" in " ".join(prior.meta["heldout_clips"])
    model = load_body_model("default")
    prior.check_model(model.num_joints)
    motion = load_clip_motion(clip_path, model, step=8)
    X = motion.poses[:, 3:]
    rng = np.random.default_rng(0)
    held = prior.log_likelihood(X)
    rand = prior.log_likelihood(rng.normal(scale=0.5, size=(200, prior.dim)))
    lim = JointLimitPrior.from_model(model)
    P = motion.poses.reshape(len(X), -1, 3).copy()
    for j, a, n in zip(lim.joints, lim.axes, lim.names, strict=True):
        if "knee" in n:
            P[:, j] += (-1.0 - P[:, j] @ a)[:, None] * a  # 1 rad past the rest pose
    bad = prior.log_likelihood(P.reshape(len(X), -1)[:, 3:])
    assert np.median(held) > np.median(rand) + 100
    assert np.median(held) > np.median(bad) + 20
    assert np.mean(held > bad) > 0.95


def test_joint_limit_allows_straightening_a_bent_rest_limb():
    """An A-pose elbow bent 45 degrees at rest: straightening it (-45 deg) is fine,
    bending it backwards past straight is not; the axis is the bones' plane normal."""
    rest = smpl_like_rest()
    i_e, i_w = SMPL_NAMES.index("left_elbow"), SMPL_NAMES.index("left_wrist")
    fore = rest[i_w] - rest[i_e]
    L = np.linalg.norm(fore)
    rest[i_w] = rest[i_e] + L * np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4)])  # forward
    lim = JointLimitPrior.from_rest_joints(rest, SMPL_NAMES, margin=0.1)
    k = lim.names.index("left_elbow")
    assert np.allclose(lim.axes[k], [0, -1, 0], atol=1e-9)
    assert np.isclose(lim.lower[k], -np.pi / 4 - 0.1)
    poses = np.zeros((3, 72))
    poses[0, 3 * i_e + 1] = np.pi / 4  # rotate about +Y by 45 deg: straight arm
    poses[1, 3 * i_e + 1] = np.pi / 4 + 0.3  # past straight, backwards
    poses[2, 3 * i_e + 1] = -1.0  # more bent: fine
    r, _ = lim.residuals_and_jacobian(poses)
    assert r[0, k] == 0 and r[2, k] == 0 and np.isclose(r[1, k], -0.2)
