"""Progress bars: one per long stage, or one across the stages of a run (tqdm on stderr)."""

from __future__ import annotations

import time

from tqdm import tqdm


def progress_bar(
    total: int, desc: str, enabled: bool = True, unit: str = "frame", position: int | None = None
):
    """A tqdm bar counting frames (or ``unit``); ``enabled=False`` gives a silent stand-in
    with the same API. ``position``: the bar's line, for bars drawn at once."""

    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        position=position,
        disable=not enabled,
        dynamic_ncols=True,
        leave=True,
        smoothing=0.1,
    )


# Seconds per unit of work of each stage until the stage has measured its own (CPU, demo
# sized views): they only shape the first estimate; the ETA follows the measured speeds.
PRIOR_SECONDS = {"detect": 0.15, "track": 0.02, "fit": 0.4, "export": 0.05}


class OverallProgress:
    """One bar across the stages of a run, with the time left for the whole run.

    work: units of each stage in run order (detect: images, track / fit / export: frames).
    The bar's position is the share of the estimated time done; the estimate of a stage is
    its units left times its seconds per unit, measured once the stage has started
    (:data:`PRIOR_SECONDS` before). ``enabled=False`` draws nothing.
    """

    def __init__(self, work: dict[str, int], enabled: bool = True, file=None):
        self.work = {k: int(v) for k, v in work.items()}
        self.done = dict.fromkeys(self.work, 0)
        self.spent = dict.fromkeys(self.work, 0.0)
        self.current: str | None = None
        self._t = self._t0 = time.perf_counter()
        self._drawn = 0.0
        self.bar = tqdm(
            total=1000,
            disable=not enabled,
            dynamic_ncols=True,
            leave=True,
            file=file,
            bar_format="{desc} {percentage:3.0f}%|{bar}|",
        )

    def seconds_left(self) -> float:
        """Estimated seconds of work left in all stages."""
        left = 0.0
        for k, n in self.work.items():
            rate = self.spent[k] / self.done[k] if self.done[k] else PRIOR_SECONDS.get(k, 0.1)
            left += max(n - self.done[k], 0) * rate
        return left

    def seconds_done(self) -> float:
        return sum(self.spent.values())

    def start(self, stage: str, total: int | None = None) -> OverallProgress:
        """Begin ``stage`` (``total``: its units, when it differs from the plan)."""
        self.current = stage
        order = list(self.work)
        if stage in order:  # the stages before it are over (a resumed one may have skipped)
            for k in order[: order.index(stage)]:
                self.work[k] = min(self.work[k], self.done[k])
        if total is not None:
            self.work[stage] = int(total)
        self.work.setdefault(stage, 0)
        self.done.setdefault(stage, 0)
        self.spent.setdefault(stage, 0.0)
        self._t = time.perf_counter()
        self._draw(force=True)
        return self

    def update(self, k: int = 1) -> None:
        """``k`` units of the current stage done."""
        now = time.perf_counter()
        if self.current is not None:
            self.done[self.current] += k
            self.spent[self.current] += now - self._t
        self._t = now
        self._draw()

    def _draw(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self._drawn < 0.2:
            return
        self._drawn = now
        done, left = self.seconds_done(), self.seconds_left()
        self.bar.n = round(1000 * done / (done + left)) if done + left > 0 else 0
        s = self.current or ""
        self.bar.set_description_str(f"{s} {self.done.get(s, 0)}/{self.work.get(s, 0)}", False)
        self.bar.bar_format = "{desc} {percentage:3.0f}%|{bar}| about " + _duration(left) + " left"
        self.bar.refresh()

    # A stage's bar: ``with overall.stage("fit", n) as bar: bar.update(1)``.
    def stage(self, name: str, total: int | None = None) -> _Stage:
        return _Stage(self, name, total)

    def close(self) -> None:
        self.bar.n = self.bar.total
        took = _duration(time.perf_counter() - self._t0)
        self.bar.set_description_str("run", False)
        self.bar.bar_format = "{desc} {percentage:3.0f}%|{bar}| done in " + took
        self.bar.close()


class _Stage:
    def __init__(self, overall: OverallProgress, name: str, total: int | None):
        self.overall, self.name, self.total = overall, name, total

    def __enter__(self) -> OverallProgress:
        return self.overall.start(self.name, self.total)

    def __exit__(self, *exc) -> None:
        self.overall._draw(force=True)


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"
