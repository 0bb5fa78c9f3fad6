"""track_sequence end to end: synthetic close contact, modes, streaming, errors, real Demo data."""

from pathlib import Path

import numpy as np
import pytest

from closecap.errors import CalibrationError, InputError
from closecap.track import TrackConfig, track_sequence
from closecap.track._synth import close_contact_scene, identity_stats
from closecap.types import FrameDetections, Person2D

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DEMO_CALIB = DATA / "pose2sim" / "Demo_MultiPerson" / "calibration" / "Calib.qca.txt"
FIXTURE = Path(__file__).resolve().parent / "data" / "track" / "demo_multiperson_step5.npz"


@pytest.fixture(scope="module")
def hard4():
    """4 views, 30 cm apart, noise, drop-outs, false positives, a bystander in two
    views, person 1 away for frames 40-70."""
    return close_contact_scene(
        num_views=4,
        num_frames=100,
        gap=0.3,
        noise_px=4,
        dropout=0.15,
        false_positive_rate=0.3,
        bystander=True,
        seed=2,
        absent=(40, 70),
    )


def test_geometric_keeps_identities_through_absence_and_rejects_bystander(hard4):
    out = list(track_sequence(hard4.frames, hard4.cams, TrackConfig()))
    assert [f.frame for f in out] == list(range(100))
    st = identity_stats(out, hard4.truth)
    assert st["switches"] == 0
    assert st["correct_fraction"] > 0.99
    assert st["false_merges"] == 0
    assert {p.id for f in out for p in f.people} == {0, 1}  # re-identified after the gap
    ids_in = [sorted(p.id for p in f.people) for f in out]
    assert all(len(ids) == 1 for ids in ids_in[41:70])  # nobody invented meanwhile


def test_tracked_person_records(hard4):
    out = list(track_sequence(hard4.frames[:5], hard4.cams))
    p = out[4].people[0]
    assert p.detection_index.shape == (4,) and p.keypoints2d.shape == (4, 23, 3)
    assert p.keypoints3d.shape == (23, 4)
    # the 3D skeleton matches the truth to a few cm
    gt = hard4.points3d[4]
    ok = p.keypoints3d[:, 3] > 0
    err = np.min([np.linalg.norm(p.keypoints3d[ok, :3] - g[ok], axis=1).mean() for g in gt])
    assert err < 0.03
    # keypoints2d are the assigned detections
    for v, d in enumerate(p.detection_index):
        if d >= 0:
            src = hard4.frames[4].views[v][d].keypoints
            np.testing.assert_allclose(p.keypoints2d[v, :, :2], src[:, :2])


def test_eight_views_two_people_in_contact():
    sc = close_contact_scene(num_views=8, num_frames=60, gap=0.25, noise_px=3, seed=7)
    out = list(track_sequence(sc.frames, sc.cams, TrackConfig()))
    st = identity_stats(out, sc.truth)
    assert st["switches"] == 0 and st["correct_fraction"] == 1.0


def test_min_views_new_decides_about_the_bystander():
    sc = close_contact_scene(
        num_views=4, num_frames=20, bystander=True, false_positive_rate=0.0, seed=3
    )
    out = list(track_sequence(sc.frames, sc.cams, TrackConfig(min_views_new=2)))
    ids = {p.id for f in out for p in f.people}
    assert len(ids) == 3  # the bystander seen by 2 views is a third person, never merged
    assert identity_stats(out, sc.truth)["false_merges"] == 0


def test_capture_volume_leaves_people_out():
    sc = close_contact_scene(num_views=4, num_frames=5, false_positive_rate=0.0, seed=1)
    out = list(track_sequence(sc.frames, sc.cams, TrackConfig(volume=(5, 5, 0, 6, 6, 2))))
    assert all(len(f.people) == 0 for f in out)


def test_none_mode_labels_by_order_and_temporal_mode_tracks(hard4):
    sc = close_contact_scene(num_views=4, num_frames=40, seed=4, false_positive_rate=0.0)
    none = list(track_sequence(sc.frames, sc.cams, TrackConfig(mode="none")))
    assert all(sorted(p.id for p in f.people) == [0, 1] for f in none)
    assert identity_stats(none, sc.truth)["switches"] > 5  # shuffled detections
    temporal = list(track_sequence(sc.frames, sc.cams, TrackConfig(mode="temporal")))
    st = identity_stats(temporal, sc.truth)
    assert st["switches"] == 0 and st["correct_fraction"] > 0.99


def test_streaming_is_online():
    sc = close_contact_scene(num_views=3, num_frames=4, false_positive_rate=0.0)
    read = []

    def frames():
        for fd in sc.frames:
            read.append(fd.frame)
            yield fd

    it = track_sequence(frames(), sc.cams)
    first = next(it)
    assert first.frame == 0 and read == [0]


def test_bad_input_raises_user_errors():
    sc = close_contact_scene(num_views=3, num_frames=2, false_positive_rate=0.0)
    with pytest.raises(InputError, match="views"):
        list(track_sequence(sc.frames, sc.cams[:2]))
    with pytest.raises(CalibrationError):
        list(track_sequence(sc.frames, sc.cams[:1]))
    with pytest.raises(InputError, match="images"):
        list(track_sequence(sc.frames, sc.cams, TrackConfig(mode="paper")))
    with pytest.raises(InputError):
        TrackConfig(mode="magic")
    with pytest.raises(InputError):
        TrackConfig(volume=(0, 0, 0))


def test_empty_frames_give_empty_tracks():
    sc = close_contact_scene(num_views=3, num_frames=1)
    empty = FrameDetections(5, ((), (), ()))
    one = FrameDetections(6, ((Person2D(np.zeros((23, 3))),), (), ()))
    out = list(track_sequence([empty, one], sc.cams))
    assert [len(f.people) for f in out] == [0, 0]


def load_fixture():
    z = np.load(FIXTURE)
    kp = z["keypoints"].astype(float) / np.array([10, 10, 100])
    frames = []
    for i, f in enumerate(z["frames"]):
        views = tuple(
            tuple(
                Person2D(np.concatenate([kp[i, v, d], np.zeros((6, 3))]))
                for d in range(z["counts"][i, v])
            )
            for v in range(4)
        )
        frames.append(FrameDetections(int(f), views))
    return frames, z["labels"]


@pytest.mark.needs_data
def test_real_demo_two_participants_keep_identities_bystander_apart():
    """Pose2Sim Demo_MultiPerson, YOLO11n-pose detections (every 5th frame of 100):
    labels checked on overlay images; the bystander (cam01/cam02) is never taken."""
    if not DEMO_CALIB.exists():
        pytest.skip(f"{DEMO_CALIB} not available")
    from closecap.calib import read_calibration

    cams = read_calibration(DEMO_CALIB)
    frames, labels = load_fixture()
    out = list(track_sequence(frames, cams, TrackConfig()))
    got = np.full_like(labels, -1)
    for i, ft in enumerate(out):
        for p in ft.people:
            for v, d in enumerate(p.detection_index):
                if d >= 0:
                    got[i, v, d] = p.id
    ids = sorted({p.id for f in out for p in f.people})
    assert len(ids) == 2
    perm = {ids[0]: 0, ids[1]: 1, -1: -1}
    if (np.vectorize(perm.get)(got) != labels).any():
        perm = {ids[0]: 1, ids[1]: 0, -1: -1}
    np.testing.assert_array_equal(np.vectorize(perm.get)(got), labels)
    # every participant is in every view of every frame; 3D skeletons are sane
    assert all(
        len(f.people) == 2 and (np.stack([p.detection_index for p in f.people]) >= 0).all()
        for f in out
    )
    heights = [np.ptp(p.keypoints3d[p.keypoints3d[:, 3] > 0, 2]) for f in out for p in f.people]
    assert 1.0 < np.median(heights) < 2.0


def test_a_rig_or_its_cameras_give_the_same_tracks():
    from closecap.cameras import Rig

    sc = close_contact_scene(num_views=3, num_frames=4, seed=1)
    a = list(track_sequence(sc.frames, sc.cams))
    b = list(track_sequence(sc.frames, Rig.from_cameras(sc.cams)))
    c = list(track_sequence(sc.frames, iter(sc.cams)))  # any iterable of cameras
    for x, y, z in zip(a, b, c, strict=True):
        assert [p.id for p in x.people] == [p.id for p in y.people] == [p.id for p in z.people]
        for p, q in zip(x.people, y.people, strict=True):
            np.testing.assert_array_equal(p.keypoints3d, q.keypoints3d)
    with pytest.raises(CalibrationError):
        next(track_sequence(sc.frames, Rig.from_cameras(sc.cams[:1])))
