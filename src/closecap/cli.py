"""Command-line entry point: ``closecap <command> ...``.

Each sub-command lives in its own module under :mod:`closecap.commands` and
exposes ``register(subparsers)``; the handler it installs (``func``) takes the
parsed arguments and returns an exit code. User errors (:class:`CloseCapError`)
are printed on one line with a non-zero exit, never as a traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import re
import sys
from collections.abc import Sequence

from closecap import __version__
from closecap.errors import CloseCapError, one_line
from closecap.runtime import tune_allocator

# Sub-command modules, in the order ``--help`` lists them. Add yours here.
COMMAND_MODULES: list[str] = [
    "closecap.commands.run",
    "closecap.commands.batch",
    "closecap.commands.view",
    "closecap.commands.detect",
    "closecap.commands.masks",
    "closecap.commands.keypoints",
    "closecap.commands.calib",
    "closecap.commands.sync",
    "closecap.commands.track",
    "closecap.commands.fit",
    "closecap.commands.synth",
    "closecap.commands.bench",
    "closecap.commands.eval",
    "closecap.commands.body",
]

log = logging.getLogger("closecap")


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line (exit 2), like every other
    user error, instead of the usage block; ``--help`` still prints the whole usage.
    Sub-command parsers inherit the class."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` that shows an option's default only where it says something: not for
    None (the option is unset, its help says what happens then) nor for on/off flags."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default is None or isinstance(action, argparse._StoreTrueAction):
            return action.help or ""
        return super()._get_help_string(action)


def _use_defaults_formatter(parser: argparse.ArgumentParser) -> None:
    """Give every (sub-)parser that asked for ArgumentDefaultsHelpFormatter the one above."""
    if parser.formatter_class is argparse.ArgumentDefaultsHelpFormatter:
        parser.formatter_class = DefaultsHelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _use_defaults_formatter(child)


# An option value that starts with "-" and a digit ("--frames -5:3") would be read by
# argparse as an option; such values are joined to their option ("--frames=-5:3") so the
# option's own check reports them in one line.
_DASH_VALUE = re.compile(r"-\d")
_VALUE_OPTIONS = ("--frames",)


def _join_dash_values(argv: list[str]) -> list[str]:
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in _VALUE_OPTIONS and i + 1 < len(argv) and _DASH_VALUE.match(argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


_OS_FIXES = {
    errno.EACCES: "check the permissions of the file or folder",
    errno.EPERM: "check the permissions of the file or folder",
    errno.EISDIR: "give a file here, not a folder",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.ENOENT: "check the path",
    errno.ENOSPC: "free some disk space and rerun (finished frames are kept)",
    errno.EROFS: "write to a folder on a writable disk",
    errno.ENAMETOOLONG: "use a shorter path",
}


def user_error_line(err: BaseException) -> str | None:
    """The one-line message for an error the user's files or machine caused that no reader
    turned into a :class:`CloseCapError`, or None for a genuine bug.

    OSError family (permissions, a folder where a file belongs, a full disk): the path
    and the fix. UnicodeDecodeError: a user file that is not UTF-8 text. MemoryError: an
    input too large for this machine.
    """
    if isinstance(err, OSError) and not isinstance(err, BrokenPipeError):
        where = f"{err.filename}: " if err.filename is not None else ""
        reason = err.strerror or type(err).__name__
        fix = _OS_FIXES.get(err.errno, "check the path, the permissions and the disk")
        return f"{where}{reason} ({fix})"
    if isinstance(err, UnicodeDecodeError):
        return (
            f"an input file is not UTF-8 text ({err.reason} at byte {err.start}) "
            "(check the input files are the text files they should be, or re-export them)"
        )
    if isinstance(err, MemoryError):
        return (
            "out of memory (an input is larger than this machine can hold: check the sizes "
            "given, use fewer frames (--frames) or a machine with more memory)"
        )
    return None


def build_parser(modules: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The command line's parser, with the sub-commands of ``modules`` (default: all of
    :data:`COMMAND_MODULES`)."""
    parser = OneLineParser(
        prog="closecap",
        description="Markerless multi-view motion capture of closely interacting people.",
    )
    parser.add_argument("--version", action="version", version=f"closecap {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log more detail")
    parser.add_argument(
        "--debug", action="store_true", help="show full tracebacks for unexpected errors"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES if modules is None else modules:
        importlib.import_module(name).register(sub)
    _use_defaults_formatter(parser)
    return parser


def command_module(argv: Sequence[str]) -> str | None:
    """The module of the sub-command ``argv`` names (its first word after the options of
    ``closecap`` itself, none of which takes a value), None when there is none or a help
    option comes before it. A command's module registers that one command, named after it."""
    for arg in argv:
        if arg in ("-h", "--help"):
            return None
        if not arg.startswith("-"):
            module = f"closecap.commands.{arg}"
            return module if module in COMMAND_MODULES else None
    return None


def main(argv: list[str] | None = None) -> int:
    tune_allocator()  # large NumPy temporaries stay in the process (see closecap.runtime)
    words = _join_dash_values(sys.argv[1:] if argv is None else list(argv))
    module = command_module(words)
    # Only the command given is imported: a run does not wait for the others' imports and
    # parsers (about 0.25 s of CPU time)
    parser = build_parser([module]) if module is not None else build_parser()
    args = parser.parse_args(words)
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
        print(f"closecap: error: {one_line(str(err))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("closecap: interrupted; finished frames are kept, rerun to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1
    except Exception as err:  # noqa: BLE001 - last line of defence for the CLI
        if args.debug:
            raise
        line = user_error_line(err)
        if line is not None:
            print(f"closecap: error: {one_line(line)}", file=sys.stderr)
            return 2
        print(
            one_line(
                f"closecap: internal error: {type(err).__name__}: {err} "
                "(rerun with --debug for a traceback and report it)"
            ),
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
