"""The one progress bar of every long stage (tqdm on stderr, frames/s shown)."""

from __future__ import annotations

from tqdm import tqdm


def progress_bar(total: int, desc: str, enabled: bool = True):
    """A tqdm bar counting frames; ``enabled=False`` gives a silent stand-in with the same API."""

    return tqdm(
        total=total,
        desc=desc,
        unit="frame",
        disable=not enabled,
        dynamic_ncols=True,
        leave=True,
        smoothing=0.1,
    )
