import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from closecap.errors import CloseCapError, InputError
from closecap.io import atomic
from closecap.io.atomic import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_npz,
    atomic_write_text,
    clean_temporaries,
)
from closecap.pipeline import manifest
from closecap.pipeline.manifest import Manifest


def test_writes_create_folders_and_leave_no_temporaries(tmp_path):
    p = atomic_write_text(tmp_path / "a" / "b" / "x.txt", "hello")
    assert p.read_text() == "hello"
    atomic_write_json(p.with_suffix(".json"), {"a": [1, 2.5]}, indent=1)
    assert json.loads(p.with_suffix(".json").read_text()) == {"a": [1, 2.5]}
    atomic_write_bytes(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"
    arr = np.arange(12.0).reshape(3, 4)
    q = atomic_write_npz(tmp_path / "r.npz", poses=arr, ids=np.array([3, 4]))
    with np.load(q) as z:
        np.testing.assert_array_equal(z["poses"], arr)
        np.testing.assert_array_equal(z["ids"], [3, 4])
    assert sorted(f.name for f in (tmp_path / "a" / "b").iterdir()) == ["x.json", "x.txt"]


def test_json_refuses_nan(tmp_path):
    with pytest.raises(ValueError, match="NaN|Out of range"):
        atomic_write_json(tmp_path / "n.json", {"x": float("nan")})
    assert not list(tmp_path.iterdir())


def test_failed_replace_keeps_old_file(tmp_path, monkeypatch):
    p = atomic_write_text(tmp_path / "x.txt", "old")

    def boom(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", boom)
    with pytest.raises(InputError, match="No space left") as err:
        atomic_write_text(p, "new")
    assert str(p) in str(err.value)
    assert p.read_text() == "old" and [f.name for f in tmp_path.iterdir()] == ["x.txt"]


def test_unwritable_output_folder(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")  # a file where a folder should be: fails even as root
    with pytest.raises(InputError, match="cannot write here") as err:
        atomic_write_text(blocker / "out" / "x.json", "{}")
    assert "output folder" in err.value.fix


_WRITER = """
import sys
from closecap.io.atomic import atomic_write_json
i = 0
while True:
    atomic_write_json(sys.argv[1], {"i": i, "pad": [i] * 20000})
    i += 1
    if i == 3:
        print("go", flush=True)
"""


def test_kill_9_never_leaves_a_partial_file(tmp_path):
    target = tmp_path / "state.json"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(target)], stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"go"
        time.sleep(0.3)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    data = json.loads(target.read_text())  # complete, parseable
    assert data["i"] >= 3 and data["pad"] == [data["i"]] * 20000
    clean_temporaries(tmp_path)
    assert [f.name for f in tmp_path.iterdir()] == ["state.json"]


def test_manifest_marks_ranges_and_reloads(tmp_path):
    path = tmp_path / "manifest.json"
    m = Manifest(path, meta={"calib": "a.toml", "views": 4})
    for f in [0, 1, 2, 3, 7, 8, 20]:
        m.mark("fit", f)
    m.mark("track", 0)
    assert json.loads(path.read_text())["stages"]["fit"] == [[0, 3], [7, 8], [20, 20]]
    again = Manifest(path, meta={"calib": "a.toml", "views": 4})
    assert again.is_done("fit", 8) and not again.is_done("fit", 9)
    assert again.missing("fit", 10) == [4, 5, 6, 9]
    assert again.finished("track") == {0}
    again.reset("track")
    assert Manifest(path).finished("track") == set()
    assert Manifest(path).meta == {"calib": "a.toml", "views": 4}


def test_manifest_of_another_job_is_refused(tmp_path):
    path = tmp_path / "manifest.json"
    Manifest(path, meta={"calib": "a.toml", "views": 4}).mark("fit", 0)
    with pytest.raises(CloseCapError, match="different job.*views") as err:
        Manifest(path, meta={"calib": "a.toml", "views": 5})
    assert "new output folder" in err.value.fix


def test_manifest_flush_every_and_context(tmp_path):
    path = tmp_path / "m.json"
    with Manifest(path, flush_every=10) as m:
        for f in range(5):
            m.mark("detect", f)
        assert not path.exists()
    assert Manifest(path).finished("detect") == set(range(5))


def test_corrupt_manifest(tmp_path):
    path = tmp_path / "m.json"
    path.write_text("[1, 2]")
    with pytest.raises(InputError, match="not a closecap manifest"):
        Manifest(path)
    path.write_text('{"stages": {"fit": [[0')
    with pytest.raises(InputError, match="malformed JSON"):
        Manifest(path)


def test_ranges_against_a_plain_set():
    rng = np.random.default_rng(5)
    r = manifest._Ranges()
    ref = set()
    for f in rng.integers(0, 300, 400):
        r.add(int(f))
        ref.add(int(f))
        if rng.random() < 0.3:
            for g in range(int(f) + 1, int(f) + 4):  # runs of consecutive frames
                r.add(g)
                ref.add(g)
    assert r.frames() == ref
    assert all((g in r) == (g in ref) for g in range(-2, 310))
    spans = r.to_list()
    assert all(a <= b for a, b in spans)
    assert all(spans[i][1] + 1 < spans[i + 1][0] for i in range(len(spans) - 1))  # disjoint
    assert manifest._Ranges(spans[::-1] + [[0, 0]]).frames() == ref | {0}
    with pytest.raises(ValueError):
        manifest._Ranges([[5, 2]])


def test_durable_false_skips_fsync_only(tmp_path, monkeypatch):
    calls = []
    real = os.fsync
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: calls.append(fd) or real(fd))
    atomic_write_json(tmp_path / "a.json", {"x": 1})
    assert len(calls) == 2  # the file and its folder
    atomic_write_json(tmp_path / "b.json", {"x": 2}, durable=False)
    Manifest(tmp_path / "m.json", durable=False).mark("fit", 3)
    assert len(calls) == 2
    assert json.loads((tmp_path / "b.json").read_text()) == {"x": 2}
    assert Manifest(tmp_path / "m.json").is_done("fit", 3)


def test_atomic_files_get_the_usual_mode(tmp_path):
    import os

    from closecap.io.atomic import atomic_write_bytes

    old = os.umask(0o022)
    try:
        p = atomic_write_bytes(tmp_path / "a.bin", b"x")
    finally:
        os.umask(old)
    assert (p.stat().st_mode & 0o777) == 0o644


def test_clean_temporaries_never_follows_a_link_out_of_the_folder(tmp_path):
    out, user = tmp_path / "out", tmp_path / "user"
    out.mkdir()
    user.mkdir()
    (user / ".tmp-x").write_text("the user's")
    (user / "keep.txt").write_text("the user's")
    (out / ".tmp-ours.123").write_text("")
    (out / "linked").symlink_to(user, target_is_directory=True)
    (out / ".tmp-link").symlink_to(user / "keep.txt")  # a link named like a temporary
    assert clean_temporaries(out / "linked", root=out) == 0
    assert clean_temporaries(out / "linked") == 0  # default root: the folder's parent
    assert clean_temporaries(out) == 2  # our temporary and the link itself
    assert (user / ".tmp-x").read_text() == "the user's"
    assert (user / "keep.txt").read_text() == "the user's"
    assert sorted(p.name for p in out.iterdir()) == ["linked"]
    # A folder inside the root reached through a link that stays inside is cleaned.
    (out / "real").mkdir()
    (out / "real" / ".tmp-y").write_text("")
    (out / "alias").symlink_to(out / "real", target_is_directory=True)
    assert clean_temporaries(out / "alias", root=out) == 1


def test_npz_bytes_do_not_depend_on_the_time_of_writing(tmp_path, monkeypatch):
    arrays = {"poses": np.arange(12.0).reshape(3, 4), "ids": np.array([3, 4])}
    a = atomic_write_npz(tmp_path / "a.npz", **arrays).read_bytes()
    now = time.time()
    monkeypatch.setattr(time, "time", lambda: now + 86400 * 400)  # zip entries carry a date
    b = atomic_write_npz(tmp_path / "b.npz", **arrays).read_bytes()
    c = atomic_write_npz(tmp_path / "c.npz", compressed=False, **arrays)
    assert a == b
    for path in (tmp_path / "b.npz", c):
        with np.load(path) as z:
            assert sorted(z.files) == ["ids", "poses"]
            np.testing.assert_array_equal(z["poses"], arrays["poses"])
            assert z["ids"].dtype == arrays["ids"].dtype
