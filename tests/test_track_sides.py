"""Left and right of people seen by two views (issue #21): the pairing of the two views'
sides checked over time, and the facing choosing between a person and its mirror."""

from __future__ import annotations

import numpy as np

from closecap.cameras import Rig
from closecap.keypoints import COCO23_FLIP
from closecap.track import TrackConfig, track_sequence
from closecap.track._synth import TEMPLATE, close_contact_scene
from closecap.track.geometric import epipolar_costs, flatten_detections, oriented
from closecap.track.multiview import GeometricTracker
from closecap.track.sides import facing, log_ratio, pair_costs
from closecap.types import FrameDetections, Person2D

PERM = list(COCO23_FLIP)


def _two_views(seed: int, num_views: int, frames: int):
    """A close-contact scene seen by ring cameras 0 and 2 of ``num_views`` (both at the
    same height: 60 degrees apart for 12, 90 for 8); (scene, cameras, frames, truth)."""
    sc = close_contact_scene(
        num_views=num_views, num_frames=frames, false_positive_rate=0.0, seed=seed
    )
    pick = (0, 2)
    cams = [sc.cams[v] for v in pick]
    fr = [FrameDetections(f.frame, tuple(f.views[v] for v in pick)) for f in sc.frames]
    truth = [[t[v] for v in pick] for t in sc.truth]
    return sc, cams, fr, truth


def _errors(X: np.ndarray, truth: np.ndarray) -> tuple[int, float, float]:
    """(nearest true person, mean distance to it, mean distance to its mirror image)."""
    ok = X[:, 3] > 0
    errs = [np.linalg.norm(X[ok, :3] - t[ok], axis=1).mean() for t in truth]
    i = int(np.argmin(errs))
    return i, errs[i], float(np.linalg.norm(X[ok, :3] - truth[i][PERM][ok], axis=1).mean())


def test_pair_costs_are_the_epipolar_costs_of_both_pairings():
    sc, cams, frames, _ = _two_views(0, 12, 1)
    rig = Rig.from_cameras(cams)
    det = flatten_detections(frames[0].views, rig, 0.1)
    a = np.flatnonzero(det.view == 0)
    b = np.flatnonzero(det.view == 1)
    aa, bb = np.repeat(a, len(b)), np.tile(b, len(a))
    got = pair_costs(det, rig, aa, bb, 0.1, 4)
    plain, _ = epipolar_costs(det, rig, 0.1, 4, flips=False)
    swapped, _ = epipolar_costs(oriented(det, det.view == 1), rig, 0.1, 4, flips=False)
    np.testing.assert_allclose(got[:, 0], plain[aa, bb], rtol=1e-9)
    np.testing.assert_allclose(got[:, 1], swapped[aa, bb], rtol=1e-9)
    # the right people of the two views pair far better as detected than swapped
    r = log_ratio(got)
    assert np.isfinite(r).all() and (np.abs(r) <= 2.0).all()


def test_facing_of_a_person_and_of_its_mirror_image():
    X = np.concatenate([TEMPLATE, np.ones((23, 1))], 1)  # faces +y, z up
    turned = X.copy()
    c, s = np.cos(2.0), np.sin(2.0)
    turned[:, :3] = X[:, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]).T
    f = facing(np.stack([X, X[PERM], turned, turned[PERM]]))
    np.testing.assert_allclose(f, [1, -1, 1, -1], atol=0.05)
    no_hips = X.copy()
    no_hips[11:13, 3] = 0.0
    assert np.isnan(facing(no_hips[None]))[0]
    seventeen = X[:17]  # a COCO-17 detector: the nose and the knees still tell
    assert facing(seventeen[None])[0] > 0.9


def test_one_view_swapped_for_a_while_does_not_mirror_the_person():
    # two views 60 degrees apart; the detector swaps person 0's left and right in view 0
    # for 15 frames (a person seen from behind). With one of two views swapped the
    # detector's labels cannot outvote the track, and swapping both views alike fits the
    # geometry as well as swapping none: before, the person was tracked mirrored for all
    # 15 frames; the facing (nose and toes behind the mirrored skeleton) now turns it
    # round from the first frame on.
    sc, cams, frames, truth = _two_views(1, 12, 20)
    swapped = []
    for f, fr in enumerate(frames):
        views = list(fr.views)
        if f < 15:
            views[0] = tuple(
                Person2D(d.keypoints[PERM], d.box, d.score) if t == 0 else d
                for d, t in zip(fr.views[0], truth[f][0], strict=True)
            )
        swapped.append(FrameDetections(fr.frame, tuple(views)))
    tracks = list(track_sequence(swapped, cams, TrackConfig()))
    for ft in tracks:
        assert len(ft.people) == 2
        for p in ft.people:
            who, right, mirror = _errors(p.keypoints3d, sc.points3d[ft.frame])
            assert right < 0.05 and right < 0.5 * mirror, (ft.frame, who, right, mirror)


def test_a_partly_mirrored_track_is_paired_again():
    # a track whose skeleton came from one view swapped and the other not (two views
    # cannot tell in a frame where the left/right offsets lie along the epipolar lines:
    # the hug pair of the sparse benchmark): every later frame's detections were oriented
    # to agree with it, and it stayed 0.2-0.3 m off. The epipolar costs of the two
    # pairings, accumulated over frames, re-pair the views.
    for seed, num_views in ((0, 12), (1, 8)):
        for person in (0, 1):
            sc, cams, frames, truth = _two_views(seed, num_views, 10)
            tr = GeometricTracker(Rig.from_cameras(cams), TrackConfig())
            tr.step(frames[0])
            det = flatten_detections(frames[0].views, tr.rig, 0.1)
            mem = [
                int(np.flatnonzero((det.view == v) & (det.index == truth[0][v].index(person)))[0])
                for v in (0, 1)
            ]
            mixed = tr.triangulate(oriented(det, np.arange(det.n) == mem[0]), [mem])[0]
            centre = sc.points3d[0, person, 11:13].mean(0)
            tracks = tr.tracks.tracks
            key = min(
                tracks, key=lambda k: np.linalg.norm(tracks[k].points[11:13, :3].mean(0) - centre)
            )
            tracks[key].points = mixed
            assert _errors(mixed, sc.points3d[0])[1] > 0.2
            for f in range(1, 10):
                ft = tr.step(frames[f])
                if f < 3:
                    continue
                errs = [_errors(p.keypoints3d, sc.points3d[f]) for p in ft.people]
                assert sorted(e[0] for e in errs) == [0, 1]
                assert max(e[1] for e in errs) < 0.05, (seed, person, f, errs)
