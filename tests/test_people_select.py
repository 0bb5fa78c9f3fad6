"""Choosing people after the fit (issue #19): merge, drop, keep the N seen most, export some;
applied at the export, so ``--from export`` with other choices re-exports without refitting."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from closecap import cli
from closecap.errors import InputError
from closecap.eval import rigs, synth
from closecap.eval.toybody import toy_body_model, write_toy_model
from closecap.pipeline.people import PeopleChoice, choose_people, parse_ids, parse_merges
from closecap.pipeline.sequence import PersonSequence

T = 10


def _person(pid: int, present, rep: float = 2.0, value: float | None = None) -> PersonSequence:
    present = np.asarray(present, bool)
    v = float(pid if value is None else value)
    return PersonSequence(
        id=pid,
        frames=np.arange(T),
        poses=np.full((T, 6), v),
        Rh=np.full((T, 3), v),
        Th=np.full((T, 3), v),
        present=present,
        betas=np.full(2, v),
        shapes=np.where(present[:, None], v, np.nan) * np.ones((T, 2)),
        reprojection_px=np.where(present, rep, np.nan),
        confidence=np.where(present, 0.9, np.nan),
    )


def _span(a: int, b: int) -> np.ndarray:
    m = np.zeros(T, bool)
    m[a:b] = True
    return m


def test_keep_the_people_seen_most():
    people = [_person(0, _span(0, 3)), _person(1, _span(0, 10)), _person(2, _span(0, 6))]
    kept, notes = choose_people(people, PeopleChoice(keep_people=2))
    assert [p.id for p in kept] == [1, 2]
    assert notes == ["kept the 2 people seen most; dropped person 0 (--keep-people)"]


def test_drop_and_export_ids():
    people = [_person(i, _span(0, 10)) for i in range(4)]
    kept, notes = choose_people(people, PeopleChoice(drop_ids=(3,), export_ids=(0, 2)))
    assert [p.id for p in kept] == [0, 2]
    assert any("dropped person 3" in n for n in notes)
    assert any("not exported: person 1" in n for n in notes)
    assert choose_people(people, PeopleChoice()) == (people, [])


def test_merge_joins_two_pieces_of_one_person():
    a, b = _person(4, _span(5, 10), value=4.0), _person(1, _span(0, 5), value=1.0)
    (m,), notes = choose_people([a, b], PeopleChoice(merges=((4, 1),)))
    assert m.id == 1 and m.present.all()
    assert (m.Th[:5] == 1.0).all() and (m.Th[5:] == 4.0).all()
    assert np.allclose(m.betas, 2.5)  # median shape of all its frames
    assert notes == ["merged person 4 into person 1"]


def test_merge_with_a_small_overlap_keeps_the_better_fitted_body():
    pa = _span(0, 10)
    pb = np.zeros(T, bool)
    pb[9] = True  # one shared frame of 10: within MERGE_OVERLAP_MAX
    a, b = _person(4, pa, rep=1.0, value=4.0), _person(1, pb, rep=5.0, value=1.0)
    (m,), notes = choose_people([a, b], PeopleChoice(merges=((4, 1),)))
    assert m.Th[9, 0] == 4.0 and m.reprojection_px[9] == 1.0  # 4 fitted better there
    assert "1 shared frames" in notes[0]


def test_merge_of_two_people_seen_together_is_refused():
    a, b = _person(4, _span(0, 10)), _person(1, _span(0, 10))
    with pytest.raises(InputError, match="both seen in 10 frames") as e:
        choose_people([a, b], PeopleChoice(merges=((4, 1),)))
    assert "--drop-ids 4" in str(e.value.fix)


def test_chained_merges_and_unknown_ids():
    people = [_person(i, _span(3 * i, 3 * i + 3)) for i in range(3)]
    kept, _ = choose_people(people, PeopleChoice(merges=((1, 0), (2, 1))))
    assert [p.id for p in kept] == [0] and kept[0].present[:9].all()
    with pytest.raises(InputError, match="no person 7"):
        choose_people(people, PeopleChoice(drop_ids=(7,)))
    with pytest.raises(InputError, match="circle"):
        choose_people(people, PeopleChoice(merges=((1, 0), (0, 1))))


def test_parsing():
    assert parse_ids("3, 5", "--drop-ids") == (3, 5)
    assert parse_merges("4:1,6:2") == ((4, 1), (6, 2))
    for bad in ("4", "4:4", "a:1", "4:1,4:2"):
        with pytest.raises(InputError):
            parse_merges(bad)
    with pytest.raises(InputError):
        parse_ids("x", "--drop-ids")


# ---- on a run -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("peoplescene")
    model = toy_body_model()
    cams = rigs.select_views(rigs.ring_rig(8, size=(320, 240)), 4)
    sc = synth.procedural_scene(model, cams, frames=4, seed=5)
    synth.write_scene(sc, synth.render_detections(sc, seed=5), root / "scene")
    write_toy_model(root / "toy.npz")
    return root


def _args(root: Path, out: Path, *extra) -> list[str]:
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


def _ids(folder: Path, suffix: str) -> list[int]:
    return sorted(int(p.stem.split("_")[1]) for p in folder.glob(f"person_*{suffix}"))


def test_reexport_with_other_people_does_not_refit(scene, tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(_args(scene, out)) == 0
    ids = _ids(out / "bvh", ".bvh")
    assert len(ids) >= 2
    fits = {p.name: p.stat().st_mtime_ns for p in (out / "smpl").glob("*.json")}
    capsys.readouterr()
    drop = str(ids[-1])
    assert cli.main(_args(scene, out, "--from", "export", "--drop-ids", drop)) == 0
    printed = capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in (out / "smpl").glob("*.json")} == fits
    for folder, suffix in (("bvh", ".bvh"), ("trc", ".trc"), ("people", ".npz")):
        assert _ids(out / folder, suffix) == ids[:-1], folder  # no file of the dropped one
    assert f"people: {', '.join(map(str, ids[:-1]))}" in printed
    exported = json.loads((out / "manifest.json").read_text())["meta"]["exported"]
    assert exported["settings"]["drop_ids"] == [int(drop)]
    assert f"dropped person {drop}" in (out / "report.html").read_text()
    assert cli.main(_args(scene, out, "--from", "export", "--keep-people", "1")) == 0
    assert len(_ids(out / "bvh", ".bvh")) == 1


def test_bad_people_options_are_one_line(scene, tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(_args(scene, out, "--merge-ids", "4-1")) == 2
    err = capsys.readouterr().err
    assert "--merge-ids" in err and err.count("\n") == 1
    assert cli.main(_args(scene, out, "--until", "fit")) == 0
    assert cli.main(_args(scene, out, "--from", "export", "--drop-ids", "99")) == 2
    err = capsys.readouterr().err
    assert "no person 99" in err and err.count("\n") == 1


def test_one_bar_across_stages_estimates_from_measured_speeds():
    import io

    from closecap.io.progress import PRIOR_SECONDS, OverallProgress

    bar = OverallProgress({"detect": 40, "track": 10, "fit": 10}, file=io.StringIO())
    assert bar.seconds_left() == pytest.approx(
        40 * PRIOR_SECONDS["detect"] + 10 * PRIOR_SECONDS["track"] + 10 * PRIOR_SECONDS["fit"]
    )
    bar.done["detect"], bar.spent["detect"] = 40, 8.0  # detect measured at 0.2 s per image
    bar.done["fit"], bar.spent["fit"] = 5, 10.0  # fit measured at 2 s per frame
    assert bar.seconds_left() == pytest.approx(10 * PRIOR_SECONDS["track"] + 5 * 2.0)
    bar.close()
    skipped = OverallProgress({"detect": 40, "fit": 10}, file=io.StringIO())
    skipped.start("fit")  # detect had nothing to do (resumed): nothing of it is left
    assert skipped.seconds_left() == pytest.approx(10 * PRIOR_SECONDS["fit"])
    skipped.close()


def test_renders_carry_frame_numbers(scene, tmp_path):
    """renders/frame_<n>.png is named by the frame number, not the position in the run."""
    out = tmp_path / "out"
    assert cli.main(_args(scene, out, "--frames", "1:4")) == 0
    names = sorted(p.name for p in (out / "renders").glob("*.png"))
    if not names:
        pytest.skip("no OpenGL renderer here")
    assert names[0] == "frame_000001.png" and "frame_000000.png" not in names
