"""``closecap batch TAKES.toml``: many takes in one command (see :mod:`closecap.pipeline.batch`)."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Iterator
from pathlib import Path

from closecap.cli import user_error_line
from closecap.commands import run as run_command
from closecap.errors import CloseCapError
from closecap.pipeline import distributed
from closecap.pipeline.batch import Take, TakeResult, read_takes, run_takes, summary_table
from closecap.pipeline.run import RunResult, run_pipeline


def register(sub) -> None:
    p = sub.add_parser(
        "batch",
        help="run many takes, each a run job, with a summary table at the end",
        description="Run every take of TAKES.toml ([takes.NAME] tables: videos, images or "
        "keypoints, calib, out, and the run settings as sub-tables; docs/batch.md). A take "
        "that fails is reported on one line and the others still run; the exit code is 2 if "
        "any take failed. Rerunning resumes: finished takes are skipped.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("takes", type=Path, metavar="TAKES.toml", help="the batch file")
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="run the takes on N local Ray worker processes (one Ray instance for all takes)",
    )
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run the takes on the Ray cluster at ADDRESS (host:port of its head, or auto)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=main)


def _run_args() -> argparse.Namespace:
    """The options of ``closecap run`` as given when none is: a take's settings come from
    the batch file alone."""
    parser = argparse.ArgumentParser(add_help=False)
    run_command.register(parser.add_subparsers())
    return parser.parse_args(["run"])


@contextlib.contextmanager
def _shared_ray(workers: int | None, address: str | None) -> Iterator[None]:
    """One Ray instance (or connection) for every take: started before the first take and
    shut down after the last; each take's run finds it initialised and leaves it running."""
    ray = distributed.import_ray()
    started = distributed.connect(ray, workers, address)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def main(args) -> int:
    takes = read_takes(args.takes)  # a broken batch file: one line, nothing runs
    progress = not args.no_progress and sys.stderr.isatty()
    defaults = _run_args()
    shared = args.workers is not None or args.ray is not None
    if args.workers is not None and args.ray is not None:
        raise CloseCapError("give --workers or --ray, not both", fix="--workers N runs locally")
    if args.workers is not None and args.workers < 1:
        raise CloseCapError(f"--workers must be 1 or more, got {args.workers}", fix="e.g. 2")

    def run_one(take: Take) -> RunResult:
        cfg = run_command.build_config(defaults, doc=take.doc, where=args.takes)
        print(f"take {take.name}: {cfg.out}", file=sys.stderr)
        if not shared:
            return run_pipeline(cfg, progress=progress)
        return distributed.run_distributed(
            cfg, workers=args.workers, address=args.ray, progress=progress
        )

    def report(res: TakeResult) -> None:
        if res.error is not None:
            print(f"closecap: error: take {res.name}: {res.error}", file=sys.stderr)

    with _shared_ray(args.workers, args.ray) if shared else contextlib.nullcontext():
        results = run_takes(takes, run_one, user_error_line, report)
    print(summary_table(results))
    if any(r.status == "error" for r in results):
        return 1
    return 2 if any(r.status == "failed" for r in results) else 0
