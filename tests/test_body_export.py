"""Pure parts of tools/export_anny.py (the anny-dependent run is checked by its own report)."""

from __future__ import annotations

import numpy as np
from toolmodules import load_tool


def _tool():
    return load_tool("export_anny")


def test_bone_merging_rules():
    ea = _tool()
    labels = [
        "root",
        "pelvis.L",
        "upperleg01.L",
        "upperleg02.L",
        "lowerleg01.L",
        "lowerleg02.L",
        "foot.L",
        "toe1-1.L",
        "toe1-2.L",
        "spine05",
        "spine04",
        "spine03",
        "spine02",
        "spine01",
        "clavicle.L",
        "shoulder01.L",
        "upperarm01.L",
        "upperarm02.L",
        "lowerarm01.L",
        "lowerarm02.L",
        "wrist.L",
        "metacarpal1.L",
        "finger2-1.L",
        "finger2-2.L",
        "neck01",
        "neck02",
        "head",
        "eye.L",
    ]
    parents = [
        -1,
        0,
        1,
        2,
        3,
        4,
        5,
        6,
        7,
        0,
        9,
        10,
        11,
        12,
        13,
        14,
        15,
        16,
        17,
        18,
        19,
        20,
        21,
        22,
        13,
        24,
        25,
        26,
    ]
    b2j = ea.bone_to_joint(labels, parents)
    name = dict(zip(labels, (ea.SMPL_JOINTS[j] for j in b2j), strict=True))
    assert name["pelvis.L"] == "pelvis" and name["spine05"] == "pelvis"
    assert name["upperleg02.L"] == "left_hip" and name["lowerleg02.L"] == "left_knee"
    assert name["toe1-2.L"] == "left_foot" and name["foot.L"] == "left_ankle"
    assert name["shoulder01.L"] == "left_collar" and name["upperarm02.L"] == "left_shoulder"
    assert name["metacarpal1.L"] == "left_wrist" and name["finger2-2.L"] == "left_hand"
    assert name["spine03"] == "spine1" and name["neck02"] == "neck" and name["eye.L"] == "head"
    assert len(ea.SMPL_JOINTS) == len(ea.SMPL_PARENTS) == 24


def test_joint_regressor_recovers_vertex_means():
    """Joints that are means of vertex groups over a linear shape space are fitted exactly."""
    ea = _tool()
    rng = np.random.default_rng(0)
    nv, nj, nbs = 300, 24, 6
    basis_v = rng.normal(size=(1 + nbs, nv, 3))
    groups = [rng.choice(nv, 5, replace=False) for _ in range(nj)]
    basis_j = np.stack([basis_v[:, g].mean(1) for g in groups], axis=1)
    basis_j[1:] = np.stack([basis_v[1:, g].mean(1) for g in groups], axis=1)
    weights = np.ones((nv, nj))  # every vertex is a candidate
    reg, resid = ea.fit_joint_regressor(basis_v, basis_j, weights, support=200, ridge=1e-10)
    assert resid.max() < 1e-6
    np.testing.assert_allclose(reg.sum(1), 1.0, atol=1e-6)
    shape = basis_v[0] + np.tensordot(rng.normal(size=nbs), basis_v[1:], axes=1)
    expect = np.stack([shape[g].mean(0) for g in groups])
    np.testing.assert_allclose(reg @ shape, expect, atol=1e-5)
