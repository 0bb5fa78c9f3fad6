"""Atheris fuzz targets for the 2D keypoint, results, EasyMocap and run-config readers.

One target per reader, selected by the first argument; the rest goes to libFuzzer::

    pip install atheris
    PYTHONPATH=src python tools/fuzz/fuzz_keypoints.py openpose -max_total_time=3600 corpus/
    PYTHONPATH=src python tools/fuzz/fuzz_keypoints.py --list

Each input is written to a file and read by the target's reader (and its frames consumed).
An input passes when the reader loads it or raises a :class:`closecap.errors.CloseCapError`
whose message is one line; any other exception, or a message holding a newline, is a finding
(atheris stops and writes the input as ``crash-*``). :data:`SEEDS` lists the real files each
target starts from (copied into the corpus folder when it is empty). The standing fuzz test
``tests/fuzz/test_fuzz_keypoints.py`` runs the same :func:`one_input` on seeded mutations of
those files; this script runs for hours where atheris is installed (docs/fuzzing.md).
"""

from __future__ import annotations

import logging
import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

from closecap.errors import CloseCapError

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"


def _read_openpose(path: Path) -> None:
    from closecap.io import read_openpose_frame

    for p in read_openpose_frame(path):
        p.bbox()


def _read_results(path: Path) -> None:
    from closecap.io import read_results_json

    for _, people in read_results_json(path):
        for p in people:
            p.bbox()


def _read_smpl(path: Path) -> None:
    from closecap.io import read_smpl_frame

    read_smpl_frame(path, frame=0)


def _read_keypoints3d(path: Path) -> None:
    from closecap.io import read_keypoints3d_frame

    read_keypoints3d_frame(path)


_PARSER = None


def _read_config(path: Path) -> None:
    """The whole ``closecap run --config FILE`` settings path (no job is started)."""
    global _PARSER
    from closecap.cli import build_parser
    from closecap.commands.run import build_config

    if _PARSER is None:
        _PARSER = build_parser()
    args = _PARSER.parse_args(["run", "--config", str(path)])
    build_config(args).stage_range()


def _read_folder(path: Path, name: str) -> None:
    """The file as the only view of a keypoint folder (``keypoints show`` reads it so)."""
    from closecap.io import read_keypoints_dir

    root = path.parent / "kp"
    shutil.rmtree(root, ignore_errors=True)
    (root / "cam01").mkdir(parents=True)
    shutil.copyfile(path, root / "cam01" / name)
    for frame in read_keypoints_dir(root, ["cam01"]):
        for people in frame.views:
            for p in people:
                p.bbox()


READERS: dict[str, Callable[[Path], None]] = {
    "openpose": _read_openpose,
    "results": _read_results,
    "smpl": _read_smpl,
    "keypoints3d": _read_keypoints3d,
    "config": _read_config,
    "folder_openpose": lambda p: _read_folder(p, "cam01_000000000000_keypoints.json"),
    "folder_results": lambda p: _read_folder(p, "alphapose-results.json"),
}

SEEDS: dict[str, tuple[Path, ...]] = {
    "openpose": (
        DATA / "io" / "openpose_body25_keypoints.json",
        DATA / "io" / "openpose_coco18_keypoints.json",
        DATA / "io" / "openpose_coco17_keypoints.json",
        DATA / "detect" / "Demo_MultiPerson" / "cam01" / "cam01_000000000000_keypoints.json",
    ),
    "results": (DATA / "io" / "alphapose-results.json", DATA / "io" / "coco_results.json"),
    "smpl": (DATA / "io" / "easymocap_smpl_000000.json",),
    "keypoints3d": (DATA / "io" / "easymocap_keypoints3d_000000.json",),
    "config": (ROOT / "examples" / "config.toml",),
    "folder_openpose": (DATA / "io" / "openpose_body25_keypoints.json",),
    "folder_results": (DATA / "io" / "alphapose-results.json",),
}


class Finding(AssertionError):
    """A reader broke the one-line promise on an input."""


def one_input(reader: str, data: bytes, workdir: Path) -> None:
    """Write ``data`` under ``workdir`` and run reader ``reader`` on it.

    Returns when the file loads or is refused with a one-line CloseCapError; raises
    :class:`Finding` when the message has a line break, and lets any other exception out.
    """
    suffix = ".toml" if reader == "config" else ".json"
    path = Path(workdir) / f"input{suffix}"
    path.write_bytes(data)
    try:
        READERS[reader](path)
    except CloseCapError as err:
        text = str(err)
        if "\n" in text or "\r" in text:
            raise Finding(f"{reader}: message is not one line: {text!r}") from err


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help", "--list") or argv[0] not in READERS:
        print(__doc__.split("\n\n")[1])
        print("targets:", ", ".join(READERS))
        return 0 if argv and argv[0] in ("-h", "--help", "--list") else 2
    import atheris  # optional: only the long runs need it (pip install atheris)

    reader, rest = argv[0], argv[1:]
    corpus = [Path(a) for a in rest if not a.startswith("-")]
    for folder in corpus:
        if folder.is_dir() and not any(folder.iterdir()):
            for seed in SEEDS[reader]:
                shutil.copy(seed, folder / seed.name)
    logging.disable(logging.WARNING)  # readers warn about every damaged value they drop
    workdir = Path(tempfile.mkdtemp(prefix=f"fuzz-{reader}-"))

    def test_one(data: bytes) -> None:
        one_input(reader, data, workdir)

    # Coverage comes from closecap's own modules only (instrumenting NumPy too takes minutes).
    with atheris.instrument_imports(include=["closecap"]):
        import closecap.cli
        import closecap.commands.run
        import closecap.io  # noqa: F401

        closecap.cli.build_parser()  # imports every sub-command module
    atheris.Setup([sys.argv[0], *rest], test_one)
    atheris.Fuzz()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
