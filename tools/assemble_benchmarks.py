"""Assemble BENCHMARKS.md from ``benchmarks/summary.md`` and ``benchmarks/results/*.md``.

Usage:

- ``python tools/assemble_benchmarks.py``: after ``make bench`` or single ``python
  benchmarks/bench_<topic>.py --write`` runs, write BENCHMARKS.md from the sources: the
  hand-written summary of targets (``benchmarks/summary.md``) first, then every table.
- ``python tools/assemble_benchmarks.py --split``: the other way, after BENCHMARKS.md was
  edited by hand (a summary row, a note under a table): every part of it goes back to its
  source (the text before the first ``<!-- benchmarks/results/NAME.md -->`` marker to the
  summary, the text after each marker to that table), then BENCHMARKS.md is assembled again.
- ``python tools/assemble_benchmarks.py --check``: exit 1 if BENCHMARKS.md is not what the
  sources assemble to (the "Assembled" line aside).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import sys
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
MARKER = re.compile(r"^<!-- benchmarks/results/([A-Za-z0-9_]+)\.md -->$", re.M)


def assemble(root: Path = ROOT) -> str:
    """BENCHMARKS.md's text from the sources under ``root``."""
    results = root / "benchmarks" / "results"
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
    summary = root / "benchmarks" / "summary.md"
    body = [summary.read_text().strip(), ""] if summary.is_file() else []
    for n in names:
        body += [f"<!-- benchmarks/results/{n}.md -->", files[n].read_text().strip(), ""]
    text = "\n".join(head + body)
    text = text.replace("\n# ", "\n## ")  # one top-level title
    return text.rstrip() + "\n"


def split(root: Path = ROOT) -> list[str]:
    """Write BENCHMARKS.md's parts back to their sources; returns the names written."""
    text = (root / "BENCHMARKS.md").read_text()
    parts = MARKER.split(text)  # [before, name, section, name, section, ...]
    before = parts[0].split("\n", 4)[4] if parts[0].startswith("# Benchmarks\n") else parts[0]
    written = ["summary"]
    (root / "benchmarks" / "summary.md").write_text(before.strip() + "\n")
    for name, section in zip(parts[1::2], parts[2::2], strict=True):
        (root / "benchmarks" / "results" / f"{name}.md").write_text(section.strip() + "\n")
        written.append(name)
    return written


def _body(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if not ln.startswith("Assembled ")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--split", action="store_true", help="BENCHMARKS.md back to its sources")
    mode.add_argument("--check", action="store_true", help="exit 1 if BENCHMARKS.md is stale")
    opts = ap.parse_args(argv)
    target = ROOT / "BENCHMARKS.md"
    if opts.check:
        if _body(assemble()) != _body(target.read_text()):
            print(
                "BENCHMARKS.md differs from benchmarks/summary.md + benchmarks/results/*.md: "
                "run python tools/assemble_benchmarks.py --split (hand edits) or without it",
                file=sys.stderr,
            )
            return 1
        return 0
    if opts.split:
        names = split()
        print(f"split BENCHMARKS.md into {len(names)} sources")
    target.write_text(assemble())
    print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
