"""``closecap batch``: many takes in one command, each a ``run`` job of its own.

A batch file (TOML) names the takes; each take holds the keys of a run TOML's ``[input]``
section (``videos`` / ``images`` / ``keypoints``, ``calib``, ``out``, and optionally
``model``, ``frames``, ``cameras``, ``fps``, ``allow_truncate``) and, as sub-tables, its own
``[detect]``, ``[track]``, ``[fit]``, ``[export]`` settings. ``[defaults.<section>]`` gives
settings for every take (a take's own keys win)::

    [defaults.export]
    renders = false

    [takes.take01]
    videos = "day1/take01"
    calib = "day1/Calib.qca.txt"
    out = "out/take01"

    [takes.take02]
    keypoints = "day1/take02/keypoints"
    calib = "day1/Calib.qca.txt"
    out = "out/take02"
    [takes.take02.fit]
    sigma_px = 80.0

Paths (the model file's too) are relative to the batch file's folder. A take that cannot
run (a missing field, bad input) is reported on one line and the others still run; every
take resumes as a run does (its manifest), so a rerun of the batch skips what is finished.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from closecap.errors import CloseCapError, one_line
from closecap.pipeline.config import INPUT_KEYS, read_toml
from closecap.pipeline.run import RunResult

SECTIONS = ("detect", "track", "fit", "export")
_SOURCES = ("videos", "images", "keypoints")
_TOP_KEYS = ("takes", "defaults")


@dataclass(frozen=True)
class Take:
    """One take of a batch file: ``doc`` is shaped like a run TOML (``{"input": {...},
    "fit": {...}, ...}``, defaults merged in); ``error`` (one line) when it cannot run."""

    name: str
    doc: dict
    error: str | None = None
    out: Path | None = None  # the take's output folder (relative paths resolved)


@dataclass
class TakeResult:
    """What one take did. status: "done" (work was done), "finished" (nothing left to do:
    finished by an earlier run), "failed" (a user error: ``error`` says which) or "error"
    (an internal error). seconds: wall time of the take."""

    name: str
    status: str
    out: str = ""
    frames: int = 0
    people: tuple[int, ...] = ()
    seconds: float = 0.0
    error: str | None = None
    result: RunResult | None = field(default=None, repr=False)


def _merged(defaults: dict, own: dict) -> dict:
    """``own`` over ``defaults``, tables merged key by key (``[fit.contact]`` included)."""
    out = dict(defaults)
    for k, v in own.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_takes(path: str | Path) -> list[Take]:
    """The takes of batch file ``path``, in file order.

    A problem with the file as a whole (not TOML, no ``[takes.NAME]``, an unknown top-level
    table, bad ``[defaults]``) raises InputError: nothing runs. A problem of one take (a
    missing or unknown field) is that take's ``error``: the others still run.
    """
    path = Path(path)
    doc = read_toml(path)
    unknown = sorted(set(doc) - set(_TOP_KEYS))
    if unknown:
        raise CloseCapError(
            f"unknown table(s) {', '.join(unknown)} in the batch file",
            path=path,
            fix="a batch file holds [takes.NAME] tables and optionally [defaults.SECTION]",
        )
    defaults = doc.get("defaults", {})
    bad = sorted(set(defaults) - {"input", *SECTIONS})
    if bad or not all(isinstance(v, dict) for v in defaults.values()):
        raise CloseCapError(
            f"[defaults] holds {', '.join(bad) or 'values outside tables'}",
            path=path,
            fix=f"write [defaults.SECTION] tables, SECTION one of input, {', '.join(SECTIONS)}",
        )
    takes = doc.get("takes", {})
    if not takes:
        raise CloseCapError(
            "the batch file names no takes",
            path=path,
            fix="add one [takes.NAME] table per take (videos/images/keypoints, calib, out)",
        )
    return [_take(name, value, defaults, path) for name, value in takes.items()]


def _take(name: str, value, defaults: dict, path: Path) -> Take:
    where = f"[takes.{name}]"
    if not isinstance(value, dict):
        return Take(name, {}, f"{where} is not a table (write [takes.{name}] then key = value)")
    unknown = sorted(k for k in value if k not in INPUT_KEYS and k not in SECTIONS)
    if unknown:
        return Take(
            name,
            {},
            f"unknown field(s) {', '.join(unknown)} in {where} (fields: "
            f"{', '.join(INPUT_KEYS)}; settings as tables {', '.join(SECTIONS)})",
        )
    for s in SECTIONS:
        if s in value and not isinstance(value[s], dict):
            return Take(name, {}, f"{where} {s} must be a table (write [takes.{name}.{s}])")
    own: dict = {"input": {k: v for k, v in value.items() if k in INPUT_KEYS}}
    own.update({s: value[s] for s in SECTIONS if s in value})
    doc = _merged(defaults, own)
    inp = doc.get("input", {})
    missing = [k for k in ("calib", "out") if k not in inp]
    if not any(k in inp for k in _SOURCES):
        missing.insert(0, "videos, images or keypoints")
    if missing:
        return Take(
            name,
            doc,
            f"{where} has no {' and no '.join(missing)} (add {missing[0].split(',')[0]} = "
            f'"..." to it, or to [defaults.input])',
        )
    model = inp.get("model")
    if isinstance(model, str) and model != "default":  # a model file, relative to the batch file
        doc["input"] = {**inp, "model": str(path.parent / model)}
    return Take(name, doc, out=path.parent / inp["out"] if isinstance(inp["out"], str) else None)


def run_takes(
    takes: Iterable[Take],
    run: Callable[[Take], RunResult],
    describe: Callable[[BaseException], str | None],
    report: Callable[[TakeResult], None] | None = None,
) -> list[TakeResult]:
    """Run every take with ``run`` (it builds the take's RunConfig and runs it) and return
    what each did; a take that fails does not stop the others.

    describe(err): the one-line message of an error the user's input or machine caused
    that is not a CloseCapError (permissions, a full disk), None for a genuine bug (the
    take's status is then "error"). report: called after each take.
    """
    results = []
    for take in takes:
        t0 = time.perf_counter()
        res = TakeResult(take.name, "failed", out="" if take.out is None else str(take.out))
        if take.error is not None:
            res.error = take.error
        else:
            try:
                before = _timings_text(take.out)
                result = run(take)
            except CloseCapError as err:
                res.error = one_line(str(err))
            except Exception as err:  # noqa: BLE001 - one take's failure must not stop the rest
                line = describe(err)
                res.status = "failed" if line is not None else "error"
                res.error = one_line(line or f"internal error: {type(err).__name__}: {err}")
            else:
                res.out, res.frames, res.people = str(result.out), result.num_frames, result.people
                res.result = result
                res.status = "finished" if before and before == _timings_text(take.out) else "done"
        res.seconds = time.perf_counter() - t0
        results.append(res)
        if report is not None:
            report(res)
    return results


def _timings_text(out: Path | None) -> str | None:
    """The take's ``timings.json`` as it is now: a run with nothing left to do keeps it as
    it was (every stage keeps the time of the run that did its work)."""
    if out is None:
        return None
    try:
        return (out / "timings.json").read_text()
    except OSError:
        return None


def summary_table(results: list[TakeResult]) -> str:
    """The batch's summary: one row per take (take, status, frames, people, time, out)."""
    rows = [("take", "status", "frames", "people", "time s", "out")]
    for r in results:
        rows.append(
            (
                r.name,
                r.status,
                str(r.frames) if r.status in ("done", "finished") else "-",
                (", ".join(map(str, r.people)) or "none")
                if r.status in ("done", "finished")
                else "-",
                f"{r.seconds:.1f}",
                r.out or "-",
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = []
    for row in rows:
        cells = [
            c.rjust(w) if i in (2, 4) else c.ljust(w)
            for i, (c, w) in enumerate(zip(row, widths, strict=True))
        ]
        lines.append("  ".join(cells).rstrip())
    done = sum(r.status in ("done", "finished") for r in results)
    lines.append(f"{done} of {len(results)} takes finished")
    return "\n".join(lines)
