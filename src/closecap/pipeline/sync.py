"""Time offsets in a run: ``offsets.json`` read and checked, the views' keypoints as
:class:`closecap.calib.sync.ViewMotion`, and the detections of a run's frames taken from
each view's own frames (``closecap run --offsets FILE | auto``).

Convention (:mod:`closecap.calib.sync`): frame ``k`` of view ``v`` shows frame
``(k - offsets[v]) * fps_ref / fps_v`` of the reference view. A synchronised run numbers its
frames by the reference view: frame ``f`` of the run is, in view ``v``, the instant
``f * fps_v / fps_ref + offsets[v]`` of its own frames. At a whole frame that view's
detections are used as they are; between two frames the 2D keypoints are interpolated
linearly in time, people of the two frames paired one-to-one by their keypoints (a person
without a partner is taken from the nearer frame when that is its frame). The run covers
the frames every view has.

``--offsets auto`` synchronises to whole frames: on real detections the sub-frame estimate
errs by about as much as rounding does (a few tenths of a frame on the Pose2Sim demo,
BENCHMARKS.md), and whole frames keep every view's own detections as they are. Sub-frame
offsets from ``closecap sync`` (a file) are applied as given.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from closecap import detect as detect_pkg  # detector chosen at call time (tests swap it)
from closecap.calib.sync import ViewMotion, synchronise
from closecap.cameras import Camera
from closecap.detect.runner import frame_path
from closecap.errors import InputError
from closecap.io.atomic import atomic_write_json
from closecap.io.frames import open_views
from closecap.io.keypoints import read_keypoints_dir
from closecap.io.openpose import read_openpose_frame
from closecap.pipeline.config import RunConfig
from closecap.pipeline.inputs import view_paths
from closecap.pipeline.timing import StageTime
from closecap.types import FrameDetections, Person2D

MAX_OFFSETS_BYTES = 1 << 20


@dataclass(frozen=True)
class RunSync:
    """The offsets of a run's views (camera order): offsets (V,) in each view's frames,
    fps (V,), counts (V,) frames of each view, reference: index of the reference view."""

    names: tuple[str, ...]
    reference: int
    offsets: tuple[float, ...]
    fps: tuple[float, ...]
    counts: tuple[int, ...]

    def view_time(self, v: int, f: int) -> float:
        """The instant of run frame ``f`` in view ``v``'s own frames."""
        return f * self.fps[v] / self.fps[self.reference] + self.offsets[v]

    def frames(self) -> range:
        """Run frames (reference numbering) that every view has."""
        lo, hi = -math.inf, math.inf
        for v in range(len(self.names)):
            rho = self.fps[v] / self.fps[self.reference]
            lo = max(lo, math.ceil((-self.offsets[v]) / rho - 1e-9))
            hi = min(hi, math.floor((self.counts[v] - 1 - self.offsets[v]) / rho + 1e-9))
        return range(int(max(lo, 0)), int(hi) + 1 if hi >= lo else int(max(lo, 0)))

    def as_json(self) -> dict:
        return {
            "reference": self.names[self.reference],
            "offsets": {n: float(o) for n, o in zip(self.names, self.offsets, strict=True)},
        }

    def text(self) -> str:
        """One line for the report: each view's offset."""
        ref = self.names[self.reference]
        parts = [f"{n} {o:+.2f}" for n, o in zip(self.names, self.offsets, strict=True)]
        return f"{', '.join(parts)} frames (reference {ref})"


def read_offsets(path: str | Path, names: Sequence[str]) -> tuple[str, dict[str, float]]:
    """(reference, offsets by view) of an ``offsets.json``; InputError naming the file on a
    malformed file, a view of the file not in the run, or a view of the run not in it."""
    path = Path(path)
    fix = 'write {"reference": VIEW, "offsets": {VIEW: FRAMES, ...}} (closecap sync makes it)'
    try:
        if path.stat().st_size > MAX_OFFSETS_BYTES:
            raise InputError("too large for an offsets file", path=path, fix=fix)
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("offsets file not found", path=path, fix="check the path") from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise InputError(f"not a readable JSON file ({err})", path=path, fix=fix) from None
    if not isinstance(doc, dict) or set(doc) != {"reference", "offsets"}:
        raise InputError("not an offsets file (keys reference, offsets)", path=path, fix=fix)
    ref, offs = doc["reference"], doc["offsets"]
    if not isinstance(ref, str) or not isinstance(offs, dict):
        raise InputError("reference must be a view name, offsets an object", path=path, fix=fix)
    bad = [k for k, v in offs.items() if isinstance(v, bool) or not isinstance(v, (int, float))]
    bad += [k for k, v in offs.items() if k not in bad and not math.isfinite(v)]
    if bad:
        raise InputError(f"offset of {', '.join(bad)} is not a number", path=path, fix=fix)
    extra = [k for k in offs if k not in names]
    if extra:
        raise InputError(
            f"offsets for view(s) {', '.join(extra)}, not in this run "
            f"(its views: {', '.join(names)})",
            path=path,
            fix="synchronise this run's views (closecap sync), or give --cameras",
        )
    missing = [n for n in names if n not in offs]
    if missing:
        raise InputError(
            f"no offset for view(s) {', '.join(missing)}", path=path, fix="give every view"
        )
    if ref not in names:
        raise InputError(f"reference {ref!r} is not a view of this run", path=path, fix=fix)
    if abs(float(offs[ref])) > 1e-9:
        raise InputError(f"the reference {ref} has offset {offs[ref]}, not 0", path=path, fix=fix)
    return ref, {n: float(offs[n]) for n in names}


def write_offsets(path: str | Path, doc: dict) -> None:
    """Write ``{"reference": ..., "offsets": {...}}`` atomically."""
    atomic_write_json(Path(path), doc, indent=1)


def motion_of(name: str, frames: Sequence[tuple[Person2D, ...]], fps: float) -> ViewMotion:
    """One view's people per frame as a :class:`ViewMotion` (padded to the most people)."""
    F = len(frames)
    P = max([len(p) for p in frames] + [1])
    K = max([x.keypoints.shape[0] for p in frames for x in p] + [17])
    xy = np.zeros((F, P, K, 2))
    conf = np.zeros((F, P, K))
    for f, people in enumerate(frames):
        for p, person in enumerate(people):
            kp = np.nan_to_num(np.asarray(person.keypoints, dtype=float))
            xy[f, p, : len(kp)] = kp[:, :2]
            conf[f, p, : len(kp)] = np.clip(kp[:, 2], 0, 1)
    return ViewMotion(name, xy, conf, float(fps))


def keypoint_views(root: Path, names: Sequence[str] | None = None):
    """Per view of a keypoint folder, its own frames: (names, [view -> frames list])."""
    allv = read_keypoints_dir(root, None if names is None else list(names), allow_uneven=True)
    names = list(allv.view_names)
    out = []
    for info in allv.views:
        one = read_keypoints_dir(info.path)  # the view alone: its own frame count
        out.append([one[f].views[0] for f in range(len(one))])
    return names, out


def _pair_people(a: Sequence[Person2D], b: Sequence[Person2D]) -> list[tuple[int, int]]:
    """People of two consecutive frames paired one-to-one by the median distance of their
    shared confident keypoints (below a fifth of the person's size)."""
    if not a or not b:
        return []
    big = 1e9
    D = np.full((len(a), len(b)), big)
    for i, p in enumerate(a):
        ka = np.nan_to_num(p.keypoints)
        oka = ka[:, 2] > 0.3
        if oka.sum() < 3:
            continue
        size = float(np.ptp(ka[oka, :2], axis=0).max())
        for j, q in enumerate(b):
            kb = np.nan_to_num(q.keypoints)
            m = oka & (kb[:, 2] > 0.3)
            if m.sum() >= 3:
                d = float(np.median(np.linalg.norm(ka[m, :2] - kb[m, :2], axis=1)))
                if d < 0.2 * size:
                    D[i, j] = d
    rows, cols = linear_sum_assignment(D)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if D[r, c] < big]


def interpolate_people(
    a: Sequence[Person2D], b: Sequence[Person2D], w: float
) -> tuple[Person2D, ...]:
    """People at fraction ``w`` in [0, 1) between the people ``a`` of one frame and ``b`` of
    the next: paired people's keypoints (and boxes) linearly interpolated, confidence the
    lower of the two; unpaired ones from the nearer frame."""
    if w < 1e-6:
        return tuple(a)
    pairs = _pair_people(a, b)
    out = []
    for i, j in pairs:
        ka, kb = np.asarray(a[i].keypoints, float), np.asarray(b[j].keypoints, float)
        n = min(len(ka), len(kb))
        kp = (1 - w) * ka[:n] + w * kb[:n]
        kp[:, 2] = np.minimum(ka[:n, 2], kb[:n, 2])
        box = None
        if a[i].box is not None and b[j].box is not None:
            box = (1 - w) * np.asarray(a[i].box, float) + w * np.asarray(b[j].box, float)
        out.append(Person2D(kp, box, min(a[i].score, b[j].score)))
    near, used = (a, {i for i, _ in pairs}) if w < 0.5 else (b, {j for _, j in pairs})
    out += [p for k, p in enumerate(near) if k not in used]
    return tuple(out)


class SyncedDetections:
    """Detections of a synchronised run by run frame: ``source[f]`` -> FrameDetections of
    frame ``f``, view ``v`` taken at :meth:`RunSync.view_time` from ``frame_of(v, k)`` (the
    people of view ``v``'s own frame ``k``)."""

    def __init__(self, sync: RunSync, frame_of: Callable[[int, int], tuple[Person2D, ...]]):
        self.sync = sync
        self.frame_of = frame_of
        self.view_names = sync.names
        self.num_frames = sync.frames().stop

    def __len__(self) -> int:
        return self.num_frames

    def view_people(self, v: int, f: int) -> tuple[Person2D, ...]:
        t = self.sync.view_time(v, f)
        k = round(t)
        if abs(t - k) < 1e-6:
            return self.frame_of(v, int(k)) if 0 <= k < self.sync.counts[v] else ()
        k0 = math.floor(t)
        if k0 < 0 or k0 + 1 >= self.sync.counts[v]:
            return ()
        return interpolate_people(self.frame_of(v, k0), self.frame_of(v, k0 + 1), t - k0)

    def __getitem__(self, frame: int) -> FrameDetections:
        f = int(frame)
        views = tuple(self.view_people(v, f) for v in range(len(self.view_names)))
        return FrameDetections(frame=f, views=views)


def view_frames_needed(sync: RunSync, frames: range) -> list[list[int]]:
    """Per view, its own frames that the run's ``frames`` read (detection targets)."""
    out = []
    for v in range(len(sync.names)):
        need: set[int] = set()
        for f in frames:
            t = sync.view_time(v, f)
            need.update({math.floor(t + 1e-6), math.ceil(t - 1e-6)})
        out.append(sorted(k for k in need if 0 <= k < sync.counts[v]))
    return out


def run_sync_of(
    names: Sequence[str],
    reference: str,
    offsets: dict[str, float],
    fps: Sequence[float],
    counts: Sequence[int],
    where,
) -> RunSync:
    """The run's :class:`RunSync`; InputError when the offsets leave no common frame."""
    sync = RunSync(
        tuple(names),
        list(names).index(reference),
        tuple(float(offsets[n]) for n in names),
        tuple(float(x) for x in fps),
        tuple(int(c) for c in counts),
    )
    if len(sync.frames()) == 0:
        listing = ", ".join(f"{n}: {c}" for n, c in zip(names, counts, strict=True))
        raise InputError(
            f"the offsets are longer than the videos: no frame is in every view "
            f"(frames per view {listing}; offsets {sync.text()})",
            path=where,
            fix="check the offsets (closecap sync) and that the videos overlap in time",
        )
    return sync


# ---- the run's detections ------------------------------------------------------------------
def stage_detect_views(
    cfg: RunConfig, cams: Sequence[Camera], out: Path, wanted: Sequence[Sequence[int] | None]
) -> StageTime:
    """Detection of a synchronised run: each view alone, on its own frames ``wanted[v]``
    (None: all of them)."""
    names = [c.name for c in cams]
    paths = view_paths(cfg, names)
    if paths is None:
        raise InputError("the detect stage needs images", fix="give --videos or --images")
    detector = detect_pkg.create_detector(
        cfg.detect.backend,
        cfg.detect.weights,
        detect_pkg.DetectConfig(conf=cfg.detect.conf, long_side=cfg.detect.long_side),
        precision=cfg.detect.precision,
    )
    t0 = time.perf_counter()
    done = 0
    for name, path, frames in zip(names, paths, wanted, strict=True):
        summary = detect_pkg.detect_views(
            [path], detector, out / "keypoints2d", names=[name], progress=False, frames=frames
        )
        done += max((v.written for v in summary.views), default=0)
    return StageTime("detect", time.perf_counter() - t0, done)


def _view_counts(paths: Sequence[Path], names: Sequence[str]) -> tuple[list[int], list[float]]:
    """Frames and frame rate of each view alone."""
    counts, fps = [], []
    for path, name in zip(paths, names, strict=True):
        with open_views([path], [name]) as r:
            counts.append(r.num_frames)
            fps.append(float(r.fps or 30.0))
    return counts, fps


def synced_run(
    cfg: RunConfig, cams, out: Path, paths, stages
) -> tuple[RunSync, SyncedDetections, float]:
    """The run's offsets (read, or found from the detections for ``auto``: detection runs
    first on every frame of every view), its detection source by run frame, and the time
    the detection took (s)."""
    names = [c.name for c in cams]
    detected = 0.0
    if cfg.keypoints is not None:
        kp_names, per_view = keypoint_views(cfg.keypoints, names)
        by = dict(zip(kp_names, per_view, strict=True))
        per_view = [by[n] for n in names]
        counts = [len(v) for v in per_view]
        fps = [float(cfg.fps or 30.0)] * len(names)
        if paths is not None:
            _, fps = _view_counts(paths, names)  # the videos give the frame rates

        def frame_of(v: int, k: int):
            return per_view[v][k] if 0 <= k < len(per_view[v]) else ()
    else:
        assert paths is not None  # videos or images
        counts, fps = _view_counts(paths, names)
        if cfg.fps is not None and cfg.images:
            fps = [float(cfg.fps)] * len(names)
        folder = out / "keypoints2d"

        def frame_of(v: int, k: int):
            path = frame_path(folder, names[v], int(k))
            return read_openpose_frame(path) if path.is_file() else ()

    if cfg.offsets == "auto":
        if cfg.keypoints is None and "detect" in stages:
            detected = stage_detect_views(cfg, cams, out, [None] * len(names)).seconds
        views = [
            motion_of(n, [frame_of(v, k) for k in range(counts[v])], fps[v])
            for v, n in enumerate(names)
        ]
        res = synchronise(views, cams, subframe=False)  # whole frames: see the module docstring
        doc = res.as_json()
        ref, offsets = doc["reference"], doc["offsets"]
        write_offsets(out / "offsets.json", doc)
        where = out / "offsets.json"
    else:
        assert cfg.offsets is not None
        ref, offsets = read_offsets(cfg.offsets, names)
        where = Path(cfg.offsets)
    sync = run_sync_of(names, ref, offsets, fps, counts, where)
    return sync, SyncedDetections(sync, frame_of), detected
