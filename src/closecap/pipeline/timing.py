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
