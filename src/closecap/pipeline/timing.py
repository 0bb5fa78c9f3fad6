"""Per-stage wall time of a run (``timings.json``, the report's table, the paper's section 4.4)."""

from __future__ import annotations

from dataclasses import dataclass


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
