"""Process-level settings for NumPy-heavy runs: glibc malloc on Linux, OpenBLAS threads.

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

import contextlib
import ctypes
import ctypes.util
import logging
import sys
from collections.abc import Iterator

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


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block with OpenBLAS (NumPy's and SciPy's bundled copies) on one thread.

    For work made of many small matrix products and vector reductions (the
    self-calibration, the body meshes of the pictures), where OpenBLAS's thread pool costs
    more CPU time than it saves on a shared machine. Linux only (the libraries are found in
    /proc/self/maps, as threadpoolctl does); elsewhere, or without OpenBLAS, a no-op.
    """
    handles = []
    try:
        with open("/proc/self/maps") as fh:
            paths = {line.split()[-1] for line in fh if "openblas" in line.lower()}
    except OSError:
        paths = set()
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for suffix in ("", "64_"):
            get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}", None)
            put = getattr(lib, f"scipy_openblas_set_num_threads{suffix}", None)
            get = get or getattr(lib, f"openblas_get_num_threads{suffix}", None)
            put = put or getattr(lib, f"openblas_set_num_threads{suffix}", None)
            if get is not None and put is not None:
                handles.append((put, int(get())))
                put(1)
                break
    try:
        yield
    finally:
        for put, n in handles:
            put(n)
