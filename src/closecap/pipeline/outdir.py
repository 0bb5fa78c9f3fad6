"""The output folder of a run: writable check and an exclusive lock.

Two runs writing into one folder would interleave their frames; the second one
is refused with a clear message. The lock is an ``flock`` on ``OUT/.closecap.lock``,
released by the kernel when the process ends (even after ``kill -9``).
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from closecap.errors import CloseCapError, InputError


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


class OutputLock:
    """Context manager holding an exclusive lock on the output folder."""

    def __init__(self, out: Path):
        self.out = Path(out)
        self.path = self.out / ".closecap.lock"
        self._fh = None

    def __enter__(self) -> OutputLock:
        ensure_writable(self.out)
        fh = open(self.path, "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            owner = fh.read().strip() or "?"
            fh.close()
            raise CloseCapError(
                f"another closecap run (pid {owner}) is writing into this folder",
                path=self.out,
                fix="wait for it to finish or use another --out folder",
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        self._fh = fh
        return self

    def __exit__(self, *exc) -> None:
        if self._fh is not None:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None
