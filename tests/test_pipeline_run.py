"""closecap run end to end on a synthetic two-person scene, and its reliability cases.

Uses the tiny toy body model (fast) through the real model loader, the real tracker and fitter.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from closecap import cli
from closecap.errors import InputError
from closecap.eval import rigs, synth
from closecap.eval.toybody import toy_body_model, write_toy_model
from closecap.io.easymocap import read_smpl_frame

FRAMES = 24


@pytest.fixture(scope="module")
def toy_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("model") / "toy.npz"
    write_toy_model(path)
    return path


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scene")
    model = toy_body_model()
    cams = rigs.select_views(rigs.ring_rig(8), 4)
    scene = synth.procedural_scene(model, cams, frames=FRAMES, seed=3)
    dets = synth.render_detections(scene, seed=3)
    synth.write_scene(scene, dets, out)
    return out


def _run(args: list[str]) -> int:
    return cli.main(["run", "--no-progress", *args])


def _base(scene: Path, toy: Path, out: Path, keypoints: Path | None = None) -> list[str]:
    return [
        "--keypoints",
        str(keypoints or scene / "keypoints"),
        "--calib",
        str(scene / "calib"),
        "--out",
        str(out),
        "--model",
        str(toy),
        "--overlays",
        "none",
    ]


def _copy_keypoints(scene: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(scene / "keypoints", dst)
    return dst


def _smpl_ids(out: Path, frame: int) -> list[int]:
    return sorted(p.id for p in read_smpl_frame(out / "smpl" / f"{frame:06d}.json", frame).people)


def test_run_writes_every_output(scene_dir, toy_path, tmp_path, capsys):
    out = tmp_path / "out"
    assert _run(_base(scene_dir, toy_path, out)) == 0
    printed = capsys.readouterr().out
    assert "report:" in printed and "fit" in printed and "s/person-frame" in printed
    assert len(list((out / "smpl").glob("*.json"))) == FRAMES
    assert len(list((out / "keypoints3d").glob("*.json"))) == FRAMES
    k3d = json.loads((out / "keypoints3d" / "000005.json").read_text())
    assert len(k3d) == 2 and np.asarray(k3d[0]["keypoints3d"]).shape == (25, 4)
    for name in ("scene.glb", "report.html", "rig.png", "timings.json", "manifest.json"):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / "bvh").iterdir()) == ["person_0.bvh", "person_1.bvh"]
    npz = np.load(out / "people" / "person_0.npz")
    assert npz["poses"].shape[0] == FRAMES and npz["keypoints3d"].shape == (FRAMES, 23, 3)
    # The fitted bodies are where the true ones are (toy model, 4 views, realistic noise).
    gt = np.load(scene_dir / "gt.npz")["keypoints3d"]  # (F, P, 23, 3)
    pred = np.stack(
        [np.load(out / "people" / f"person_{i}.npz")["keypoints3d"] for i in (0, 1)], axis=1
    )
    err = np.linalg.norm(pred[:, :, None] - gt[:, None], axis=-1).mean(-1).mean(0)  # (2, 2)
    best = min(err[0, 0] + err[1, 1], err[0, 1] + err[1, 0]) / 2
    assert best < 0.06, err
    assert not list(out.rglob("*.tmp*"))


def test_rerun_resumes_without_redoing(scene_dir, toy_path, tmp_path):
    out = tmp_path / "out"
    assert _run(_base(scene_dir, toy_path, out) + ["--until", "fit"]) == 0
    before = {p.name: p.stat().st_mtime_ns for p in (out / "smpl").glob("*.json")}
    assert _run(_base(scene_dir, toy_path, out)) == 0
    after = {p.name: p.stat().st_mtime_ns for p in (out / "smpl").glob("*.json")}
    assert before == after  # nothing refitted
    assert (out / "report.html").is_file()
    # --from fit recomputes the fit (files rewritten).
    assert _run(_base(scene_dir, toy_path, out) + ["--from", "fit", "--until", "fit"]) == 0
    again = {p.name: p.stat().st_mtime_ns for p in (out / "smpl").glob("*.json")}
    assert all(again[k] > before[k] for k in before)


def test_kill9_mid_fit_then_resume(scene_dir, toy_path, tmp_path):
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "closecap",
        "run",
        "--no-progress",
        *_base(scene_dir, toy_path, out),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    killed_at = None
    while time.time() < deadline and proc.poll() is None:
        done = len(list((out / "smpl").glob("*.json"))) if (out / "smpl").is_dir() else 0
        if done >= 3:
            os.kill(proc.pid, signal.SIGKILL)
            killed_at = done
            break
        time.sleep(0.02)
    proc.wait()
    if killed_at is None:
        pytest.skip("the run finished before it could be killed (machine too fast)")
    # Finished = recorded in the manifest (a frame written but not yet recorded when the kill
    # came is redone, which is safe: its files are replaced atomically).
    from closecap.pipeline.manifest import Manifest

    done = Manifest(out / "manifest.json").finished("fit")
    finished = {f"{f:06d}.json": (out / "smpl" / f"{f:06d}.json").read_bytes() for f in done}
    assert 0 < len(finished) < FRAMES
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    files = sorted((out / "smpl").glob("*.json"))
    assert len(files) == FRAMES
    for name, data in finished.items():  # finished frames were kept, not redone
        assert (out / "smpl" / name).read_bytes() == data
    for f in files:  # and nothing is half-written
        json.loads(f.read_text())
    assert (out / "report.html").is_file() and not list(out.rglob("*.tmp*"))


def test_second_run_into_same_folder_is_refused(scene_dir, toy_path, tmp_path, capsys):
    from closecap.pipeline.outdir import OutputLock

    out = tmp_path / "out"
    with OutputLock(out):
        code = subprocess.run(
            [
                sys.executable,
                "-m",
                "closecap",
                "run",
                "--no-progress",
                *_base(scene_dir, toy_path, out),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert code.returncode == 2
    assert "another closecap process" in code.stderr and code.stderr.count("\n") == 1
    assert "Traceback" not in code.stderr


def test_output_folder_not_writable(scene_dir, toy_path, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert _run(_base(scene_dir, toy_path, blocker / "out")) == 2
    err = capsys.readouterr().err
    assert "not writable" in err and str(blocker) in err


def test_camera_missing_in_calibration(scene_dir, toy_path, tmp_path, capsys):
    from closecap.calib import read_calibration, write_calibration

    cams = read_calibration(scene_dir / "calib")
    calib = tmp_path / "calib"
    write_calibration(cams[:-1], calib, "easymocap")
    code = _run(
        [
            "--keypoints",
            str(scene_dir / "keypoints"),
            "--calib",
            str(calib),
            "--out",
            str(tmp_path / "out"),
            "--model",
            str(toy_path),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and cams[-1].name in err and err.count("\n") == 1


def test_view_without_detections_for_many_frames(scene_dir, toy_path, tmp_path):
    kp = _copy_keypoints(scene_dir, tmp_path / "kp")
    view = sorted(p for p in kp.iterdir())[1]
    files = sorted(view.glob("*.json"))
    for f in files[4:20]:
        f.write_text(json.dumps({"version": 1.3, "people": []}))
    out = tmp_path / "out"
    assert _run(_base(scene_dir, toy_path, out, kp)) == 0
    assert all(_smpl_ids(out, f) == [0, 1] for f in range(FRAMES))


def test_person_leaving_and_reentering_keeps_identity(scene_dir, toy_path, tmp_path):
    gt_ids = np.load(scene_dir / "gt.npz")["view_ids"]  # (F, V, D) true person per detection
    kp = _copy_keypoints(scene_dir, tmp_path / "kp")
    views = sorted(p for p in kp.iterdir())
    gone = range(8, 14)
    for v, view in enumerate(views):
        for f in gone:
            path = sorted(view.glob("*.json"))[f]
            doc = json.loads(path.read_text())
            doc["people"] = [p for i, p in enumerate(doc["people"]) if gt_ids[f, v, i] != 1]
            path.write_text(json.dumps(doc))
    out = tmp_path / "out"
    assert _run(_base(scene_dir, toy_path, out, kp)) == 0
    assert [len(_smpl_ids(out, f)) for f in gone] == [1] * len(gone)

    def pelvis(frame):
        doc = json.loads((out / "keypoints3d" / f"{frame:06d}.json").read_text())
        return {d["id"]: np.asarray(d["keypoints3d"])[8, :3] for d in doc}

    before, after = pelvis(gone.start - 1), pelvis(gone.stop + 1)
    assert sorted(before) == sorted(after)  # the same two identities come back
    for pid in before:  # and each identity is the same body (people move slowly here)
        assert np.linalg.norm(before[pid] - after[pid]) < 0.3


def test_nan_and_absurd_keypoints_do_not_crash(scene_dir, toy_path, tmp_path):
    kp = _copy_keypoints(scene_dir, tmp_path / "kp")
    view = sorted(kp.iterdir())[0]
    for k, path in enumerate(sorted(view.glob("*.json"))[:10]):
        doc = json.loads(path.read_text())
        for p in doc["people"]:
            flat = p["pose_keypoints_2d"]
            flat[0] = float("nan") if k % 2 else 1e12
            flat[3 * 5 + 1] = -1e9
        path.write_text(json.dumps(doc).replace("NaN", "NaN"))
    out = tmp_path / "out"
    assert _run(_base(scene_dir, toy_path, out, kp)) == 0
    assert len(list((out / "smpl").glob("*.json"))) == FRAMES


def test_more_people_than_two_cameras_can_resolve(toy_path, tmp_path):
    """Four people seen by two cameras: ambiguous; the run completes and reports who it could."""
    model = toy_body_model()
    cams = rigs.select_views(rigs.ring_rig(8), 2)
    a = synth.procedural_scene(model, cams, frames=10, seed=1, distance=0.6)
    b = synth.procedural_scene(model, cams, frames=10, seed=2, distance=0.6)
    people = list(a.people) + [
        synth.transform_motion(p, np.eye(3), np.array([1.2, 0.4, 0])) for p in b.people
    ]
    scene = synth.scene_from_people("crowd", model, cams, people, a.fps)
    synth.write_scene(scene, synth.render_detections(scene, seed=1), tmp_path / "scene")
    out = tmp_path / "out"
    code = _run(
        [
            "--keypoints",
            str(tmp_path / "scene" / "keypoints"),
            "--calib",
            str(tmp_path / "scene" / "calib"),
            "--out",
            str(out),
            "--model",
            str(toy_path),
            "--overlays",
            "none",
        ]
    )
    assert code == 0
    assert len(list((out / "smpl").glob("*.json"))) == 10
    assert (out / "report.html").is_file()


def test_config_file_sets_and_cli_overrides(scene_dir, toy_path, tmp_path):
    from closecap.commands.run import build_config

    cfgf = tmp_path / "c.toml"
    cfgf.write_text(f"""
[input]
keypoints = "{scene_dir / "keypoints"}"
calib = "{scene_dir / "calib"}"
out = "{tmp_path / "o"}"
[track]
mode = "none"
[fit]
sigma_px = 50.0
[export]
meshes = "ply"
""")
    args = cli.build_parser().parse_args(
        ["run", "--config", str(cfgf), "--track-mode", "geometric"]
    )
    cfg = build_config(args)
    assert cfg.track.mode == "geometric" and cfg.fit.robust.sigma_px == 50.0
    assert cfg.export.meshes == "ply" and cfg.keypoints == scene_dir / "keypoints"
    bad = tmp_path / "bad.toml"
    bad.write_text("[fit]\nsigma = 3\n")
    with pytest.raises(Exception) as info:
        build_config(cli.build_parser().parse_args(["run", "--config", str(bad)]))
    assert "sigma" in str(info.value) and "bad.toml" in str(info.value)


def test_fit_section_maps_flat_keys_and_group_tables(tmp_path):
    """[fit]: the flat keys users write (FLAT_KEYS) and [fit.GROUP] tables reach the
    nested FitConfig; a wrong type names the key and the file."""
    from closecap.fit import FitConfig
    from closecap.pipeline.config import apply_fit_section, read_toml

    cfgf = tmp_path / "fit.toml"
    cfgf.write_text(
        "[fit]\ncollision_weight = 0\nview_robust = false\nshape_window = 5\n"
        "[fit.temporal]\npose_weight = 10\n"
    )
    fit = apply_fit_section(FitConfig.for_mode(), read_toml(cfgf)["fit"], cfgf)
    assert fit.contact.weight == 0.0 and isinstance(fit.contact.weight, float)
    assert fit.robust.views is False and fit.shape_window == 5
    assert fit.temporal.pose_weight == 10.0 and fit.temporal.trans_weight == 2.0e4
    assert fit == FitConfig().updated(
        collision_weight=0.0, view_robust=False, shape_window=5, temporal_pose_weight=10.0
    )
    for bad in ("[fit]\njoint_limit_weight = 'x'\n", "[fit]\ncontact = 3\n"):
        cfgf.write_text(bad)
        with pytest.raises(InputError) as info:
            apply_fit_section(FitConfig(), read_toml(cfgf)["fit"], cfgf)
        assert "fit.toml" in str(info.value)


def test_example_config_parses():
    from closecap.commands.run import build_config

    root = Path(__file__).resolve().parents[1]
    cfg = build_config(
        cli.build_parser().parse_args(["run", "--config", str(root / "examples" / "config.toml")])
    )
    assert cfg.videos and cfg.videos[0].is_dir() and cfg.calib.is_file()


def test_bad_frame_range_is_refused_before_any_work(scene_dir, toy_path, tmp_path, capsys):
    out = tmp_path / "out"
    assert _run(_base(scene_dir, toy_path, out) + ["--frames", "5:2"]) == 2
    assert "--frames" in capsys.readouterr().err and not out.exists()


# ---- the output folder: links out of it, one lock and one job for every command -----------
def _cli(args: list[str], timeout: int = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "closecap", *args], capture_output=True, text=True, timeout=timeout
    )


def _listing(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.lstat().st_mtime_ns for p in folder.rglob("*")}


@pytest.fixture(scope="module")
def finished_run(scene_dir, toy_path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("finished") / "out"
    assert _run(_base(scene_dir, toy_path, out) + ["--until", "fit"]) == 0
    return out


def test_symlinked_folder_inside_out_is_written_through_never_cleaned(
    scene_dir, toy_path, tmp_path, caplog
):
    user = tmp_path / "user"
    user.mkdir()
    (user / ".tmp-x").write_text("a user's file")
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine").symlink_to(user, target_is_directory=True)
    with caplog.at_level("WARNING"):
        assert _run(_base(scene_dir, toy_path, out) + ["--until", "fit"]) == 0
        assert _run(_base(scene_dir, toy_path, out) + ["--until", "fit"]) == 0  # resume cleans
    assert (user / ".tmp-x").read_text() == "a user's file"
    warned = [r.getMessage() for r in caplog.records if "outside the output folder" in r.message]
    assert len(warned) == 2 and str(out / "mine") in warned[0] and "\n" not in warned[0]


def test_stale_files_are_removed_only_inside_out(tmp_path):
    from closecap.pipeline.outdir import remove_stale

    out, user = tmp_path / "out", tmp_path / "user"
    (out / "keypoints2d" / "own").mkdir(parents=True)
    user.mkdir()
    (out / "keypoints2d" / "own" / "a_keypoints.json").write_text("{}")
    (user / "b_keypoints.json").write_text("{}")
    (out / "keypoints2d" / "cam").symlink_to(user, target_is_directory=True)
    assert remove_stale((out / "keypoints2d").glob("*/*_keypoints.json"), out) == 1
    assert (user / "b_keypoints.json").is_file()
    assert not (out / "keypoints2d" / "own" / "a_keypoints.json").exists()


def test_fit_into_a_run_folder_is_refused_and_writes_nothing(finished_run, scene_dir, toy_path):
    out = finished_run
    before = _listing(out)
    res = _cli(
        ["fit", "--tracks", str(out / "tracks"), "--calib", str(scene_dir / "calib")]
        + ["--out", str(out), "--mode", "paper", "--model", str(toy_path)]
    )
    assert res.returncode == 2, res.stderr
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.stderr
    assert "closecap run" in res.stderr and str(out) in res.stderr
    assert _listing(out) == before


def test_track_and_synth_into_a_run_folder_are_refused(finished_run, scene_dir):
    out = finished_run
    before = _listing(out)
    for args in (
        ["track", "--keypoints", str(scene_dir / "keypoints"), "--calib", str(scene_dir / "calib")],
        ["synth", "--scene", "procedural", "--model", "toy", "--views", "4", "--frames", "2"],
    ):
        res = _cli([*args, "--out", str(out)])
        assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
        assert "closecap run" in res.stderr
    assert _listing(out) == before


def test_fit_reruns_its_own_job_and_refuses_another(finished_run, scene_dir, toy_path, tmp_path):
    base = ["fit", "--tracks", str(finished_run / "tracks"), "--calib", str(scene_dir / "calib")]
    base += ["--out", str(tmp_path / "fit"), "--model", str(toy_path), "--mode", "paper"]
    assert cli.main(base) == 0
    assert cli.main(base) == 0  # the same job again: allowed
    assert cli.main([*base[:-1], "default"]) == 2  # another job into its folder: refused
    run_args = _base(scene_dir, toy_path, tmp_path / "fit")
    assert _run(run_args) == 2  # and a run into a fit folder too


def test_a_live_holder_refuses_every_command(scene_dir, toy_path, tmp_path, finished_run):
    out = tmp_path / "held"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from pathlib import Path; from closecap.pipeline.outdir import "
            "OutputLock\nwith OutputLock(Path(sys.argv[1]), 'fit'):\n"
            "    print('held', flush=True); sys.stdin.read()",
            str(out),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        before = _listing(out)
        fit = ["fit", "--tracks", str(finished_run / "tracks"), "--calib"]
        fit += [str(scene_dir / "calib"), "--out", str(out), "--model", str(toy_path)]
        track = ["track", "--keypoints", str(scene_dir / "keypoints"), "--calib"]
        track += [str(scene_dir / "calib"), "--out", str(out)]
        for args in (fit, track, ["run", "--no-progress", *_base(scene_dir, toy_path, out)]):
            res = _cli(args)
            assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
            assert f"pid {holder.pid}, closecap fit" in res.stderr
        assert _listing(out) == before
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
