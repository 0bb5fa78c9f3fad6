"""Per-stage wall time of a run (``timings.json``, the report's table, the paper's section 4.4).

Besides the stages proper (detect, refine, track, fit, export, pictures), a run's table has
``setup`` (from the start of the run, for the command line the start of the process: Python
and the imports, the options, the calibration, probing the views, the manifest), ``quality``
(the report's quality measures: the time the run waited for them, the part computed while
the pictures were drawn not counted twice), ``report`` (``rig.png`` and ``report.html``)
and ``other`` (what falls between the rows: loading the body model, the manifest's writes),
so that the rows of a run in one process add up to its wall time.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class StageTime:
    """Wall time of one stage: total seconds, frames and person-frames processed."""

    stage: str
    seconds: float
    frames: int
    person_frames: int = 0


def add_times(rows: list[StageTime], more: list[StageTime]) -> list[StageTime]:
    """``rows`` with ``more`` added: a stage already there gets the seconds, frames and
    person-frames of its new row added (a stage run in two parts); the others appended."""
    out = list(rows)
    where = {r.stage: i for i, r in enumerate(out)}
    for r in more:
        if r.stage in where:
            a = out[where[r.stage]]
            out[where[r.stage]] = StageTime(
                r.stage,
                a.seconds + r.seconds,
                a.frames + r.frames,
                a.person_frames + r.person_frames,
            )
        else:
            where[r.stage] = len(out)
            out.append(r)
    return out


def process_age() -> float | None:
    """Seconds since this process started (interpreter start-up and imports included), from
    ``/proc`` (Linux, 10 ms resolution); None where that is not known."""
    try:
        stat = Path("/proc/self/stat").read_text()
        # field 22, starttime (clock ticks after boot); the fields after the command's ")"
        # start at field 3
        ticks = int(stat.rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return max(0.0, uptime - ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def process_start() -> float:
    """The :func:`time.perf_counter` reading at this process's start (now where unknown)."""
    now = time.perf_counter()
    return now - (process_age() or 0.0)


def old_timings(out: Path) -> dict[str, dict]:
    """The rows of ``out/timings.json`` (an earlier run's), by stage; empty when unreadable."""
    try:
        rows = json.loads((out / "timings.json").read_text())
        return {r["stage"]: r for r in rows if isinstance(r, dict) and "stage" in r}
    except (OSError, ValueError, TypeError):
        return {}


def keep_timings(timings: list[StageTime], old: dict[str, dict]) -> list[StageTime]:
    """A stage that had nothing to do (no frame processed) keeps the time of the run that did
    its work, rather than a time per frame of nan."""
    out = []
    for t in timings:
        if t.frames == 0 and (old.get(t.stage) or {}).get("frames"):
            try:
                t = StageTime(**old[t.stage])
            except TypeError:
                pass
        out.append(t)
    return out


def old_table(old: dict[str, dict]) -> list[StageTime]:
    """The rows of the previous run's ``timings.json`` (``old``, by stage), in its order."""
    rows = []
    for r in old.values():
        try:
            rows.append(StageTime(**r))
        except TypeError:
            return []
    return rows
