"""``closecap run --refine-calib``: the given rig refined on the tracked people
(closecap.pipeline.refine): a perturbed camera recovered on a synthetic scene, an exact rig
left as given, the gauge (the given world frame), the command line and the written files."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap import cli
from closecap.calib import read_calibration, write_calibration
from closecap.cameras import Camera, project
from closecap.commands.run import build_config
from closecap.errors import InputError
from closecap.eval import rigs, synth
from closecap.eval.toybody import toy_body_model, write_toy_model
from closecap.pipeline.refine import (
    REFINED_JSON,
    moved_by,
    refine_frames,
    refine_rig,
    similarity_to_given,
)
from closecap.types import FrameTracks, TrackedPerson

# COCO-17 standing pose (x right, y forward, z up), metres
POSE = np.array(
    [
        [0.00, 0.08, 1.60],
        [-0.03, 0.07, 1.63],
        [0.03, 0.07, 1.63],
        [-0.07, 0.02, 1.61],
        [0.07, 0.02, 1.61],
        [-0.18, 0.0, 1.42],
        [0.18, 0.0, 1.42],
        [-0.22, 0.02, 1.15],
        [0.22, 0.02, 1.15],
        [-0.24, 0.06, 0.92],
        [0.24, 0.06, 0.92],
        [-0.10, 0.0, 0.87],
        [0.10, 0.0, 0.87],
        [-0.10, 0.02, 0.49],
        [0.10, 0.02, 0.49],
        [-0.10, -0.02, 0.09],
        [0.10, -0.02, 0.09],
    ]
)


def _people(frames: int) -> np.ndarray:
    """(F, 2, 17, 3): two people walking around each other, turning and waving."""
    out = np.zeros((frames, 2, 17, 3))
    for f in range(frames):
        a = 0.05 * f
        for i, (r, h) in enumerate(((0.9, 1.0), (0.6, 0.95))):
            c, s = np.cos(a + i * np.pi), np.sin(a + i * np.pi)
            Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
            p = POSE * h
            p[9:11, 2] += 0.3 * np.sin(0.2 * f + i)  # wrists up and down
            out[f, i] = p @ Rz.T + [r * c, r * s, 0]
    return out


def _tracks(cams, frames=60, noise_px=1.0, seed=0) -> list[FrameTracks]:
    """Tracked frames of :func:`_people` seen by ``cams`` (detections with Gaussian noise;
    the tracker's triangulation stood in for by the truth plus 1 cm of noise)."""
    rng = np.random.default_rng(seed)
    X = _people(frames)
    out = []
    for f in range(frames):
        people = []
        for i in range(X.shape[1]):
            k2 = np.zeros((len(cams), 23, 3))
            for v, c in enumerate(cams):
                k2[v, :17, :2] = project(c, X[f, i]) + rng.normal(0, noise_px, (17, 2))
                k2[v, :17, 2] = rng.uniform(0.5, 1.0, 17)
            k3 = np.zeros((23, 4))
            k3[:17, :3] = X[f, i] + rng.normal(0, 0.01, (17, 3))
            k3[:17, 3] = 1.0
            people.append(TrackedPerson(i, np.zeros(len(cams), int), k2, k3))
        out.append(FrameTracks(f, tuple(people)))
    return out


def _perturbed(c: Camera, shift_m, rot_deg) -> Camera:
    """``c`` with its centre moved by ``shift_m`` (3,) and turned by ``rot_deg`` about
    its own y axis (it still sees the same scene)."""
    dR = cv2.Rodrigues(np.radians([0.0, rot_deg, 0.0]))[0]
    R = dR @ c.R
    centre = c.center + np.asarray(shift_m, float)
    return Camera(c.name, c.K, c.dist, R, -R @ centre, c.width, c.height, c.model)


def _angle(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a @ b.T) - 1) / 2, -1, 1))))


def test_exact_rig_is_left_as_given():
    cams = rigs.ring_rig(4, radius=4.0)
    res = refine_rig(cams, _tracks(cams))
    assert not res.accepted and "rig kept as given" in res.reason
    assert res.cameras == tuple(cams)  # the very cameras given
    # the adjustment itself (not used) moves the cameras by the noise only: about a
    # millimetre and a few hundredths of a degree at 1 px
    for a, b in zip(res.refined, cams, strict=True):
        assert np.linalg.norm(a.center - b.center) < 3e-3
        assert _angle(a.R, b.R) < 0.05


def test_perturbed_camera_is_recovered():
    true = rigs.ring_rig(4, radius=4.0)
    given = list(true)
    given[2] = _perturbed(true[2], [0.06, -0.04, 0.03], 2.0)
    tracks = _tracks(true)  # the people as the true cameras see them
    res = refine_rig(given, tracks)
    assert res.accepted and res.after_px < 0.5 * res.before_px
    moved = res.moves[2]
    assert moved.centre_m > 0.03 and moved.rotation_deg > 1.5
    assert moved.after_px < 2.0 < moved.before_px
    # up to the gauge (the similarity to the given centres, one of them 8 cm off) the
    # refined rig is the true one
    s, Rs, tr = similarity_to_given(res.cameras, true)
    back = moved_by(res.cameras, s, Rs, tr)
    for a, b in zip(back, true, strict=True):
        assert np.linalg.norm(a.center - b.center) < 0.005
        assert _angle(a.R, b.R) < 0.1
    # and the world keeps the given frame: origin, axes and scale within the pull of the
    # one wrong centre (8 cm over 4 cameras)
    assert abs(s - 1) < 0.02 and np.linalg.norm(tr) < 0.05


def test_held_view_keeps_its_given_pose():
    true = rigs.ring_rig(4, radius=4.0)
    given = list(true)
    given[1] = _perturbed(true[1], [0.05, 0.0, 0.0], 1.5)
    res = refine_rig(given, _tracks(true), use_views=[0, 2, 3], min_gain=0.0)
    assert res.cameras[1] is given[1] and res.moves[1].observations == 0
    assert res.moves[1].centre_m == 0.0


def test_two_camera_gauge_keeps_the_first_camera_and_the_baseline():
    true = rigs.ring_rig(4, radius=4.0)[:2]
    given = [true[0], _perturbed(true[1], [0.0, 0.0, 0.05], 1.0)]
    res = refine_rig(given, _tracks(true), min_gain=0.0)
    a, b = res.refined
    assert np.allclose(a.R, given[0].R, atol=1e-9) and np.allclose(a.t, given[0].t, atol=1e-9)
    base = np.linalg.norm(given[1].center - given[0].center)
    assert np.linalg.norm(b.center - a.center) == pytest.approx(base, rel=1e-9)


def test_too_few_points_refines_nothing():
    cams = rigs.ring_rig(4)
    res = refine_rig(cams, _tracks(cams, frames=1))
    assert not res.accepted and "too few" in res.reason and res.cameras == tuple(cams)
    # nothing measured: nulls, not NaN (a run with nobody to refine on wrote invalid JSON)
    doc = json.loads(json.dumps(res.as_json(), allow_nan=False))
    assert doc["median_error_px"] == {"before": None, "after": None}


def test_long_takes_use_blocks_spread_over_the_take():
    assert refine_frames(range(10, 50), 300) == [range(10, 50)]
    blocks = refine_frames(range(0, 10_000), 300)
    assert sum(len(b) for b in blocks) == 300 and blocks[0].start == 0
    assert blocks[-1].stop == 10_000 and all(len(b) == 30 for b in blocks)


# ---- the command line -------------------------------------------------------------------
@pytest.fixture(scope="module")
def toy_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("model") / "toy.npz"
    write_toy_model(path)
    return path


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scene")
    cams = rigs.select_views(rigs.ring_rig(8), 4)
    scene = synth.procedural_scene(toy_body_model(), cams, frames=30, seed=3)
    synth.write_scene(scene, synth.render_detections(scene, seed=3), out)
    return out


def _run(scene: Path, toy: Path, calib: Path, out: Path, *extra: str) -> int:
    return cli.main(
        [
            "run",
            "--no-progress",
            "--keypoints",
            str(scene / "keypoints"),
            "--calib",
            str(calib),
            "--out",
            str(out),
            "--model",
            str(toy),
            "--overlays",
            "none",
            *extra,
        ]
    )


def test_run_refines_a_perturbed_calibration(scene_dir, toy_path, tmp_path):
    cams = read_calibration(scene_dir / "calib")
    bad = list(cams)
    bad[1] = _perturbed(cams[1], [0.05, 0.03, 0.0], 1.5)
    write_calibration(bad, tmp_path / "bad")
    out = tmp_path / "out"
    assert _run(scene_dir, toy_path, tmp_path / "bad", out, "--refine-calib") == 0
    doc = json.loads((out / REFINED_JSON).read_text())
    assert doc["accepted"] and doc["file"] == "calibration_refined"
    assert doc["cameras"][1]["centre_moved_cm"] > 3.0
    refined = read_calibration(out / "calibration_refined")  # EasyMocap in, EasyMocap out
    assert np.linalg.norm(refined[1].center - cams[1].center) < 0.03
    timings = {r["stage"] for r in json.loads((out / "timings.json").read_text())}
    assert "refine" in timings
    assert "refined on the people" in (out / "report.html").read_text()
    # a rerun keeps the refinement (nothing is redone)
    assert _run(scene_dir, toy_path, tmp_path / "bad", out, "--refine-calib") == 0
    assert json.loads((out / REFINED_JSON).read_text()) == doc


def test_run_keeps_an_exact_calibration(scene_dir, toy_path, tmp_path):
    out = tmp_path / "out"
    assert _run(scene_dir, toy_path, scene_dir / "calib", out, "--refine-calib") == 0
    doc = json.loads((out / REFINED_JSON).read_text())
    assert not doc["accepted"] and doc["file"] is None
    assert not (out / "calibration_refined").exists()
    same = tmp_path / "plain"
    assert _run(scene_dir, toy_path, scene_dir / "calib", same, "--no-refine-calib") == 0
    assert not (same / REFINED_JSON).exists()
    for f in ("smpl/000010.json", "keypoints3d/000010.json"):
        assert (out / f).read_text() == (same / f).read_text()


def test_config_section_and_flags(tmp_path):
    base = ["run", "--keypoints", "kp", "--calib", "c.toml", "--out", "o"]
    cfg_file = tmp_path / "run.toml"
    cfg_file.write_text("[calib]\nrefine = true\nmin_gain = 0.1\n")
    parser = cli.build_parser()
    cfg = build_config(parser.parse_args([*base, "--config", str(cfg_file)]))
    assert cfg.refine.refine and cfg.refine.min_gain == 0.1
    cfg = build_config(parser.parse_args([*base, "--config", str(cfg_file), "--no-refine-calib"]))
    assert not cfg.refine.refine
    cfg = build_config(parser.parse_args([*base, "--refine-focal"]))
    assert cfg.refine.refine and cfg.refine.refine_focal
    cfg_file.write_text("[calib]\nrefine = 1.5\n")
    with pytest.raises(InputError, match="refine"):
        build_config(parser.parse_args([*base, "--config", str(cfg_file)]))
    cfg_file.write_text("[calib]\nrefin = true\n")
    with pytest.raises(InputError, match="unknown key"):
        build_config(parser.parse_args([*base, "--config", str(cfg_file)]))
