"""Mocap files -> body motion in one call, for the synthetic scenes and the prior.

- :func:`load_clip` reads BVH, ASF/AMC or CMU expmap by extension.
- :func:`load_clip_motion` reads a single-person clip and retargets it (cached).
- :func:`load_salsa_pair` reads one CMU salsa trial (subjects 60 lead, 61 follow),
  scales both dancers by ONE factor (from the lead's target height, since the
  files were rescaled by their uploader) so their relative placement and contact
  are kept, and retargets each.

All motion is in the mocap world convention of :mod:`closecap.mocap.clip`:
metres, Z up, the floor at z = 0 (as captured).
"""

from __future__ import annotations

from pathlib import Path

from closecap.errors import InputError
from closecap.mocap.asfamc import load_asf_amc
from closecap.mocap.bvh import bvh_scale, load_bvh, parse_bvh
from closecap.mocap.clip import MocapClip
from closecap.mocap.expmap import load_expmap
from closecap.mocap.retarget import BodyMotion, retarget

SALSA_TRIALS = (1, 2, 3, 4, 5, 6, 7, 9, 10)
SALSA_LEAD_HEIGHT_M = 1.65  # rest-skeleton extent (toe to head end site) of subject 60


def load_clip(path: str | Path, asf: str | Path | None = None, **kwargs) -> MocapClip:
    """Read a mocap clip by extension: ``.bvh``, ``.amc`` (with its ``.asf``: given, or
    the ``.asf`` in the same folder whose name starts with the subject number before
    ``_``), or ``.txt`` / ``.csv`` CMU expmap. ``kwargs`` go to the reader."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".bvh":
        return load_bvh(path, **kwargs)
    if ext == ".amc":
        if asf is None:
            subject = path.stem.split("_")[0]
            cands = sorted(path.parent.glob(f"{subject}*.asf"))
            if not cands:
                raise InputError(
                    "no ASF skeleton found for this AMC", path=path, fix="pass asf=PATH"
                )
            asf = cands[0]
        return load_asf_amc(asf, path, **kwargs)
    if ext in (".txt", ".csv"):
        return load_expmap(path, **kwargs)
    raise InputError(
        f"unknown mocap format {ext!r}", path=path, fix="use .bvh, .amc (+ .asf) or CMU expmap .txt"
    )


def load_clip_motion(
    path: str | Path,
    model,
    cache_dir: str | Path | None = None,
    step: int = 1,
    asf: str | Path | None = None,
    **retarget_kwargs,
) -> BodyMotion:
    """Read a single-person clip and retarget it onto ``model``.

    step: keep every ``step``-th frame first (e.g. 4 for 30 fps from CMU's 120 fps);
    cache_dir: retarget cache folder (None: no cache).
    """
    clip = load_clip(path, asf=asf)
    if step > 1:
        clip = clip.subsample(step)
    return retarget(clip, model, cache_dir=cache_dir, **retarget_kwargs)


def salsa_clips(
    trial: int, data_root: str | Path, lead_height_m: float = SALSA_LEAD_HEIGHT_M
) -> tuple[MocapClip, MocapClip]:
    """The two dancers of salsa ``trial`` as clips in one world, scaled by one factor."""
    root = _salsa_root(Path(data_root))
    paths = [root / s / f"{s}_{int(trial):02d}_scaled.bvh" for s in ("60", "61")]
    for p in paths:
        if not p.exists():
            raise InputError(
                f"salsa trial {trial} not found", path=p, fix=f"trials available: {SALSA_TRIALS}"
            )
    unit = bvh_scale(parse_bvh(paths[0])[0], None, lead_height_m, paths[0])
    lead, follow = (load_bvh(p, unit_m=unit) for p in paths)
    return lead, follow


def load_salsa_pair(
    trial: int,
    data_root: str | Path,
    model,
    cache_dir: str | Path | None = None,
    step: int = 1,
    lead_height_m: float = SALSA_LEAD_HEIGHT_M,
    **retarget_kwargs,
) -> tuple[BodyMotion, BodyMotion]:
    """(lead, follow) body motions of one salsa trial in one world frame.

    data_root: ``.../mocap`` or ``.../mocap/cmu_salsa_60_61``; step: frame subsampling;
    lead_height_m: the lead's rest-skeleton height after scaling (both use its factor).
    """
    lead, follow = salsa_clips(trial, data_root, lead_height_m)
    if step > 1:
        lead, follow = lead.subsample(step), follow.subsample(step)
    return (
        retarget(lead, model, cache_dir=cache_dir, **retarget_kwargs),
        retarget(follow, model, cache_dir=cache_dir, **retarget_kwargs),
    )


def _salsa_root(root: Path) -> Path:
    for cand in (root, root / "cmu_salsa_60_61", root / "mocap" / "cmu_salsa_60_61"):
        if (cand / "60").is_dir() and (cand / "61").is_dir():
            return cand
    raise InputError(
        "no CMU salsa folder (60/, 61/) here",
        path=root,
        fix="pass the folder holding cmu_salsa_60_61",
    )
