"""closecap eval: ground-truth readers, person matching, metrics, identity switches, CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from closecap import cli
from closecap.eval import rigs, synth
from closecap.eval.evaluate import evaluate_run, read_prediction
from closecap.eval.groundtruth import detect_format, read_ground_truth
from closecap.eval.toybody import toy_body_model, write_toy_model
from closecap.io.easymocap import frame_file, read_keypoints3d_frame, write_keypoints3d_frame
from closecap.io.joint_maps import COCO_TO_SHELF12, MARKER_TO_COCO23
from closecap.io.layouts import BODY25_NAMES, to_coco23_table

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
FRAMES = 12


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A small synthetic two-person scene (toy model, 4 views) and closecap run on it."""
    root = tmp_path_factory.mktemp("evalrun")
    write_toy_model(root / "toy.npz")
    model = toy_body_model()
    cams = rigs.select_views(rigs.ring_rig(8), 4)
    scene = synth.procedural_scene(model, cams, frames=FRAMES, seed=3)
    synth.write_scene(scene, synth.render_detections(scene, seed=3), root / "scene", vertices=True)
    out = root / "run"
    args = ["run", "--no-progress", "--keypoints", str(root / "scene" / "keypoints")]
    args += ["--calib", str(root / "scene" / "calib"), "--out", str(out)]
    args += ["--model", str(root / "toy.npz"), "--overlays", "none"]
    assert cli.main(args) == 0
    return out


def _gt_path(run_dir: Path) -> Path:
    return run_dir.parent / "scene" / "gt.npz"


def _write_prediction(out: Path, frames, people: dict[int, np.ndarray]) -> Path:
    """keypoints3d/%06d.json from {id: (F, 23, 3)} COCO23 (NaN = missing joint / absent)."""
    for t, f in enumerate(frames):
        doc = {}
        for pid, k in people.items():
            kt = k[t]
            if not np.isfinite(kt).any():
                continue
            have = np.isfinite(kt).all(-1, keepdims=True)
            doc[pid] = np.concatenate([np.where(have, kt, 0.0), have * 1.0], -1)
        write_keypoints3d_frame(out, int(f), doc)
    return out


def _eval(args: list[str], capsys) -> tuple[int, str, str]:
    rc = cli.main(["eval", *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_eval_synthetic_run(run_dir, tmp_path, capsys):
    out_json = tmp_path / "eval.json"
    rc, printed, _ = _eval(
        [str(run_dir), "--gt", str(_gt_path(run_dir)), "--out", str(out_json)], capsys
    )
    assert rc == 0
    assert "| true person |" in printed and "| mean |" in printed and "PCK@150mm" in printed
    res = json.loads(out_json.read_text())
    assert res["ground_truth"]["format"] == "synth" and res["frames"]["scored"] == FRAMES
    assert len(res["people"]) == 2
    for row in res["people"]:
        assert row["mpjpe"] < 40.0 and row["pa_mpjpe"] <= row["mpjpe"] + 1e-9
        assert row["pck150"] > 0.95 and row["missed"] == 0.0
        assert row["pve"] is not None and row["pve"] < 60.0  # gt.npz has vertices
        assert row["pcp"] is not None and row["pcp"] > 0.9
        assert row["id_switches"] == 0 and row["id_mismatch"] == 0
    assert res["identity"]["switches"] == 0 and res["identity"]["idf1"] == 1.0
    assert res["mean"]["mpjpe"] == pytest.approx(np.mean([r["mpjpe"] for r in res["people"]]))


def test_eval_writes_and_reads_own_trc(run_dir, capsys):
    """The export stage's TRC files, read as ground truth, give back the run (~0 mm)."""
    assert sorted(p.name for p in (run_dir / "trc").glob("*.trc")) == [
        "person_0.trc",
        "person_1.trc",
    ]
    from closecap.export.c3d import c3d_available

    assert len(list((run_dir / "c3d").glob("*.c3d"))) == (2 if c3d_available() else 0)
    res = evaluate_run(read_prediction(run_dir), read_ground_truth(run_dir / "trc"))
    assert [r["pred_id"] for r in res["people"]] == [0, 1]
    assert all(r["mpjpe"] < 1e-3 for r in res["people"])  # mm


def test_shifted_prediction_gives_the_offset(run_dir, tmp_path):
    gt = read_ground_truth(_gt_path(run_dir))
    shift = np.array([0.1, 0.0, 0.0])  # 100 mm
    people = {7: gt.keypoints[:, 0] + shift, 9: gt.keypoints[:, 1] + shift}
    pred = read_prediction(_write_prediction(tmp_path / "p", gt.frames, people))
    res = evaluate_run(pred, gt, pck_mm=(50.0, 150.0))
    assert [r["pred_id"] for r in res["people"]] == [7, 9]
    for r in res["people"]:
        assert r["mpjpe"] == pytest.approx(100.0, abs=1e-6)
        assert r["pa_mpjpe"] == pytest.approx(0.0, abs=1e-6)
        assert r["pck50"] == 0.0 and r["pck150"] == 1.0
    # the real run, shifted: the error grows to about the offset
    base = evaluate_run(read_prediction(run_dir), gt)
    moved = tmp_path / "moved"
    (moved / "keypoints3d").mkdir(parents=True)
    for f in sorted((run_dir / "keypoints3d").glob("*.json")):
        doc = read_keypoints3d_frame(f)
        for k in doc.values():
            k[:, :3] += np.where(k[:, 3:4] > 0, shift, 0.0)
        write_keypoints3d_frame(moved, int(f.stem), doc)
    res = evaluate_run(read_prediction(moved), gt)
    for r, b in zip(res["people"], base["people"], strict=True):
        assert 100.0 - b["mpjpe"] <= r["mpjpe"] <= 100.0 + b["mpjpe"]


def test_identity_switches_and_matching(run_dir, tmp_path):
    gt = read_ground_truth(_gt_path(run_dir))
    a, b = gt.keypoints[:, 0].copy(), gt.keypoints[:, 1].copy()
    a[8:], b[8:] = gt.keypoints[8:, 1], gt.keypoints[8:, 0]  # the ids swap at frame 8
    pred = read_prediction(_write_prediction(tmp_path / "p", gt.frames, {3: a, 4: b}))
    res = evaluate_run(pred, gt)
    assert res["identity"]["switches"] == 2
    assert [r["id_switches"] for r in res["people"]] == [1, 1]
    assert [r["pred_id"] for r in res["people"]] == [3, 4]  # 8 of 12 frames decide
    assert [r["id_mismatch"] for r in res["people"]] == [4, 4]
    assert [r["matched_frames"] for r in res["people"]] == [FRAMES, FRAMES]


def test_missed_frames_and_unmatched_predictions(run_dir, tmp_path):
    gt = read_ground_truth(_gt_path(run_dir))
    a = gt.keypoints[:, 0].copy()
    a[:3] = np.nan  # person 0 not found in 3 frames; person 1 never found
    ghost = gt.keypoints[:, 0] + np.array([5.0, 0, 0])
    pred = read_prediction(_write_prediction(tmp_path / "p", gt.frames, {0: a, 1: ghost}))
    res = evaluate_run(pred, gt)
    r0, r1 = res["people"]
    assert r0["missed"] == pytest.approx(3 / FRAMES) and r0["mpjpe"] == pytest.approx(0, abs=1e-6)
    assert r1["pred_id"] == 1 and r1["mpjpe"] > 4000  # matched, but 5 m away
    assert r0["pcp"] == 0.75 and r1["pcp"] == 0.0  # Shelf protocol: a miss is all wrong
    nobody = read_prediction(_write_prediction(tmp_path / "q", gt.frames, {}))
    res = evaluate_run(nobody, gt)
    assert [r["missed"] for r in res["people"]] == [1.0, 1.0] and res["mean"]["pcp"] == 0.0
    assert res["identity"]["switches"] == 0 and np.isnan(res["mean"]["mpjpe"])


@pytest.mark.needs_data
def test_panoptic_ground_truth_with_frame_offset(tmp_path, capsys):
    folder = DATA / "panoptic" / "160906_band1" / "hdPose3d_stage1_coco19"
    if not folder.is_dir():
        pytest.skip("no Panoptic data")
    assert detect_format(folder) == "panoptic" and detect_format(folder.parent) == "panoptic"
    gt = read_ground_truth(folder)
    assert gt.frames[0] == 168 and len(gt.frames) == 20 and gt.keypoints.shape[1:] == (3, 23, 3)
    run = _write_prediction(
        tmp_path / "run", gt.frames - 168, {i: gt.keypoints[:, i] for i in range(3)}
    )
    rc, _, err = _eval([str(run), "--gt", str(folder)], capsys)
    assert rc == 2 and "\n" not in err.strip() and "--frame-offset" in err
    out_json = tmp_path / "r.json"
    rc, printed, _ = _eval(
        [str(run), "--gt", str(folder), "--frame-offset", "-168", "--out", str(out_json)], capsys
    )
    assert rc == 0, printed
    res = json.loads(out_json.read_text())
    assert res["frames"]["scored"] == 20 and len(res["people"]) == 3
    assert all(r["mpjpe"] == pytest.approx(0.0, abs=1e-6) for r in res["people"])
    assert all(r["pcp"] == 1.0 for r in res["people"])


@pytest.mark.needs_data
def test_shelf_ground_truth_pcp(tmp_path):
    mat = DATA / "shelf_campus_samples" / "shelf_mmpose_subset" / "actorsGT.mat"
    if not mat.is_file():
        pytest.skip("no Shelf data")
    gt = read_ground_truth(mat)
    assert gt.format == "shelf" and gt.space == "shelf14"
    assert gt.keypoints.shape == (3, 4, 14, 3)
    present = np.isfinite(gt.keypoints).all((-1, -2))
    assert present[:, [0, 2]].all() and not present[:, [1, 3]].any()
    # COCO predictions holding the true limb joints: every limb part is right
    people = {}
    for a in (0, 2):
        k = np.full((3, 23, 3), np.nan)
        k[:, list(COCO_TO_SHELF12)] = gt.keypoints[:, a, :12]
        head = gt.keypoints[:, a, 12:].mean(1)
        k[:, 0:5] = head[:, None]
        people[a + 10] = k
    res = evaluate_run(read_prediction(_write_prediction(tmp_path / "p", gt.frames, people)), gt)
    assert [r["gt_id"] for r in res["people"]] == [0, 2]
    assert [r["pred_id"] for r in res["people"]] == [10, 12]
    for r in res["people"]:
        g = r["pcp_groups"]
        assert g["upper_arms"] == g["lower_arms"] == g["upper_legs"] == g["lower_legs"] == 1.0


def test_errors_are_one_line(run_dir, tmp_path, capsys):
    bad = tmp_path / "gt.npz"
    bad.write_bytes(b"not a zip")
    for gt in (bad, tmp_path / "missing.npz", tmp_path / "x.trc"):
        if gt.suffix == ".trc":
            gt.write_text("PathFileType\t4\t(X/Y/Z)\n")
        rc, _, err = _eval([str(run_dir), "--gt", str(gt)], capsys)
        assert rc == 2 and "\n" not in err.strip() and str(gt) in err, err
    odd = tmp_path / "gt.bin"
    odd.write_bytes(b"\x00" * 10)
    rc, _, err = _eval([str(run_dir), "--gt", str(odd)], capsys)
    assert rc == 2 and "unknown format" in err
    rc, _, err = _eval([str(tmp_path), "--gt", str(_gt_path(run_dir))], capsys)
    assert rc == 2 and "keypoints3d" in err and "\n" not in err.strip()
    rc, _, err = _eval([str(run_dir), "--gt", str(_gt_path(run_dir)), "--pck", "x"], capsys)
    assert rc == 2 and "--pck" in err


def test_prediction_from_people_npz(run_dir, tmp_path):
    """Without keypoints3d/, the people/*.npz of the export stage are read."""
    only = tmp_path / "run"
    shutil.copytree(run_dir / "people", only / "people")
    a = read_prediction(run_dir)
    b = read_prediction(only)
    assert b.source == "people" and list(b.ids) == list(a.ids)
    np.testing.assert_allclose(b.keypoints, a.keypoints, atol=1e-9, equal_nan=True)
    assert frame_file(run_dir, "keypoints3d", 0).is_file()


def test_marker_to_coco23_agrees_with_layouts():
    table = to_coco23_table("body25")
    for k, i in enumerate(table):
        assert MARKER_TO_COCO23[BODY25_NAMES[i]] == k
