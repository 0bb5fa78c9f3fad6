"""``closecap run --workers N`` and ``--ray ADDRESS``: the run as Ray tasks over time chunks
gives the outputs of the single-process run (the same files, identities identical, 3D
points within 1 mm), on a real two-node cluster, after a worker or the driver is killed, and
on the demo videos; bad input is one line, exit 2.

Ray runs inside a network namespace of its own (tests/_netns.py, loopback only); the
single-process references run outside. The scene: the toy two-person scene of
test_resume_identical (4 views) made 48 frames long, person 1 entering at frame 10, shape
windows of 8 frames, chunks of 10 frames with 4 frames of warm-up: 5 chunks, a shape
window across a chunk border.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _netns import run_isolated, unavailable
from _runcompare import VARYING, compare_runs

from closecap import cli
from closecap.commands.run import build_config, register
from closecap.eval import rigs, synth
from closecap.eval.toybody import toy_body_model, write_toy_model
from closecap.pipeline.chunks import Chunk, Stitcher, TrackSummary, plan_chunks
from closecap.pipeline.export import whole_take_export
from closecap.pipeline.export_chunks import chunked_exporter
from closecap.pipeline.run import run_pipeline
from closecap.pipeline.timing import StageTime, add_times
from closecap.track.config import TrackConfig

HERE = Path(__file__).resolve().parent
CASES = HERE / "_ray_cases.py"
ROOT = HERE.parent
DEMO = ROOT / "examples" / "demo"
FRAMES, LATE = 48, 10
CHUNKS = ["--chunk-frames", "10", "--chunk-overlap", "4"]
THREADS = dict.fromkeys(("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"), "1")

needs_netns = pytest.mark.skipif(unavailable() is not None, reason=f"Ray: {unavailable()}")


def _has_ray() -> bool:
    try:
        import ray  # noqa: F401  optional extra: these tests need it
    except ImportError:
        return False
    return True


needs_ray = pytest.mark.skipif(not _has_ray(), reason="ray not installed (pip install .[ray])")


@pytest.fixture(scope="module")
def job(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("dist")
    toy = root / "toy.npz"
    write_toy_model(toy)
    model = toy_body_model()
    cams = rigs.select_views(rigs.ring_rig(8), 4)
    scene = synth.procedural_scene(model, cams, frames=FRAMES, seed=3)
    dets = synth.render_detections(scene, seed=3)
    synth.write_scene(scene, dets, root / "scene")
    gt_ids = np.load(root / "scene" / "gt.npz")["view_ids"]
    for v, view in enumerate(sorted((root / "scene" / "keypoints").iterdir())):
        for f, path in enumerate(sorted(view.glob("*.json"))[:LATE]):
            doc = json.loads(path.read_text())
            doc["people"] = [p for i, p in enumerate(doc["people"]) if gt_ids[f, v, i] != 1]
            path.write_text(json.dumps(doc))
    config = root / "run.toml"
    config.write_text("[fit]\nshape_window = 8\n")
    args = [
        "--keypoints",
        str(root / "scene" / "keypoints"),
        "--calib",
        str(root / "scene" / "calib"),
        "--model",
        str(toy),
        "--overlays",
        "none",
        "--config",
        str(config),
    ]
    reference = root / "reference"
    res = _single(args, reference)
    assert res.returncode == 0, res.stderr
    return {"root": root, "args": args, "reference": reference}


def _single(args: list[str], out: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), **THREADS}
    return subprocess.run(
        [sys.executable, "-m", "closecap", "run", "--no-progress", *args, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )


def _case(case: str, out: Path, args: list[str]) -> dict:
    res = run_isolated(CASES, case, out, "--", *args, timeout=1500, env=THREADS)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def _assert_same(out: Path, reference: Path) -> None:
    got = compare_runs(out, reference)
    assert got["files"] == [], got["files"]
    assert got["ids"] == [], got["ids"][:5]
    assert got["track_mm"] < 1.0 and got["fit_mm"] < 1.0, got
    assert not (out / ".chunks").exists() and not (out / ".export-parts").exists()
    assert VARYING <= {p.name for p in out.iterdir()}
    if got["fit_mm"] == 0.0:  # the same fits: the export's files are the same bytes
        want, have = _exported(reference), _exported(out)
        assert [k for k in want if have.get(k) != want[k]] == []


# ---- no Ray: chunks, stitching, the default run, bad input ----------------------------------
def test_chunks_cover_the_frames_once():
    chunks = plan_chunks(range(5, 48), 10, 4)
    assert [(c.start, c.stop, c.warm) for c in chunks][:2] == [(5, 15, 5), (15, 25, 11)]
    assert [f for c in chunks for f in c.frames] == list(range(5, 48))
    assert plan_chunks(range(0, 3), 500, 30) == [Chunk(0, 0, 3, 0)]


def _skeleton(x: float) -> np.ndarray:
    k = np.zeros((23, 4))
    k[:, 0] = x + np.linspace(0, 0.3, 23)
    k[:, 1] = np.linspace(0, 0.4, 23)
    k[:, 2] = np.linspace(0, 1.7, 23)
    k[:, 3] = 1.0
    return k


def test_stitcher_keeps_identities_across_chunks_and_numbers_new_people_in_order():
    st = Stitcher(TrackConfig())
    a = TrackSummary(
        tail={0: {8: _skeleton(0)}, 1: {8: _skeleton(2)}},
        first={0: (0, _skeleton(0)), 1: (3, _skeleton(2))},
        last={0: (9, _skeleton(0)), 1: (9, _skeleton(2))},
    )
    assert st.stitch(Chunk(0, 0, 10, 0), a) == {0: 0, 1: 1}
    # the next chunk's tracker numbers them the other way round, and a newcomer
    b = TrackSummary(
        head={0: {8: _skeleton(2)}, 1: {8: _skeleton(0)}},
        first={0: (10, _skeleton(2)), 1: (10, _skeleton(0)), 2: (12, _skeleton(5))},
        last={0: (19, _skeleton(2)), 1: (15, _skeleton(0)), 2: (19, _skeleton(5))},
    )
    assert st.stitch(Chunk(1, 10, 20, 6), b) == {0: 1, 1: 0, 2: 2}
    # person 0, lost at frame 15, comes back two chunks later near where it was
    c = TrackSummary(first={0: (41, _skeleton(0.1))}, last={0: (45, _skeleton(0.1))})
    restored = Stitcher(TrackConfig(), json.loads(json.dumps(st.state())))
    assert restored.stitch(Chunk(4, 40, 50, 36), c) == {0: 0}
    assert restored.next_id == 3


def test_a_stage_run_in_two_parts_is_one_row_of_times():
    first = [StageTime("detect", 2.0, 10), StageTime("refine", 1.0, 8)]
    then = [StageTime("detect", 3.0, 14), StageTime("track", 4.0, 24, 40)]
    assert add_times(first, then) == [
        StageTime("detect", 5.0, 24),
        StageTime("refine", 1.0, 8),
        StageTime("track", 4.0, 24, 40),
    ]


def test_default_run_never_imports_ray(job, tmp_path):
    code = (
        "import sys; from closecap import cli; rc = cli.main(sys.argv[1:]); "
        "assert 'ray' not in sys.modules, 'ray imported'; sys.exit(rc)"
    )
    args = ["run", "--no-progress", *job["args"], "--out", str(tmp_path / "o"), "--until", "track"]
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    res = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env
    )
    assert res.returncode == 0, res.stderr


def test_ray_not_installed_is_one_line(job, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    code = cli.main(["run", *job["args"], "--out", str(tmp_path / "o"), "--workers", "2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "pip install closecap[ray]" in err[0]


def test_local_ray_that_does_not_start_is_one_line(job, tmp_path, monkeypatch, capsys):
    # Ray raises a bare Exception when its local instance does not start (e.g. "The current
    # node timed out during startup" on a loaded machine): one line, exit 2, not an internal
    # error.
    import types

    def init(**kw):
        raise Exception("The current node timed out during startup. This could happen because")

    fake = types.SimpleNamespace(is_initialized=lambda: False, init=init)
    monkeypatch.setitem(sys.modules, "ray", fake)
    code = cli.main(["run", *job["args"], "--out", str(tmp_path / "o"), "--workers", "2"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "did not start" in err and "timed out during startup" in err and "internal" not in err


def test_workers_and_ray_together_are_refused(job, tmp_path, capsys):
    args = ["run", *job["args"], "--out", str(tmp_path / "o"), "--workers", "2", "--ray", "auto"]
    assert cli.main(args) == 2
    assert "not both" in capsys.readouterr().err


def _exported(out: Path) -> dict[str, bytes]:
    """The export's files of a run folder (but the report, which shows the run's times)."""
    skip = VARYING | {"report.html"}
    names = ("scene.glb", "rig.png", "bvh", "trc", "c3d", "people", "renders", "overlays")
    found = {}
    for name in names:
        for p in [out / name, *(out / name).rglob("*")] if (out / name).exists() else []:
            if p.is_file() and p.name not in skip:
                found[str(p.relative_to(out))] = p.read_bytes()
    return found


@pytest.mark.parametrize("choice", [[], ["--drop-ids", "0"]])
def test_export_in_chunks_writes_the_files_of_the_single_process(job, tmp_path, choice):
    """The chunked export (tasks run here) of the reference's fits: the same bytes, with
    person 1 absent over the first chunk and a chunk border, held bodies across chunks."""
    # the reference: the whole take's export at once (the single process's before the
    # export in time chunks became its default too)
    reference = _bare_copy(job["reference"], tmp_path / "reference")
    _rerun_export(job["args"], reference, choice, whole_take_export)
    out = _bare_copy(job["reference"], tmp_path / "out")
    result = _rerun_export(job["args"], out, choice, chunked_exporter(7))
    want, got = _exported(reference), _exported(out)
    assert sorted(got) == sorted(want)
    assert len(want) >= 7, sorted(want)
    assert [k for k in want if got[k] != want[k]] == []
    assert _report(out) == _report(reference)  # the quality measures, viewer, plots
    assert not (out / ".export-parts").exists()
    assert (out / "report.html").is_file() and result.people == ((1,) if choice else (0, 1))


def _report(out: Path) -> str:
    """report.html without its table of the stages' times and the folder's name."""
    text = (out / "report.html").read_text().replace(f"capture: {out.name}<", "capture: OUT<")
    return re.sub(r"<h2>Time per stage</h2>.*?</table>", "", text)


def _bare_copy(run: Path, to: Path) -> Path:
    """A copy of a run folder without its export's files."""
    shutil.copytree(run, to)
    for name in ("scene.glb", "bvh", "trc", "c3d", "people", "renders", "rig.png"):
        shutil.rmtree(to / name, ignore_errors=True)
        (to / name).unlink(missing_ok=True)
    return to


def _rerun_export(args: list[str], out: Path, choice: list[str], exporter):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    cfg = build_config(
        parser.parse_args(["run", *args, *choice, "--out", str(out), "--from", "export"])
    )
    return run_pipeline(cfg, progress=False, exporter=exporter)


# ---- on Ray, in a namespace of their own -------------------------------------------------------
@pytest.mark.slow
@needs_ray
@needs_netns
def test_two_node_cluster_gives_the_single_process_outputs(job, tmp_path):
    out = tmp_path / "out"
    seen = _case("cluster", out, [*job["args"], *CHUNKS])
    assert seen["code"] == 0, seen["stderr"]
    _assert_same(out, job["reference"])
    code, line, lines = seen["bad_address"]
    assert code == 2 and "127.0.0.1:1" in line and "ray status" in line, seen["bad_stderr"]
    assert lines == 1, seen["bad_stderr"]
    code, line, lines = seen["hidden"]
    assert code == 2 and "cannot see" in line and "127.0.0.1" in line, seen["hidden_stderr"]
    assert lines == 1, seen["hidden_stderr"]
    assert str(job["root"] / "scene") in line


@pytest.mark.slow
@needs_ray
@needs_netns
def test_worker_killed_mid_task_is_retried(job, tmp_path):
    out = tmp_path / "out"
    seen = _case("worker_kill", out, [*job["args"], *CHUNKS])
    assert seen["killed"] is not None, "no fit task was seen running"
    assert seen["code"] == 0, seen["stderr"]
    _assert_same(out, job["reference"])


@pytest.mark.slow
@needs_ray
@needs_netns
def test_driver_killed_rerun_redoes_only_unfinished_chunks(job, tmp_path):
    out = tmp_path / "out"
    seen = _case("driver_kill", out, [*job["args"], *CHUNKS])
    assert seen["code"] == 0, seen["stderr"]
    assert 1 <= seen["recorded"] < 5, seen
    assert seen["fitted_after"] <= FRAMES - 10 * seen["recorded"] + 10, seen
    _assert_same(out, job["reference"])


@pytest.mark.slow
@needs_ray
@needs_netns
def test_driver_killed_in_the_export_rerun_redoes_only_unfinished_export_chunks(job, tmp_path):
    out = tmp_path / "out"
    seen = _case("export_kill", out, [*job["args"], *CHUNKS])
    assert seen["code"] == 0, seen["stderr"]
    chunks = len(plan_chunks(range(FRAMES), 16, 0))  # export chunks: whole blocks of 8 frames
    recorded, redone = seen["recorded"], seen["redone"]
    assert 1 <= recorded["bodies"] < chunks, seen
    assert recorded["gather"] == chunks and "gather" not in redone, seen
    assert redone["bodies"] == chunks - recorded["bodies"], seen
    _assert_same(out, job["reference"])


@pytest.mark.slow
@needs_ray
@needs_netns
def test_two_workers_on_the_demo_videos(tmp_path):
    if not (DEMO / "videos").is_dir():
        pytest.skip("demo videos not available")
    # the calibration is refined on the people in both runs, on the frames 0..7 only (the
    # distributed one after its workers detected the first chunk: the second chunk is then
    # detected while the first is tracked and fitted): the same rig, tracks and fits
    config = tmp_path / "run.toml"
    config.write_text("[calib]\nmax_frames = 8\n")
    args = [
        "--config",
        str(config),
        "--videos",
        str(DEMO / "videos"),
        "--calib",
        str(DEMO / "calibration" / "Calib.qca.txt"),
        "--frames",
        "0:24",
        "--overlays",
        "thumbs",  # drawn per chunk (the chunks of the worst frames)
        "--chunk-frames",
        "12",
        "--chunk-overlap",
        "6",
    ]
    reference = tmp_path / "reference"
    res = _single(args[:-4], reference)
    assert res.returncode == 0, res.stderr
    out = tmp_path / "out"
    seen = _case("workers", out, args)
    assert seen["code"] == 0, seen["stderr"]
    _assert_same(out, reference)
    # the report's silhouette scores and mask pictures: from the masks a task made while
    # the fits went on, the single process's
    assert _report(out) == _report(reference)
    assert not (out / ".report-masks.npz").exists()
    rows = [r for r in json.loads((out / "timings.json").read_text()) if r["stage"] == "detect"]
    assert len(rows) == 1 and rows[0]["frames"] == 24, rows  # detected in two parts, one row
    a = json.loads((out / "keypoints2d" / "detect_info.json").read_text())
    b = json.loads((reference / "keypoints2d" / "detect_info.json").read_text())
    assert a["views"] == b["views"] and a["detector"] == b["detector"]
    # the first chunk detected in two parts (the refinement's frames 0..7, then the rest):
    # every frame counted once, as written, none as skipped
    counts = {v: (r["written"], r["skipped"], r["failed"]) for v, r in a["last_run"].items()}
    assert counts == {
        v: (r["written"], r["skipped"], r["failed"]) for v, r in b["last_run"].items()
    }
    assert set(counts.values()) == {(24, 0, 0)}, counts
