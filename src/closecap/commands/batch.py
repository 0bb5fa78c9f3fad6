"""``closecap batch TAKES.toml``: many takes in one command (see :mod:`closecap.pipeline.batch`)."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
from collections.abc import Iterator
from pathlib import Path

from closecap.cli import user_error_line
from closecap.commands import run as run_command
from closecap.errors import CloseCapError
from closecap.pipeline.batch import Take, TakeResult, read_takes, run_takes, summary_table
from closecap.pipeline.run import RunResult, run_pipeline

DISTRIBUTED = "closecap.pipeline.distributed"  # the Ray runner (``closecap run --workers``)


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


def _distributed():
    """The distributed runner module, or CloseCapError (one line) when this closecap has none."""
    try:
        # Imported by name, only with --workers/--ray: the module (and Ray, its optional
        # extra) is not needed by the default single-process batch.
        return importlib.import_module(DISTRIBUTED)
    except ModuleNotFoundError as err:
        if err.name != DISTRIBUTED:
            raise
        raise CloseCapError(
            "--workers and --ray need the distributed runner "
            f"({DISTRIBUTED}), which this closecap does not have",
            fix="leave --workers and --ray out to run the takes one after another",
        ) from None


@contextlib.contextmanager
def _shared_ray(distributed, workers: int | None, address: str | None) -> Iterator[None]:
    """One Ray instance (or connection) for every take: started before the first take and
    shut down after the last; each take's run finds it initialised and leaves it running."""
    import_ray = getattr(distributed, "import_ray", None)
    connect = getattr(distributed, "connect", None)
    if import_ray is None or connect is None:  # each run then starts and stops its own
        yield
        return
    ray = import_ray()
    started = connect(ray, workers, address)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def main(args) -> int:
    takes = read_takes(args.takes)  # a broken batch file: one line, nothing runs
    progress = not args.no_progress and sys.stderr.isatty()
    defaults = _run_args()
    distributed = None
    if args.workers is not None or args.ray is not None:
        if args.workers is not None and args.workers < 1:
            raise CloseCapError(f"--workers must be 1 or more, got {args.workers}", fix="e.g. 2")
        distributed = _distributed()

    def run_one(take: Take) -> RunResult:
        cfg = run_command.build_config(defaults, doc=take.doc, where=args.takes)
        print(f"take {take.name}: {cfg.out}", file=sys.stderr)
        if distributed is None:
            return run_pipeline(cfg, progress=progress)
        return distributed.run_distributed(
            cfg, workers=args.workers, address=args.ray, progress=progress
        )

    def report(res: TakeResult) -> None:
        if res.error is not None:
            print(f"closecap: error: take {res.name}: {res.error}", file=sys.stderr)

    ray = _shared_ray(distributed, args.workers, args.ray) if distributed else None
    with ray if ray is not None else contextlib.nullcontext():
        results = run_takes(takes, run_one, user_error_line, report)
    print(summary_table(results))
    if any(r.status == "error" for r in results):
        return 1
    return 2 if any(r.status == "failed" for r in results) else 0
