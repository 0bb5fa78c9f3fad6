"""The manifest of finished frames per stage that makes ``closecap run`` resumable.

A :class:`Manifest` records, per stage, which frames are finished. A stage
writes a frame's outputs first and marks the frame afterwards, so after a crash
a frame is either marked and complete on disk or redone. The file itself is
written atomically (:mod:`closecap.io.atomic`).
"""

from __future__ import annotations

import bisect
import json
from pathlib import Path

from closecap.errors import CloseCapError, InputError
from closecap.io.atomic import atomic_write_json
from closecap.io.jsonfile import load_json


class _Ranges:
    """A set of frame indices kept as sorted, disjoint, inclusive ranges.

    Adding the next frame after a range is O(1) and any other add or lookup
    O(log ranges), so a manifest stays fast (and its file small) for long runs.
    """

    def __init__(self, ranges=()):
        self.starts: list[int] = []
        self.ends: list[int] = []
        for a, b in sorted((int(a), int(b)) for a, b in ranges):
            if b < a:
                raise ValueError(f"range [{a}, {b}] ends before it starts")
            if self.ends and a <= self.ends[-1] + 1:  # overlapping or touching: merge
                self.ends[-1] = max(self.ends[-1], b)
            else:
                self.starts.append(a)
                self.ends.append(b)

    def __contains__(self, f: int) -> bool:
        i = bisect.bisect_right(self.starts, f) - 1
        return i >= 0 and f <= self.ends[i]

    def add(self, f: int) -> None:
        if self.ends and f == self.ends[-1] + 1:  # the common case: the next frame
            self.ends[-1] = f
            return
        i = bisect.bisect_right(self.starts, f) - 1  # range starting at or before f
        if i >= 0 and f <= self.ends[i]:
            return
        join_left = i >= 0 and self.ends[i] == f - 1
        join_right = i + 1 < len(self.starts) and self.starts[i + 1] == f + 1
        if join_left and join_right:
            self.ends[i] = self.ends[i + 1]
            del self.starts[i + 1], self.ends[i + 1]
        elif join_left:
            self.ends[i] = f
        elif join_right:
            self.starts[i + 1] = f
        else:
            self.starts.insert(i + 1, f)
            self.ends.insert(i + 1, f)

    def frames(self) -> set[int]:
        out: set[int] = set()
        for a, b in zip(self.starts, self.ends, strict=True):
            out.update(range(a, b + 1))
        return out

    def to_list(self) -> list[list[int]]:
        return [[a, b] for a, b in zip(self.starts, self.ends, strict=True)]


class Manifest:
    """Finished frames per stage, kept in one small JSON file written atomically.

    File layout: ``{"version": 1, "meta": {...}, "stages": {"fit": [[0, 41], [43, 50]]}}``
    where each stage lists inclusive ranges of finished frame indices.

    meta: what identifies the job (inputs, settings). Opening an existing
        manifest with different ``meta`` raises CloseCapError rather than mixing
        the outputs of two jobs; ``meta=None`` accepts any.
    flush_every: rewrite the file after this many :meth:`mark` calls (1 = every
        frame; the file stays tiny, a few ranges).
    durable: fsync each rewrite (see :func:`atomic_write_bytes`).
    """

    def __init__(
        self, path: str | Path, meta: dict | None = None, flush_every: int = 1, durable: bool = True
    ):
        self.path = Path(path)
        self.durable = durable
        self.flush_every = max(1, int(flush_every))
        self._pending = 0
        self._stages: dict[str, _Ranges] = {}
        self.meta: dict = dict(meta or {})
        if self.path.exists():
            self._load(meta)

    def _load(self, meta: dict | None) -> None:
        data = load_json(self.path)
        if not isinstance(data, dict) or not isinstance(data.get("stages"), dict):
            raise InputError(
                "not a closecap manifest",
                path=self.path,
                fix="delete it to start the run from scratch",
            )
        old_meta = data.get("meta") or {}
        if meta is not None and old_meta != json.loads(json.dumps(meta)):
            changed = sorted(k for k in set(old_meta) | set(meta) if old_meta.get(k) != meta.get(k))
            raise CloseCapError(
                f"this output folder holds a different job (settings differ: {', '.join(changed)})",
                path=self.path,
                fix="use a new output folder, or delete it to start over",
            )
        self.meta = old_meta if meta is None else dict(meta)
        try:
            self._stages = {k: _Ranges(v) for k, v in data["stages"].items()}
        except (TypeError, ValueError):
            raise InputError(
                "manifest has malformed frame ranges",
                path=self.path,
                fix="delete it to start the run from scratch",
            ) from None

    def is_done(self, stage: str, frame: int) -> bool:
        ranges = self._stages.get(stage)
        return ranges is not None and int(frame) in ranges

    def finished(self, stage: str) -> set[int]:
        """Copy of the finished frame indices of ``stage``."""
        ranges = self._stages.get(stage)
        return set() if ranges is None else ranges.frames()

    def missing(self, stage: str, num_frames: int) -> list[int]:
        """Frames in ``0 .. num_frames-1`` that ``stage`` has not finished, ascending."""
        done = self._stages.get(stage, _Ranges())
        return [f for f in range(int(num_frames)) if f not in done]

    def mark(self, stage: str, frame: int) -> None:
        """Record that ``stage`` finished ``frame`` (after its outputs are on disk)."""
        self._stages.setdefault(stage, _Ranges()).add(int(frame))
        self._pending += 1
        if self._pending >= self.flush_every:
            self.save()

    def mark_all(self, stage: str, frames) -> None:
        """Record that ``stage`` finished every frame of ``frames`` (one rewrite)."""
        ranges = self._stages.setdefault(stage, _Ranges())
        for f in frames:
            ranges.add(int(f))
        self.save()

    def reset(self, stage: str) -> None:
        """Forget every finished frame of ``stage`` (to rerun it)."""
        self._stages.pop(stage, None)
        self.save()

    def save(self) -> None:
        data = {
            "version": 1,
            "meta": self.meta,
            "stages": {k: v.to_list() for k, v in sorted(self._stages.items())},
        }
        atomic_write_json(self.path, data, durable=self.durable)
        self._pending = 0

    def __enter__(self) -> Manifest:
        return self

    def __exit__(self, *exc) -> None:
        if self._pending:
            self.save()
