"""Run Pose2Sim's kinematics step (OpenSim scaling and inverse kinematics) on a run's TRC files.

This is the check that closecap's ``trc/person_<id>.trc`` is what Pose2Sim's own
triangulation writes: Pose2Sim's ``kinematics_all`` scales its OpenSim model to each
person's markers and solves inverse kinematics over every frame, and this tool prints
OpenSim's marker error (RMS over the markers, per frame; metres) per person.

It needs ``pose2sim`` and ``opensim`` (both on PyPI; together about 2 GB with their
dependencies), so it runs in a virtual environment of its own, not closecap's::

    python -m venv /tmp/osim && /tmp/osim/bin/pip install pose2sim opensim
    /tmp/osim/bin/python tools/opensim_check.py out/demo --keep out/demo/opensim

The run folder is only read; OpenSim's models (``.osim``), joint angles (``.mot``) and log
go to a temporary folder, or to ``--keep DIR``.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

RMS = re.compile(r"marker error: RMS = ([0-9.eE+-]+), max = ([0-9.eE+-]+) \((\w+)\)")


def marker_errors(log_text: str) -> list[dict[str, float | int | str]]:
    """Per inverse-kinematics run in OpenSim's log (one per TRC, in order): the number of
    frames, the median and largest per-frame marker RMS (m) and the marker most often worst."""
    runs = log_text.split("InverseKinematicsTool completed")[:-1]
    out: list[dict[str, float | int | str]] = []
    for run in runs:
        found = RMS.findall(run)
        if not found:
            continue
        rms = [float(r) for r, _, _ in found]
        worst = [m for _, _, m in found]
        out.append(
            {
                "frames": len(rms),
                "median_rms_m": statistics.median(rms),
                "max_rms_m": max(rms),
                "worst_marker": max(set(worst), key=worst.count),
            }
        )
    return out


def run_kinematics(trc_files: list[Path], work: Path, layout: str) -> list[dict[str, object]]:
    """Pose2Sim's ``kinematics_all`` over ``trc_files`` in the project folder ``work``."""
    # Optional: Pose2Sim and OpenSim live in their own environment (see the module docstring).
    from Pose2Sim.kinematics import kinematics_all

    pose3d = work / "pose-3d"
    pose3d.mkdir(parents=True, exist_ok=True)
    for trc in trc_files:
        shutil.copy2(trc, pose3d / trc.name)
    config = {
        "project": {
            "project_dir": str(work),
            "multi_person": True,
            "participant_height": "auto",
            "participant_mass": 70.0,
        },
        "pose": {"pose_model": layout},
        "kinematics": {
            "use_augmentation": False,
            "use_simple_model": True,
            "parallel_workers_kinematics": 1,
        },
    }
    kinematics_all(config)
    log = (work / "kinematics" / "opensim_logs.txt").read_text(encoding="utf-8", errors="replace")
    errors = marker_errors(log)
    # Pose2Sim solves the files in sorted order, one IK log block each.
    names = sorted(t.name for t in trc_files)
    rows: list[dict[str, object]] = []
    for name, err in zip(names, errors, strict=False):
        stem = Path(name).stem
        rows.append(
            {
                "trc": name,
                "model": str(work / "kinematics" / f"{stem}.osim"),
                "angles": str(work / "kinematics" / f"{stem}.mot"),
                **err,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="a closecap run folder (holds trc/)")
    ap.add_argument("--layout", default="BODY_25", help="Pose2Sim pose model of the TRC markers")
    ap.add_argument("--keep", type=Path, help="keep OpenSim's outputs in this folder")
    ap.add_argument("--json", type=Path, help="write the table as JSON here")
    args = ap.parse_args(argv)
    trcs = sorted((args.out / "trc").glob("person_*.trc"))
    if not trcs:
        print(f"{args.out / 'trc'}: no person_*.trc; run closecap with the TRC export on")
        return 2
    logging.basicConfig(level=logging.WARNING)
    work = args.keep if args.keep else Path(tempfile.mkdtemp(prefix="closecap-opensim-"))
    rows = run_kinematics(trcs, work, args.layout)
    print(f"{'trc':<18} {'frames':>6} {'median RMS':>11} {'max RMS':>9}  worst marker")
    for r in rows:
        print(
            f"{r['trc']!s:<18} {r['frames']:>6} {float(r['median_rms_m']) * 100:>9.1f}cm "  # type: ignore[arg-type]
            f"{float(r['max_rms_m']) * 100:>7.1f}cm  {r['worst_marker']}"  # type: ignore[arg-type]
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2), encoding="utf-8")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if len(rows) == len(trcs) else 1


if __name__ == "__main__":
    sys.exit(main())
