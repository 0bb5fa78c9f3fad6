"""Crash-safe file writes and a manifest of finished frames for resumable runs.

Every write goes to a temporary file in the destination's folder, is flushed
and ``fsync``-ed, then moved over the destination with :func:`os.replace`
(atomic on POSIX and Windows within one file system). A reader therefore sees
either the old file or the complete new one, never a partial write, even after
``kill -9`` or a power cut (the folder is fsync-ed too where the OS allows).

A :class:`Manifest` records, per stage, which frames are finished. A stage
writes a frame's outputs first and marks the frame afterwards, so after a crash
a frame is either marked and complete on disk or redone.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from closecap.errors import CloseCapError, InputError
from closecap.io.jsonfile import load_json

_TMP_PREFIX = ".tmp-"


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # not possible on Windows; the replace is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically, creating parent folders. Returns the path."""
    path = Path(path)
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX + path.name + ".", dir=folder)
    except OSError as err:
        raise InputError(
            f"cannot write here ({err.strerror or err})", path=folder,
            fix="choose an output folder you can write to (--out)",
        ) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(err, OSError):
            raise InputError(
                f"cannot write file ({err.strerror or err})", path=path,
                fix="check free disk space and permissions of the output folder",
            ) from None
        raise
    _fsync_dir(folder)
    return path


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` atomically."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | Path, obj, indent: int | None = None) -> Path:
    """Write ``obj`` as JSON atomically (NaN is refused: JSON has no NaN)."""
    try:
        text = json.dumps(obj, indent=indent, allow_nan=False)
    except ValueError as err:
        raise ValueError(f"cannot write {path}: {err}") from None
    return atomic_write_text(path, text + "\n")


def atomic_write_npz(path: str | Path, compressed: bool = True, **arrays: np.ndarray) -> Path:
    """Write arrays into a ``.npz`` file atomically (the name is used as given)."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def clean_temporaries(folder: str | Path) -> int:
    """Delete temporary files a killed writer left in ``folder``; returns how many."""
    n = 0
    for p in Path(folder).glob(_TMP_PREFIX + "*"):
        try:
            p.unlink()
            n += 1
        except OSError:
            pass
    return n


def _to_ranges(frames: Iterable[int]) -> list[list[int]]:
    out: list[list[int]] = []
    for f in sorted(set(int(f) for f in frames)):
        if out and f == out[-1][1] + 1:
            out[-1][1] = f
        else:
            out.append([f, f])
    return out


def _from_ranges(ranges) -> set[int]:
    frames: set[int] = set()
    for a, b in ranges:
        frames.update(range(int(a), int(b) + 1))
    return frames


class Manifest:
    """Finished frames per stage, kept in one small JSON file written atomically.

    File layout: ``{"version": 1, "meta": {...}, "stages": {"fit": [[0, 41], [43, 50]]}}``
    where each stage lists inclusive ranges of finished frame indices.

    meta: what identifies the job (inputs, settings). Opening an existing
        manifest with different ``meta`` raises CloseCapError rather than mixing
        the outputs of two jobs; ``meta=None`` accepts any.
    flush_every: rewrite the file after this many :meth:`mark` calls (1 = every
        frame; the file is tiny, a rewrite costs well under a millisecond).
    """

    def __init__(self, path: str | Path, meta: dict | None = None, flush_every: int = 1):
        self.path = Path(path)
        self.flush_every = max(1, int(flush_every))
        self._pending = 0
        self._stages: dict[str, set[int]] = {}
        self.meta: dict = dict(meta or {})
        if self.path.exists():
            self._load(meta)

    def _load(self, meta: dict | None) -> None:
        data = load_json(self.path)
        if not isinstance(data, dict) or not isinstance(data.get("stages"), dict):
            raise InputError(
                "not a closecap manifest", path=self.path,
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
            self._stages = {k: _from_ranges(v) for k, v in data["stages"].items()}
        except (TypeError, ValueError):
            raise InputError(
                "manifest has malformed frame ranges", path=self.path,
                fix="delete it to start the run from scratch",
            ) from None

    def is_done(self, stage: str, frame: int) -> bool:
        return int(frame) in self._stages.get(stage, ())

    def finished(self, stage: str) -> set[int]:
        """Copy of the finished frame indices of ``stage``."""
        return set(self._stages.get(stage, ()))

    def missing(self, stage: str, num_frames: int) -> list[int]:
        """Frames in ``0 .. num_frames-1`` that ``stage`` has not finished, ascending."""
        done = self._stages.get(stage, set())
        return [f for f in range(int(num_frames)) if f not in done]

    def mark(self, stage: str, frame: int) -> None:
        """Record that ``stage`` finished ``frame`` (after its outputs are on disk)."""
        self._stages.setdefault(stage, set()).add(int(frame))
        self._pending += 1
        if self._pending >= self.flush_every:
            self.save()

    def reset(self, stage: str) -> None:
        """Forget every finished frame of ``stage`` (to rerun it)."""
        self._stages.pop(stage, None)
        self.save()

    def save(self) -> None:
        data = {
            "version": 1,
            "meta": self.meta,
            "stages": {k: _to_ranges(v) for k, v in sorted(self._stages.items())},
        }
        atomic_write_json(self.path, data)
        self._pending = 0

    def __enter__(self) -> Manifest:
        return self

    def __exit__(self, *exc) -> None:
        if self._pending:
            self.save()
