"""Identity switches and IDF1 on hand-made sequences."""

import numpy as np
import pytest

from closecap.eval.identity import (
    IdentityFrame,
    detection_frames_2d,
    identity_scores,
    keypoint_distance_matrix,
)


def _frames(assignments, num_gt=2):
    """assignments[f] = predicted id of each true person (None = missed)."""
    out = []
    for a in assignments:
        gt = np.arange(num_gt)
        pred = np.array([p for p in a if p is not None], int)
        dist = np.full((num_gt, len(pred)), np.inf)
        j = 0
        for g, p in enumerate(a):
            if p is not None:
                dist[g, j] = 0.0
                j += 1
        out.append(IdentityFrame(gt, pred, dist))
    return out


def test_perfect_tracking():
    s = identity_scores(_frames([[0, 1]] * 10), threshold=1.0)
    assert s.switches == 0 and s.idf1 == pytest.approx(1.0)


def test_one_swap_in_the_middle():
    # ids swap after 6 of 10 frames: 2 switches; best global matching keeps 6 frames each
    s = identity_scores(_frames([[0, 1]] * 6 + [[1, 0]] * 4), threshold=1.0)
    assert s.switches == 2
    assert s.idtp == 12
    assert s.idf1 == pytest.approx(12 / 20)


def test_new_id_after_a_gap_and_misses():
    # person 0 lost for 2 frames then comes back as id 5
    s = identity_scores(_frames([[0, 1]] * 4 + [[None, 1]] * 2 + [[5, 1]] * 4), threshold=1.0)
    assert s.switches == 1
    assert s.num_gt == 20 and s.num_pred == 18
    assert s.idtp == 4 + 10
    assert s.idf1 == pytest.approx(2 * 14 / 38)


def test_threshold_excludes_far_pairs():
    fr = IdentityFrame(np.array([0]), np.array([0]), np.array([[2.0]]))
    s = identity_scores([fr] * 3, threshold=1.0)
    assert s.idtp == 0 and s.matched == 0 and s.idf1 == 0.0


def test_keypoint_distance_matrix_masks_invalid():
    gt = np.zeros((2, 3, 3))
    gt[1] += 1
    pred = np.zeros((1, 3, 3))
    pred[0, 2] = 100
    valid = np.array([[True, True, False], [False, False, False]])
    d = keypoint_distance_matrix(gt, pred, valid)
    assert d[0, 0] == 0.0 and np.isinf(d[1, 0])


def test_detection_frames_2d_pairs_by_detection():
    gt = [[np.array([1, 0, -1])], [np.array([0, 1])]]
    pred = [[np.array([7, 3, 9])], [np.array([3, 7])]]  # consistent: 0->3, 1->7
    frames = detection_frames_2d(gt, pred)
    assert len(frames) == 1 and len(frames[0]) == 2
    s = identity_scores(frames[0], threshold=0.5)
    # the tracker labelled the false positive (id 9): one unmatched prediction
    assert s.switches == 0 and s.idtp == 4
    assert s.idf1 == pytest.approx(2 * 4 / (4 + 5))
    pred_bad = [[np.array([7, 3, 9])], [np.array([7, 3])]]
    s = identity_scores(detection_frames_2d(gt, pred_bad)[0], threshold=0.5)
    assert s.switches == 2
