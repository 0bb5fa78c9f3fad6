"""Metrics on hand-made cases with known answers."""

import numpy as np
import pytest

from closecap.eval import metrics as M


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def test_mpjpe_known_offset_and_mask():
    gt = np.zeros((2, 4, 3))
    pred = gt.copy()
    pred[..., 0] += 0.01  # 10 mm everywhere
    pred[0, 3] = [5.0, 0, 0]  # a wild joint, masked out
    valid = np.ones((2, 4), bool)
    valid[0, 3] = False
    assert M.mpjpe(pred, gt, valid) == pytest.approx(10.0)
    assert M.mpjpe(pred, gt) > 100
    assert np.isnan(M.mpjpe(pred, gt, np.zeros((2, 4), bool)))


def test_pa_mpjpe_removes_similarity_not_shape():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(3, 17, 3))
    R = _rot([1, 2, 3], 0.7)
    pred = 1.3 * gt @ R.T + np.array([1.0, -2.0, 0.5])
    assert M.pa_mpjpe(pred, gt) == pytest.approx(0.0, abs=1e-8)
    assert M.mpjpe(pred, gt) > 500
    # a reflection is not a rotation: it must not be removed
    mirrored = gt * np.array([-1, 1, 1])
    assert M.pa_mpjpe(mirrored, gt) > 100
    # without scale, a scaled copy keeps an error
    al = M.procrustes_align(2.0 * gt, gt, scale=False)
    assert M.mpjpe(al, gt) > 100


def test_pa_mpjpe_ignores_invalid_joints_in_the_fit():
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(10, 3))
    pred = gt @ _rot([0, 0, 1], 0.3).T
    pred[0] += 10.0
    valid = np.ones(10, bool)
    valid[0] = False
    assert M.pa_mpjpe(pred, gt, valid) == pytest.approx(0.0, abs=1e-8)


def test_pck_thresholds():
    gt = np.zeros((4, 3))
    pred = np.array([[0.01, 0, 0], [0.06, 0, 0], [0.12, 0, 0], [0.5, 0, 0]])
    np.testing.assert_allclose(M.pck(pred, gt, (50, 100, 150)), [0.25, 0.5, 0.75])


def test_pve_alignment_modes():
    v = np.random.default_rng(2).normal(size=(100, 3))
    assert M.pve(v + [0.1, 0, 0], v) == pytest.approx(100.0)
    assert M.pve(v + [0.1, 0, 0], v, align="translation") == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError):
        M.pve(v, v, align="bogus")


def _coco_person():
    k = np.zeros((23, 3))
    k[3] = [-0.08, 0, 1.6]  # left ear
    k[4] = [0.08, 0, 1.6]  # right ear
    k[5] = [-0.2, 0, 1.4]  # shoulders
    k[6] = [0.2, 0, 1.4]
    for i in range(7, 17):
        k[i] = [0.1 * i, 0.01 * i, 1.0 - 0.05 * i]
    return k


def test_coco_to_shelf14_head_rule_and_copies():
    k = _coco_person()
    s = M.coco_to_shelf14(k)
    assert s.shape == (14, 3)
    np.testing.assert_allclose(s[0], k[16])  # right ankle
    np.testing.assert_allclose(s[11], k[9])  # left wrist
    np.testing.assert_allclose(s[12], [0, 0, 1.5])  # between shoulder and ear midpoints
    np.testing.assert_allclose(s[13], [0, 0, 1.7])  # mirrored beyond the ears
    k4 = np.concatenate([k, np.ones((23, 1))], 1)
    k4[4, 3] = 0.2
    s4 = M.coco_to_shelf14(k4)
    assert s4[12, 3] == pytest.approx(0.2) and s4[0, 3] == 1.0


def test_pcp_mean_of_endpoints_rule():
    gt = M.coco_to_shelf14(_coco_person())
    # limb 0 (right ankle - knee)
    length = np.linalg.norm(gt[0] - gt[1])
    pred = gt.copy()
    # one endpoint off by 0.9 L, the other exact: mean 0.45 L <= 0.5 L -> correct
    pred[0] = gt[0] + [0.9 * length, 0, 0]
    assert M.pcp_parts(pred, gt)[0]
    # both endpoints off by 0.6 L: mean 0.6 L -> wrong (a max rule would say so too,
    # but 0.9 / 0 above would be wrong under a "both endpoints" rule)
    pred[0] = gt[0] + [0.6 * length, 0, 0]
    pred[1] = gt[1] + [0.6 * length, 0, 0]
    parts = M.pcp_parts(pred, gt)
    assert not parts[0]
    # limb 1 (knee - hip) has one endpoint off by 0.6 L: mean 0.3 L vs half its own length
    assert parts[1] == (0.3 * length <= 0.5 * np.linalg.norm(gt[1] - gt[2]))
    assert parts[4:9].all()


def test_pcp_shelf_per_actor_and_missing_prediction():
    gt = M.coco_to_shelf14(_coco_person())
    gt2 = gt + [3.0, 0, 0]
    frames_gt = [np.stack([gt, gt2]), np.stack([gt, gt2])]
    # frame 0: both predicted exactly; frame 1: only actor 0
    frames_pred = [np.stack([gt2, gt]), gt[None]]
    r = M.pcp_shelf(frames_pred, frames_gt)
    np.testing.assert_allclose(r["per_actor"], [1.0, 0.5])
    assert r["average"] == pytest.approx(0.75)
    assert set(r["groups"]) == set(M.SHELF_PART_GROUPS)
    # NaN ground truth = actor absent: not counted
    frames_gt[1][1] = np.nan
    r = M.pcp_shelf(frames_pred, frames_gt)
    np.testing.assert_allclose(r["per_actor"], [1.0, 1.0])


def test_match_people_hungarian():
    gt = np.zeros((2, 5, 3))
    gt[1] += 1.0
    pred = np.stack([gt[1] + 0.01, gt[0] - 0.01, gt[0] + 10])
    rows, cols = M.match_people(pred, gt, max_dist=0.5)
    assert dict(zip(rows.tolist(), cols.tolist(), strict=True)) == {0: 1, 1: 0}
    rows, cols = M.match_people(pred[2:], gt, max_dist=0.5)
    assert len(rows) == 0
