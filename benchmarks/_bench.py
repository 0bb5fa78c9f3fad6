"""Helpers shared by the ``bench_*.py`` scripts: a calibrated timing loop, result files,
and worker processes that run another git revision side by side with this checkout."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def loop_count(fn: Callable[[], object], min_time: float) -> tuple[int, float]:
    """Calls per timing loop: after one warm-up call, double ``n`` until ``n`` calls take at
    least ``min_time`` seconds (wall). Returns ``n`` and that last loop's seconds."""
    fn()
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        dt = time.perf_counter() - t0
        if dt >= min_time:
            return n, dt
        n *= 2


def write_result(name: str, text: str) -> Path:
    """Write ``text`` to ``benchmarks/results/<name>``; returns the path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / name
    path.write_text(text)
    return path


@contextmanager
def revision_source(root: Path, rev: str) -> Iterator[tuple[Path, str]]:
    """The ``src`` folder of git revision ``rev`` of the repository at ``root``, unpacked in
    a temporary directory, and its short commit id."""
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(
            ["git", "-C", str(root), "archive", rev, "src"], capture_output=True, check=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", rev],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        yield Path(tmp) / "src", commit


class Worker:
    """A benchmark script serving timings in its own process: one request line in, one JSON
    line out (the script prints "ready" first).

    argv: the script and its arguments; src: a ``src`` folder to import ``closecap`` from
    (another revision, see :func:`revision_source`), or None for this checkout.
    """

    def __init__(self, argv: list[str], src: Path | None, cwd: Path):
        env = dict(os.environ)
        if src is not None:
            env["PYTHONPATH"] = os.pathsep.join(
                [str(src)] + [p for p in [env.get("PYTHONPATH")] if p]
            )
        self.proc = subprocess.Popen(
            [sys.executable, *argv],
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=tempfile.gettempdir() if src is not None else cwd,
        )
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError(f"benchmark worker {argv} failed to start")

    def ask(self, request: str):
        self.proc.stdin.write(request + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()
