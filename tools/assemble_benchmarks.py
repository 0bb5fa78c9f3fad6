"""Assemble BENCHMARKS.md from the latest ``benchmarks/results/*.md`` tables.

Usage: ``python tools/assemble_benchmarks.py`` (after ``make bench`` or single
``python benchmarks/bench_<topic>.py --write`` runs). The hand-written summary of
targets lives in ``benchmarks/summary.md`` and comes first.
"""

from __future__ import annotations

import datetime
import os
import platform
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ORDER = (
    "summary",
    "detect",
    "cameras",
    "body",
    "body_watch",
    "prior",
    "track",
    "fit",
    "fit_baseline",
    "pipeline",
    "paper_tables",
    "io",
)


def main() -> None:
    results = ROOT / "benchmarks" / "results"
    files = {p.stem: p for p in results.glob("*.md")}
    names = [n for n in ORDER if n in files] + sorted(set(files) - set(ORDER))
    head = [
        "# Benchmarks",
        "",
        f"Assembled {datetime.date.today()} on {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()} (each table states its own "
        "date, machine and load). Reproduce a table with `python benchmarks/bench_<topic>.py "
        "--write`, then `python tools/assemble_benchmarks.py`.",
        "",
    ]
    summary = ROOT / "benchmarks" / "summary.md"
    body = [summary.read_text().strip(), ""] if summary.is_file() else []
    for n in names:
        body += [f"<!-- benchmarks/results/{n}.md -->", files[n].read_text().strip(), ""]
    text = "\n".join(head + body)
    text = text.replace("\n# ", "\n## ")  # one top-level title
    (ROOT / "BENCHMARKS.md").write_text(text.rstrip() + "\n")
    print(f"wrote {ROOT / 'BENCHMARKS.md'} from {len(names)} tables")


if __name__ == "__main__":
    main()
