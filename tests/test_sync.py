"""Time offsets between views (closecap.calib.sync, closecap.pipeline.sync, closecap sync)."""

import json

import numpy as np
import pytest

from closecap import cli
from closecap.calib.sync import SyncError, ViewMotion, synchronise
from closecap.calib.sync_cost import epipolar_cost
from closecap.calib.sync_signal import chains, next_person, sample_view
from closecap.errors import InputError
from closecap.eval import rigs
from closecap.eval.occlusion import keypoint_visibility
from closecap.eval.synth import _shifted_keypoints, procedural_scene, render_detections
from closecap.eval.toybody import load_model
from closecap.io.openpose import write_openpose_frame
from closecap.pipeline.sync import (
    SyncedDetections,
    interpolate_people,
    motion_of,
    read_offsets,
    run_sync_of,
)
from closecap.types import Person2D


def _no_occlusion(cam, kp, f):
    return keypoint_visibility(cam, kp, np.full((0, 1, 1), np.inf))


@pytest.fixture(scope="module")
def scene():
    model = load_model("toy")
    return procedural_scene(model, rigs.ring_rig(4), frames=80, seed=1)


def _views(dets, cams, crop=None, fps=30.0):
    out = []
    for v, c in enumerate(cams):
        frames = [fr.views[v] for fr in dets.frames][(int(crop[v]) if crop is not None else 0) :]
        P = max(1, max(len(p) for p in frames))
        xy = np.zeros((len(frames), P, 23, 2))
        cf = np.zeros((len(frames), P, 23))
        for f, people in enumerate(frames):
            for p, person in enumerate(people):
                xy[f, p] = person.keypoints[:, :2]
                cf[f, p] = person.keypoints[:, 2]
        out.append(ViewMotion(c.name, xy, cf, fps))
    return out


@pytest.fixture(scope="module")
def detections(scene):
    return render_detections(scene, seed=2, visibility_fn=_no_occlusion)


@pytest.mark.parametrize("with_calib", [True])
def test_whole_frame_offsets_recovered(scene, detections, with_calib):
    truth = np.array([0, 6, -4, 9])
    s = truth.max() - truth  # view v starts at frame s[v]: frame k shows k - truth[v] of view 0
    views = _views(detections, scene.cams, crop=s)
    res = synchronise(views, scene.cams if with_calib else None, subframe=False)
    assert res.method == ("epipolar" if with_calib else "speed")
    np.testing.assert_array_equal(res.offsets, truth)
    doc = res.as_json()
    assert set(doc) == {"reference", "offsets"} and doc["reference"] == scene.cams[0].name


def test_subframe_offsets_close(scene):
    shift = np.array([0.0, 0.4, -1.7, 2.3])
    dets = render_detections(scene, seed=2, visibility_fn=_no_occlusion, time_shift=shift)
    res = synchronise(_views(dets, scene.cams), scene.cams)
    # 0.30 before each pair's sub-frame cost was taken on one fixed set of frames and
    # instants where the other view shows nobody were left out of its mean
    assert np.abs(res.offsets - shift).max() < 0.15
    assert res.offsets[0] == 0.0
    assert res.pairs and all(p.frames > 0 for p in res.pairs)


def test_epipolar_cost_skips_instants_without_people_in_the_other_view():
    """A frame where view j shows nobody (the end of its video, a missed frame) adds
    nothing: counted at the truncation, it made the cost jump as offsets moved it in and out."""
    K = 17
    rng = np.random.default_rng(0)
    xa = rng.uniform(100, 900, (3, 1, K, 2))
    ca = np.ones((3, 1, K))
    Fm = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # same rows: y_a = y_b
    xb = xa + np.array([3.0, 2.0])  # 2 px off the epipolar line everywhere
    cb = np.ones((3, 1, K))
    cb[2] = 0.0  # nobody in view j at the last instant
    cost, n = epipolar_cost(Fm, xa, ca, xb, cb, 50.0)
    assert n == 2
    assert cost == pytest.approx(2.0)


def test_subframe_offsets_with_other_frame_rates():
    """A 60 fps scene; views 1 and 3 keep every other frame (30 fps, offsets in their frames)."""
    model = load_model("toy")
    sc = procedural_scene(model, rigs.ring_rig(4), frames=120, fps=60.0, seed=1)
    shift = np.array([0.0, 1.3, -3.4, 4.5])  # frames of the 60 fps scene
    dets = render_detections(sc, seed=2, visibility_fn=_no_occlusion, time_shift=shift)
    views, truth = [], shift.copy()
    for v, c in enumerate(sc.cams):
        per = [fr.views[v] for fr in dets.frames]
        if v % 2:
            views.append(motion_of(c.name, per[::2], 30.0))
            truth[v] = shift[v] / 2
        else:
            views.append(motion_of(c.name, per, 60.0))
    res = synchronise(views, sc.cams)
    assert np.abs(res.offsets - truth).max() < 0.5
    whole = synchronise(views, sc.cams, subframe=False)
    np.testing.assert_array_equal(whole.offsets, np.round(whole.offsets))
    assert np.abs(whole.offsets - truth).max() <= 1.0


def test_time_shift_is_a_crop(scene):
    """A whole-frame time shift in synth is the same scene a few frames later."""
    kp = scene.keypoints3d
    moved, _ = _shifted_keypoints(kp, 10 - 3.0)
    np.testing.assert_allclose(moved, kp[7])
    half, _ = _shifted_keypoints(kp, 7.5)
    np.testing.assert_allclose(half, 0.5 * (kp[7] + kp[8]))
    assert np.isnan(_shifted_keypoints(kp, -1.0)[0]).all()


def test_sampling_follows_a_steady_motion():
    F, K = 20, 17
    t = np.arange(F, dtype=float)
    xy = np.zeros((F, 1, K, 2))
    xy[..., 0] = 100 + 5 * t[:, None, None]
    xy[..., 1] = 300 + 20 * np.arange(K)
    conf = np.ones((F, 1, K))
    view = ViewMotion("a", xy, conf, 30.0)
    links = chains(next_person(view), 3)
    at = np.array([0.0, 3.25, 10.5, 18.9])
    out, c = sample_view(xy, conf, links, at)
    np.testing.assert_allclose(
        out[:, 0, :, 0], 100 + 5 * at[:, None] + 0 * out[:, 0, :, 0], atol=1e-9
    )
    assert (c > 0).all()


def test_static_people_are_too_little_motion():
    F, K = 40, 17
    rng = np.random.default_rng(0)
    base = rng.uniform(100, 900, (1, 1, K, 2))
    views = [
        ViewMotion(
            n, np.repeat(base, F, 0) + rng.normal(0, 0.01, (F, 1, K, 2)), np.ones((F, 1, K)), 30.0
        )
        for n in ("a", "b")
    ]
    with pytest.raises(SyncError, match="too little motion"):
        synchronise(views)


def _person(x):
    kp = np.zeros((17, 3))
    kp[:, 0] = x + np.arange(17) * 10
    kp[:, 1] = 200 + np.arange(17) * 20
    kp[:, 2] = 0.9
    return Person2D(kp)


def test_interpolated_people_pair_by_keypoints():
    a = (_person(100), _person(600))
    b = (_person(610), _person(110))
    mid = interpolate_people(a, b, 0.5)
    xs = sorted(p.keypoints[0, 0] for p in mid)
    assert xs == pytest.approx([105, 605])
    assert interpolate_people(a, b, 0.0) == a


def test_synced_detections_take_each_views_frames():
    sync = run_sync_of(["a", "b"], "a", {"a": 0.0, "b": 2.0}, [30.0, 30.0], [10, 10], "x")
    assert sync.frames() == range(0, 8)
    src = SyncedDetections(sync, lambda v, k: (_person(100 * v + k),))
    fr = src[3]
    assert fr.frame == 3
    assert fr.views[0][0].keypoints[0, 0] == 3 and fr.views[1][0].keypoints[0, 0] == 105
    half = run_sync_of(["a", "b"], "a", {"a": 0.0, "b": 0.5}, [30.0, 30.0], [10, 10], "x")
    src = SyncedDetections(half, lambda v, k: (_person(100 * v + k),))
    assert src[2].views[1][0].keypoints[0, 0] == pytest.approx(102.5)


def test_other_frame_rates():
    sync = run_sync_of(["a", "b"], "a", {"a": 0.0, "b": 1.0}, [30.0, 60.0], [10, 30], "x")
    assert sync.view_time(1, 4) == 9.0
    assert sync.frames() == range(0, 10)


def test_offsets_longer_than_the_videos():
    with pytest.raises(InputError, match="longer than the videos"):
        run_sync_of(["a", "b"], "a", {"a": 0.0, "b": 40.0}, [30.0, 30.0], [30, 30], "off.json")


@pytest.mark.parametrize(
    "doc, message",
    [
        ("{not json", "not a readable JSON"),
        ('{"reference": "a"}', "not an offsets file"),
        ('{"reference": "a", "offsets": {"a": 0, "b": 1, "zz": 3}}', "zz, not in this run"),
        ('{"reference": "a", "offsets": {"a": 0}}', "no offset for view"),
        ('{"reference": "a", "offsets": {"a": 1, "b": 1}}', "not 0"),
        ('{"reference": "a", "offsets": {"a": 0, "b": "x"}}', "not a number"),
    ],
)
def test_bad_offsets_files(tmp_path, doc, message):
    path = tmp_path / "off.json"
    path.write_text(doc)
    with pytest.raises(InputError, match=message):
        read_offsets(path, ["a", "b"])


def _write_keypoints(root, dets, cams, crop):
    for v, cam in enumerate(cams):
        for k, fr in enumerate(dets.frames[crop[v] :]):
            write_openpose_frame(
                root / cam.name / f"{cam.name}_{k:012d}_keypoints.json", list(fr.views[v])
            )


def test_sync_command_writes_offsets(tmp_path, scene, detections, capsys):
    from closecap.eval.synth import write_rig

    truth = np.array([0, 5, -3, 7])
    _write_keypoints(tmp_path / "kp", detections, scene.cams, truth.max() - truth)
    write_rig(scene.cams, tmp_path / "calib")
    out = tmp_path / "offsets.json"
    args = ["sync", "--keypoints", str(tmp_path / "kp"), "--out", str(out), "--whole-frames"]
    assert cli.main(args + ["--calib", str(tmp_path / "calib")]) == 0
    doc = json.loads(out.read_text())
    assert set(doc) == {"reference", "offsets"}
    assert [doc["offsets"][c.name] for c in scene.cams] == truth.tolist()
    capsys.readouterr()
    # bad input: one line, exit 2, nothing written
    bad = tmp_path / "bad.json"
    assert (
        cli.main(["sync", "--keypoints", str(tmp_path / "kp"), "--out", str(bad), "--fps", "1,2"])
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--fps" in err and not bad.exists()


def test_run_refuses_offsets_of_other_views(tmp_path, scene, detections, capsys):
    from closecap.eval.synth import write_rig

    _write_keypoints(tmp_path / "kp", detections, scene.cams, [0, 0, 0, 0])
    write_rig(scene.cams, tmp_path / "calib")
    off = tmp_path / "off.json"
    names = [c.name for c in scene.cams]
    off.write_text(
        json.dumps({"reference": names[0], "offsets": {**{n: 0 for n in names}, "zz": 1}})
    )
    args = ["run", "--keypoints", str(tmp_path / "kp"), "--calib", str(tmp_path / "calib")]
    assert cli.main(args + ["--offsets", str(off), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "zz" in err
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_run_with_auto_offsets_tracks_each_views_frames(tmp_path, scene, detections):
    from closecap.eval.synth import write_rig

    truth = np.array([0, 4, -3, 6])
    _write_keypoints(tmp_path / "kp", detections, scene.cams, truth.max() - truth)
    write_rig(scene.cams, tmp_path / "calib")
    out = tmp_path / "out"
    args = ["run", "--keypoints", str(tmp_path / "kp"), "--calib", str(tmp_path / "calib")]
    assert cli.main(args + ["--offsets", "auto", "--out", str(out), "--until", "track"]) == 0
    doc = json.loads((out / "offsets.json").read_text())
    found = np.array([doc["offsets"][c.name] for c in scene.cams])
    np.testing.assert_array_equal(np.round(found), truth)
    meta = json.loads((out / "manifest.json").read_text())["meta"]
    assert meta["track"]["sync"] == doc
    # frames every view has, in the reference's numbering: 80 - 6 frames of cam01 ...
    assert (out / "tracks").is_dir() and any((out / "tracks").iterdir())


def test_synth_time_shift_needs_one_value_per_view(tmp_path, capsys):
    args = ["synth", "--model", "toy", "--rig", "ring", "--views", "3", "--frames", "4"]
    assert cli.main(args + ["--time-shift", "0,1", "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--time-shift" in err


class _FrameCodedDetector:
    """Returns the synthetic people of the frame whose index is coded in the image."""

    name = "fake"

    def __init__(self, people):
        self.people = people  # view -> frame -> people

    def detect(self, image):
        view = int(round(image[0, 0, 1] / 40.0))
        k = int(round(image[0, 0, 2] / 3.0))
        return list(self.people[view][k])


def test_sync_command_from_videos(tmp_path, scene, detections, monkeypatch):
    import cv2

    from closecap import detect as detect_pkg
    from closecap.eval.synth import write_rig

    truth = np.array([0, 3, -2, 5])
    crop = truth.max() - truth
    people = []
    for v, cam in enumerate(scene.cams):
        frames = [fr.views[v] for fr in detections.frames][crop[v] :]
        people.append(frames)
        (tmp_path / "videos").mkdir(exist_ok=True)
        path = tmp_path / "videos" / f"{cam.name}.avi"
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
        for k in range(len(frames)):
            img = np.zeros((48, 64, 3), np.uint8)
            img[..., 1] = 40 * v
            img[..., 2] = 3 * k
            w.write(img)
        w.release()
    monkeypatch.setattr(detect_pkg, "create_detector", lambda *a, **k: _FrameCodedDetector(people))
    write_rig(scene.cams, tmp_path / "calib")
    out = tmp_path / "offsets.json"
    args = ["sync", "--videos", str(tmp_path / "videos"), "--calib", str(tmp_path / "calib")]
    assert cli.main(args + ["--out", str(out), "--whole-frames"]) == 0
    doc = json.loads(out.read_text())
    assert [doc["offsets"][c.name] for c in scene.cams] == truth.tolist()
