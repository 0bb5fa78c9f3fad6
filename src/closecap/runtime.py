"""Process-level memory settings for NumPy-heavy runs (glibc malloc on Linux).

glibc returns freed blocks of more than a few MB to the kernel (``munmap``, heap trim)
and maps fresh zero pages for the next one, so a kernel that builds a 12 MB array per
call (a batch-256 keypoint Jacobian) pays one page fault per 4 KB page every call
(the cost is in docs/body_models.md, "Timings"). :func:`tune_allocator` keeps such blocks
in the process instead (``mallopt``: blocks up to ``mmap_threshold`` come from the heap,
which is trimmed only above ``trim_threshold`` of free memory at its top). The cost is
that up to ``trim_threshold`` of freed memory may stay in the process's resident size.

The ``closecap`` command calls it at start-up; library users may call it themselves.
Elsewhere than glibc (macOS, Windows, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD = -1  # glibc <malloc.h>
M_MMAP_THRESHOLD = -3


def tune_allocator(mmap_threshold: int = 64 << 20, trim_threshold: int = 128 << 20) -> bool:
    """Keep freed blocks below ``mmap_threshold`` bytes in the process; True if applied.

    Sizes in bytes (defaults 64 MB and 128 MB).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    ok = bool(mallopt(M_MMAP_THRESHOLD, int(mmap_threshold))) and bool(
        mallopt(M_TRIM_THRESHOLD, int(trim_threshold))
    )
    log.debug(
        "malloc: mmap threshold %d, trim threshold %d (%s)",
        mmap_threshold,
        trim_threshold,
        "applied" if ok else "refused",
    )
    return ok
