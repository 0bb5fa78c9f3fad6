"""Writes done in order by one background thread (:class:`OrderedWriter`), so that the
waits of durable writes (fsync) overlap the caller's work."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

__all__ = ["OrderedWriter"]


class OrderedWriter:
    """Runs the submitted calls one after another, in submission order, in one background
    thread.

    At most ``max_pending`` calls wait, so a slow disk holds the caller back rather than
    memory growing; the first error of a call is raised by the next :meth:`submit` that
    sees it, or by :meth:`close`. Leaving the ``with`` block (or :meth:`close`) waits for
    every queued call, also after an error or an interrupt, so only complete files remain.
    """

    def __init__(self, max_pending: int, name: str):
        self.max_pending = max(1, int(max_pending))
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
        self.pending: list[Future] = []

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue ``fn(*args)`` after the calls queued before."""
        still = []
        for f in self.pending:
            if f.done():
                f.result()  # a write error, as soon as it is seen
            else:
                still.append(f)
        self.pending = still
        while len(self.pending) >= self.max_pending:
            self.pending.pop(0).result()
        self.pending.append(self.pool.submit(fn, *args))

    def close(self) -> None:
        """Wait for every queued call; raise the first error among them."""
        self.pool.shutdown(wait=True)
        pending, self.pending = self.pending, []
        for f in pending:
            f.result()

    def __enter__(self) -> OrderedWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
