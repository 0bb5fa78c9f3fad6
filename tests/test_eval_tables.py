"""Benchmark scoring on known results, the triangulation baseline and table formatting."""

import numpy as np
import pytest

from closecap.eval import rigs, synth, tables
from closecap.eval.noise import NoiseConfig
from closecap.eval.toybody import toy_body_model


@pytest.fixture(scope="module")
def scene():
    return synth.procedural_scene(toy_body_model(), rigs.ring_rig(4), frames=6, seed=4)


@pytest.fixture(scope="module")
def clean(scene):
    return synth.render_detections(scene, NoiseConfig.clean(), seed=0)


def _truth(scene, offset=0.0, swap_from=None):
    kps, verts = [], []
    for f in range(scene.num_frames):
        vs = scene.vertices(f)
        ids = [0, 1] if swap_from is None or f < swap_from else [1, 0]
        kps.append({ids[p] + 10: scene.keypoints3d[f, p] + offset for p in range(2)})
        verts.append({ids[p] + 10: vs[p] + offset for p in range(2)})
    return tables.RunResult("truth", kps, verts)


def test_evaluate_perfect_offset_and_swapped_results(scene, clean):
    perfect = tables.evaluate(scene, clean, _truth(scene))
    assert perfect["mpjpe"] == pytest.approx(0, abs=1e-9)
    assert perfect["pve"] == pytest.approx(0, abs=1e-9)
    assert perfect["marker_mean"] == pytest.approx(0, abs=1e-9)
    assert perfect["id_switches_3d"] == 0 and perfect["idf1_3d"] == pytest.approx(1)
    assert perfect["miss"] == 0
    off = tables.evaluate(scene, clean, _truth(scene, offset=np.array([0.01, 0, 0])))
    assert off["mpjpe"] == pytest.approx(10.0)
    assert off["pa_mpjpe"] == pytest.approx(0, abs=1e-6)
    assert off["pve"] == pytest.approx(10.0) and off["marker_mean"] == pytest.approx(10.0)
    swapped = tables.evaluate(scene, clean, _truth(scene, swap_from=3))
    assert swapped["mpjpe"] == pytest.approx(0, abs=1e-9)  # matching is per frame
    assert swapped["id_switches_3d"] == 2
    assert swapped["idf1_3d"] == pytest.approx(0.5)
    # a person never predicted is missed
    half = _truth(scene)
    for d in half.keypoints:
        d.pop(11)
    assert tables.evaluate(scene, clean, half)["miss"] == pytest.approx(0.5)


def test_triangulation_baseline_is_exact_on_clean_detections(scene, clean):
    res = tables.triangulation_baseline(scene, clean)
    row = tables.evaluate(scene, clean, res)
    assert row["mpjpe"] < 1.0 and row["miss"] == 0
    noisy = synth.render_detections(scene, NoiseConfig(), seed=0)
    row_n = tables.evaluate(scene, noisy, tables.triangulation_baseline(scene, noisy))
    assert 1.0 < row_n["mpjpe"] < 150.0


def test_tracking_only_pipeline_scores(scene, clean):
    res = tables.run_pipeline(scene, clean, "geometric", fit=False)
    row = tables.evaluate(scene, clean, res)
    assert row["mpjpe"] < 5.0
    assert row["id_switches_3d"] == 0 and row["id_switches_2d"] == 0
    assert row["idf1_2d"] == pytest.approx(1.0)
    assert "t_track" in row


def test_markdown_table_formats_and_skips_missing():
    rows = [
        {"method": "a", "mpjpe": 12.345, "miss": 0.25, "id_switches_3d": 3},
        {"method": "b", "mpjpe": float("nan")},
    ]
    md = tables.markdown_table(rows, "method", "method")
    lines = md.splitlines()
    assert lines[0] == "| method | MPJPE mm | missed | ID sw. 3D |"
    assert lines[2] == "| a | 12.3 | 25.0% | 3 |"
    assert lines[3] == "| b | - | - | - |"
    t = tables.timing_table([{"method": "x", "t_fit": 0.0123}])
    assert "| x | 12.3 |" in t
