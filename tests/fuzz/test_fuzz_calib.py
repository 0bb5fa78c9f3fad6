"""Standing fuzz test of every calibration reader (issue #20).

Seeded mutations (:mod:`fuzz.mutate`) of real files of every format must either load into
valid cameras (safe unique names, finite values, a rotation, sizes and distances in range,
drawable by ``calib show``) or raise :class:`CloseCapError` with a one-line message naming
the file. Any other exception fails the test with the case's label (``seed=.. case=..``),
from which :func:`fuzz.mutate.mutations` rebuilds the case. The committed seeds
(``tests/data/calib/seeds``, ``examples/demo``) always run; the shared data's Qualisys,
Panoptic and Shelf/Campus files run when ``../shared/data`` is present.

EasyMocap YAML once went through OpenCV's parser, which aborts the process on some inputs;
its cases run in a child process so that a crash fails the test instead of killing pytest.

Run one batch by hand: ``PYTHONPATH=src:tests python -m fuzz.test_fuzz_calib FORMAT PATH
TARGET SEED COUNT`` (prints the failures as JSON).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

import closecap
from closecap.calib import load_calibration
from closecap.calib._util import MAX_CAMERA_DISTANCE_M
from closecap.calib.plot import draw_rig
from closecap.cameras import Camera
from closecap.cameras.camera import MAX_IMAGE_SIDE
from closecap.commands.calib import camera_table
from closecap.errors import CloseCapError
from closecap.io.naming import unsafe_name_reason
from fuzz.mutate import mutations

ROOT = Path(__file__).resolve().parents[2]
SEEDS = ROOT / "tests" / "data" / "calib" / "seeds"
DATA = ROOT / ".." / "shared" / "data"
P2S = DATA / "pose2sim"
SHELF = DATA / "shelf_campus_samples"

# (format, file or EasyMocap folder, file to mutate, seed, cases)
COMMITTED = [
    ("easymocap", SEEDS / "easymocap", "intri.yml", 1, 300),
    ("easymocap", SEEDS / "easymocap", "extri.yml", 2, 200),
    ("easymocap", SEEDS / "easymocap_crlf", "intri.yml", 3, 200),
    ("pose2sim", SEEDS / "Calib.toml", "Calib.toml", 4, 500),
    ("qualisys", ROOT / "examples" / "demo" / "calibration" / "Calib.qca.txt", "", 5, 400),
    ("panoptic", SEEDS / "panoptic.json", "", 6, 300),
    ("voxelpose", SEEDS / "voxelpose.json", "", 7, 300),
    ("fourda", SEEDS / "fourda.json", "", 8, 300),
]
REAL = [
    ("qualisys", P2S / "Demo_MultiPerson" / "calibration" / "Calib.qca.txt", "", 11, 150),
    ("qualisys", P2S / "Demo_SinglePerson" / "calibration" / "Calib.qca.txt", "", 12, 100),
    ("panoptic", DATA / "panoptic" / "160906_band1" / "calibration_160906_band1.json", "", 13, 60),
    ("voxelpose", SHELF / "shelf_voxelpose_calibration" / "calibration_shelf.json", "", 14, 150),
    ("voxelpose", SHELF / "campus_voxelpose_calibration" / "calibration_campus.json", "", 15, 100),
]


def check_cameras(cams) -> str | None:
    """Why a loaded rig is not valid, or None."""
    names = [c.name for c in cams]
    if not cams or len({n.casefold() for n in names}) != len(names):
        return f"empty or repeated names {names}"
    for c in cams:
        if not isinstance(c, Camera) or unsafe_name_reason(c.name) is not None:
            return f"bad camera or name {c.name!r}"
        arrays = (c.K, c.dist, c.R, c.t)
        if not all(np.all(np.isfinite(a)) for a in arrays):
            return f"camera {c.name!r}: non-finite values"
        if not (1 <= c.width <= MAX_IMAGE_SIDE and 1 <= c.height <= MAX_IMAGE_SIDE):
            return f"camera {c.name!r}: size {c.width}x{c.height}"
        if np.abs(c.R @ c.R.T - np.eye(3)).max() > 1e-9 or abs(np.linalg.det(c.R) - 1) > 1e-9:
            return f"camera {c.name!r}: R is not a rotation"
        if not np.linalg.norm(c.center) <= MAX_CAMERA_DISTANCE_M:
            return f"camera {c.name!r}: centre {c.center}"
    camera_table(cams)
    img = draw_rig(cams, size=160)
    return None if img.shape == (160, 160, 3) else "bad drawing"


def run_cases(fmt: str, source: Path, target: str, seed: int, count: int, trace=None) -> dict:
    """Mutate ``target`` of ``source`` ``count`` times; {'loaded', 'refused', 'failures'}."""
    out = {"loaded": 0, "refused": 0, "failures": []}
    calib_log = logging.getLogger("closecap.calib")
    level = calib_log.level
    calib_log.setLevel(logging.ERROR)  # "no image size stored" warnings, thousands of them
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if source.is_dir():
            for f in source.iterdir():
                shutil.copy(f, work / f.name)
            entry = work
            victim = work / target
        else:
            entry = victim = work / source.name
        original = (source / target if source.is_dir() else source).read_bytes()
        try:
            for label, data in mutations(original, seed, count):
                label = f"{fmt} {source.name}/{target} {label}"
                if trace is not None:
                    print(label, file=trace, flush=True)
                victim.write_bytes(data)
                try:
                    cams = load_calibration(entry)[1]
                except CloseCapError as err:
                    msg = str(err)
                    if "\n" in msg or "\r" in msg or str(victim.parent) not in msg:
                        out["failures"].append(f"{label}: message {msg[:300]!r}")
                    out["refused"] += 1
                    continue
                except Exception as err:  # noqa: BLE001 - the point of the test
                    out["failures"].append(f"{label}: {type(err).__name__}: {str(err)[:300]}")
                    continue
                try:
                    why = check_cameras(cams)
                except Exception as err:  # noqa: BLE001
                    why = f"{type(err).__name__} after loading: {str(err)[:300]}"
                if why:
                    out["failures"].append(f"{label}: {why}")
                out["loaded"] += 1
        finally:
            calib_log.setLevel(level)
    return out


def _run(fmt, source, target, seed, count) -> dict:
    if not source.exists():
        pytest.skip(f"{source} not available")
    if fmt != "easymocap":
        return run_cases(fmt, source, target, seed, count)
    # In a child process: a C-level crash must fail the test, not end the session.
    env = dict(os.environ)
    paths = [str(ROOT / "tests"), str(Path(closecap.__file__).resolve().parents[1])]
    env["PYTHONPATH"] = os.pathsep.join(paths + [env.get("PYTHONPATH", "")])
    argv = [sys.executable, "-m", "fuzz.test_fuzz_calib", fmt, str(source), target]
    proc = subprocess.run(
        argv + [str(seed), str(count)], capture_output=True, text=True, env=env, timeout=600
    )
    last = proc.stderr.strip().splitlines()[-3:]
    assert proc.returncode == 0, f"child died ({proc.returncode}) after: {last}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _case_id(case) -> str:
    return f"{case[0]}-{case[1].name}-{case[2] or 'file'}"


@pytest.mark.parametrize("case", COMMITTED, ids=_case_id)
def test_fuzz_committed_seeds(case):
    result = _run(*case)
    assert not result["failures"], "\n".join(result["failures"][:20])
    assert result["loaded"] > 0 and result["refused"] > 0  # both outcomes are exercised


@pytest.mark.needs_data
@pytest.mark.parametrize("case", REAL, ids=_case_id)
def test_fuzz_real_files(case):
    result = _run(*case)
    assert not result["failures"], "\n".join(result["failures"][:20])


if __name__ == "__main__":
    fmt_, path_, target_, seed_, count_ = sys.argv[1:6]
    res = run_cases(fmt_, Path(path_), target_, int(seed_), int(count_), trace=sys.stderr)
    print(json.dumps(res))
