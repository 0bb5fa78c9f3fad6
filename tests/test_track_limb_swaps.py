"""Single left/right keypoint pairs swapped in one view (e.g. only the wrists) are repaired
by the geometric tracker before its final triangulation (closecap.track.geometric.swap_pairs)."""

from __future__ import annotations

import dataclasses

import numpy as np

from closecap.cameras import Rig
from closecap.track import TrackConfig, track_sequence
from closecap.track._synth import close_contact_scene
from closecap.types import FrameDetections, Person2D

LEFT_WRIST, RIGHT_WRIST = 9, 10


def _scene():
    return close_contact_scene(num_views=5, num_frames=2, gap=0.5, false_positive_rate=0.0, seed=3)


def _swap_wrists(frame: FrameDetections, view: int, person: int) -> FrameDetections:
    views = [list(v) for v in frame.views]
    p = views[view][person]
    kp = p.keypoints.copy()
    kp[[LEFT_WRIST, RIGHT_WRIST]] = kp[[RIGHT_WRIST, LEFT_WRIST]]
    views[view][person] = dataclasses.replace(p, keypoints=kp)
    return FrameDetections(frame.frame, tuple(tuple(v) for v in views))


def _wrists(tracks, view: int, det_index: int) -> np.ndarray:
    for person in tracks.people:
        if person.detection_index[view] == det_index:
            return person.keypoints2d[view, [LEFT_WRIST, RIGHT_WRIST], :2]
    raise AssertionError("detection not tracked")


def test_wrists_swapped_in_one_view_are_swapped_back():
    scene = _scene()
    view, person = 2, 0
    true = scene.frames[0].views[view][person].keypoints[[LEFT_WRIST, RIGHT_WRIST], :2]
    assert np.linalg.norm(true[0] - true[1]) > 40  # far enough apart to tell
    bad = [_swap_wrists(scene.frames[0], view, person), scene.frames[1]]
    out = list(track_sequence(bad, Rig(scene.cams), TrackConfig(fix_limb_pairs=True)))
    np.testing.assert_allclose(_wrists(out[0], view, person), true)
    # without the repair (its default: off) the swap stays
    off = list(track_sequence(bad, Rig(scene.cams), TrackConfig()))
    np.testing.assert_allclose(_wrists(off[0], view, person), true[::-1])


def test_untouched_detections_stay_as_they_are():
    scene = _scene()
    out = list(track_sequence(scene.frames, Rig(scene.cams), TrackConfig(fix_limb_pairs=True)))
    for f, tracks in enumerate(out):
        for person in tracks.people:
            for v, i in enumerate(person.detection_index):
                if i >= 0:
                    p: Person2D = scene.frames[f].views[v][i]
                    np.testing.assert_allclose(person.keypoints2d[v, :, :2], p.keypoints[:, :2])
