"""Paper-style tables (Table 1 views, Table 2 tracking, 4.4 timings) on synthetic scenes.

Runs the same code as ``closecap bench``. ``--write`` also writes
``benchmarks/results/paper_tables.md``.

    .venv/bin/python benchmarks/bench_paper_tables.py [--quick] [--model toy] [--write]
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from closecap.commands.bench import config_from_args
from closecap.eval.bench import run_bench
from closecap.io import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results" / "paper_tables.md"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--scene", default="auto", choices=("auto", "salsa", "procedural"))
    parser.add_argument("--model", default="default")
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", default="default", choices=("clean", "default", "hard"))
    parser.add_argument("--trial", default="01")
    parser.add_argument(
        "--data-root", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data")
    )
    parser.add_argument("--no-fit", action="store_true")
    parser.add_argument("--images", action="store_true", help="render images (paper tracker)")
    parser.add_argument("--no-panoptic", action="store_true", help="skip Table 3")
    parser.add_argument("--write", action="store_true", help=f"also write {RESULTS}")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    report = run_bench(config_from_args(args))
    print(report, end="")
    if args.write:
        atomic_write_text(RESULTS, report)


if __name__ == "__main__":
    main()
