"""Standing fuzz test of the 2D keypoint, results, EasyMocap and run-config readers.

Seeded mutations (:mod:`fuzz.mutate`) of the real seed files of every target of
``tools/fuzz/fuzz_keypoints.py``: each case must load or raise a one-line CloseCapError; any
other exception fails with the case's label (seed, case number, mutations), from which the
input can be rebuilt. A handful of cases also go through ``closecap keypoints show``.
"""

from __future__ import annotations

import importlib.util
import logging
import shutil
from pathlib import Path

import pytest

from closecap import cli
from fuzz.mutate import mutations

TOOL = Path(__file__).resolve().parents[2] / "tools" / "fuzz" / "fuzz_keypoints.py"


def _load_tool():
    spec = importlib.util.spec_from_file_location("fuzz_keypoints_tool", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


fk = _load_tool()

# Cases per seed file: 3,100 in all over the 11 seed files of the 7 targets.
CASES = {
    "openpose": 300,
    "results": 300,
    "smpl": 300,
    "keypoints3d": 300,
    "config": 400,
    "folder_openpose": 150,
    "folder_results": 150,
}


@pytest.fixture(autouse=True)
def _quiet():
    logging.disable(logging.WARNING)  # readers warn about each damaged value they drop
    yield
    logging.disable(logging.NOTSET)


@pytest.mark.parametrize("reader", sorted(CASES))
def test_seed_files_load(reader, tmp_path):
    for seed in fk.SEEDS[reader]:
        fk.one_input(reader, seed.read_bytes(), tmp_path)  # the unmutated files are fine


@pytest.mark.parametrize("reader", sorted(CASES))
def test_mutated_files_load_or_fail_in_one_line(reader, tmp_path):
    failures = []
    for k, seed in enumerate(fk.SEEDS[reader]):
        data = seed.read_bytes()
        for label, case in mutations(data, seed=1000 + k, count=CASES[reader]):
            try:
                fk.one_input(reader, case, tmp_path)
            except Exception as err:  # noqa: BLE001 - any other exception is the finding
                failures.append(f"{seed.name} {label}: {type(err).__name__}: {err}"[:300])
    assert not failures, f"{len(failures)} case(s) broke the promise:\n" + "\n".join(failures[:10])


def test_cli_prints_one_line_exit_2(tmp_path, capsys):
    """Mutated files that the readers refuse, through ``closecap keypoints show DIR``."""
    seed = fk.SEEDS["openpose"][0]
    refused = 0
    for label, case in mutations(seed.read_bytes(), seed=7, count=60):
        root = tmp_path / "kp"
        shutil.rmtree(root, ignore_errors=True)
        (root / "cam01").mkdir(parents=True)
        (root / "cam01" / "cam01_000000000000_keypoints.json").write_bytes(case)
        capsys.readouterr()
        code = cli.main(["keypoints", "show", str(root)])
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.startswith("closecap")]
        assert code in (0, 2), f"{label}: exit {code}: {err}"
        if code == 2:
            refused += 1
            assert len(lines) == 1 and err.count("\n") == 1, f"{label}: {err!r}"
            assert "internal error" not in err and str(root) in err, f"{label}: {err}"
    assert refused >= 10  # the handful this test is about did reach the error path


def test_atheris_target_runs_without_atheris(tmp_path, capsys, monkeypatch):
    """The long-run target imports and its one-input function runs here without atheris."""
    assert fk.main(["--list"]) == 0 and "openpose" in capsys.readouterr().out
    assert set(fk.READERS) == set(fk.SEEDS) == set(CASES)
    fk.one_input("openpose", fk.SEEDS["openpose"][0].read_bytes(), tmp_path)
    fk.one_input("openpose", b'{"people": [{"pose_keypoints_2d": 5}]}', tmp_path)  # refused

    def two_lines(path):
        raise fk.CloseCapError("first\nsecond")  # escaped by CloseCapError: still one line

    monkeypatch.setitem(fk.READERS, "openpose", two_lines)
    fk.one_input("openpose", b"{}", tmp_path)

    class Raw(fk.CloseCapError):
        def __str__(self):
            return "first\nsecond"

    def raw(path):
        raise Raw("x")

    monkeypatch.setitem(fk.READERS, "openpose", raw)
    with pytest.raises(fk.Finding, match="not one line"):
        fk.one_input("openpose", b"{}", tmp_path)

    def bug(path):
        raise KeyError("people")

    monkeypatch.setitem(fk.READERS, "openpose", bug)
    with pytest.raises(KeyError):
        fk.one_input("openpose", b"{}", tmp_path)
