"""Gather a fitted sequence (per-frame ``smpl/*.json``) into per-person arrays."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from closecap.io.easymocap import frame_file, read_smpl_frame
from closecap.io.jsonfile import load_json


@dataclass
class PersonSequence:
    """One person over the run's frames (T = number of frames of the run).

    poses: (T, J*3); Rh, Th: (T, 3); present: (T,) bool; betas: (nb,) the person's shape
    (median over frames); reprojection_px, confidence: (T,) diagnostics, NaN where absent.
    """

    id: int
    frames: np.ndarray
    poses: np.ndarray
    Rh: np.ndarray
    Th: np.ndarray
    present: np.ndarray
    betas: np.ndarray
    shapes: np.ndarray  # (T, nb) per-frame shapes as fitted
    reprojection_px: np.ndarray
    confidence: np.ndarray


def gather_sequence(
    out: Path, frames: range, num_joints: int, num_betas: int
) -> list[PersonSequence]:
    """Read the fitted frames of ``frames`` into one :class:`PersonSequence` per person."""
    T = len(frames)
    acc: dict[int, dict[str, np.ndarray]] = {}
    for t, f in enumerate(frames):
        path = frame_file(out, "smpl", f)
        if not path.is_file():
            continue
        bodies = read_smpl_frame(path, f)
        dpath = out / "diagnostics" / f"{f:06d}.json"
        diag = {int(d["id"]): d for d in load_json(dpath)} if dpath.is_file() else {}
        for p in bodies.people:
            a = acc.get(p.id)
            if a is None:
                a = acc[p.id] = {
                    "poses": np.zeros((T, num_joints * 3)),
                    "Rh": np.zeros((T, 3)),
                    "Th": np.zeros((T, 3)),
                    "present": np.zeros(T, bool),
                    "shapes": np.full((T, num_betas), np.nan),
                    "rep": np.full(T, np.nan),
                    "conf": np.full(T, np.nan),
                }
            a["poses"][t] = p.poses
            a["Rh"][t] = p.Rh
            a["Th"][t] = p.Th
            a["present"][t] = True
            a["shapes"][t, : len(p.shapes)] = p.shapes[:num_betas]
            d = diag.get(p.id, {})
            a["rep"][t] = d.get("reprojection_px", np.nan)
            a["conf"][t] = d.get("confidence", np.nan)
    people = []
    for pid in sorted(acc):
        a = acc[pid]
        _fill_absent(a["poses"], a["present"])
        _fill_absent(a["Rh"], a["present"])
        _fill_absent(a["Th"], a["present"])
        betas = np.nanmedian(a["shapes"][a["present"]], axis=0)
        people.append(
            PersonSequence(
                id=pid,
                frames=np.asarray(frames),
                poses=a["poses"],
                Rh=a["Rh"],
                Th=a["Th"],
                present=a["present"],
                betas=np.nan_to_num(betas),
                shapes=a["shapes"],
                reprojection_px=a["rep"],
                confidence=a["conf"],
            )
        )
    return people


def _fill_absent(values: np.ndarray, present: np.ndarray) -> None:
    """Hold the last (or first) present value where the person is absent (in place)."""
    idx = np.flatnonzero(present)
    if idx.size == 0:
        return
    src = np.maximum.accumulate(np.where(present, np.arange(len(present)), -1))
    src = np.where(src < 0, idx[0], src)
    values[:] = values[src]
