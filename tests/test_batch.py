"""closecap batch: many takes in one command, one broken take reported and the others run.

Takes are the synthetic two-person scene of test_pipeline_run (toy body model, 4 views, a
few frames) through ``--keypoints``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from closecap import cli
from closecap.errors import CloseCapError
from closecap.eval import rigs, synth
from closecap.eval.toybody import toy_body_model, write_toy_model
from closecap.pipeline import distributed
from closecap.pipeline.batch import read_takes

FRAMES = 12


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("batch")
    write_toy_model(root / "toy.npz")
    cams = rigs.select_views(rigs.ring_rig(8), 4)
    sc = synth.procedural_scene(toy_body_model(), cams, frames=FRAMES, seed=3)
    synth.write_scene(sc, synth.render_detections(sc, seed=3), root / "scene")
    return root


def _write(root: Path, text: str) -> Path:
    path = root / "takes.toml"
    path.write_text(text)
    return path


DEFAULTS = """
[defaults.input]
model = "toy.npz"
calib = "scene/calib"
[defaults.export]
overlays = "none"
renders = false
"""


def test_batch_runs_the_good_takes_and_reports_the_broken_one(scene, tmp_path, capsys):
    root = scene
    takes = _write(
        root,
        DEFAULTS
        + """
[takes.a]
keypoints = "scene/keypoints"
out = "out_a"

[takes.broken]
keypoints = "scene/no-such-folder"
out = "out_b"

[takes.noout]
keypoints = "scene/keypoints"
calib = "scene/calib"

[takes.b]
keypoints = "scene/keypoints"
out = "out_c"
frames = [0, 6]
[takes.b.fit]
sigma_px = 80.0
""",
    )
    assert cli.main(["batch", "--no-progress", str(takes)]) == 2
    captured = capsys.readouterr()
    errors = [x for x in captured.err.splitlines() if x.startswith("closecap: error:")]
    assert len(errors) == 2, captured.err
    assert errors[0].startswith("closecap: error: take broken:") and "no-such-folder" in errors[0]
    assert "take noout:" in errors[1] and "no out" in errors[1]
    assert "Traceback" not in captured.err
    # The good takes ran to the end, each into its own folder, with its own settings.
    for out in ("out_a", "out_c"):
        assert (root / out / "report.html").is_file()
    assert len(list((root / "out_a" / "smpl").glob("*.json"))) == FRAMES
    assert len(list((root / "out_c" / "smpl").glob("*.json"))) == 6
    meta = json.loads((root / "out_c" / "manifest.json").read_text())["meta"]
    assert meta["fit"]["sigma_px"] == 80.0
    # The summary: one row per take, in file order.
    rows = captured.out.splitlines()
    head = next(i for i, x in enumerate(rows) if x.startswith("take"))
    assert [r.split()[:2] for r in rows[head + 1 : head + 5]] == [
        ["a", "done"],
        ["broken", "failed"],
        ["noout", "failed"],
        ["b", "done"],
    ]
    assert rows[head + 1].split()[2] == str(FRAMES) and "0, 1" in rows[head + 1]
    assert rows[-1] == "2 of 4 takes finished"

    # A rerun skips the finished takes (their manifests): nothing is rewritten.
    before = {p: p.stat().st_mtime_ns for p in (root / "out_a").rglob("*") if p.is_file()}
    assert cli.main(["batch", "--no-progress", str(takes)]) == 2
    rows = capsys.readouterr().out.splitlines()
    assert [r.split()[1] for r in rows[head + 1 : head + 5]] == [
        "finished",
        "failed",
        "failed",
        "finished",
    ]
    after = {p: p.stat().st_mtime_ns for p in (root / "out_a").rglob("*") if p.is_file()}
    changed = sorted(p.name for p in before if before[p] != after.get(p))
    assert set(changed) <= {"manifest.json", "timings.json", ".closecap.lock"}, changed


def test_all_takes_good_exit_zero(scene, tmp_path, capsys):
    takes = _write(
        scene,
        DEFAULTS
        + f"""
[takes.only]
keypoints = "scene/keypoints"
out = "{tmp_path / "only"}"
frames = [0, 4]
""",
    )
    assert cli.main(["batch", "--no-progress", str(takes)]) == 0
    assert "1 of 1 takes finished" in capsys.readouterr().out


def test_missing_fields_name_the_take_and_the_field(tmp_path):
    path = _write(
        tmp_path,
        """
[takes.t1]
calib = "c.toml"
out = "o"

[takes.t2]
videos = "v"
out = "o"

[takes.t3]
images = "i"
calib = "c.toml"
out = "o"
colour = "red"
""",
    )
    t1, t2, t3 = read_takes(path)
    assert "[takes.t1]" in t1.error and "no videos, images or keypoints" in t1.error
    assert "[takes.t2]" in t2.error and "no calib" in t2.error
    assert "unknown field(s) colour in [takes.t3]" in t3.error


@pytest.mark.parametrize(
    "text, words",
    [
        ("[input]\nvideos = 'v'\n", "unknown table(s) input"),
        ("[defaults.input]\ncalib = 'c'\n", "names no takes"),
        ("[defaults.colour]\nx = 1\n[takes.a]\nvideos='v'\n", "[defaults] holds colour"),
        ("[takes\n", "malformed TOML"),
    ],
)
def test_a_broken_batch_file_is_one_line_and_runs_nothing(tmp_path, capsys, text, words):
    path = _write(tmp_path, text)
    with pytest.raises(CloseCapError) as err:
        read_takes(path)
    assert words in str(err.value)
    assert cli.main(["batch", str(path)]) == 2
    err_lines = capsys.readouterr().err.strip().splitlines()
    assert len(err_lines) == 1 and words in err_lines[0]


def test_workers_without_ray_is_one_line(scene, tmp_path, capsys, monkeypatch):
    def no_ray():  # as where the ray extra is not installed
        raise CloseCapError("--workers and --ray run on Ray, which is not installed", fix="pip")

    monkeypatch.setattr(distributed, "import_ray", no_ray)
    takes = _write(scene, DEFAULTS + "\n[takes.a]\nkeypoints = 'scene/keypoints'\nout = 'x'\n")
    assert cli.main(["batch", "--workers", "2", str(takes)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not installed" in err[0]
    assert not (scene / "x").exists()
    assert cli.main(["batch", "--workers", "2", "--ray", "auto", str(takes)]) == 2
    assert "not both" in capsys.readouterr().err
