"""``closecap run`` as a user runs it (issue #19): frame numbers, camera names, image sizes,
camera subsets, frame rates, tracking settings, snapshots, refits and extensions.

Image input runs through the real frame reader and detect stage with a replaying stand-in
detector (as in test_pipeline_images.py): every image encodes its view and frame in its
first pixels and the stand-in returns that frame's synthetic detections.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap import cli
from closecap.eval import rigs, synth
from closecap.eval.toybody import toy_body_model, write_toy_model
from closecap.io.openpose import read_openpose_frame
from closecap.track.records import read_tracks_frame, track_file

FRAMES = 12


class ReplayDetector:
    name = "replay"

    def __init__(self, scene: Path, views: list[str], scale: float = 1.0):
        self.scene, self.views, self.scale = scene, views, scale

    def detect(self, image):
        v, f = int(image[0, 0, 0]), int(image[0, 1, 0])
        folder = self.scene / "keypoints" / self.views[v]
        people = list(read_openpose_frame(sorted(folder.glob("*.json"))[f]))
        if self.scale == 1.0:
            return people
        import dataclasses

        out = []
        for p in people:
            k = np.array(p.keypoints, float)
            k[:, :2] *= self.scale
            box = None if p.box is None else np.asarray(p.box, float) * self.scale
            out.append(dataclasses.replace(p, keypoints=k, box=box))
        return out


def _write_images(folder: Path, cams, frames: int, scale: float = 1.0, names=None) -> None:
    for v, cam in enumerate(cams):
        d = folder / cam.name
        d.mkdir(parents=True)
        w, h = round(cam.width * scale), round(cam.height * scale)
        for f in range(frames):
            img = np.full((h, w, 3), 90, np.uint8)
            img[0, 0], img[0, 1] = v, f
            name = f"{f:04d}.png" if names is None else names[f]
            cv2.imwrite(str(d / name), img)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("userscene")
    model = toy_body_model()
    cams = rigs.select_views(rigs.ring_rig(8, size=(320, 240)), 4)
    scene = synth.procedural_scene(model, cams, frames=FRAMES, seed=5)
    synth.write_scene(scene, synth.render_detections(scene, seed=5), root / "scene")
    _write_images(root / "images", cams, FRAMES)
    write_toy_model(root / "toy.npz")
    return root, [c.name for c in cams], cams


@pytest.fixture
def replay(monkeypatch, setup):
    root, names, _ = setup
    import closecap.detect as det

    holder = {"scale": 1.0}
    monkeypatch.setattr(
        det,
        "create_detector",
        lambda *a, **k: ReplayDetector(root / "scene", names, holder["scale"]),
    )
    return holder


def _args(root: Path, out: Path, *extra, images: Path | None = None):
    return [
        "run",
        "--no-progress",
        "--images",
        str(images or root / "images"),
        "--calib",
        str(root / "scene" / "calib"),
        "--out",
        str(out),
        "--model",
        str(root / "toy.npz"),
        "--overlays",
        "none",
        *extra,
    ]


def _kp_args(root: Path, out: Path, *extra):
    return [
        "run",
        "--no-progress",
        "--keypoints",
        str(root / "scene" / "keypoints"),
        "--calib",
        str(root / "scene" / "calib"),
        "--out",
        str(out),
        "--model",
        str(root / "toy.npz"),
        "--overlays",
        "none",
        *extra,
    ]


def _frame_error(out: Path, root: Path, frame: int, gt_frame: int) -> float:
    """Mean 3D keypoint distance (m) of the tracks of ``frame`` to the true people of
    ``gt_frame`` (each tracked person to its nearest true one)."""
    gt = np.load(root / "scene" / "gt.npz")["keypoints3d"][gt_frame]  # (P, 23, 3)
    ft = read_tracks_frame(track_file(out / "tracks", frame))
    errs = []
    for p in ft.people:
        k = np.asarray(p.keypoints3d)[:, :3]
        errs.append(min(float(np.linalg.norm(k - g, axis=-1).mean()) for g in gt))
    return float(np.mean(errs)) if errs else np.inf


def _matches_frame(out: Path, root: Path, frame: int) -> bool:
    """The tracks of ``frame`` are closest to the true people of that frame of all frames."""
    errs = [_frame_error(out, root, frame, g) for g in range(FRAMES)]
    return int(np.argmin(errs)) == frame and errs[frame] < 0.2


# ---- 1a: frame numbers are frame numbers everywhere ------------------------------------------
def test_frame_range_keeps_frame_numbers(setup, replay, tmp_path, capsys):
    root, names, _ = setup
    out = tmp_path / "out"
    assert cli.main(_args(root, out, "--frames", "4:9", "--until", "track")) == 0
    assert "frames: 5" in capsys.readouterr().out
    kp = sorted(p.name for p in (out / "keypoints2d" / names[0]).glob("*_keypoints.json"))
    assert kp == [f"{names[0]}_{f:012d}_keypoints.json" for f in range(4, 9)]
    assert sorted(p.name for p in (out / "tracks").glob("tracks_*.json")) == [
        track_file(out / "tracks", f).name for f in range(4, 9)
    ]
    for f in (4, 8):  # frame f's tracks are frame f's people, not those of frame f + 4
        assert _matches_frame(out, root, f)
        assert read_tracks_frame(track_file(out / "tracks", f)).frame == f
    from closecap.pipeline.manifest import Manifest

    assert Manifest(out / "manifest.json").finished("track") == set(range(4, 9))


def test_last_frames_are_tracked(setup, replay, tmp_path, capsys):
    root, _, _ = setup
    out = tmp_path / "out"
    assert cli.main(_args(root, out, "--frames", "9:12", "--until", "track")) == 0
    assert "frames: 3" in capsys.readouterr().out
    assert len(list((out / "tracks").glob("tracks_*.json"))) == 3
    assert _matches_frame(out, root, 11)


def test_frames_past_the_end_is_one_line(setup, replay, tmp_path, capsys):
    root, _, _ = setup
    assert cli.main(_args(root, tmp_path / "out", "--frames", "20:30")) == 2
    err = capsys.readouterr().err
    assert "past the end" in err and "12 frames" in err and "detect_info" not in err
    assert err.count("\n") == 1 and "--frames" in err


def test_fit_and_export_keep_frame_numbers(setup, tmp_path):
    root, _, _ = setup
    out = tmp_path / "out"
    assert cli.main(_kp_args(root, out, "--frames", "6:9", "--fps", "50")) == 0
    assert sorted(p.name for p in (out / "smpl").glob("*.json")) == [
        f"{f:06d}.json" for f in range(6, 9)
    ]
    npz = np.load(out / "people" / "person_0.npz")
    assert list(npz["frames"]) == [6, 7, 8]
    assert float(npz["fps"]) == 50.0  # --fps: the exports' frame rate
    bvh = (out / "bvh" / "person_0.bvh").read_text()
    assert "Frame Time: 0.02" in bvh


# ---- 1b: files matched to cameras by name --------------------------------------------------
def test_view_files_are_matched_by_name(setup, tmp_path):
    from closecap.pipeline.config import RunConfig
    from closecap.pipeline.inputs import view_paths

    _, names, _ = setup
    files = []
    for n in names:
        files.append(tmp_path / f"{n}.mp4")
        files[-1].write_bytes(b"")
    shuffled = [files[1], files[0], files[3], files[2]]
    cfg = RunConfig(out=tmp_path / "out", calib=tmp_path, videos=tuple(shuffled))
    assert view_paths(cfg, names) == files


def test_view_files_that_match_no_camera_are_refused(setup, tmp_path, capsys):
    root, names, _ = setup
    imgs = tmp_path / "imgs"
    shutil.copytree(root / "images", imgs)
    (imgs / names[0]).rename(imgs / "elsewhere")
    given = [str(imgs / "elsewhere"), *(str(imgs / n) for n in names[1:])]
    args = _args(root, tmp_path / "out")
    i = args.index("--images")
    args[i + 1 : i + 2] = given
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "elsewhere" in err and names[0] in err and err.count("\n") == 1


def test_shuffled_image_folders_give_each_camera_its_own(setup, replay, tmp_path):
    root, names, _ = setup
    args = _args(root, tmp_path / "out", "--frames", "0:2", "--until", "track")
    i = args.index("--images")
    order = [names[2], names[0], names[3], names[1]]
    args[i + 1 : i + 2] = [str(root / "images" / n) for n in order]
    assert cli.main(args) == 0
    assert _matches_frame(tmp_path / "out", root, 1)


def test_missing_input_says_not_found(setup, tmp_path, capsys):
    root, _, _ = setup
    args = _args(root, tmp_path / "out")
    i = args.index("--images")
    args[i : i + 2] = ["--videos", str(tmp_path / "nonexistent")]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "not found" in err and "nonexistent" in err and "calibrated cameras" not in err


# ---- 1c: image size against the calibration; why nobody was found --------------------------
def test_half_resolution_images_scale_the_intrinsics(setup, replay, tmp_path, caplog):
    root, _, cams = setup
    _write_images(tmp_path / "half", cams, 3, scale=0.5)
    replay["scale"] = 0.5
    out = tmp_path / "out"
    with caplog.at_level(logging.WARNING):
        assert cli.main(_args(root, out, "--until", "track", images=tmp_path / "half")) == 0
    assert "intrinsics are scaled by 0.5" in caplog.text
    assert _matches_frame(out, root, 2)


def test_images_of_another_size_are_refused(setup, replay, tmp_path, capsys):
    root, names, cams = setup
    _write_images(tmp_path / "odd", cams, 2, scale=0.5)
    bad = tmp_path / "odd" / names[1]
    for p in bad.iterdir():
        cv2.imwrite(str(p), np.zeros((100, 77, 3), np.uint8))
    assert cli.main(_args(root, tmp_path / "out", images=tmp_path / "odd")) == 2
    err = capsys.readouterr().err
    assert "77x100" in err and names[1] in err and err.count("\n") == 1


def test_nobody_associated_says_why(setup, tmp_path, capsys):
    from closecap.calib import read_calibration, write_calibration

    root, _, _ = setup
    cams = read_calibration(root / "scene" / "calib")
    # Cameras 1-3 turned about their optical axes (centres kept): the detections no longer
    # agree with the calibration's geometry.
    import dataclasses

    swapped = [cams[0]]
    for i, cam in enumerate(cams[1:], 1):
        a = np.radians(50.0 * i)
        Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        swapped.append(dataclasses.replace(cam, R=Rz @ cam.R, t=Rz @ cam.t))
    calib = tmp_path / "calib"
    write_calibration(swapped, calib, "easymocap")
    args = _kp_args(root, tmp_path / "out", "--frames", "0:2")
    args[args.index("--calib") + 1] = str(calib)
    assert cli.main(args) == 0
    printed = capsys.readouterr().out
    assert "people: none" in printed
    assert "why:" in printed and "epipolar_threshold" in printed


# ---- 2: messages -----------------------------------------------------------------------------
def test_uneven_keypoints_hint_names_a_run_option(setup, tmp_path, capsys):
    root, names, _ = setup
    kp = tmp_path / "kp"
    shutil.copytree(root / "scene" / "keypoints", kp)
    sorted((kp / names[1]).glob("*.json"))[-1].unlink()
    args = _kp_args(root, tmp_path / "out")
    args[args.index("--keypoints") + 1] = str(kp)
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "--allow-truncate" in err and "--allow-uneven" not in err and err.count("\n") == 1


def test_synth_data_scene_names_data_root(tmp_path, capsys):
    code = cli.main(
        ["synth", "--scene", "salsa", "--data-root", str(tmp_path), "--out", str(tmp_path / "s")]
    )
    err = capsys.readouterr().err
    assert code == 2 and "--data-root" in err and err.count("\n") == 1


# ---- 3: camera subsets, tracking settings, snapshots -----------------------------------------
def test_cameras_picks_part_of_the_calibration(setup, replay, tmp_path, capsys):
    root, names, _ = setup
    imgs = tmp_path / "imgs"
    shutil.copytree(root / "images", imgs)
    shutil.rmtree(imgs / names[3])
    out = tmp_path / "out"
    assert cli.main(_args(root, out, "--frames", "0:2", "--until", "track", images=imgs)) == 2
    assert "--cameras" in capsys.readouterr().err
    extra = ["--frames", "0:2", "--until", "track", "--cameras", *names[:3]]
    assert cli.main(_args(root, out, *extra, images=imgs)) == 0
    assert json.loads(track_file(out / "tracks", 1).read_text())["views"] == names[:3]
    assert cli.main(_args(root, tmp_path / "o2", "--cameras", "nope", images=imgs)) == 2
    assert "nope" in capsys.readouterr().err


def test_tracking_settings_on_the_command_line(setup, tmp_path):
    root, _, _ = setup
    out = tmp_path / "out"
    extra = ["--frames", "0:2", "--until", "track", "--min-views-new", "4"]
    extra += ["--confirm-frames", "1", "--num-people", "2", "--min-views", "3"]
    extra += ["--volume", "-9", "-9", "-9", "9", "9", "9"]
    assert cli.main(_kp_args(root, out, *extra)) == 0
    track = json.loads((out / "manifest.json").read_text())["meta"]["track"]
    assert track["min_views_new"] == 4 and track["confirm_frames"] == 1
    assert track["num_people"] == 2 and track["min_views"] == 3
    assert track["volume"] == [-9, -9, -9, 9, 9, 9]
    assert cli.main(_kp_args(root, tmp_path / "o2", "--confirm-frames", "0")) == 2


def test_snapshots_are_detected_and_fitted_apart(setup, replay, tmp_path, caplog):
    root, _, cams = setup
    names = [f"snap_{n:08d}.png" for n in (4500, 5514, 6859)]
    _write_images(tmp_path / "snaps", cams, 3, names=names)
    out = tmp_path / "out"
    with caplog.at_level(logging.INFO):
        assert cli.main(_args(root, out, "--until", "fit", images=tmp_path / "snaps")) == 0
    assert "snapshots" in caplog.text
    meta = json.loads((out / "manifest.json").read_text())["meta"]
    assert meta["track"]["confirm_frames"] == 1
    assert len(list((out / "smpl").glob("*.json"))) == 3


def test_segment_starts():
    from closecap.pipeline.inputs import segment_starts

    assert segment_starts(None, range(5)) == set()
    assert segment_starts([0, 1, 2, 10, 11], range(5)) == {3}
    assert segment_starts([0, 1, 2, 10, 11], range(3, 5)) == set()
    assert segment_starts([4500, 5514, 6859], range(3)) == {1, 2}


# ---- 4: refit and extend in place ------------------------------------------------------------
def _mtimes(folder: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in folder.glob("*.json")}


def test_refit_with_other_settings_keeps_tracks(setup, tmp_path, capsys):
    root, _, _ = setup
    out = tmp_path / "out"
    assert cli.main(_kp_args(root, out, "--frames", "0:3", "--until", "fit")) == 0
    tracks = _mtimes(out / "tracks")
    fits = _mtimes(out / "smpl")
    capsys.readouterr()
    paper = ["--frames", "0:3", "--until", "fit", "--fit-mode", "paper"]
    assert cli.main(_kp_args(root, out, *paper)) == 2  # the fit would mix two settings
    err = capsys.readouterr().err
    assert "--from fit" in err and err.count("\n") == 1
    assert cli.main(_kp_args(root, out, *paper, "--from", "fit")) == 0
    assert _mtimes(out / "tracks") == tracks  # kept
    assert all(v > fits[k] for k, v in _mtimes(out / "smpl").items())  # refitted
    retrack = ["--frames", "0:3", "--until", "fit", "--min-views-new", "4"]
    assert cli.main(_kp_args(root, out, *retrack, "--fit-mode", "paper")) == 2
    assert "--from track" in capsys.readouterr().err


def test_extending_a_finished_run_reuses_it(setup, tmp_path):
    root, _, _ = setup
    out = tmp_path / "out"
    assert cli.main(_kp_args(root, out, "--frames", "0:3", "--until", "fit")) == 0
    before = _mtimes(out / "smpl")
    tracks = _mtimes(out / "tracks")
    assert cli.main(_kp_args(root, out, "--frames", "0:5", "--until", "fit")) == 0
    after = _mtimes(out / "smpl")
    assert len(after) == 5 and all(after[k] == v for k, v in before.items())
    assert all(_mtimes(out / "tracks")[k] == v for k, v in tracks.items())


def test_rerun_of_a_finished_run_keeps_its_timings(setup, tmp_path, capsys):
    root, _, _ = setup
    out = tmp_path / "out"
    assert cli.main(_kp_args(root, out, "--frames", "0:3")) == 0
    first = json.loads((out / "timings.json").read_text())
    printed = capsys.readouterr().out
    drawn = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.suffix in (".png", ".html")}
    assert drawn
    assert cli.main(_kp_args(root, out, "--frames", "0:3")) == 0
    again = json.loads((out / "timings.json").read_text())
    assert again == first  # not overwritten with the nothing this rerun did (nan per frame)
    assert {p: p.stat().st_mtime_ns for p in drawn} == drawn  # nothing redrawn
    assert capsys.readouterr().out == printed  # the same people, outputs and report


# ---- 3/5: --cameras on the stage commands; calib show writes only when asked ----------------
def test_track_and_fit_commands_take_cameras(setup, tmp_path, capsys):
    root, names, _ = setup
    kp = tmp_path / "kp"
    for n in names[:3]:
        shutil.copytree(root / "scene" / "keypoints" / n, kp / n)
    calib = str(root / "scene" / "calib")
    base = ["track", "--keypoints", str(kp), "--calib", calib, "--out", str(tmp_path / "t")]
    assert cli.main(base) == 2  # four calibrated cameras, three keypoint views
    assert cli.main([*base, "--cameras", *names[:3]]) == 0
    assert json.loads((tmp_path / "t" / "tracks_000000.json").read_text())["views"] == names[:3]
    fit = ["fit", "--tracks", str(tmp_path / "t"), "--calib", calib, "--out", str(tmp_path / "f")]
    fit += ["--model", str(root / "toy.npz"), "--cameras", names[3]]
    assert cli.main(fit) == 2  # the tracks' views are not among the cameras given
    assert names[0] in capsys.readouterr().err


def test_detect_command_takes_cameras(setup, replay, tmp_path):
    root, names, _ = setup
    out = tmp_path / "kp"
    args = ["detect", "--images", str(root / "images"), "--out", str(out), "--no-progress"]
    assert cli.main([*args, "--frames", "0:2", "--cameras", names[1], names[2]]) == 0
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted(names[1:3])


def test_calib_show_writes_a_picture_only_when_asked(setup, tmp_path, monkeypatch, capsys):
    root, _, _ = setup
    monkeypatch.chdir(tmp_path)
    calib = root / "scene" / "calib"
    assert cli.main(["calib", "show", str(calib)]) == 0
    assert not list(tmp_path.iterdir())  # nothing written into the current folder
    assert cli.main(["calib", "show", str(calib), "--out", str(tmp_path / "o")]) == 0
    assert list((tmp_path / "o").glob("*_rig.png"))


def test_rerun_from_images_keeps_the_detect_time(setup, replay, tmp_path):
    root, _, _ = setup
    out = tmp_path / "out"
    args = _args(root, out, "--frames", "0:2", "--until", "track")
    assert cli.main(args) == 0
    first = json.loads((out / "timings.json").read_text())
    assert cli.main(args) == 0  # detects nothing: its time is the first run's, not nan/frame
    assert json.loads((out / "timings.json").read_text()) == first


def test_progress_lines_without_a_terminal(setup, tmp_path, caplog, monkeypatch):
    import closecap.pipeline.run as run_mod

    root, _, _ = setup
    monkeypatch.setattr(run_mod, "LOG_EVERY", 2)
    with caplog.at_level(logging.INFO):
        code = cli.main(_kp_args(root, tmp_path / "out", "--frames", "0:5", "--until", "track"))
    assert code == 0
    assert "track: 5 frames" in caplog.text and "track: 2/5 frames" in caplog.text
    assert "left" in caplog.text and "track: done, 5 frames" in caplog.text
