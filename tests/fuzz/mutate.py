"""Seeded mutations of real input files, shared by the standing fuzz tests and tools/fuzz.

:func:`mutations` turns one real file's bytes into a reproducible stream of hostile variants:
byte flips, truncation, deleted and duplicated spans, numbers replaced by values a reader must
refuse (NaN, infinities, 1e309, integers of hundreds of digits, negatives, zero), deep nesting
for JSON/TOML/YAML, and text a path or a one-line message must not carry (``../``, NUL, newlines,
backslashes, bad UTF-8). Each case is ``(label, bytes)``; the label says how it was made, so a
failing case can be rebuilt from the seed and the label alone.
"""

from __future__ import annotations

import random
import re
from collections.abc import Iterator

HOSTILE_NUMBERS: tuple[bytes, ...] = (
    b"nan",
    b"NaN",
    b"inf",
    b"-inf",
    b"Infinity",
    b"1e309",
    b"-1e309",
    b"9" * 400,
    b"-" + b"9" * 400,
    b"0",
    b"-1",
    b"1e-320",
    b"123456789012345678901234567890",
)

HOSTILE_TEXT: tuple[bytes, ...] = (
    b"../../x/cam01",
    b"/abs/cam04",
    b"a\\b",
    b"cam\x00",
    b"cam\n01",
    b".hidden",
    b"\xff\xfe\xfa",
    b"cam.01",
    "caméra".encode(),
    b"",
)

_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
_WORD = re.compile(rb"[A-Za-z_][A-Za-z0-9_]*")


def _replace_span(data: bytes, start: int, end: int, new: bytes) -> bytes:
    return data[:start] + new + data[end:]


def _mutate_once(data: bytes, rng: random.Random) -> tuple[str, bytes]:
    kind = rng.choice(
        ("flip", "truncate", "delete", "duplicate", "number", "number", "text", "nest", "swap")
    )
    n = len(data)
    if n == 0:
        return "empty", b""
    if kind == "flip":
        buf = bytearray(data)
        for _ in range(rng.randint(1, 4)):
            buf[rng.randrange(n)] ^= 1 << rng.randrange(8)
        return kind, bytes(buf)
    if kind == "truncate":
        return kind, data[: rng.randrange(n)]
    if kind == "delete":
        a = rng.randrange(n)
        b = min(n, a + rng.randint(1, max(1, n // 8)))
        return kind, data[:a] + data[b:]
    if kind == "duplicate":
        a = rng.randrange(n)
        b = min(n, a + rng.randint(1, max(1, n // 8)))
        return kind, data[:b] + data[a:b] + data[b:]
    if kind == "number":
        spans = [m.span() for m in _NUMBER.finditer(data)]
        if not spans:
            return "flip-fallback", data[: n // 2]
        out = data
        for start, end in sorted(rng.sample(spans, min(len(spans), rng.randint(1, 3))))[::-1]:
            out = _replace_span(out, start, end, rng.choice(HOSTILE_NUMBERS))
        return kind, out
    if kind == "text":
        spans = [m.span() for m in _WORD.finditer(data)]
        if not spans:
            return "text-fallback", data + rng.choice(HOSTILE_TEXT)
        start, end = rng.choice(spans)
        return kind, _replace_span(data, start, end, rng.choice(HOSTILE_TEXT))
    if kind == "nest":
        depth = rng.choice((50, 2000, 20000))
        opener, closer = rng.choice(((b"[", b"]"), (b'{"a":', b"}")))
        at = rng.randrange(n)
        return kind, data[:at] + opener * depth + b"1" + closer * depth + data[at:]
    # swap two lines
    lines = data.split(b"\n")
    if len(lines) > 2:
        i, j = rng.sample(range(len(lines)), 2)
        lines[i], lines[j] = lines[j], lines[i]
    return "swap", b"\n".join(lines)


def mutations(data: bytes, seed: int, count: int) -> Iterator[tuple[str, bytes]]:
    """Yield ``count`` seeded variants of ``data`` as ``(label, bytes)``.

    Each variant applies one to three mutations to the original; the label lists them with the
    seed and the case number (``seed=3 case=17 number+flip``).
    """
    rng = random.Random(seed)
    for case in range(count):
        out = data
        kinds = []
        for _ in range(rng.choice((1, 1, 2, 3))):
            kind, out = _mutate_once(out, rng)
            kinds.append(kind)
        yield f"seed={seed} case={case} {'+'.join(kinds)}", out
