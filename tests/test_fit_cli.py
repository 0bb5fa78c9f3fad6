import json

import numpy as np
from test_fit_support import make_stick_arrays, make_tracks, ring_cameras, smooth_motion

from closecap import cli
from closecap.cameras import Camera


def _setup(tmp_path):
    from closecap.body import build_model
    from closecap.calib import write_calibration
    from closecap.track.records import write_tracks_frame

    arrays = make_stick_arrays()
    np.savez(tmp_path / "stick.npz", **arrays)
    model = build_model(arrays)
    rig = ring_cameras(4)
    cams = [
        Camera(name=c.name, K=c.K, dist=np.zeros(5), R=c.R, t=c.t, width=1000, height=1000)
        for c in rig
    ]
    write_calibration(cams, tmp_path / "calib", "easymocap")
    rng = np.random.default_rng(0)
    people = {
        0: smooth_motion(rng, 3, [0.2, 0, 0, 0], [0, 0, 0.3], [0.5, 0, 0]),
        1: smooth_motion(rng, 3, [-0.2, 0, 0, 0], [0, 0, 3.0], [-0.5, 0, 0]),
    }
    frames, truth = make_tracks(model, rig, people, rng, noise_px=1.0)
    for ft in frames:
        write_tracks_frame(tmp_path / "tracks", ft, [c.name for c in cams])
    return model, truth


def test_fit_command_writes_easymocap_json(tmp_path, capsys):
    model, truth = _setup(tmp_path)
    out = tmp_path / "fit"
    code = cli.main(
        [
            "fit",
            "--tracks",
            str(tmp_path / "tracks"),
            "--calib",
            str(tmp_path / "calib"),
            "--out",
            str(out),
            "--model",
            str(tmp_path / "stick.npz"),
            "--prior",
            "gaussian",
        ]
    )
    assert code == 0
    assert "person-frames" in capsys.readouterr().out
    smpl = json.loads((out / "smpl" / "000002.json").read_text())
    assert sorted(p["id"] for p in smpl) == [0, 1]
    for p in smpl:
        assert len(p["poses"][0]) == 72 and len(p["shapes"][0]) == 4
        assert len(p["Rh"][0]) == 3 and len(p["Th"][0]) == 3
    k3d = json.loads((out / "keypoints3d" / "000002.json").read_text())
    rows = np.asarray(k3d[0]["keypoints3d"])
    assert rows.shape == (25, 4)
    # BODY_25 row 2 = right shoulder (COCO23 6), metres, close to the truth
    pid = k3d[0]["id"]
    assert np.linalg.norm(rows[2, :3] - truth[pid][2][6]) < 0.03
    assert np.allclose(rows[1, :3], 0.5 * (rows[2, :3] + rows[5, :3]))  # neck
    diag = json.loads((out / "diagnostics" / "000000.json").read_text())
    assert {"reprojection_px", "iterations", "time_ms"} <= set(diag[0])


def test_fit_command_reports_missing_tracks(tmp_path, capsys):
    code = cli.main(
        [
            "fit",
            "--tracks",
            str(tmp_path / "nope"),
            "--calib",
            str(tmp_path),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "closecap: error" in err and "nope" in err
