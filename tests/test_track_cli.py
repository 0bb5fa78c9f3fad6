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
            write_openpose_frame(kp_dir / cam.name / f"{cam.name}_{fd.frame:012d}_keypoints.json",
                                 fd.views[v], layout="coco23")
    calib = tmp_path / "calib.toml"
    write_calibration(sc.cams, calib, "pose2sim")
    return sc, kp_dir, calib


def test_track_command_writes_per_frame_json(tmp_path, capsys):
    sc, kp_dir, calib = write_scene(tmp_path)
    out = tmp_path / "tracks"
    rc = cli.main(["track", "--keypoints", str(kp_dir), "--calib", str(calib),
                   "--out", str(out)])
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
    rc = cli.main(["track", "--keypoints", str(kp_dir), "--calib", str(tmp_path / "none.toml"),
                   "--out", str(tmp_path / "o")])
    assert rc == 2
    rc = cli.main(["track", "--keypoints", str(kp_dir), "--calib", str(calib),
                   "--out", str(tmp_path / "o"), "--mode", "paper"])
    assert rc == 2
    assert "images" in capsys.readouterr().err
    rc = cli.main(["track", "--keypoints", str(kp_dir), "--calib", str(calib),
                   "--out", str(tmp_path / "o"), "--overlays", str(tmp_path / "ov")])
    assert rc == 2
