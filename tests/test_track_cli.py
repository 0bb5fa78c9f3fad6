"""``closecap track`` on OpenPose folders written from a synthetic scene."""

import json

import numpy as np

from closecap import cli
from closecap.calib import write_calibration
from closecap.io import write_openpose_frame
from closecap.track._synth import close_contact_scene, identity_stats
from closecap.track.records import read_tracks_dir


def write_scene(tmp_path, frames=8):
    sc = close_contact_scene(num_views=4, num_frames=frames, false_positive_rate=0.2, seed=9)
    kp_dir = tmp_path / "kp"
    for fd in sc.frames:
        for v, cam in enumerate(sc.cams):
            write_openpose_frame(
                kp_dir / cam.name / f"{cam.name}_{fd.frame:012d}_keypoints.json",
                fd.views[v],
                layout="coco23",
            )
    calib = tmp_path / "calib.toml"
    write_calibration(sc.cams, calib, "pose2sim")
    return sc, kp_dir, calib


def test_track_command_writes_per_frame_json(tmp_path, capsys):
    sc, kp_dir, calib = write_scene(tmp_path)
    out = tmp_path / "tracks"
    rc = cli.main(["track", "--keypoints", str(kp_dir), "--calib", str(calib), "--out", str(out)])
    assert rc == 0
    assert "2 identities" in capsys.readouterr().out
    files = sorted(out.glob("tracks_*.json"))
    assert len(files) == 8
    doc = json.loads(files[0].read_text())
    assert doc["views"] == [c.name for c in sc.cams]
    p = doc["people"][0]
    assert set(p) == {"id", "detection_index", "keypoints3d", "keypoints2d"}
    assert len(p["detection_index"]) == 4 and np.shape(p["keypoints3d"]) == (23, 4)
    tracks = list(read_tracks_dir(out))
    assert [t.frame for t in tracks] == list(range(8))
    st = identity_stats(tracks, sc.truth)
    assert st["switches"] == 0 and st["correct_fraction"] == 1.0
    assert not list(out.glob("*.tmp*"))  # atomic writes leave no temporaries


def test_track_command_user_errors(tmp_path, capsys):
    sc, kp_dir, calib = write_scene(tmp_path, frames=2)
    rc = cli.main(
        [
            "track",
            "--keypoints",
            str(kp_dir),
            "--calib",
            str(tmp_path / "none.toml"),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 2
    rc = cli.main(
        [
            "track",
            "--keypoints",
            str(kp_dir),
            "--calib",
            str(calib),
            "--out",
            str(tmp_path / "o"),
            "--mode",
            "paper",
        ]
    )
    assert rc == 2
    assert "images" in capsys.readouterr().err
    rc = cli.main(
        [
            "track",
            "--keypoints",
            str(kp_dir),
            "--calib",
            str(calib),
            "--out",
            str(tmp_path / "o"),
            "--overlays",
            str(tmp_path / "ov"),
        ]
    )
    assert rc == 2


def test_records_round_trip(tmp_path):
    from closecap.track.records import read_tracks_frame, write_tracks_frame
    from closecap.types import FrameTracks, TrackedPerson

    rng = np.random.default_rng(0)
    p = TrackedPerson(
        3,
        np.array([0, -1, 2]),
        rng.uniform(0, 100, (3, 23, 3)),
        np.c_[rng.normal(size=(23, 3)), rng.uniform(0, 1, 23)],
    )
    path = write_tracks_frame(tmp_path, FrameTracks(7, (p,)), ["a", "b", "c"])
    back = read_tracks_frame(path)
    assert back.frame == 7 and back.people[0].id == 3
    np.testing.assert_array_equal(back.people[0].detection_index, [0, -1, 2])
    np.testing.assert_allclose(back.people[0].keypoints3d, p.keypoints3d, atol=1e-5)
    np.testing.assert_allclose(back.people[0].keypoints2d, p.keypoints2d, atol=1e-2)


def test_torso_histograms_tell_shirts_apart():
    from closecap.track.appearance import box_histogram
    from closecap.track.tracks3d import appearance_distance
    from closecap.types import Person2D

    img = np.zeros((200, 200, 3), np.uint8)
    img[:, :100] = (0, 0, 255)  # red shirt on the left
    img[:, 100:] = (255, 0, 0)  # blue on the right
    kp = np.zeros((23, 3))

    def person(x):
        k = kp.copy()
        k[[5, 6, 11, 12], :2] = [[x, 40], [x + 60, 40], [x, 150], [x + 60, 150]]
        k[[5, 6, 11, 12], 2] = 0.9
        return Person2D(k)

    left, left2, right = (box_histogram(img, person(x)) for x in (10, 20, 120))
    assert appearance_distance(left, left2) < 0.05 < 0.9 < appearance_distance(left, right)
    assert box_histogram(img, Person2D(kp)) is None  # no torso keypoints


def test_overlay_draws_identities_in_their_colours():
    from closecap.types import FrameDetections, FrameTracks, Person2D, TrackedPerson
    from closecap.viz.colors import person_bgr as id_colour
    from closecap.viz.overlay2d import draw_tracks

    kp = np.zeros((23, 3))
    kp[[5, 7, 9], :2] = [[100, 100], [100, 200], [100, 300]]
    kp[[5, 7, 9], 2] = 0.9
    k2 = np.zeros((2, 23, 3))
    k2[0] = kp
    person = TrackedPerson(1, np.array([0, -1]), k2, np.zeros((23, 4)))
    other = kp.copy()
    other[:, 0] += 200  # an unassigned detection, drawn grey
    fd = FrameDetections(0, ((Person2D(kp), Person2D(other)), ()))
    img = np.zeros((400, 400, 3), np.uint8)
    out = draw_tracks(img, 0, FrameTracks(0, (person,)), fd)
    assert img.max() == 0  # the input is not modified

    def has(colour, x):
        patch = out[140:160, x - 5 : x + 6].reshape(-1, 3)
        return (patch == np.array(colour)).all(-1).any()

    assert has(id_colour(1), 100) and not has(id_colour(1), 300)
    grey = out[140:160, 295:306].reshape(-1, 3).astype(int)
    assert ((grey[:, 0] > 100) & (grey[:, 0] == grey[:, 1]) & (grey[:, 1] == grey[:, 2])).any()
