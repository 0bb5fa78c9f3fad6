"""Parsing TOML text (calibrations, run settings) with one-line errors that name the file."""

from __future__ import annotations

import sys
from pathlib import Path

from closecap.errors import CloseCapError, InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib


def parse_toml(
    text: str,
    path: str | Path,
    error: type[CloseCapError] = InputError,
    fix: str = "repair the file",
) -> dict:
    """Parse the TOML ``text`` read from ``path``; ``error`` (naming the file, with ``fix``)
    when it is malformed, nested too deeply or holds integers Python refuses to convert
    (``int()`` past 4,300 digits)."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise error(f"malformed TOML ({_one_line(err)})", path=path, fix=fix) from None
    except RecursionError:
        raise error("TOML nested too deeply", path=path, fix=fix) from None
    except ValueError as err:
        raise error(f"malformed TOML ({_one_line(err)})", path=path, fix=fix) from None


def _one_line(err: Exception, limit: int = 120) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
