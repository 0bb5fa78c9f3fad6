"""closecap run --rerun FILE.rrd: a Rerun recording of the run (cameras, 2D keypoints by person,
3D skeletons, meshes over the frame timeline), refused up front when it cannot be written."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import pytest

from closecap import cli
from closecap.eval import rigs, synth
from closecap.eval.toybody import toy_body_model, write_toy_model
from closecap.viz import rerun as viz_rerun

FRAMES = 6


def _scene(root: Path) -> list[str]:
    write_toy_model(root / "toy.npz")
    cams = rigs.select_views(rigs.ring_rig(8), 4)
    scene = synth.procedural_scene(toy_body_model(), cams, frames=FRAMES, seed=3)
    synth.write_scene(scene, synth.render_detections(scene, seed=3), root / "scene")
    args = ["run", "--no-progress", "--keypoints", str(root / "scene" / "keypoints")]
    args += ["--calib", str(root / "scene" / "calib"), "--model", str(root / "toy.npz")]
    return args + ["--overlays", "none", "--out", str(root / "run")]


def _contents(path: Path) -> tuple[dict[str, int], dict[str, set[str]]]:
    from rerun.chunk import RrdReader  # noqa: PLC0415 - the optional extra, checked by the caller

    rows: dict[str, int] = defaultdict(int)
    cols: dict[str, set[str]] = defaultdict(set)
    for chunk in RrdReader(path).stream():
        rows[chunk.entity_path] += chunk.num_rows
        cols[chunk.entity_path] |= {n.split(":")[-1] for n in chunk.to_record_batch().schema.names}
    return rows, cols


def test_run_writes_a_recording(tmp_path: Path) -> None:
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (closecap[rerun])")
    rrd = tmp_path / "take.rrd"
    assert cli.main([*_scene(tmp_path), "--rerun", str(rrd)]) == 0
    rows, cols = _contents(rrd)
    cams = [p for p in rows if p.count("/") == 3 and p.startswith("/world/cameras/")]
    assert len(cams) == 4
    assert all({"translation", "mat3x3"} <= cols[c] for c in cams)
    assert all({"image_from_camera", "resolution"} <= cols[f"{c}/image"] for c in cams)
    # 2D keypoints of every view and frame, skeleton and mesh of both people
    assert all(rows[f"{c}/image/keypoints/joints"] == FRAMES for c in cams)
    people = [p for p in rows if p.startswith("/world/people/")]
    people = sorted(p for p in people if p.endswith("/skeleton/joints"))
    assert len(people) == 2
    for p in people:
        base = p.removesuffix("/skeleton/joints")
        assert rows[p] == FRAMES
        assert {"triangle_indices", "vertex_positions"} <= cols[f"{base}/mesh"]
    assert not list(tmp_path.glob(".tmp-*"))


def test_a_finished_run_gets_its_recording_without_redoing_work(tmp_path: Path) -> None:
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (closecap[rerun])")
    args = _scene(tmp_path)
    assert cli.main(args) == 0
    stamp = (tmp_path / "run" / "timings.json").read_bytes()
    rrd = tmp_path / "later.rrd"
    assert cli.main([*args, "--rerun", str(rrd)]) == 0
    assert rrd.is_file() and rrd.stat().st_size > 0
    assert (tmp_path / "run" / "timings.json").read_bytes() == stamp


def test_bad_recording_path_is_refused_before_the_run(tmp_path: Path, capsys) -> None:
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (closecap[rerun])")
    rc = cli.main([*_scene(tmp_path), "--rerun", str(tmp_path / "take.mp4")])
    err = capsys.readouterr().err
    assert rc == 2 and "ending in .rrd" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_missing_rerun_names_the_extra(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(viz_rerun, "rerun_available", lambda: False)
    rc = cli.main([*_scene(tmp_path), "--rerun", str(tmp_path / "take.rrd")])
    err = capsys.readouterr().err
    assert rc == 2 and "closecap[rerun]" in err
    assert not (tmp_path / "run").exists()
