"""The output folder of a command: writable check, one exclusive lock, the job it holds.

Every command that writes a folder (``run``, ``detect``, ``track``, ``fit``, ``synth``,
``keypoints convert``) claims it with :class:`OutputLock` first:

- an ``flock`` on ``OUT/.closecap.lock`` (released by the kernel when the process ends,
  even after ``kill -9``): a second process writing into the folder is refused;
- the job the folder holds: ``manifest.json`` (written by ``closecap run``) or
  ``OUT/.closecap-job`` (the other commands). A job of another command, or of the
  same command with other settings, is refused rather than mixed in. ``run`` compares its
  settings through :class:`closecap.pipeline.manifest.Manifest`.

Symbolic links inside the folder that point out of it are written through (a warning
names each) but never cleaned: see :func:`links_out_of` and
:func:`closecap.io.atomic.clean_temporaries`.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
from collections.abc import Iterable
from pathlib import Path
from typing import IO

from closecap.errors import CloseCapError, InputError
from closecap.io.atomic import atomic_write_json, is_inside
from closecap.io.jsonfile import json_ready

log = logging.getLogger(__name__)

LOCK_NAME = ".closecap.lock"
JOB_NAME = ".closecap-job"  # JSON, named so that no *.json reader picks it up
MANIFEST_NAME = "manifest.json"
_LINK_DEPTH = 2  # OUT/x and OUT/x/y (e.g. keypoints2d/<view>) are checked for links


def ensure_writable(out: Path) -> None:
    """Create ``out`` if needed and prove a file can be written there."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise InputError(
            f"output folder is not writable ({err.strerror})",
            path=out,
            fix="choose another --out folder or fix its permissions",
        ) from None


def links_out_of(out: Path, depth: int = _LINK_DEPTH) -> list[tuple[Path, Path]]:
    """Symbolic links to folders inside ``out`` (``depth`` levels) that lead out of it.

    Returns (link, resolved target) pairs. Links are not followed while looking.
    """
    out = Path(out)
    found: list[tuple[Path, Path]] = []
    level = [out]
    for _ in range(depth):
        nxt = []
        for folder in level:
            try:
                entries = sorted(os.scandir(folder), key=lambda e: e.name)
            except OSError:
                continue
            for e in entries:
                if e.is_symlink():
                    target = Path(e.path).resolve()
                    if target.is_dir() and not is_inside(target, out):
                        found.append((Path(e.path), target))
                elif e.is_dir(follow_symlinks=False):
                    nxt.append(Path(e.path))
        level = nxt
    return found


def job_record(command: str, **settings) -> dict:
    """What identifies a job of ``command``: paths resolved, values made JSON-ready."""
    meta = {}
    for k, v in sorted(settings.items()):
        if isinstance(v, Path):
            v = str(v.resolve())
        elif isinstance(v, (list, tuple)) and any(isinstance(x, Path) for x in v):
            v = [str(Path(x).resolve()) for x in v]
        meta[k] = json_ready(v)
    return {"command": command, "meta": json.loads(json.dumps(meta))}


def _held_job(out: Path) -> tuple[dict | None, Path | None]:
    """The job recorded in ``out`` ({"command", "meta"}) and the file it is recorded in."""
    manifest = out / MANIFEST_NAME
    if manifest.is_file():
        try:
            data = json.loads(manifest.read_text())
        except (OSError, ValueError):
            data = None
        if isinstance(data, dict) and isinstance(data.get("stages"), dict):
            return {"command": "run", "meta": data.get("meta") or {}}, manifest
    record = out / JOB_NAME
    if record.is_file():
        try:
            data = json.loads(record.read_text())
        except (OSError, ValueError):
            data = None
        if isinstance(data, dict) and isinstance(data.get("command"), str):
            return data, record
    return None, None


class OutputLock:
    """Context manager: the exclusive claim of one command on its output folder.

    command: the closecap command writing (``"run"``, ``"fit"``, ``"keypoints convert"``).
    job: what identifies the job (from :func:`job_record`), recorded in
        ``OUT/.closecap-job`` and compared with what the folder holds; None (``run``,
        whose manifest compares its settings) checks only the command.
    Raises CloseCapError (one line: the folder and the fix) when another live process
    holds the folder or the folder holds another job.
    """

    def __init__(self, out: Path, command: str = "run", job: dict | None = None):
        self.out = Path(out)
        self.path = self.out / LOCK_NAME
        self.command = command
        self.job = job
        self._fh: IO[str] | None = None

    def __enter__(self) -> OutputLock:
        ensure_writable(self.out)
        fh = open(self.path, "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            pid, _, what = (fh.read().strip() or "?").partition(" ")
            fh.close()
            raise CloseCapError(
                f"another closecap process (pid {pid}{', ' + what if what else ''}) "
                "is writing into this folder",
                path=self.out,
                fix="wait for it to finish or use another --out folder",
            ) from None
        try:
            self._check_job()
        except BaseException:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
            fh.close()
            raise
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()} closecap {self.command}")
        fh.flush()
        self._fh = fh
        if self.job is not None:
            atomic_write_json(self.out / JOB_NAME, self.job, indent=1)
        for link, target in links_out_of(self.out):
            log.warning(
                "closecap: warning: %s is a link to %s, outside the output folder: files are "
                "written through it, never cleaned there",
                link,
                target,
            )
        return self

    def _check_job(self) -> None:
        held, where = _held_job(self.out)
        if held is None:
            return
        assert where is not None  # a job always comes with the file it is recorded in
        if held["command"] != self.command:
            raise CloseCapError(
                f"this folder holds the output of 'closecap {held['command']}' ({where.name}); "
                f"'closecap {self.command}' would mix its files into it",
                path=self.out,
                fix="use another --out folder, or delete this one to start over",
            )
        if self.job is not None and held.get("meta") != self.job["meta"]:
            old, new = held.get("meta") or {}, self.job["meta"]
            changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise CloseCapError(
                f"this folder holds a different 'closecap {self.command}' job "
                f"(settings differ: {', '.join(changed)})",
                path=self.out,
                fix="use another --out folder, or delete this one to start over",
            )

    def __exit__(self, *exc) -> None:
        if self._fh is not None:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None


def remove_stale(files: Iterable[Path], root: Path) -> int:
    """Delete ``files`` that lie inside ``root`` (links followed nowhere); returns how many.

    A file reached through a symlinked folder that leads out of ``root`` is kept: it is
    the user's, not the run's.
    """
    n = 0
    for f in files:
        f = Path(f)
        if not is_inside(f.parent, root):
            continue
        try:
            f.unlink()  # a link is removed itself, never its target
            n += 1
        except OSError:
            pass
    return n
