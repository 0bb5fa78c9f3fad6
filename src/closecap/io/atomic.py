"""Crash-safe file writes.

Every write goes to a temporary file in the destination's folder, is flushed
and ``fsync``-ed, then moved over the destination with :func:`os.replace`
(atomic on POSIX and Windows within one file system). A reader therefore sees
either the old file or the complete new one, never a partial write, even after
``kill -9`` or a power cut (the folder is fsync-ed too where the OS allows).

The resume manifest built on these writes is :class:`closecap.pipeline.manifest.Manifest`.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

from closecap.errors import InputError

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


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes, durable: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically, creating parent folders. Returns the path.

    durable: fsync the file and its folder (survives power loss and OS crashes). Without
        it the write is still atomic for crashes of the process itself (``kill -9``) and
        needs no disk flush, which a busy disk makes slow (figures: docs/formats.md).
    """
    with atomic_writer(path, durable) as fh:
        fh.write(data)
    return Path(path)


@contextlib.contextmanager
def atomic_writer(path: str | Path, durable: bool = True) -> Iterator[BinaryIO]:
    """A binary file to write ``path`` piece by piece, atomically: the pieces go to a
    temporary file in the same folder that replaces ``path`` when the block ends without
    an error (it is removed otherwise). For outputs too large to build in memory (a long
    take's BVH or TRC); ``durable`` as in :func:`atomic_write_bytes`."""
    path = Path(path)
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX + path.name + ".", dir=folder)
    except OSError as err:
        raise InputError(
            f"cannot write here ({err.strerror or err})",
            path=folder,
            fix="choose an output folder you can write to (--out)",
        ) from None
    try:
        # mkstemp creates 0600 files; give the result the usual mode (0666 less the umask) so
        # outputs are readable like any file the user writes (a web server, other users).
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            if durable:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(err, OSError):
            raise InputError(
                f"cannot write file ({err.strerror or err})",
                path=path,
                fix="check free disk space and permissions of the output folder",
            ) from None
        raise
    if durable:
        _fsync_dir(folder)


def atomic_write_text(
    path: str | Path, text: str, encoding: str = "utf-8", durable: bool = True
) -> Path:
    """Write ``text`` atomically."""
    return atomic_write_bytes(path, text.encode(encoding), durable=durable)


def atomic_write_json(
    path: str | Path, obj, indent: int | None = None, durable: bool = True
) -> Path:
    """Write ``obj`` as JSON atomically (NaN is refused: JSON has no NaN)."""
    try:
        text = json.dumps(obj, indent=indent, allow_nan=False)
    except ValueError as err:
        raise ValueError(f"cannot write {path}: {err}") from None
    return atomic_write_text(path, text + "\n", durable=durable)


def atomic_write_npz(
    path: str | Path, compressed: bool = True, durable: bool = True, **arrays: np.ndarray
) -> Path:
    """Write arrays into a ``.npz`` file atomically (the name is used as given). The same
    arrays give the same bytes (NumPy dates every zip entry 1980-01-01). Written straight
    into the temporary file (no copy of the archive in memory)."""
    with atomic_writer(path, durable=durable) as fh:
        if compressed:
            np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]  # stubs: **kwds as flags
        else:
            np.savez(fh, **arrays)  # type: ignore[arg-type]  # (same)
    return Path(path)


def is_inside(path: str | Path, root: str | Path) -> bool:
    """Whether ``path``, every link resolved, lies in ``root`` (resolved too) or is it."""
    return Path(path).resolve().is_relative_to(Path(root).resolve())


def clean_temporaries(folder: str | Path, root: str | Path | None = None) -> int:
    """Delete temporary files a killed writer left in ``folder``; returns how many.

    root: the folder the caller owns (a command's ``--out``; default ``folder``'s parent).
        Nothing is deleted unless ``folder`` resolves inside ``root``: a symlinked folder
        leading elsewhere (a user's own folder, whose ``.tmp-*`` files are not ours) is
        left alone. A ``.tmp-*`` entry that is itself a link is removed, never its target.
    """
    folder = Path(folder)
    if not is_inside(folder, folder.parent if root is None else root):
        return 0
    n = 0
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return 0
    for e in entries:
        if not e.name.startswith(_TMP_PREFIX) or e.is_dir(follow_symlinks=False):
            continue
        try:
            os.unlink(e.path)
            n += 1
        except OSError:
            pass
    return n
