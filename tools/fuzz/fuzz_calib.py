"""Fuzz one calibration reader, coverage-guided with atheris or by seeded mutations.

    python tools/fuzz/fuzz_calib.py FORMAT [-atheris_runs=N ...]       # needs: pip install atheris
    python tools/fuzz/fuzz_calib.py FORMAT --mutations 20000 [--seed 1] [--batch 2000]

FORMAT: easymocap (mutates intri.yml), easymocap-extri, pose2sim, qualisys, panoptic,
voxelpose or fourda. Seed files: ``tests/data/calib/seeds`` and ``examples/demo`` (or
``--seed-file PATH``). Every input must load into valid cameras (the checks of
``tests/fuzz/test_fuzz_calib.py``) or raise ``CloseCapError`` with a one-line message;
anything else is a finding. With atheris a finding stops the run and leaves a
``crash-*`` file to replay (``python tools/fuzz/fuzz_calib.py FORMAT crash-...``).

``--mutations`` needs no extra package: it runs the seeded mutations of
``tests/fuzz/mutate.py`` in child processes of ``--batch`` cases each, so a case that kills
the interpreter (a C-level crash) is counted and reported by its label, and the run goes on
after it. It prints a summary and exits 1 when anything failed or crashed.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT / "src"), str(ROOT / "tests")]

from fuzz.mutate import mutations  # noqa: E402
from fuzz.test_fuzz_calib import check_cameras  # noqa: E402

from closecap.calib import read_calibration  # noqa: E402 - after the path set-up above
from closecap.errors import CloseCapError  # noqa: E402

SEEDS = ROOT / "tests" / "data" / "calib" / "seeds"
FORMATS = {  # format: (seed file or folder, file to mutate)
    "easymocap": (SEEDS / "easymocap", "intri.yml"),
    "easymocap-extri": (SEEDS / "easymocap", "extri.yml"),
    "pose2sim": (SEEDS / "Calib.toml", ""),
    "qualisys": (ROOT / "examples" / "demo" / "calibration" / "Calib.qca.txt", ""),
    "panoptic": (SEEDS / "panoptic.json", ""),
    "voxelpose": (SEEDS / "voxelpose.json", ""),
    "fourda": (SEEDS / "fourda.json", ""),
}


class Target:
    """A work folder holding the seed; :meth:`run` tries one input and says what went wrong
    (None: loaded into valid cameras or refused with a one-line CloseCapError)."""

    def __init__(self, source: Path, target: str):
        logging.getLogger("closecap.calib").setLevel(logging.ERROR)  # "no image size" warnings
        self.tmp = tempfile.mkdtemp(prefix="fuzz-calib-")
        work = Path(self.tmp)
        if source.is_dir():
            for f in source.iterdir():
                shutil.copy(f, work / f.name)
            self.entry, self.victim = work, work / target
            self.seed = (source / target).read_bytes()
        else:
            self.entry = self.victim = work / source.name
            self.seed = source.read_bytes()

    def run(self, data: bytes) -> str | None:
        self.victim.write_bytes(data)
        try:
            cams = read_calibration(self.entry)
        except CloseCapError as err:
            msg = str(err)
            if "\n" in msg or "\r" in msg:
                return f"message on more than one line: {msg[:300]!r}"
            return None
        except Exception as err:  # noqa: BLE001 - the point of fuzzing
            return f"{type(err).__name__}: {str(err)[:300]}"
        return check_cameras(cams)

    def close(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def _atheris(target: Target, argv: list[str]) -> None:
    try:
        import atheris  # optional: only this mode needs it
    except ImportError:
        sys.exit("atheris is not installed (pip install atheris); or use --mutations N")
    seeds = Path(target.tmp) / "corpus"
    seeds.mkdir()
    (seeds / "seed").write_bytes(target.seed)

    def one_input(data: bytes) -> None:
        why = target.run(data)
        if why:
            raise RuntimeError(why)

    atheris.instrument_all()  # coverage feedback for the already imported closecap code
    atheris.Setup([sys.argv[0], *argv, str(seeds)], one_input)
    atheris.Fuzz()


def _child(target: Target, seed: int, start: int, count: int) -> None:
    """Run cases start..start+count-1 of ``seed``; one label line before each case."""
    for i, (label, data) in enumerate(mutations(target.seed, seed, start + count)):
        if i < start:
            continue
        print(f"case {i} {label}", flush=True)
        why = target.run(data)
        if why:
            print("FAIL " + json.dumps(f"{label}: {why}"), flush=True)


def _mutations(fmt: str, seed_file: Path | None, seed: int, total: int, batch: int) -> int:
    failures, crashes, start = [], [], 0
    while start < total:
        count = min(batch, total - start)
        argv = [sys.executable, __file__, fmt, "--child", str(start), str(count), "--seed"]
        argv += [str(seed)] + (["--seed-file", str(seed_file)] if seed_file else [])
        proc = subprocess.run(argv, capture_output=True, text=True)
        lines = proc.stdout.splitlines()
        failures += [json.loads(x[5:]) for x in lines if x.startswith("FAIL ")]
        done = [x for x in lines if x.startswith("case ")]
        if proc.returncode == 0:
            start += count
            continue
        if not done:
            print(proc.stderr[-2000:], file=sys.stderr)
            return 2
        last = done[-1].split(" ", 2)
        crashes.append(f"{last[2]} (exit {proc.returncode})")
        start = int(last[1]) + 1
    print(f"{fmt}: {total} cases (seed {seed}), {len(failures)} failures, {len(crashes)} crashes")
    for line in failures[:20] + crashes[:20]:
        print("  " + line)
    return 1 if failures or crashes else 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("format", choices=sorted(FORMATS))
    p.add_argument("--mutations", type=int, default=0, metavar="N", help="seeded cases to run")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--batch", type=int, default=2000, help="cases per child process")
    p.add_argument("--seed-file", type=Path, default=None, help="another file to mutate")
    p.add_argument("--child", nargs=2, type=int, metavar=("START", "COUNT"), help=argparse.SUPPRESS)
    args, rest = p.parse_known_args()
    source, target = FORMATS[args.format]
    if args.seed_file is not None:
        source, target = (args.seed_file, "") if args.seed_file.is_file() else (source, target)
    t = Target(source, target)
    try:
        if args.child:
            _child(t, args.seed, *args.child)
            return 0
        if args.mutations:
            return _mutations(args.format, args.seed_file, args.seed, args.mutations, args.batch)
        _atheris(t, rest)
        return 0
    finally:
        t.close()


if __name__ == "__main__":
    sys.exit(main())
