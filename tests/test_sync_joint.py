"""The joint triangulation cost of the synchronisation (calib.sync_joint)."""

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from closecap.calib import sync as sync_mod
from closecap.calib.sync import synchronise
from closecap.eval import rigs
from closecap.eval.noise import NoiseConfig
from closecap.eval.occlusion import keypoint_visibility
from closecap.eval.synth import procedural_scene, render_detections
from closecap.eval.toybody import load_model
from closecap.pipeline.sync import motion_of

SHIFT = np.array([0.0, 0.4, -1.7, 2.3])


def _no_occlusion(cam, kp, f):
    return keypoint_visibility(cam, kp, np.full((0, 1, 1), np.inf))


@pytest.fixture(scope="module")
def views():
    scene = procedural_scene(load_model("toy"), rigs.ring_rig(4), frames=80, seed=1)
    cfg = dataclasses.replace(
        NoiseConfig(), outlier_rate=0, swap_rate=0, miss_rate=0, false_positive_rate=0
    )
    dets = render_detections(
        scene, noise=cfg, seed=3, visibility_fn=_no_occlusion, time_shift=SHIFT
    )
    out = [
        motion_of(c.name, [fr.views[v] for fr in dets.frames], 30.0)
        for v, c in enumerate(scene.cams)
    ]
    return out, scene.cams


def test_joint_subframe_offsets_close(views):
    """The joint cost over all views, minimised continuously, recovers sub-frame shifts on
    a scene with Gaussian keypoint noise."""
    vs, cams = views
    res = synchronise(vs, cams, joint=True)
    assert np.abs(res.offsets - SHIFT).max() < 0.1
    whole = synchronise(vs, cams, joint=True, subframe=False)
    assert np.array_equal(whole.offsets, np.round(SHIFT))


def test_person_groups_join_each_person_across_all_views(views, monkeypatch):
    """Both people of the scene become one group each, seen by every view."""
    seen = {}
    orig = sync_mod.person_groups

    def spy(*args):
        seen["groups"] = orig(*args)
        return seen["groups"]

    monkeypatch.setattr(sync_mod, "person_groups", spy)  # the groups synchronise builds
    synchronise(*views, joint=True, subframe=False)
    groups = seen["groups"]
    assert groups.count == 2
    for gid in groups.gid:
        assert set(np.unique(gid[gid >= 0])) == {0, 1}


def test_benchmarks_write_markdown_results():
    """Every benchmark writes its table to a ``.md`` file (the assembler reads only those;
    bench_sync wrote ``results/sync``, outside BENCHMARKS.md)."""
    root = Path(__file__).resolve().parents[1] / "benchmarks"
    names = re.findall(
        r"write_result\(\s*[\"']([^\"']+)[\"']",
        "".join(p.read_text() for p in root.glob("bench_*.py")),
    )
    assert names and all(n.endswith(".md") for n in names)
