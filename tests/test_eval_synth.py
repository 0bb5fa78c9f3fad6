"""Synthetic scenes: geometry, determinism, identities, files; Panoptic skeletons."""

from pathlib import Path

import numpy as np
import pytest

from closecap.cameras import project
from closecap.eval import rigs, synth
from closecap.eval.markers import body_frame
from closecap.eval.noise import NoiseConfig
from closecap.eval.toybody import toy_body_model

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


@pytest.fixture(scope="module")
def toy():
    return toy_body_model()


@pytest.fixture(scope="module")
def scene(toy):
    return synth.procedural_scene(toy, rigs.ring_rig(6), frames=6, seed=2, distance=0.7)


def test_procedural_scene_people_face_each_other_on_the_floor(scene):
    kp = scene.keypoints3d
    assert kp.shape == (6, 2, 23, 3)
    hips = 0.5 * (kp[0, :, 11] + kp[0, :, 12])
    assert np.linalg.norm(hips[0, :2] - hips[1, :2]) == pytest.approx(0.7, abs=0.1)
    fa, fb = body_frame(kp[0, 0])[0], body_frame(kp[0, 1])[0]
    towards = (hips[1] - hips[0]) / np.linalg.norm(hips[1] - hips[0])
    assert fa @ towards > 0.8 and fb @ towards < -0.8
    assert np.nanmin(kp[:, :, 15:, 2]) > -0.02


def test_transform_motion_moves_every_point_rigidly(toy, scene):
    from scipy.spatial.transform import Rotation

    m = scene.people[0].window(0, 2)
    R = Rotation.from_rotvec([0.1, -0.4, 1.0]).as_matrix()
    s = np.array([0.3, -1.0, 0.2])
    a = synth.keypoints_of(toy, m)
    b = synth.keypoints_of(toy, synth.transform_motion(m, R, s))
    np.testing.assert_allclose(b, a @ R.T + s, atol=1e-9)


def test_clean_detections_are_exact_projections_with_true_ids(scene):
    d = synth.render_detections(scene, NoiseConfig.clean(), seed=0)
    kp = scene.keypoints3d
    for f in (0, 5):
        for v, cam in enumerate(scene.cams):
            ids = d.view_ids[f][v]
            people = d.frames[f].views[v]
            assert len(people) == len(ids) == 2
            for p, i in zip(people, ids, strict=True):
                ok = p.keypoints[:, 2] > 0
                np.testing.assert_allclose(
                    p.keypoints[ok, :2], project(cam, kp[f, i])[ok], atol=1e-9
                )
    # occlusion happened somewhere (two people 0.7 m apart, six views around them)
    assert (d.visibility == 2).any() and (d.visibility == 0).mean() > 0.5


def test_noisy_detections_deterministic_and_subset_consistent(scene):
    a = synth.render_detections(scene, NoiseConfig(false_positive_rate=0.5), seed=5)
    b = synth.render_detections(scene, NoiseConfig(false_positive_rate=0.5), seed=5)
    c = synth.render_detections(scene, NoiseConfig(false_positive_rate=0.5), seed=6)

    def flat(d):
        return np.concatenate([p.keypoints.ravel() for fr in d.frames for v in fr.views for p in v])

    np.testing.assert_array_equal(flat(a), flat(b))
    assert flat(a).shape != flat(c).shape or not np.array_equal(flat(a), flat(c))
    # a 2-camera subset rendered alone (with its rig indices) equals the subset of the full
    sub = scene.with_cams([scene.cams[1], scene.cams[4]])
    d_sub = synth.render_detections(
        sub, NoiseConfig(false_positive_rate=0.5), seed=5, camera_index=[1, 4]
    )
    d_cut = synth.subset_detections(a, [1, 4])
    np.testing.assert_array_equal(flat(d_sub), flat(d_cut))
    assert all(
        np.array_equal(x, y)
        for f1, f2 in zip(d_sub.view_ids, d_cut.view_ids, strict=True)
        for x, y in zip(f1, f2, strict=True)
    )


def test_write_scene_round_trip(scene, tmp_path):
    from closecap.io import read_keypoints_dir

    d = synth.render_detections(scene, NoiseConfig(), seed=1)
    synth.write_scene(scene, d, tmp_path, vertices=True, markers=np.arange(38))
    names = [c.name for c in scene.cams]
    src = read_keypoints_dir(tmp_path / "keypoints", names)
    assert src.num_frames == 6
    fr = src[3]
    for v in range(len(names)):
        got = np.array([p.keypoints for p in fr.views[v]])
        want = np.array([p.keypoints for p in d.frames[3].views[v]])
        assert got.shape == want.shape
        np.testing.assert_allclose(
            got[..., :2][want[..., 2] > 0], want[..., :2][want[..., 2] > 0], atol=1e-3
        )
    gt = np.load(tmp_path / "gt.npz")
    np.testing.assert_allclose(gt["keypoints3d"], scene.keypoints3d)
    assert gt["vertices"].shape == (6, 2, scene.model.num_vertices, 3)
    assert gt["view_ids"].shape[:2] == (6, len(names))
    assert (tmp_path / "calib" / "intri.yml").is_file()
    assert (tmp_path / "calib" / "extri.yml").is_file()


def test_synth_cli_writes_a_scene(tmp_path):
    from closecap.cli import main

    rc = main(
        [
            "synth",
            "--scene",
            "procedural",
            "--model",
            "toy",
            "--views",
            "3",
            "--frames",
            "2",
            "--out",
            str(tmp_path / "s"),
        ]
    )
    assert rc == 0
    assert len(list((tmp_path / "s" / "keypoints").iterdir())) == 3
    assert (
        main(
            [
                "synth",
                "--model",
                "toy",
                "--views",
                "13",
                "--frames",
                "2",
                "--out",
                str(tmp_path / "t"),
            ]
        )
        == 2
    )


@pytest.mark.needs_data
def test_panoptic_skeletons_project_into_the_real_rig():
    if not (DATA / "panoptic" / "160906_band1").is_dir():
        pytest.skip("shared data absent")
    from closecap.eval.panoptic import panoptic_scene, panoptic_visibility

    sc = panoptic_scene(DATA, "160906_band1", num_views=6, frames=3)
    assert sc.keypoints3d.shape == (3, 3, 23, 3)
    kp = sc.keypoints3d[0]
    # metres: shoulder width of real people
    sw = np.linalg.norm(kp[:, 5] - kp[:, 6], axis=-1)
    assert np.all((sw > 0.2) & (sw < 0.6))
    assert np.isnan(kp[:, 17:]).all()
    d = synth.render_detections(sc, NoiseConfig.clean(), visibility_fn=panoptic_visibility)
    seen = [len(v) for v in d.frames[0].views]
    assert sum(seen) >= 12  # most of the 3 people in most of the 6 views
    cam = sc.cams[0]
    for p, i in zip(d.frames[0].views[0], d.view_ids[0][0], strict=True):
        ok = p.keypoints[:, 2] > 0
        np.testing.assert_allclose(p.keypoints[ok, :2], project(cam, kp[i])[ok], atol=1e-6)


def test_joints19_to_coco23_units_order_and_missing():
    from closecap.eval.panoptic import joints19_to_coco23

    j = np.zeros((19, 4))
    j[:, 0] = np.arange(19) * 100.0  # x = joints19 index, in cm
    j[:, 3] = 0.5
    j[17, 3] = -1  # rEye missing
    k = joints19_to_coco23(j)
    assert k.shape == (23, 3)
    assert k[0, 0] == pytest.approx(1.0)  # nose = joints19[1], 1 m
    assert k[5, 0] == pytest.approx(3.0)  # left shoulder = joints19[3]
    assert k[16, 0] == pytest.approx(14.0)  # right ankle = joints19[14]
    assert np.isnan(k[2]).all()  # right eye missing
    assert np.isnan(k[17:]).all()  # no feet in joints19


def test_oracle_tracks_and_bench_smoke(scene, monkeypatch):
    from closecap.eval import bench

    d = synth.render_detections(scene, NoiseConfig(), seed=0)
    tr = bench.oracle_tracks(scene, d)
    assert len(tr) == scene.num_frames
    for ft, ids in zip(tr, d.view_ids, strict=True):
        for person in ft.people:
            for v, di in enumerate(person.detection_index):
                if di >= 0:
                    assert ids[v][di] == person.id
    monkeypatch.setattr(bench.rigs, "mhhi_rig", lambda: rigs.ring_rig(4))
    report = bench.run_bench(
        bench.BenchConfig(
            scene="procedural",
            model="toy",
            frames=3,
            views=(2,),
            table2_views=2,
            fit=False,
            panoptic=False,
        )
    )
    assert "## Table 1" in report and "## Table 2" in report and "N. track" in report
    assert "| 2 views: triangulation (true association) |" in report


def test_rig_round_trips_through_the_easymocap_calibration(tmp_path):
    cams = rigs.sparse_rig(3, seed=2)
    synth.write_rig(cams, tmp_path / "calib")
    back = rigs.rig_from_calibration(tmp_path / "calib")
    assert [c.name for c in back] == [c.name for c in cams]
    for a, b in zip(cams, back, strict=True):
        np.testing.assert_allclose(b.K, a.K, atol=1e-6)
        np.testing.assert_allclose(b.R, a.R, atol=1e-6)
        np.testing.assert_allclose(b.center, a.center, atol=1e-6)
        assert (b.width, b.height) == (a.width, a.height)
