"""Helpers shared by the ``bench_*.py`` scripts: a calibrated timing loop, result files."""

from __future__ import annotations

import time
from collections.abc import Callable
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
