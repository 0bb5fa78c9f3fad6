"""Re-identification across gaps of unknown length (issue #19: the Panoptic snapshots).

The CMU Panoptic demo holds 5 views x 5 instants minutes apart. The people are not the
same at every instant (read off the images): man A (dark T-shirt, khaki shorts) at the
first and fourth instant; C, D, E (grey hoodie; two women in black) at the second and
third; the others once each. Before the fix the tracker predicted its tracks over the
gaps as if one frame had passed: identities were handed to whoever stood nearby, and at
the last instant one person was seeded by two stale tracks and reported twice.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from closecap.calib import read_calibration
from closecap.track import TrackConfig, track_sequence
from closecap.track.appearance import appearance_distance, box_histogram
from closecap.track.skeleton import pelvis
from closecap.types import FrameDetections, Person2D

HERE = Path(__file__).resolve().parent
DATA = HERE.parents[0] / ".." / "shared" / "data" / "panoptic" / "demo"
DETECTIONS = HERE / "data" / "track" / "panoptic_snapshots_yolo.json"


def _load():
    cv2 = pytest.importorskip("cv2")
    if not (DATA / "camera_parameters.json").is_file():
        pytest.skip("CMU Panoptic demo images not available")
    golden = json.loads(DETECTIONS.read_text())
    names, stamps = golden["cameras"], golden["images"]
    cams = {c.name: c for c in read_calibration(DATA / "camera_parameters.json")}
    frames = [
        FrameDetections(f, tuple(tuple(Person2D(np.array(p)) for p in v) for v in views))
        for f, views in enumerate(golden["frames"])
    ]
    images = [[cv2.imread(str(DATA / n / f"{n}_{s}.jpg")) for n in names] for s in stamps]
    return [cams[n] for n in names], frames, images


def _ids(frames, cams, images, config):
    """Per instant: {detection index in the first view that has one: identity}, and the
    pelvis of every reported person."""
    out, centres = [], []
    for ft in track_sequence(frames, cams, config, images=images):
        out.append({tuple(p.detection_index.tolist()): p.id for p in ft.people})
        centres.append([pelvis(p.keypoints3d) for p in ft.people])
    return out, centres


def _identities_right(ids, centres) -> bool:
    """The truth of the module docstring, read off the detection indices per view."""
    for c in centres:  # nobody reported twice (the last instant had one woman twice)
        d = np.linalg.norm(np.array(c)[:, None] - np.array(c)[None], axis=-1)
        if ((d + 10 * np.eye(len(c))) < 0.3).any():
            return False
    try:
        a0, b0 = ids[0][(0, 0, 0, 1, 1)], ids[0][(1, 1, 2, 2, 0)]
        c1, d1, e1 = ids[1][(0, 0, 0, 1, 1)], ids[1][(1, 2, 2, 0, 0)], ids[1][(-1, 1, 1, 2, 2)]
        c2, d2, e2 = ids[2][(1, 2, 1, 1, 1)], ids[2][(0, 0, 0, 2, 2)], ids[2][(2, 1, 2, 0, 0)]
        a3 = ids[3][(-1, 2, 0, 0, 1)]
    except KeyError:  # a person associated otherwise
        return False
    earlier = {a0, b0, c1, d1, e1}
    new3 = set(ids[3].values()) - {a0}
    return (
        (c1, d1, e1) == (c2, d2, e2)  # who returns keeps the identity
        and a3 == a0
        and len(earlier) == 5
        and not new3 & earlier  # newcomers get new identities
        and not set(ids[4].values()) & ({a0, b0, c1} | new3)
    )


def test_snapshots_keep_who_returns_and_give_newcomers_new_identities():
    cams, frames, images = _load()
    config = TrackConfig(confirm_frames=1, segment_starts=(1, 2, 3, 4))
    assert _identities_right(*_ids(frames, cams, images, config))


def test_without_the_gaps_identities_go_to_other_people():
    """The same frames without ``segment_starts``: tracks are predicted over the gaps as if
    one frame had passed (the behaviour before the fix)."""
    cams, frames, images = _load()
    assert not _identities_right(*_ids(frames, cams, images, TrackConfig(confirm_frames=1)))


def test_appearance_tells_black_from_grey_and_trousers_from_shorts():
    """The grey value bins separate achromatic clothes (black vs light grey), which the
    hue-saturation histogram alone mixes up, and the thighs count."""
    img = np.zeros((300, 200, 3), np.uint8)
    img[:150, :100] = 20  # black shirt, left
    img[:150, 100:] = 200  # light grey shirt, right
    img[150:, :100] = (60, 140, 190)  # khaki trousers, left
    img[150:, 100:] = 20  # black trousers, right
    kp = np.zeros((23, 3))

    def person(x, thighs=True):
        k = kp.copy()
        k[[5, 6, 11, 12], :2] = [[x, 20], [x + 60, 20], [x, 140], [x + 60, 140]]
        k[[13, 14], :2] = [[x, 280], [x + 60, 280]]
        k[[5, 6, 11, 12], 2] = 0.9
        k[[13, 14], 2] = 0.9 if thighs else 0.0
        return Person2D(k)

    left, left2, right = (box_histogram(img, person(x)) for x in (10, 20, 120))
    assert appearance_distance(left, left2) < 0.1 < 0.6 < appearance_distance(left, right)
    no_thighs = box_histogram(img, person(10, thighs=False))
    assert no_thighs is not None and not no_thighs[72:].any()
    assert appearance_distance(left, no_thighs) < 0.1  # the unseen block is left out
