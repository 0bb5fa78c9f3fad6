"""Cross-view association pieces: epipolar/reprojection costs, clustering, per-view assignment."""

import itertools

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from closecap.cameras import Rig
from closecap.keypoints import COCO23_FLIP
from closecap.track._synth import close_contact_scene
from closecap.track.geometric import (
    cluster_detections,
    epipolar_costs,
    flatten_detections,
    oriented,
    reprojection_costs,
)
from closecap.track.multiview import assign_per_view
from closecap.types import FrameDetections, Person2D


@pytest.fixture(scope="module")
def scene():
    return close_contact_scene(num_views=6, num_frames=3, gap=0.35, false_positive_rate=0.0, seed=5)


def flat(scene, f=0):
    rig = Rig(scene.cams)
    return rig, flatten_detections(scene.frames[f].views, rig, 0.1)


def truth_of(scene, det, f=0):
    return np.array([scene.truth[f][v][i] for v, i in zip(det.view, det.index, strict=True)])


def test_fundamental_matrices_satisfy_epipolar_constraint(scene):
    geo = Rig(scene.cams)
    X = scene.points3d[0, 0]
    from closecap.cameras import project

    for a, b in itertools.permutations(range(len(scene.cams)), 2):
        xa = np.c_[project(scene.cams[a], X), np.ones(len(X))]
        xb = np.c_[project(scene.cams[b], X), np.ones(len(X))]
        r = np.einsum("ni,ij,nj->n", xb, geo.F[a, b], xa)
        assert np.abs(r).max() < 1e-6


def test_epipolar_costs_separate_people_and_are_symmetric(scene):
    geo, det = flat(scene)
    cost, flipped = epipolar_costs(det, geo, clip=0.1, min_shared=4)
    gt = truth_of(scene, det)
    same_view = det.view[:, None] == det.view[None, :]
    assert np.isinf(cost[same_view]).all()
    finite = ~same_view
    np.testing.assert_allclose(cost[finite], cost.T[finite])
    same = (gt[:, None] == gt[None, :]) & finite
    other = (gt[:, None] != gt[None, :]) & finite
    assert cost[same].max() < 0.01  # 2 px noise at f = 1000
    # pairwise costs alone can be ambiguous (opposite cameras share a baseline through
    # both people); the clustering below resolves that with all views together
    assert np.median(cost[other]) > 5 * cost[same].max()
    assert not flipped[same].any()


def test_left_right_swapped_detection_is_recognised(scene):
    geo, det = flat(scene)
    views = [list(v) for v in scene.frames[0].views]
    p = views[2][0]
    views[2][0] = Person2D(p.keypoints[list(COCO23_FLIP)])
    det2 = flatten_detections(tuple(tuple(v) for v in views), geo, 0.1)
    gt = truth_of(scene, det2)
    n = int(np.flatnonzero((det2.view == 2) & (det2.index == 0))[0])
    mates = np.flatnonzero((gt == gt[n]) & (det2.view != 2))
    cost, flipped = epipolar_costs(det2, geo, 0.1, 4)
    plain, _ = epipolar_costs(det2, geo, 0.1, 4, flips=False)
    assert flipped[n, mates].all() and flipped[mates, n].all()
    assert cost[n, mates].max() < 0.01 < plain[n, mates].min()
    # swapping it back gives the unswapped costs
    back = oriented(det2, np.arange(det2.n) == n)
    c3, f3 = epipolar_costs(back, geo, 0.1, 4)
    assert not f3[n, mates].any()
    np.testing.assert_allclose(c3[n, mates], cost[n, mates], atol=1e-12)


def test_reprojection_costs_small_for_own_skeleton(scene):
    geo, det = flat(scene)
    gt = truth_of(scene, det)
    X = np.concatenate([scene.points3d[0], np.ones((2, 23, 1))], -1)
    cost, flipped = reprojection_costs(X, det, geo, 0.1, 4)
    for p in range(2):
        assert cost[p, gt == p].max() < 0.005
        assert cost[p, gt != p].min() > 0.02
        assert not flipped[p, gt == p].any()
    # a missing skeleton (confidence 0) cannot be compared
    X[1, :, 3] = 0
    cost, _ = reprojection_costs(X, det, geo, 0.1, 4)
    assert np.isinf(cost[1]).all()


def test_clusters_are_people_one_detection_per_view(scene):
    geo, det = flat(scene)
    cost, _ = epipolar_costs(det, geo, 0.1, 4)
    clusters = cluster_detections(cost, det.view, gate=0.04)
    gt = truth_of(scene, det)
    assert len(clusters) == 2
    for c in clusters:
        assert len(set(det.view[c])) == len(c) == len(scene.cams)
        assert len(set(gt[c])) == 1


def test_seeded_clusters_stay_apart_and_absorb_missing_views(scene):
    geo, det = flat(scene)
    cost, _ = epipolar_costs(det, geo, 0.1, 4)
    gt = truth_of(scene, det)
    seeds = [list(np.flatnonzero(gt == p)[:2]) for p in range(2)]
    clusters = cluster_detections(cost, det.view, gate=0.04, seeds=seeds)
    assert [sorted(c[:2]) for c in clusters[:2]] == [sorted(s) for s in seeds]
    for p, c in enumerate(clusters[:2]):
        assert sorted(c) == sorted(np.flatnonzero(gt == p).tolist())
    # two seeds of different people are never merged even with a loose gate
    both = cluster_detections(cost, det.view, gate=1.0, seeds=[[0], [1]])
    assert 0 not in both[1] and 1 not in both[0]


def test_cluster_respects_gate():
    view = np.array([0, 1, 2])
    cost = np.array([[np.inf, 0.5, 0.5], [0.5, np.inf, 0.5], [0.5, 0.5, np.inf]])
    assert cluster_detections(cost, view, gate=0.1) == [[0], [1], [2]]
    assert sorted(cluster_detections(cost, view, gate=0.6)[0]) == [0, 1, 2]


def test_block_assignment_equals_per_view_hungarian():
    rng = np.random.default_rng(0)
    for _ in range(30):
        V, P = 4, 3
        view = np.sort(rng.integers(0, V, 9))
        cost = rng.uniform(0, 1, (P, len(view)))

        class D:
            pass

        d = D()
        d.view, d.n = view, len(view)
        got = assign_per_view(cost, d, gate=0.7)
        ref = [[] for _ in range(P)]
        for v in np.unique(view):
            cols = np.flatnonzero(view == v)
            c = np.where(cost[:, cols] < 0.7, cost[:, cols], 1e6)
            c = np.concatenate([c, np.where(np.eye(P) > 0, 0.7, 1e6)], 1)  # may stay unmatched
            for r, k in zip(*linear_sum_assignment(c), strict=True):
                if k < len(cols) and c[r, k] < 1e6:
                    ref[r].append(int(cols[k]))

        def total(a, cost=cost, view=view, P=P):
            return sum(cost[p, i] for p in range(P) for i in a[p]) + 0.7 * sum(
                len(np.unique(view)) - len(a[p]) for p in range(P)
            )

        assert total(got) == pytest.approx(total(ref))
        for p in range(P):
            assert len(set(view[got[p]])) == len(got[p])


def test_epipolar_rows_subset_matches_the_full_matrix(scene):
    geo, det = flat(scene)
    full, ff = epipolar_costs(det, geo, 0.1, 4)
    rows = np.array([1, 4, 7])
    sub, sf = epipolar_costs(det, geo, 0.1, 4, rows=rows)
    np.testing.assert_allclose(sub[rows], full[rows])
    np.testing.assert_allclose(sub[:, rows], full[:, rows])
    np.testing.assert_array_equal(sf[rows], ff[rows])
    others = np.setdiff1d(np.arange(det.n), rows)
    assert np.isinf(sub[np.ix_(others, others)]).all()


def test_assignment_may_leave_a_row_unmatched():
    from closecap.track.hungarian import assign_min_cost

    # row 0's own column is missing; taking (0, 0) forces row 1 onto a poor column
    cost = np.array([[0.03, 0.09], [0.005, 0.06]])
    assert sorted(assign_min_cost(cost, 0.08)) == [(0, 0), (1, 1)]
    assert assign_min_cost(cost, 0.08, unmatched=0.08) == [(1, 0)]


def test_flatten_zeroes_low_confidence_and_nan():
    from closecap.track._synth import ring_cameras

    cams = ring_cameras(2)
    geo = Rig(cams)
    kp = np.full((23, 3), 0.9)
    kp[:, :2] = 100.0
    kp[0, 2] = 0.05
    kp[1, 0] = np.nan
    fd = FrameDetections(0, ((Person2D(kp),), ()))
    det = flatten_detections(fd.views, geo, 0.1)
    assert det.n == 1 and det.keypoints[0, 0, 2] == 0 and det.keypoints[0, 1, 2] == 0
    assert np.isfinite(det.normalized).all()


def test_flattened_detections_are_undistorted_per_view():
    from closecap.cameras import undistort_pixels
    from closecap.track._synth import ring_cameras

    cams = ring_cameras(3, k1=-0.2)
    rng = np.random.default_rng(1)
    people = [np.c_[rng.uniform(100, 900, (23, 2)), np.full(23, 0.9)] for _ in range(5)]
    views = ((Person2D(people[0]), Person2D(people[1])), (), tuple(map(Person2D, people[2:])))
    det = flatten_detections(views, Rig(cams), 0.1)
    np.testing.assert_array_equal(det.view, [0, 0, 2, 2, 2])
    for n in range(5):
        cam = cams[det.view[n]]
        und = undistort_pixels(cam, people[n][:, :2])
        np.testing.assert_allclose(det.undistorted[n], und, atol=1e-9)
        ref = (und - cam.K[:2, 2]) / np.diag(cam.K)[:2]
        np.testing.assert_allclose(det.normalized[n], ref, atol=1e-12)
