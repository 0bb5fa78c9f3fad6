"""What identifies the job an output folder holds, and whether a rerun may continue it."""

from __future__ import annotations

import json
import logging
from dataclasses import asdict
from pathlib import Path

from closecap.errors import CloseCapError
from closecap.io.jsonfile import json_ready
from closecap.pipeline.config import RunConfig

log = logging.getLogger(__name__)


def job_meta(cfg: RunConfig, start: int = 0) -> dict:
    """What identifies a job, per stage: the input (calibration, cameras, views, model) for
    all of them; the detect settings for the detections, the track settings (and the first
    frame, where tracking starts) for the tracks, the fit settings for the fits. A rerun
    with other settings of a stage it does not redo is refused, not mixed in; the frame
    range is not part of it (a run extended to more frames reuses what it has). The
    calibration's refinement (``[calib]``, before the tracking) belongs to the tracks; it
    is left out when off, as folders of versions without it hold."""
    track = {k: v for k, v in json_ready(asdict(cfg.track)).items() if not callable(v)}
    if cfg.refine.refine:
        track["refine_calib"] = json_ready(asdict(cfg.refine))
    return {
        "input": {
            "calib": str(Path(cfg.calib).resolve()),
            "cameras": list(cfg.cameras),
            "input": [str(Path(p).resolve()) for p in (cfg.videos or cfg.images)]
            or [str(Path(cfg.keypoints).resolve()) if cfg.keypoints else ""],
            "model": str(cfg.model),
        },
        "detect": None if cfg.keypoints is not None else json_ready(asdict(cfg.detect)),
        "track": {**track, "start": int(start)},
        "fit": json_ready(cfg.fit.flat()),
    }


_JOB_STAGES = ("detect", "track", "fit")


def check_job(old: dict, new: dict, stages: tuple[str, ...], redo: bool, path: Path) -> list[str]:
    """Compare the job a folder holds (``old`` manifest meta) with this run's (``new``).

    Returns the stages whose results must be redone (this run redoes them anyway, or only
    the first tracked frame moved: tracks and fits are then recomputed). Raises
    CloseCapError when the input differs, or a stage this run keeps was made with other
    settings (the fix names ``--from STAGE``).
    """
    old = json.loads(json.dumps(old))
    new = json.loads(json.dumps(new))
    if not old:
        return []
    if old.get("input") != new["input"]:
        a, b = old.get("input") or {}, new["input"]
        changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k)) or ["version"]
        raise CloseCapError(
            f"this output folder holds a different job (input differs: {', '.join(changed)})",
            path=path,
            fix="use a new output folder, or delete it to start over",
        )
    redone: list[str] = []
    for s in _JOB_STAGES:
        if s in redone or old.get(s) == new[s]:
            continue
        a, b = old.get(s) or {}, new[s] or {}
        changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        if redo and s in stages:
            redone += [t for t in _JOB_STAGES[_JOB_STAGES.index(s) :] if t not in redone]
        elif s == "track" and changed == ["start"]:
            log.info("tracking starts at another frame: tracks and fits are recomputed")
            redone += ["track", "fit"]
        else:
            raise CloseCapError(
                f"this output folder holds {s} results made with other {s} settings "
                f"({', '.join(changed)})",
                path=path,
                fix=f"add --from {s} to redo {s} and what follows, or use a new output folder",
            )
    return redone
