"""Command-line entry point: ``closecap <command> ...``.

Each sub-command lives in its own module under :mod:`closecap.commands` and
exposes ``register(subparsers)``; the handler it installs (``func``) takes the
parsed arguments and returns an exit code. User errors (:class:`CloseCapError`)
are printed on one line with a non-zero exit, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from closecap import __version__
from closecap.errors import CloseCapError

# Sub-command modules, in the order ``--help`` lists them. Add yours here.
COMMAND_MODULES: list[str] = [
    "closecap.commands.run",
    "closecap.commands.view",
    "closecap.commands.detect",
    "closecap.commands.keypoints",
    "closecap.commands.calib",
    "closecap.commands.track",
    "closecap.commands.fit",
    "closecap.commands.synth",
    "closecap.commands.bench",
    "closecap.commands.body",
]

log = logging.getLogger("closecap")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="closecap",
        description="Markerless multi-view motion capture of closely interacting people.",
    )
    parser.add_argument("--version", action="version", version=f"closecap {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log more detail")
    parser.add_argument(
        "--debug", action="store_true", help="show full tracebacks for unexpected errors"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from closecap.runtime import tune_allocator

    tune_allocator()  # large NumPy temporaries stay in the process (see closecap.runtime)
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(message)s",
        stream=sys.stderr,
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CloseCapError as err:
        print(f"closecap: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("closecap: interrupted; finished frames are kept, rerun to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1
    except Exception as err:  # noqa: BLE001 - last line of defence for the CLI
        if args.debug:
            raise
        print(
            f"closecap: internal error: {type(err).__name__}: {err} "
            "(rerun with --debug for a traceback and report it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
