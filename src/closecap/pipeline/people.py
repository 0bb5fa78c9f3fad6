"""Choosing people before the export: merge ids, drop ids, keep the N seen most, export some.

A pure function over the fitted per-person sequences (:class:`PersonSequence`), applied by
the export stage after the fit, so ``--from export`` with other choices re-exports without
refitting. The choices are :class:`closecap.pipeline.config.ExportOptions` fields
(``keep_people``, ``drop_ids``, ``merge_ids``, ``export_ids``), recorded with the export
settings in the manifest.

Order: merges first (``4:1``: person 4 becomes person 1), then drops, then the N people seen
in most frames, then ``export_ids``. Two ids merged must be two pieces of one person: when
both are present in more than :data:`MERGE_OVERLAP_MAX` of the frames of the shorter one
(and in more than :data:`MERGE_OVERLAP_FRAMES` frames), the merge is refused (a one-line
error); a smaller overlap (a tracker that started a new id a frame before dropping the old
one) keeps, in each shared frame, the body with the lower reprojection error.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from closecap.errors import InputError
from closecap.pipeline.sequence import PersonSequence, _fill_absent

MERGE_OVERLAP_MAX = 0.1  # shared frames / frames of the shorter of two merged ids, at most
MERGE_OVERLAP_FRAMES = 2  # ... or this many shared frames, whichever is more


@dataclass(frozen=True)
class PeopleChoice:
    """Which people to export. keep_people: the N seen in most frames (None: all).
    drop_ids: ids left out. merges: (from, into) pairs, ``from`` becomes ``into``.
    export_ids: only these ids (empty: all that remain)."""

    keep_people: int | None = None
    drop_ids: tuple[int, ...] = ()
    merges: tuple[tuple[int, int], ...] = ()
    export_ids: tuple[int, ...] = ()

    def is_empty(self) -> bool:
        return (
            self.keep_people is None
            and not self.drop_ids
            and not self.merges
            and not self.export_ids
        )


def parse_ids(text: str, option: str) -> tuple[int, ...]:
    """``"3,5"`` -> (3, 5); InputError naming ``option`` otherwise."""
    try:
        ids = tuple(int(x) for x in str(text).replace(" ", "").split(",") if x != "")
    except ValueError:
        raise InputError(
            f"bad {option} {text!r}", fix=f"write person ids separated by commas, e.g. {option} 3,5"
        ) from None
    if any(i < 0 for i in ids):
        raise InputError(f"bad {option} {text!r}: ids are 0 or more", fix=f"e.g. {option} 3,5")
    return ids


def parse_merges(text: str, option: str = "--merge-ids") -> tuple[tuple[int, int], ...]:
    """``"4:1,6:2"`` -> ((4, 1), (6, 2)); InputError naming ``option`` otherwise."""
    pairs = []
    for part in str(text).replace(" ", "").split(","):
        if not part:
            continue
        try:
            a, b = (int(x) for x in part.split(":"))
        except ValueError:
            raise InputError(
                f"bad {option} {text!r}",
                fix=f"write FROM:INTO pairs separated by commas, e.g. {option} 4:1",
            ) from None
        if a == b or a < 0 or b < 0:
            raise InputError(
                f"bad {option} {part!r}: two different ids, 0 or more", fix=f"e.g. {option} 4:1"
            )
        pairs.append((a, b))
    if len({a for a, _ in pairs}) != len(pairs):
        raise InputError(f"bad {option} {text!r}: an id merged twice", fix="merge each id once")
    return tuple(pairs)


def _check_known(ids, known: set[int], option: str) -> None:
    unknown = sorted(set(ids) - known)
    if unknown:
        raise InputError(
            f"{option}: no person {', '.join(map(str, unknown))} in this run",
            fix=f"the fitted people are {', '.join(map(str, sorted(known))) or 'none'}",
        )


def _merge(a: PersonSequence, b: PersonSequence) -> tuple[PersonSequence, int]:
    """``a`` merged into ``b`` (b's id); returns it and the number of shared frames."""
    both = a.present & b.present
    shared = int(both.sum())
    shorter = min(int(a.present.sum()), int(b.present.sum()))
    if shared > max(MERGE_OVERLAP_FRAMES, MERGE_OVERLAP_MAX * shorter):
        f = np.asarray(a.frames)[both]
        raise InputError(
            f"--merge-ids {a.id}:{b.id}: persons {a.id} and {b.id} are both seen in {shared} "
            f"frames ({f[0]}..{f[-1]}): they are two people",
            fix=f"merge ids that are not seen together, or drop one with --drop-ids {a.id}",
        )
    ra = np.where(np.isfinite(a.reprojection_px), a.reprojection_px, np.inf)
    rb = np.where(np.isfinite(b.reprojection_px), b.reprojection_px, np.inf)
    take_a = a.present & (~b.present | (ra < rb))
    present = a.present | b.present

    def pick(x, y):
        out = np.where(take_a.reshape(-1, *([1] * (x.ndim - 1))), x, y).copy()
        return out

    poses, Rh, Th = pick(a.poses, b.poses), pick(a.Rh, b.Rh), pick(a.Th, b.Th)
    shapes = pick(a.shapes, b.shapes)
    shapes[~present] = np.nan
    for v in (poses, Rh, Th):
        _fill_absent(v, present)
    betas = np.nanmedian(shapes[present], axis=0) if present.any() else b.betas
    merged = dataclasses.replace(
        b,
        poses=poses,
        Rh=Rh,
        Th=Th,
        present=present,
        betas=np.nan_to_num(betas),
        shapes=shapes,
        reprojection_px=pick(a.reprojection_px, b.reprojection_px),
        confidence=pick(a.confidence, b.confidence),
    )
    return merged, shared


def choose_people(
    people: list[PersonSequence], choice: PeopleChoice
) -> tuple[list[PersonSequence], list[str]]:
    """The people to export under ``choice`` (sorted by id) and one line per change made
    (for the log and the report). Raises InputError for an id not in ``people`` or a merge
    of two people seen together."""
    by_id = {p.id: p for p in people}
    known = set(by_id)
    notes: list[str] = []
    _check_known([i for m in choice.merges for i in m], known, "--merge-ids")
    _check_known(choice.drop_ids, known, "--drop-ids")
    _check_known(choice.export_ids, known, "--export-ids")
    for a, b in choice.merges:
        into = b
        while into not in by_id:  # b was itself merged on: follow it
            into = next(t for s, t in choice.merges if s == into)
        if into == a:
            raise InputError(
                f"--merge-ids: the merges of person {a} go round in a circle",
                fix="give each person one FROM:INTO pair, e.g. --merge-ids 4:1",
            )
        merged, shared = _merge(by_id.pop(a), by_id[into])
        by_id[into] = merged
        note = f"merged person {a} into person {into}"
        if shared:
            note += f" ({shared} shared frames: the better-fitted body kept in each)"
        notes.append(note)
    dropped = [i for i in choice.drop_ids if i in by_id]
    for i in dropped:
        del by_id[i]
    if dropped:
        notes.append(f"dropped person {', '.join(map(str, dropped))} (--drop-ids)")
    if choice.keep_people is not None and len(by_id) > choice.keep_people:
        ranked = sorted(by_id.values(), key=lambda p: (-int(p.present.sum()), p.id))
        gone = sorted(p.id for p in ranked[choice.keep_people :])
        for i in gone:
            del by_id[i]
        notes.append(
            f"kept the {choice.keep_people} people seen most; dropped person "
            f"{', '.join(map(str, gone))} (--keep-people)"
        )
    if choice.export_ids:
        gone = sorted(set(by_id) - set(choice.export_ids))
        for i in gone:
            del by_id[i]
        if gone:
            notes.append(f"not exported: person {', '.join(map(str, gone))} (--export-ids)")
    return [by_id[i] for i in sorted(by_id)], notes


def choice_of(opts) -> PeopleChoice:
    """The :class:`PeopleChoice` of the export settings (an ``ExportOptions``)."""
    return PeopleChoice(
        keep_people=opts.keep_people,
        drop_ids=tuple(int(i) for i in opts.drop_ids),
        merges=parse_merges(opts.merge_ids),
        export_ids=tuple(int(i) for i in opts.export_ids),
    )
