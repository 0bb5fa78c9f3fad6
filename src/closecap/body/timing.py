"""How fast a body model runs here: keypoints, Jacobians and meshes per call and per person.

Used by ``closecap body timing`` (to pick a batch size and precision on the user's
machine) and by ``benchmarks/bench_body.py``. Times are the best over ``repeat`` loops,
each of enough calls to last ``min_time`` seconds; CPU time (``time.process_time``) is
reported next to wall time because shared machines inflate wall time, not CPU time.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np

from closecap.body.model import BodyModel


def best_time(
    fn: Callable[[], object], repeat: int = 5, min_time: float = 0.2
) -> tuple[float, float]:
    """Best (wall, CPU) seconds per call of ``fn`` over ``repeat`` loops.

    After one warm-up call the number of calls per loop doubles until a loop lasts at
    least ``min_time`` seconds (wall).
    """
    fn()
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        if time.perf_counter() - t0 >= min_time:
            break
        n *= 2
    best_wall = best_cpu = float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n):
            fn()
        best_wall = min(best_wall, (time.perf_counter() - t0) / n)
        best_cpu = min(best_cpu, (time.process_time() - c0) / n)
    return best_wall, best_cpu


def random_params(model: BodyModel, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """poses, betas, Rh, Th of ``batch`` random people (poses about 0.4 rad per axis)."""
    return (
        rng.normal(scale=0.4, size=(batch, model.num_joints * 3)),
        rng.normal(size=(batch, model.num_betas)),
        rng.normal(size=(batch, 3)),
        rng.normal(size=(batch, 3)),
    )


@dataclass(frozen=True)
class Timing:
    """One timed case: seconds per call (wall and CPU) for ``batch`` people."""

    case: str
    precision: str
    batch: int
    wall_s: float
    cpu_s: float

    @property
    def cpu_per_person_s(self) -> float:
        return self.cpu_s / self.batch


def time_model(
    model: BodyModel,
    batches: Sequence[int],
    precisions: Sequence[str] = ("float64",),
    repeat: int = 5,
    min_time: float = 0.2,
    mesh: bool = True,
) -> list[Timing]:
    """Keypoints only, keypoints + Jacobian and (``mesh``, batch 1 only) the full mesh."""
    rng = np.random.default_rng(0)
    params = {b: random_params(model, b, rng) for b in batches}  # the same for each precision
    out = []
    for precision in precisions:
        m = model.astype(precision)
        for b in batches:
            args = tuple(a.astype(m.dtype) for a in params[b])
            cases: list[tuple[str, Callable[..., object]]] = [
                ("keypoints", m.keypoints),
                ("keypoints + Jacobian", m.keypoints_jacobian),
            ]
            if mesh and b == 1:
                cases.append(("full mesh", m.forward))
            for case, fn in cases:
                wall, cpu = best_time(partial(fn, *args), repeat, min_time)
                out.append(Timing(case, precision, b, wall, cpu))
    return out
