"""The per-frame fast paths of the tracker against plain reference implementations.

The tracker's numerics are written for few NumPy calls per frame (normal equations from
per-view constants, complex-number distances, matrix-product sums, batched track
updates). Each is checked here against a straightforward loop that follows the
definition in its docstring.
"""

import copy

import numpy as np
import pytest

from closecap.cameras import Rig
from closecap.cameras.triangulation import _dlt_terms, _errors_by_point, _solve_terms
from closecap.keypoints import COCO23_FLIP
from closecap.track._synth import TEMPLATE, close_contact_scene, ring_cameras
from closecap.track.config import TrackConfig
from closecap.track.geometric import (
    cluster_detections,
    flatten_detections,
    reprojection_costs,
)
from closecap.track.skeleton import triangulate_people
from closecap.track.tracks3d import MAX_SPEED, TrackSet, _new_track, update_tracks


def dlt_rows_lstsq(Rt, xy, w):
    """Reference DLT: least squares on the stacked rows ``w (x r3 - r1)``, ``w (y r3 - r2)``."""
    A = np.concatenate(
        [
            w[:, None] * (xy[:, :1] * Rt[:, 2] - Rt[:, 0]),
            w[:, None] * (xy[:, 1:] * Rt[:, 2] - Rt[:, 1]),
        ]
    )
    return np.linalg.lstsq(A[:, :3], -A[:, 3], rcond=None)[0]


def test_dlt_normal_equations_match_least_squares_on_the_rows():
    rng = np.random.default_rng(0)
    geo = Rig(ring_cameras(5))
    X = rng.uniform(-1, 1, (7, 3)) + [0, 0, 1]
    Xc = np.einsum("vij,nj->vni", geo.Rt[:, :, :3], X) + geo.Rt[:, None, :, 3]
    xy = Xc[..., :2] / Xc[..., 2:] + rng.normal(0, 0.01, (5, 7, 2))
    w = rng.uniform(0.2, 1.0, (5, 7))
    got, _ = geo.triangulate_normalized(xy, w, "dlt")
    ref = np.stack([dlt_rows_lstsq(geo.Rt, xy[:, n], w[:, n]) for n in range(7)])
    np.testing.assert_allclose(got[:, :3], ref, atol=1e-10)
    # a leading batch (view pairs, as RANSAC's hypotheses) gives one solution per pair
    pairs = np.array([[0, 1], [1, 3], [2, 4]])
    batched = _solve_terms(_dlt_terms(geo.basis[pairs], xy[pairs], w[pairs]).sum(-3))
    for c, p in enumerate(pairs):
        ref = np.stack([dlt_rows_lstsq(geo.Rt[p], xy[p, n], w[p, n]) for n in range(7)])
        np.testing.assert_allclose(batched[c], ref, atol=1e-10)


def trimmed_reference(Rt, focal, xy, w, outlier_px, iterations, sigma_px=10.0):
    """Point by point, as the docstring of cameras.triangulation.trimmed says."""
    N, V = w.shape
    out = np.zeros((N, 4))
    inl = np.zeros((N, V), dtype=bool)
    for n in range(N):
        used = (w[n] > 0) & np.isfinite(xy[n]).all(-1)
        for it in range(iterations + 1):
            if used.sum() < 2:
                break
            X = dlt_rows_lstsq(Rt[used], xy[n, used], np.sqrt(w[n, used]))
            Xc = Rt[:, :, :3] @ X + Rt[:, :, 3]
            err = np.where(
                Xc[:, 2] > 0, np.linalg.norm(Xc[:, :2] / Xc[:, 2:] - xy[n], axis=1), np.inf
            )
            if it == iterations:
                break
            rel = np.where(used, err * focal / outlier_px, -1.0)
            v = int(np.argmax(rel))
            if not (rel[v] > 1 and used.sum() >= 3):
                break
            used[v] = False
        if used.sum() < 2 or not np.isfinite(err[used]).all():
            continue
        err_px = err * focal
        q = min(w[n, used].mean(), 1.0) * np.exp(-0.5 * np.mean(err_px[used] ** 2) / sigma_px**2)
        if q > 0:
            out[n] = [*X, q]
            inl[n] = used & (err_px < outlier_px)
    return out, inl


@pytest.mark.parametrize("iterations", [0, 1, 2])
def test_trimmed_triangulation_matches_point_by_point_reference(iterations):
    rng = np.random.default_rng(iterations)
    cams = ring_cameras(6)
    geo = Rig(cams)
    P, K, V = 3, 23, 6
    X = np.stack([TEMPLATE + [0.6 * p - 0.6, 0.1 * p, 0] for p in range(P)]).reshape(-1, 3)
    Xc = np.einsum("vij,nj->nvi", geo.Rt[:, :, :3], X) + geo.Rt[None, :, :, 3]
    xy = Xc[..., :2] / Xc[..., 2:] + rng.normal(0, 0.002, (P * K, V, 2))
    wrong = rng.random((P * K, V)) < 0.15
    xy[wrong] += rng.normal(0, 0.08, (wrong.sum(), 2))  # outlier keypoints
    w = rng.uniform(0.3, 1.0, (P * K, V))
    w[rng.random((P * K, V)) < 0.2] = 0.0  # unseen
    w[0, :] = 0.0
    w[0, 2] = 1.0  # one point seen by a single view
    w[1, 3] = -0.5  # a negative confidence counts as unseen
    out, inl = geo.triangulate_normalized(
        xy, w, "trimmed", 25.0, iterations=iterations, layout="points"
    )
    ref, ref_inl = trimmed_reference(geo.Rt, geo.focal, xy, w, 25.0, iterations)
    assert (out[:, 3] > 0).sum() > 60
    done = ref[:, 3] > 0
    np.testing.assert_allclose(out[done], ref[done], atol=1e-7)
    assert (out[~done, 3] == 0).all()
    assert np.array_equal(inl[done], ref_inl[done])
    assert np.isnan(out[0, :3]).all() and not inl[0].any()
    # the views-first layout is the same computation
    X2, inl2 = geo.triangulate_normalized(
        xy.transpose(1, 0, 2), w.T, "trimmed", 25.0, iterations=iterations
    )
    np.testing.assert_array_equal(X2, out)
    np.testing.assert_array_equal(inl2.T, inl)


def test_trimmed_triangulation_edge_cases():
    cams = ring_cameras(4)
    geo = Rig(cams)

    def trimmed(xy, w, threshold=25.0, iterations=2):
        return geo.triangulate_normalized(xy, w, "trimmed", threshold, iterations=iterations)

    out, inl = trimmed(np.zeros((4, 0, 2)), np.zeros((4, 0)))
    assert out.shape == (0, 4) and inl.shape == (4, 0)
    X, inl = triangulate_people(geo, np.zeros((0, 4, 23, 3)), 25.0, "trimmed")
    assert X.shape == (0, 23, 4) and inl.shape == (0, 4, 23)
    # NaN pixels count as unseen; a point behind a used camera gets quality 0
    Xw = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    p2d = np.concatenate([geo.project(Xw), np.ones((4, 2, 1))], -1)
    p2d[1, 0, 0] = np.nan
    out, inl = geo.triangulate(p2d, "trimmed")
    np.testing.assert_allclose(out[:, :3], Xw, atol=1e-9)
    assert not inl[1, 0] and inl.sum() == 7
    # observations of a point 1 m behind camera 0: the linear solution finds it, and
    # camera 0 cannot have seen it
    Xb = cams[0].center - cams[0].R[2]
    Xc = geo.Rt[:, :, :3] @ Xb + geo.Rt[:, :, 3]
    assert Xc[0, 2] < 0 < Xc[1:, 2].min()
    out, inl = trimmed((Xc[:, :2] / Xc[:, 2:])[:, None], np.ones((4, 1)), 1e9, iterations=0)
    assert out[0, 3] == 0 and not inl[0].any()


def test_reprojection_costs_match_loop_reference():
    sc = close_contact_scene(
        num_views=4, num_frames=2, gap=0.3, noise_px=3, dropout=0.2, false_positive_rate=0.5, seed=4
    )
    geo = Rig(sc.cams)
    det = flatten_detections(sc.frames[1].views, geo, 0.1)
    rng = np.random.default_rng(0)
    X = np.concatenate([sc.points3d[1], rng.uniform(0.2, 1.0, (2, 23, 1))], -1)
    X[0, :4, 3] = 0.0  # missing keypoints
    X[1, 5, :3] = [0, 0, 1e4]  # far away: clipped distances
    clip, min_shared = 0.1, 4
    cost, flipped = reprojection_costs(X, det, geo, clip, min_shared)
    ref = np.full((2, det.n), np.inf)
    ref_flip = np.zeros((2, det.n), dtype=bool)
    for p in range(2):
        for n in range(det.n):
            Rt = geo.Rt[det.view[n]]
            xc = X[p, :, :3] @ Rt[:, :3].T + Rt[:, 3]
            proj = xc[:, :2] / xc[:, 2:]
            pair = []
            for perm in (np.arange(23), np.array(COCO23_FLIP)):
                d = np.minimum(np.linalg.norm(det.normalized[n, perm] - proj, axis=1), clip)
                w = det.keypoints[n, perm, 2] * X[p, :, 3]
                pair.append(
                    (w * d).sum() / max(w.sum(), 1e-12)
                    if np.count_nonzero(w) >= min_shared
                    else np.inf
                )
            ref_flip[p, n] = pair[1] < 0.75 * pair[0]
            ref[p, n] = pair[1] if ref_flip[p, n] else pair[0]
    assert np.isfinite(ref).any()
    np.testing.assert_allclose(cost, ref, rtol=1e-12)
    assert np.array_equal(flipped, ref_flip)
    plain, no_flip = reprojection_costs(X, det, geo, clip, min_shared, flips=False)
    assert not no_flip.any() and (plain >= cost - 1e-15).all()


def test_batched_track_updates_equal_one_by_one():
    rng = np.random.default_rng(2)
    tracks = []
    for k in range(3):
        pts = np.c_[TEMPLATE + [k, 0, 0], np.ones(23)]
        tracks.append(_new_track(k, pts, 0, None))
    new = np.stack(
        [np.c_[TEMPLATE + [k + 0.02 * k, 0.01, 0], rng.uniform(0, 1, 23)] for k in range(3)]
    )
    new[1, :3, 3] = 0.0  # stale keypoints keep their old position at half confidence
    new[2, :, :3] += [1.0, 0, 0]  # far too fast: the velocity is clipped
    one = copy.deepcopy(tracks)
    for t, p in zip(one, new, strict=True):
        t.update(p, 2, None)
    update_tracks(tracks, new, 2, [None] * 3)
    for a, b in zip(tracks, one, strict=True):
        for f in ("points", "velocity", "bones", "bone_count"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        assert (a.last_frame, a.hits) == (b.last_frame, b.hits) == (2, 2)
    np.testing.assert_array_equal(tracks[1].points[:3, :3], TEMPLATE[:3] + [1, 0, 0])
    assert (tracks[1].points[:3, 3] == 0.5).all()
    assert np.linalg.norm(tracks[2].velocity) == pytest.approx(0.5 * MAX_SPEED)


def test_cached_predictions_do_not_change_assignments():
    cfg = TrackConfig()
    a, b = TrackSet(cfg), TrackSet(cfg)
    for f in range(6):
        pts = np.stack(
            [
                np.c_[TEMPLATE + [0.03 * f, 0, 0], np.ones(23)],
                np.c_[TEMPLATE + [1.0, 0.02 * f, 0], np.ones(23)],
            ]
        )
        ids_b, _ = b.predictions(f)  # the tracker asks for predictions before assigning
        seeds = ids_b if len(ids_b) == 2 else [-1, -1]
        ka = a.assign(pts, seeds, np.array([True, True]), f)
        kb = b.assign(pts, seeds, np.array([True, True]), f)
        assert ka == kb
    for ta, tb in zip(a.tracks.values(), b.tracks.values(), strict=True):
        np.testing.assert_array_equal(ta.points, tb.points)
        np.testing.assert_array_equal(ta.velocity, tb.velocity)


def test_clustering_returns_early_only_when_nothing_can_merge():
    view = np.array([0, 1, 2, 0, 1])
    cost = np.full((5, 5), 0.5)
    cost[view[:, None] == view[None, :]] = np.inf
    seeds = [[0, 1, 2]]
    # detections 3 and 4 cannot merge with anything: seeds then singletons
    assert cluster_detections(cost, view, 0.04, seeds=seeds) == [[0, 1, 2], [3], [4]]
    cost[3, 4] = cost[4, 3] = 0.01  # now they can
    assert cluster_detections(cost, view, 0.04, seeds=seeds) == [[0, 1, 2], [3, 4]]


def test_normalized_errors_with_a_leading_batch_match_per_view_projection():
    rng = np.random.default_rng(5)
    geo = Rig(ring_cameras(4))
    X = rng.uniform(-1, 1, (3, 5, 3))  # (C, N, 3) hypotheses
    xy = rng.normal(0, 0.2, (5, 4, 2))  # (N, V, 2)
    err, z = _errors_by_point(geo.P_cat, X, xy)
    assert err.shape == z.shape == (3, 5, 4)
    for c in range(3):
        for v in range(4):
            Xc = X[c] @ geo.Rt[v, :, :3].T + geo.Rt[v, :, 3]
            np.testing.assert_allclose(z[c, :, v], Xc[:, 2], atol=1e-12)
            np.testing.assert_allclose(
                err[c, :, v], np.linalg.norm(Xc[:, :2] / Xc[:, 2:] - xy[:, v], axis=1), atol=1e-12
            )


def test_flatten_keeps_the_first_keypoints_of_ragged_detections():
    from closecap.types import Person2D

    cams = ring_cameras(2)
    geo = Rig(cams)
    rng = np.random.default_rng(3)
    a = np.c_[rng.uniform(100, 900, (25, 2)), np.full(25, 0.9)]  # 25 rows (e.g. BODY_25)
    b = np.c_[rng.uniform(100, 900, (23, 2)), np.full(23, 0.9)]
    for views in [((Person2D(a),), (Person2D(b),)), ((Person2D(a),), (Person2D(a[:24]),))]:
        det = flatten_detections(views, geo, 0.1)
        assert det.keypoints.shape == (2, 23, 3)
        np.testing.assert_array_equal(det.keypoints[0], a[:23])
        np.testing.assert_array_equal(det.view, [0, 1])
        np.testing.assert_array_equal(det.index, [0, 0])


@pytest.mark.parametrize("gate", [0.15, 0.5])
def test_per_view_assignment_with_and_without_conflicts_is_the_per_view_optimum(gate):
    from scipy.optimize import linear_sum_assignment

    from closecap.track.multiview import assign_per_view

    rng = np.random.default_rng(1)
    fast = 0
    for _ in range(60):
        V, P = 4, 3
        view = np.sort(rng.integers(0, V, 8))
        cost = rng.uniform(0, 1, (P, len(view)))
        cost[rng.random(cost.shape) < 0.1] = np.inf
        det = type("D", (), {"view": view, "n": len(view)})()
        got = assign_per_view(cost, det, gate=gate)
        ok = cost < gate
        by_view = [ok[:, view == v] for v in np.unique(view)]
        fast += all((b.sum(0) <= 1).all() and (b.sum(1) <= 1).all() for b in by_view)
        ref = [[] for _ in range(P)]
        for v in np.unique(view):
            cols = np.flatnonzero(view == v)
            c = np.where(cost[:, cols] < gate, cost[:, cols], 1e6)
            c = np.concatenate([c, np.where(np.eye(P) > 0, gate, 1e6)], 1)
            for r, k in zip(*linear_sum_assignment(c), strict=True):
                if k < len(cols) and c[r, k] < 1e6:
                    ref[r].append(int(cols[k]))
        assert got == ref
    assert 0 < fast < 60 if gate == 0.15 else fast < 60  # both branches are exercised
