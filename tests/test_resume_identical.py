"""A run killed (SIGKILL, SIGINT) in the track or fit stage and rerun gives the bytes of an
uninterrupted run; the uninterrupted run is itself deterministic.

The scene: the synthetic two-person scene of test_pipeline_run (toy body model, 4 views, 24
frames), person 1 entering at frame 10, and a shape window of 8 frames: shapes are estimated
over two windows (frames 0-7, and 10-17 when person 1 arrives), so kills land inside a
window, between windows and after them. The killed process kills itself at the k-th write of
a stage (a real signal, at a chosen point, whatever the machine's speed).

Compared: every file of smpl/, keypoints3d/, people/, bvh/, tracks/ and scene.glb byte for
byte, and diagnostics/ byte for byte once its two timing fields (time_ms, cpu_ms) are
removed. timings.json and report.html hold timings too and are not compared.

Every run is a fresh process with one BLAS thread: the last bits of a fit depend on the BLAS
thread count (multi-threaded and single-threaded OpenBLAS differ by ~1e-14), so a resumed run
matches an uninterrupted one on the same machine with the same thread settings.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from closecap.eval import rigs, synth
from closecap.eval.toybody import toy_body_model, write_toy_model

FRAMES = 24
LATE = 10  # person 1 is first seen in this frame
TIMING_FIELDS = ("time_ms", "cpu_ms")
COMPARED = ("smpl", "keypoints3d", "people", "bvh", "tracks", "diagnostics")
SRC = str(Path(__file__).resolve().parents[1] / "src")
THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

# Runs ``closecap run`` and sends the process SIGNAL at the K-th call of MODULE.NAME, before
# or after the call: a kill at an exact point of a stage.
KILLER = """
import os, signal, sys, importlib
module, name, k, when, sig = sys.argv[1:6]
mod = importlib.import_module(module)
orig, count = getattr(mod, name), [0]
def wrapped(*a, **kw):
    count[0] += 1
    if when == "before" and count[0] == int(k):
        os.kill(os.getpid(), getattr(signal, sig))
    result = orig(*a, **kw)
    if when == "after" and count[0] == int(k):
        os.kill(os.getpid(), getattr(signal, sig))
    return result
setattr(mod, name, wrapped)
from closecap import cli
sys.exit(cli.main(sys.argv[6:]))
"""


@pytest.fixture(scope="module")
def job(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("resume")
    toy = root / "toy.npz"
    write_toy_model(toy)
    model = toy_body_model()
    cams = rigs.select_views(rigs.ring_rig(8), 4)
    scene = synth.procedural_scene(model, cams, frames=FRAMES, seed=3)
    dets = synth.render_detections(scene, seed=3)
    synth.write_scene(scene, dets, root / "scene")
    gt_ids = np.load(root / "scene" / "gt.npz")["view_ids"]  # (F, V, D) true person
    for v, view in enumerate(sorted((root / "scene" / "keypoints").iterdir())):
        for f, path in enumerate(sorted(view.glob("*.json"))[:LATE]):
            doc = json.loads(path.read_text())
            doc["people"] = [p for i, p in enumerate(doc["people"]) if gt_ids[f, v, i] != 1]
            path.write_text(json.dumps(doc))
    config = root / "run.toml"
    config.write_text("[fit]\nshape_window = 8\n")
    args = [
        "run",
        "--no-progress",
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
    assert _closecap([*args, "--out", str(reference)]).returncode == 0
    return {"root": root, "args": args, "reference": reference}


def _contents(out: Path) -> dict[str, bytes]:
    files = {}
    for folder in COMPARED:
        for p in sorted((out / folder).iterdir()):
            data = p.read_bytes()
            if folder == "diagnostics":
                rows = [
                    {k: v for k, v in row.items() if k not in TIMING_FIELDS}
                    for row in json.loads(data)
                ]
                data = json.dumps(rows).encode()
            files[f"{folder}/{p.name}"] = data
    files["scene.glb"] = (out / "scene.glb").read_bytes()
    return files


def _assert_same(out: Path, reference: Path) -> None:
    got, want = _contents(out), _contents(reference)
    assert sorted(got) == sorted(want)
    differ = [name for name in want if got[name] != want[name]]
    assert not differ, f"{len(differ)} files differ, first {differ[:5]}"


def _closecap(args: list[str], killer: list[str] | None = None) -> subprocess.CompletedProcess:
    """``closecap ARGS`` in a fresh process (one BLAS thread); with ``killer`` (module,
    name, k, when, signal) interrupted at the k-th call of module.name."""
    env = {**os.environ, "PYTHONPATH": SRC, **dict.fromkeys(THREADS, "1")}
    code = KILLER if killer else "import sys; from closecap import cli; sys.exit(cli.main())"
    return subprocess.run(
        [sys.executable, "-c", code, *(killer or []), *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )


def _resume(job, out: Path) -> None:
    res = _closecap([*job["args"], "--out", str(out)])
    assert res.returncode == 0, res.stderr


def _interrupted(job, out: Path, target: str, k: int, when: str, sig: str = "SIGKILL") -> int:
    """Run the job into ``out``, interrupted at the k-th call of ``target``; return code."""
    module, name = target.rsplit(".", 1)
    res = _closecap([*job["args"], "--out", str(out)], [module, name, str(k), when, sig])
    return res.returncode


def test_uninterrupted_run_is_deterministic(job, tmp_path):
    out = tmp_path / "again"
    _resume(job, out)
    _assert_same(out, job["reference"])
    assert not (out / "fit_state.npz").exists()  # the finished fit leaves no state behind


@pytest.mark.parametrize(
    ("k", "when"),
    [
        (5, "before"),  # frame 4 being written, inside the first shape window
        (13, "after"),  # frame 12 written, not yet recorded, inside person 1's shape window
        (21, "before"),  # after both windows
    ],
)
def test_sigkill_in_fit_resumes_identically(job, tmp_path, k, when):
    from closecap.pipeline.manifest import Manifest

    out = tmp_path / "out"
    code = _interrupted(job, out, "closecap.fit.outputs.write_fit_frame", k, when)
    assert code == -signal.SIGKILL
    done = Manifest(out / "manifest.json").finished("fit")
    assert 0 < len(done) < FRAMES and (out / "fit_state.npz").is_file()
    _resume(job, out)
    _assert_same(out, job["reference"])


def test_sigkill_between_record_and_state_resumes_identically(job, tmp_path):
    # Frame 11 is recorded in the manifest but the fitter's state after it is not saved:
    # the resumed run refits it from the state after frame 10 (the same bytes again).
    from closecap.pipeline.manifest import Manifest

    out = tmp_path / "out"
    code = _interrupted(job, out, "closecap.pipeline.run.atomic_write_npz", 12, "before")
    assert code == -signal.SIGKILL
    assert max(Manifest(out / "manifest.json").finished("fit")) == 11
    _resume(job, out)
    _assert_same(out, job["reference"])


def test_ctrl_c_in_fit_resumes_identically(job, tmp_path):
    out = tmp_path / "out"
    code = _interrupted(job, out, "closecap.fit.outputs.write_fit_frame", 15, "after", "SIGINT")
    assert code == 130  # the CLI's "interrupted; rerun to resume"
    _resume(job, out)
    _assert_same(out, job["reference"])


def test_sigkill_in_track_resumes_identically(job, tmp_path):
    from closecap.pipeline.manifest import Manifest

    out = tmp_path / "out"
    code = _interrupted(job, out, "closecap.pipeline.run.write_tracks_frame", 14, "before")
    assert code == -signal.SIGKILL
    assert len(Manifest(out / "manifest.json").finished("track")) == 13
    _resume(job, out)
    _assert_same(out, job["reference"])


def test_fitter_state_round_trip_continues_identically(job):
    """SequenceFitter alone: restoring the state kept after frame k and pushing frames
    k+1.. gives exactly the bodies of the uninterrupted fitter."""
    from closecap.body import load_body_model
    from closecap.calib import read_calibration
    from closecap.fit import FitConfig
    from closecap.fit.sequence import SequenceFitter
    from closecap.track.records import read_tracks_dir

    ref = job["reference"]
    cams = read_calibration(job["root"] / "scene" / "calib")
    model = load_body_model(str(job["root"] / "toy.npz"))
    cfg = FitConfig.for_mode("default", shape_window=8)
    tracks = list(read_tracks_dir(ref / "tracks"))

    def run(fitter, frames):
        out = []
        for ft in frames:
            out += fitter.push(ft)
        return out + fitter.flush()

    full = SequenceFitter(cams, model, cfg, keep_states=True)
    bodies = run(full, tracks)
    states = {b.frame: full.pop_state(b.frame) for b in bodies}
    assert len(states) == FRAMES and all(s is not None for s in states.values())

    def key(fb):
        return [
            (b.id, b.poses.tobytes(), b.shapes.tobytes(), b.Rh.tobytes(), b.Th.tobytes())
            for b in fb.people
        ]

    for k in (3, 7, 9, 12, 20):
        resumed = SequenceFitter(cams, model, cfg)
        assert resumed.restore_state(states[k]) == k
        again = run(resumed, tracks[k + 1 :])
        assert [key(fb) for fb in again] == [key(fb) for fb in bodies[k + 1 :]], k
    with pytest.raises(ValueError):
        SequenceFitter(cams, model, cfg).restore_state({"version": np.array(99)})


def test_unreadable_state_refits_from_the_start(job, tmp_path):
    import shutil

    from closecap.pipeline.manifest import Manifest

    out = tmp_path / "out"
    shutil.copytree(job["reference"], out)
    manifest = Manifest(out / "manifest.json")
    manifest.reset("fit")
    for f in range(12):
        manifest.mark("fit", f)
    (out / "fit_state.npz").write_bytes(b"PK\x03\x04 not a zip")
    for f in range(12, FRAMES):  # as if the kill came right after frame 11
        (out / "smpl" / f"{f:06d}.json").unlink()
    _resume(job, out)
    _assert_same(out, job["reference"])
