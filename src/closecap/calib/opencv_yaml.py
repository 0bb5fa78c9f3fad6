"""Reading and writing the YAML subset of OpenCV's FileStorage, without OpenCV.

OpenCV's own parser (``cv2.FileStorage``) trusts a matrix's ``rows`` x ``cols`` and writes
past its buffer when ``data`` holds another count (a process abort, not an exception), so
calibration files are parsed here instead. The subset is what OpenCV and EasyMocap write:

- an optional ``%YAML:1.0`` (or ``%YAML 1.2``) line and ``---``; ``#`` comments;
- a top-level mapping ``key: value`` (keys are anything up to ``": "``, unique);
- values: numbers (``.Inf`` / ``.NaN`` too), strings (plain, ``"double"`` or
  ``'single'`` quoted), flow lists ``[ a, b ]`` (may span lines, nested up to
  MAX_DEPTH), block lists (``- a`` on the following, indented lines), indented
  mappings, and ``!!opencv-matrix`` mappings with ``rows``, ``cols``, ``dt`` and ``data``.

A matrix becomes a float64 ndarray of shape (rows, cols) only when ``rows`` and ``cols``
are integers in 1..MAX_DIM, ``dt`` is a single-channel type and ``data`` holds exactly
rows x cols numbers; anything else raises :class:`CalibrationError` naming the file and
line. Nesting deeper than MAX_DEPTH is refused, so no input reaches Python's recursion
limit. :func:`dump` writes the same subset (readable by ``cv2.FileStorage``).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from closecap.errors import CalibrationError

MAX_DEPTH = 16
MAX_DIM = 4096
_DT = re.compile(r"^[ucwsifdh]$")
_NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
_SPECIAL = {".inf": math.inf, "+.inf": math.inf, "-.inf": -math.inf, ".nan": math.nan}
_FIX = "repair the file or write it again with closecap calib convert"


class _Lines:
    """Lines without comments, with their 1-based numbers and indentation."""

    def __init__(self, text: str, path: Path):
        self.path = path
        self.items: list[tuple[int, int, str]] = []  # (line number, indent, content)
        for number, raw in enumerate(text.splitlines(), start=1):
            line = _strip_comment(raw.rstrip("\r\n"))
            content = line.strip()
            if not content or content.startswith("%") or content in ("---", "..."):
                continue
            stripped = line.lstrip(" ")
            if stripped.startswith("\t"):
                self.fail(number, "a tab in the indentation")
            self.items.append((number, len(line) - len(stripped), content))
        self.pos = 0

    def fail(self, number: int, message: str):
        raise CalibrationError(f"line {number}: {message}", path=self.path, fix=_FIX)

    def peek(self) -> tuple[int, int, str] | None:
        return self.items[self.pos] if self.pos < len(self.items) else None


def _strip_comment(line: str) -> str:
    """The line without a ``#`` comment (one outside quotes, at the start or after a space)."""
    if "#" not in line:
        return line
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i]
    return line


def _scalar(token: str, lines: _Lines, number: int):
    """A plain or quoted scalar: float for numbers, str otherwise."""
    token = token.strip()
    if len(token) >= 2 and token[0] == token[-1] and token[0] in "\"'":
        body = token[1:-1]
        if token[0] == '"':
            body = body.replace('\\"', '"').replace("\\\\", "\\")
        return body
    if token[:1] in "\"'":
        lines.fail(number, f"unterminated quoted string {token[:40]!r}")
    if _NUMBER.match(token):
        return float(token)  # may be inf for 1e309 or huge integers: the readers check
    special = _SPECIAL.get(token.lower())
    if special is not None:
        return special
    if token[:1] in "[]{}":
        lines.fail(number, f"unexpected {token[:1]!r}")
    return token


def _split_flow(body: str, lines: _Lines, number: int, depth: int) -> list:
    """Items of a flow list's inside (without the outer brackets)."""
    if depth > MAX_DEPTH:
        lines.fail(number, f"lists nested deeper than {MAX_DEPTH}")
    items, start, level, quote = [], 0, 0, None
    for i, ch in enumerate(body):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            level += 1
            if level + depth > MAX_DEPTH:
                lines.fail(number, f"lists nested deeper than {MAX_DEPTH}")
        elif ch == "]":
            level -= 1
        elif ch == "," and level == 0:
            items.append(body[start:i])
            start = i + 1
    items.append(body[start:])
    out = []
    for item in items:
        item = item.strip()
        if not item:
            continue
        if item.startswith("["):
            if not item.endswith("]"):
                lines.fail(number, "malformed nested list")
            out.append(_split_flow(item[1:-1], lines, number, depth + 1))
        elif item.startswith("{"):
            lines.fail(number, "flow mappings { } are not supported")
        else:
            out.append(_scalar(item, lines, number))
    return out


def _flow_list(first: str, lines: _Lines, number: int):
    """A flow list starting with ``[`` on this line, continued on later lines until its
    brackets balance."""
    parts, balance, quote, piece = [], 0, None, first
    while True:
        parts.append(piece)
        for ch in piece:
            if quote:
                if ch == quote:
                    quote = None
            elif ch in "\"'":
                quote = ch
            elif ch == "[":
                balance += 1
            elif ch == "]":
                balance -= 1
                if balance < 0:
                    lines.fail(number, "unbalanced ']'")
        if balance == 0:
            break
        nxt = lines.peek()
        if nxt is None:
            lines.fail(number, "list '[' not closed before the end of the file")
        lines.pos += 1
        piece = " " + nxt[2]
    text = "".join(parts).strip()
    if not text.endswith("]"):
        lines.fail(number, f"text after the list: {text[text.rfind(']') + 1 :][:40]!r}")
    return _split_flow(text[1:-1], lines, number, 1)


def _value(rest: str, lines: _Lines, number: int, indent: int, depth: int):
    """The value after ``key:`` (``rest``, may be empty: then an indented block follows)."""
    tag = None
    if rest.startswith("!!"):
        tag, _, rest = rest.partition(" ")
        rest = rest.strip()
    if rest.startswith("["):
        value = _flow_list(rest, lines, number)
    elif rest.startswith("{"):
        lines.fail(number, "flow mappings { } are not supported")
    elif rest:
        value = _scalar(rest, lines, number)
    else:
        nxt = lines.peek()
        item = nxt is not None and (nxt[2] == "-" or nxt[2].startswith("- "))
        if nxt is None or nxt[1] < indent or (nxt[1] == indent and not item):
            value = None  # an empty value
        else:
            value = _block(lines, nxt[1], depth + 1)
    if tag == "!!opencv-matrix":
        return _matrix(value, lines, number)
    if tag is not None:
        lines.fail(number, f"unsupported type {tag!r}")
    return value


def _block(lines: _Lines, indent: int, depth: int):
    """A block mapping or block list whose lines start at ``indent``."""
    if depth > MAX_DEPTH:
        lines.fail(lines.peek()[0], f"blocks nested deeper than {MAX_DEPTH}")
    first = lines.peek()
    if first[2] == "-" or first[2].startswith("- "):
        out_list = []
        while (item := lines.peek()) is not None and item[1] == indent:
            number, _, content = item
            if not (content == "-" or content.startswith("- ")):
                break  # a list at its key's indentation ends at the next key
            lines.pos += 1
            rest = content[1:].strip()
            if re.match(r"^[^\"'\[{].*?:(\s|$)", rest):
                lines.fail(number, "mappings inside list items are not supported")
            out_list.append(_value(rest, lines, number, indent, depth))
        _check_dedent(lines, indent)
        return out_list
    out: dict = {}
    while (item := lines.peek()) is not None and item[1] == indent:
        number, _, content = item
        key, sep, rest = _split_key(content)
        if not sep:
            lines.fail(number, f"expected 'key: value', got {content[:40]!r}")
        if key in out:
            lines.fail(number, f"key {key!r} appears twice")
        lines.pos += 1
        out[key] = _value(rest, lines, number, indent, depth)
    _check_dedent(lines, indent)
    return out


def _check_dedent(lines: _Lines, indent: int) -> None:
    item = lines.peek()
    if item is not None and item[1] > indent:
        lines.fail(item[0], "unexpected indentation")


def _split_key(content: str) -> tuple[str, str, str]:
    """``key: rest`` -> (key, ":", rest); keys may be quoted."""
    if content[:1] in "\"'":
        end = content.find(content[0], 1)
        if end > 0 and content[end + 1 : end + 2] == ":":
            rest = content[end + 2 :]
            if not rest or rest[0] == " ":
                return content[1:end], ":", rest.strip()
        return content, "", ""
    m = re.match(r"^(.*?):(\s+|$)(.*)$", content)
    if not m or not m.group(1) or m.group(1).startswith("- "):
        return content, "", ""
    return m.group(1).strip(), ":", m.group(3).strip()


def _count(value, what: str, lines: _Lines, number: int) -> int:
    if not isinstance(value, float) or not value.is_integer() or not 1 <= value <= MAX_DIM:
        lines.fail(number, f"matrix {what} must be an integer in 1..{MAX_DIM}, got {value!r}"[:160])
    return int(value)


def _matrix(node, lines: _Lines, number: int) -> np.ndarray:
    if not isinstance(node, dict):
        lines.fail(number, "an !!opencv-matrix needs rows, cols, dt and data")
    missing = [k for k in ("rows", "cols", "dt", "data") if k not in node]
    if missing:
        lines.fail(number, f"matrix without {', '.join(missing)}")
    rows = _count(node["rows"], "rows", lines, number)
    cols = _count(node["cols"], "cols", lines, number)
    dt = node["dt"]
    if not isinstance(dt, str) or not _DT.match(dt):
        lines.fail(number, f"matrix dt {str(dt)[:20]!r} is not a one-channel type (d, f, i, ...)")
    data = node["data"]
    if not isinstance(data, list):
        lines.fail(number, "matrix data must be a list of numbers [ .. ]")
    bad = next((v for v in data if not isinstance(v, float)), None)
    if bad is not None:
        lines.fail(number, f"matrix data holds {str(bad)[:20]!r}, not a number")
    if len(data) != rows * cols:
        lines.fail(number, f"matrix of {rows}x{cols} with {len(data)} data values")
    return np.array(data, dtype=np.float64).reshape(rows, cols)


def load(text: str, path: Path) -> dict:
    """Parse OpenCV FileStorage YAML text into {key: float | str | list | ndarray | dict}."""
    lines = _Lines(text, path)
    first = lines.peek()
    if first is None:
        raise CalibrationError("empty YAML file", path=path, fix=_FIX)
    if first[1] != 0 or first[2] == "-" or first[2].startswith("- ") or first[2][:1] == "[":
        lines.fail(first[0], "the top level must be a mapping of 'key: value' lines")
    doc = _block(lines, 0, 0)
    if lines.peek() is not None:
        lines.fail(lines.peek()[0], "unexpected indentation")
    return doc


def _num(v: float) -> str:
    v = float(v)
    if math.isnan(v):
        return ".Nan"
    if math.isinf(v):
        return ".Inf" if v > 0 else "-.Inf"
    return repr(v)


def _quote(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def dump(entries: list[tuple[str, object]]) -> str:
    """OpenCV FileStorage YAML text for (key, value) pairs; values: int, float, str,
    a list of str, or a 2-D ndarray (written as ``!!opencv-matrix`` of doubles)."""
    out = ["%YAML:1.0", "---"]
    for key, value in entries:
        if isinstance(value, np.ndarray):
            mat = np.atleast_2d(np.asarray(value, dtype=np.float64))
            out += [
                f"{key}: !!opencv-matrix",
                f"   rows: {mat.shape[0]}",
                f"   cols: {mat.shape[1]}",
                "   dt: d",
                "   data: [ " + ", ".join(_num(v) for v in mat.reshape(-1)) + " ]",
            ]
        elif isinstance(value, list):
            out.append(f"{key}:")
            out += [f"   - {_quote(str(v))}" for v in value]
        elif isinstance(value, str):
            out.append(f"{key}: {_quote(value)}")
        elif isinstance(value, (int, np.integer)):
            out.append(f"{key}: {int(value)}")
        else:
            out.append(f"{key}: {_num(value)}")
    return "\n".join(out) + "\n"
