"""Detection as a per-view stream: the full image where needed, windows or crops in between.

Per view, frame after frame (:meth:`StreamDetector.detect_stream`):

- **Full pass** (the whole image letterboxed at ``DetectConfig.long_side``) on a view's
  first frame, every ``every``-th frame after its last full pass, and at once on a frame
  where a person of the view is lost (see below). People who enter a view are found by
  its next full pass, at most ``every - 1`` frames late (or at once inside a window).
- **Windows** (``windows``): each person's box of the view's previous frame, moved by its
  last frame-to-frame motion, grown by ``window_margin`` of its height per side and by
  that motion; the grown boxes grouped so that people in contact share one window
  (:mod:`closecap.detect.regions`); each window a rectangle of the image at the full
  pass's pixels per image pixel (or fewer where its tallest person would be taller than
  ``window_height`` input pixels), sides in steps of ``window_step``; the windows of one
  size (all views of the frame) run as one batch. The view gets a full pass in the same
  frame when a person predicted is found in none of the windows (IoU >= 0.3), is found
  at a window edge inside the image, or scores below ``keep_score`` times its last score;
  and instead of windows costing 80 % of the full pass's pixels or more. A person nobody
  predicted is kept unless a window edge cuts it; a view with nobody waits for its next
  full pass.
- **Crop pass** (``crops``): around each person of the view - the boxes of this frame's
  full pass, or the view's previous frame's boxes moved by their last frame-to-frame
  motion - a crop of ``crop_size`` pixels high (:func:`closecap.detect.crops.crop_for_box`);
  all crops of all views of the frame run as one batch of one graph. Each crop keeps the
  detection that overlaps its box most (IoU >= 0.3). A person is *lost* when its crop
  has none, or two crops keep the same person; the view then gets a full pass in the
  same frame (and crops around what it finds).
- **Flip** (``flip``): every input of the final pass is also run mirrored and each
  person's keypoints averaged with the mirrored detection's (left and right renamed).

The state of a view is its previous frame's boxes (and scores) only, so a view's frames
can be detected in chunks (each chunk starts with a full pass) in parallel with other
views. With the defaults of :class:`StreamConfig` (``every=1``, no windows, no crops, no
flip) it is the plain full-image detector.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field

import numpy as np

from closecap.detect.crops import crop_for_box, crop_image, pick_person, same_person
from closecap.detect.geometry import Letterbox, box_iou, letterbox_geometry
from closecap.detect.regions import Window, at_inner_edge, cut_window, grow_box, plan_windows
from closecap.detect.yolo_onnx import YoloOnnxDetector
from closecap.errors import InputError
from closecap.types import Person2D


@dataclass(frozen=True)
class StreamConfig:
    """Where and how the detector runs (see the module docstring).

    every: full pass every N frames of a view (1: every frame; > 1 needs ``windows`` or
    ``crops``). windows: windows of the full pass between full passes; window_margin:
    context per side, fraction of a person's height; window_step: window sides in
    multiples of this many input pixels (each size is one graph); window_height: the
    tallest person of a window at most this many input pixels (0: the full pass's scale
    always); keep_score: a person scoring below this fraction of its last score gets a
    full pass. crops: the crop pass around each person, on every frame (not with
    ``windows``). crop_size: crop input height in pixels (multiple of 32; the width is
    5/8 of it, rounded up to 32). margin: context around a box in a crop, fraction of the
    box's width and height per side. flip: mirrored inputs too (twice the inferences of
    the final pass). keyframes: the detector (full pass or windows) on every k-th frame of
    a view only, its people interpolated in time in between (1: every frame;
    :mod:`closecap.detect.keyframes`; not with ``crops``); keyframe_move: the frames
    between two keyframes are detected too where a person's keypoint moved more than this
    many input pixels of the full pass between them (0: no limit).
    """

    every: int = 1
    crops: bool = False
    crop_size: int = 256
    margin: float = 0.15
    flip: bool = False
    windows: bool = False
    window_margin: float = 0.1
    window_step: int = 64
    window_height: int = 0
    keep_score: float = 0.6
    keyframes: int = 1
    keyframe_move: float = 0.0

    def __post_init__(self):
        if self.every < 1:
            raise ValueError(f"every must be >= 1, got {self.every}")
        if self.crops and self.windows:
            raise ValueError("person crops and windows are two modes: choose one")
        if self.every > 1 and not (self.crops or self.windows):
            raise ValueError(
                "a full pass every N > 1 frames needs the crop pass or windows in between"
            )
        if not 0.0 <= self.window_margin <= 1.0:
            raise ValueError(f"window_margin must be in [0, 1], got {self.window_margin}")
        if self.window_step < 32 or self.window_step % 32:
            raise ValueError(f"window_step must be a multiple of 32, got {self.window_step}")
        if not 0.0 <= self.keep_score <= 1.0:
            raise ValueError(f"keep_score must be in [0, 1], got {self.keep_score}")
        if self.crop_size < 64 or self.crop_size % 32:
            raise ValueError(f"crop_size must be a multiple of 32, >= 64; got {self.crop_size}")
        if not 0.0 <= self.margin <= 1.0:
            raise ValueError(f"margin must be in [0, 1], got {self.margin}")
        if self.keyframes < 1:
            raise ValueError(f"keyframes must be >= 1, got {self.keyframes}")
        if self.keyframes > 1 and self.crops:
            raise ValueError("keyframes run the full pass or windows, not person crops")
        if self.keyframe_move < 0:
            raise ValueError(f"keyframe_move must be >= 0, got {self.keyframe_move}")

    @property
    def crop_input(self) -> tuple[int, int]:
        """(w, h) of the crop model input."""
        h = int(self.crop_size)
        return (-(-h * 5 // (8 * 32)) * 32, h)

    @property
    def plain(self) -> bool:
        """True when this is the full-image detector on every frame, nothing else."""
        return (
            self.every == 1
            and not self.crops
            and not self.flip
            and not self.windows
            and self.keyframes == 1
        )

    @property
    def mode(self) -> str:
        """ "full" (the full image on every frame), "crops" (person crops between full
        passes), "windows" (windows of the full pass between full passes) or "keyframes"
        (the full image on keyframes only)."""
        if self.crops or self.windows:
            return "crops" if self.crops else "windows"
        return "keyframes" if self.keyframes > 1 else "full"


# The defaults: the full image on every frame. Crops with a full pass every 10 frames cost
# 0.55x on the demo at the same consistency but find fewer people in synthetic close
# contact, and the refinements cost 2x (docs/detection.md has the measurements).
DEFAULT_STREAM = StreamConfig(every=1, crops=False, crop_size=256, flip=False)

# The full pass every this many frames when windows or crops are asked for without
# ``every`` (windows: as accurate at 20 as at 5 or 10 on the demo and the synthetic scenes,
# BENCHMARKS.md).
DEFAULT_EVERY = {"windows": 20, "crops": 10}

# ``--detect-mode keyframes``: the full pass on every this many frames of a view, the
# frames between interpolated (docs/detection.md has the measurements).
DEFAULT_KEYFRAMES = 3


@dataclass
class _ViewState:
    frame: int  # the last frame detected
    last_full: int  # the last frame with a full pass
    boxes: list[np.ndarray]  # (4,) per person at ``frame``
    moves: list[np.ndarray]  # (4,) per person: its box change from the frame before
    scores: list[float] = field(default_factory=list)  # per person at ``frame``


@dataclass
class StreamCounts:
    """What the stream ran: images, full passes, crops, lost people (full passes
    they caused), mirrored inputs, windows and their input pixels, view-frames filled by
    interpolation between keyframes (``interpolated``; not in ``images``), and by reason
    (``why``) the extra full passes of windows mode (missing, edge, score, large) and the
    frames between keyframes detected anyway (keyframes: disagree, move, gap)."""

    images: int = 0
    full: int = 0
    crops: int = 0
    lost: int = 0
    flipped: int = 0
    windows: int = 0
    window_pixels: int = 0
    interpolated: int = 0
    why: dict = field(default_factory=dict)  # windows: full passes by reason

    def as_dict(self) -> dict:
        keys = (
            "images",
            "full",
            "crops",
            "lost",
            "flipped",
            "windows",
            "window_pixels",
            "interpolated",
        )
        return {**{k: getattr(self, k) for k in keys}, "why": dict(self.why)}


class StreamDetector:
    """A :class:`~closecap.detect.yolo_onnx.YoloOnnxDetector` run as a per-view stream.

    ``detect(image)`` / ``detect_batch(images)``: one frame without history (full pass,
    then crops around what it found when ``crops``); ``detect_stream(frame, keys,
    images)``: the images of views ``keys`` at ``frame``, each view continuing its own
    stream. ``counts`` says what ran.
    """

    def __init__(self, base: YoloOnnxDetector, config: StreamConfig):
        if config.windows and getattr(base, "fixed_input", None) is not None:
            raise InputError(
                "windows need graphs of other input sizes; this .onnx has one fixed input",
                path=getattr(base, "weights", None),
                fix="pass the .pt weights (closecap exports each size once), or "
                "--detect-mode full or crops",
            )
        self.base = base
        self.config = config
        self.name = base.name
        self.counts = StreamCounts()
        self._state: dict[Hashable, _ViewState] = {}

    def __getattr__(self, item):  # weights, timings, precision, ... of the base detector
        if item == "base":
            raise AttributeError(item)
        return getattr(self.base, item)

    def reset(self) -> None:
        """Forget every view's history (the next frame of each gets a full pass)."""
        self._state.clear()

    def view_state(self, key: Hashable) -> object:
        """The history of view ``key`` (None: none yet), for :meth:`restore_state`."""
        return self._state.get(key)

    def restore_state(self, key: Hashable, state: object) -> None:
        """Set the history of view ``key`` back to one :meth:`view_state` returned."""
        if state is None:
            self._state.pop(key, None)
        else:
            assert isinstance(state, _ViewState)
            self._state[key] = state

    def continue_with(
        self, key: Hashable, frame: int, people: Sequence[Person2D], after: object
    ) -> None:
        """Make ``people`` the people of view ``key`` at ``frame``: found earlier (a
        keyframe's, ``after`` the view's :meth:`view_state` then), before the frames
        between the keyframes were detected again; the motion is from those frames."""
        assert isinstance(after, _ViewState) and after.frame == frame
        old = self._state.get(key)
        self._state[key] = _next_state(
            frame, after.last_full, list(people), old, self.config.keyframes
        )

    def detect(self, image: np.ndarray) -> list[Person2D]:
        return self.detect_batch([image])[0]

    def detect_batch(self, images: Sequence[np.ndarray]) -> list[list[Person2D]]:
        """One frame of several views, no history: a full pass of each, crops around its
        people when ``crops``."""
        return self._frame(list(images), [True] * len(images), [[] for _ in images])[0]

    def detect_stream(
        self, frame: int, keys: Sequence[Hashable], images: Sequence[np.ndarray]
    ) -> list[list[Person2D]]:
        """People in ``images[k]``, the image of view ``keys[k]`` at ``frame``: a full pass
        where the view needs one, else crops around its previous frame's people (see the
        module docstring). Frames of a view must come in increasing order; a gap
        (a frame not given) restarts its stream with a full pass."""
        cfg = self.config
        if cfg.windows:
            return self._windows_stream(frame, keys, images)
        full, seeds = [], []
        for key in keys:
            st = self._state.get(key)
            cont = st is not None and st.frame == frame - 1 and cfg.crops
            need = not cont or frame - st.last_full >= cfg.every  # type: ignore[union-attr]
            full.append(need)
            seeds.append([] if need else [b + m for b, m in zip(st.boxes, st.moves, strict=True)])  # type: ignore[union-attr]
        people, seeds_used = self._frame(list(images), full, seeds)
        for k, key in enumerate(keys):
            old = self._state.get(key)
            last_full = frame if full[k] or seeds_used[k] is None else old.last_full  # type: ignore[union-attr]
            boxes = [p.bbox() for p in people[k]]
            moves = [np.zeros(4) for _ in boxes]
            if seeds_used[k] is not None and old is not None:
                # a crop's person keeps the motion of its box (clipped to a fifth of its size)
                for j, (b, prev) in enumerate(zip(boxes, seeds_used[k], strict=False)):
                    if prev is not None:
                        size = np.tile(b[2:] - b[:2], 2)
                        moves[j] = np.clip(b - prev, -0.2 * size, 0.2 * size)
            self._state[key] = _ViewState(frame, last_full, boxes, moves)
        return people

    # ---- windows of the full pass -------------------------------------------------------
    def _windows_stream(
        self, frame: int, keys: Sequence[Hashable], images: Sequence[np.ndarray]
    ) -> list[list[Person2D]]:
        """``detect_stream`` with windows between the full passes (module docstring)."""
        cfg = self.config
        n = len(images)
        self.counts.images += n
        olds = [self._state.get(key) for key in keys]
        # a view continues from a frame at most ``keyframes`` back (keyframes skip frames)
        full = [
            st is None
            or not 0 < frame - st.frame <= cfg.keyframes
            or frame - st.last_full >= cfg.every
            for st in olds
        ]
        people: list[list[Person2D] | None] = [None] * n
        plans: dict[int, tuple[Letterbox, list[Window], list[np.ndarray]]] = {}
        for k in range(n):
            st = olds[k]
            if full[k] or st is None:
                continue
            if not st.boxes:  # nobody to follow: new people wait for the next full pass
                people[k] = []
                continue
            src = (images[k].shape[1], images[k].shape[0])
            model = self.base.model_for(src)
            lb = letterbox_geometry(src, model.size)
            gap = frame - st.frame
            pred = [b + gap * m for b, m in zip(st.boxes, st.moves, strict=True)]
            grown = [
                grow_box(b, cfg.window_margin, gap * m) for b, m in zip(pred, st.moves, strict=True)
            ]
            wins = plan_windows(
                grown,
                src,
                lb.scale,
                model.size,
                cfg.window_step,
                heights=[b[3] - b[1] for b in pred],
                max_height=cfg.window_height,
            )
            pixels = sum(w.size[0] * w.size[1] for w in wins)
            if pixels >= FULL_SHARE * model.size[0] * model.size[1]:
                full[k] = True  # the windows would cost about what the full pass does
                self.counts.why["large"] = self.counts.why.get("large", 0) + 1
                continue
            plans[k] = (lb, wins, pred)
        found = self._run_windows(images, plans)
        lost = []
        for k, (lb, wins, pred) in plans.items():
            got, why = _window_people(found[k], wins, lb, pred, olds[k].scores, cfg.keep_score)  # type: ignore[union-attr]
            if got is None:
                lost.append(k)
                self.counts.why[why] = self.counts.why.get(why, 0) + 1
            else:
                people[k] = got
        self.counts.lost += len(lost)
        redo = [k for k in range(n) if full[k]] + lost
        for k, f in zip(redo, self._full([images[k] for k in redo], cfg.flip), strict=True):
            people[k] = f
        for k, key in enumerate(keys):
            last_full = frame if k in redo else olds[k].last_full  # type: ignore[union-attr]
            self._state[key] = _next_state(
                frame, last_full, people[k] or [], olds[k], cfg.keyframes
            )
        return [p or [] for p in people]

    def _run_windows(
        self,
        images: Sequence[np.ndarray],
        plans: dict[int, tuple[Letterbox, list[Window], list[np.ndarray]]],
    ) -> dict[int, list[list[Person2D]]]:
        """Per planned view, per window: the people found in it (image pixels); the
        windows of one size (all views) run as one inference call."""
        cfg = self.config
        out = {k: [[] for _ in wins] for k, (_, wins, _) in plans.items()}
        by_size: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for k, (_, wins, _) in plans.items():
            for j, w in enumerate(wins):
                by_size.setdefault(w.size, []).append((k, j))
        for size, jobs in by_size.items():
            model = self.base.model_at(size)
            batch = np.empty((len(jobs), size[1], size[0], 3), np.uint8)
            maps = []
            for i, (k, j) in enumerate(jobs):
                lb, wins, _ = plans[k]
                cut_window(images[k], wins[j], batch[i])
                maps.append(wins[j].crop(lb.src_size))
            self.counts.windows += len(jobs)
            self.counts.window_pixels += len(jobs) * size[0] * size[1]
            self.counts.flipped += len(jobs) if cfg.flip else 0
            for (k, j), f in zip(
                jobs, self.base.infer(model, batch, maps, flip=cfg.flip), strict=True
            ):
                out[k][j] = f
        return out

    # ---- one frame ----------------------------------------------------------------------
    def _frame(
        self, images: list[np.ndarray], full: list[bool], seeds: list[list[np.ndarray]]
    ) -> tuple[list[list[Person2D]], list[list[np.ndarray | None] | None]]:
        """(people per image, per image the previous boxes of its people (None for a
        person new in a full pass; None for the image when it had a full pass))."""
        cfg = self.config
        n = len(images)
        self.counts.images += n
        people: list[list[Person2D]] = [[] for _ in range(n)]
        prev: list[list[np.ndarray | None] | None] = [None] * n
        final_flip = cfg.flip and not cfg.crops
        idx = [k for k in range(n) if full[k]]
        found = self._full([images[k] for k in idx], final_flip)
        for k, f in zip(idx, found, strict=True):
            people[k] = f
        if not cfg.crops:
            return people, prev
        # crops around this frame's full-pass people, or the previous frame's boxes
        boxes = [[p.bbox() for p in people[k]] if full[k] else seeds[k] for k in range(n)]
        picked = self._crops(images, boxes)
        lost = []
        for k in range(n):
            kept = _unique(picked[k])
            if full[k]:  # a crop that finds nobody keeps the full pass's person
                pairs = zip(kept, people[k], strict=True)
                people[k] = [c if c is not None else p for c, p in pairs]
            elif any(c is None for c in kept):
                lost.append(k)
            else:
                people[k] = list(kept)  # type: ignore[arg-type]
                prev[k] = list(boxes[k])
        if lost:
            self.counts.lost += len(lost)
            found = self._full([images[k] for k in lost], False)
            again = self._crops([images[k] for k in lost], [[p.bbox() for p in f] for f in found])
            for k, f, c in zip(lost, found, again, strict=True):
                people[k] = [q if q is not None else p for q, p in zip(_unique(c), f, strict=True)]
        return people, prev

    def _full(self, images: list[np.ndarray], flip: bool) -> list[list[Person2D]]:
        if not images:
            return []
        self.counts.full += len(images)
        self.counts.flipped += len(images) if flip else 0
        return self.base.detect_batch(images, flip=flip)

    def _crops(
        self, images: list[np.ndarray], boxes: list[list[np.ndarray]]
    ) -> list[list[Person2D | None]]:
        """Per image, per box: the person its crop finds (None: nobody overlaps the box)."""
        cfg = self.config
        jobs = [(k, b) for k, bs in enumerate(boxes) for b in bs]
        out: list[list[Person2D | None]] = [[] for _ in images]
        if not jobs:
            return out
        model = self.base.model_at(cfg.crop_input)
        w, h = model.size
        batch = np.empty((len(jobs), h, w, 3), np.uint8)
        maps = []
        for j, (k, b) in enumerate(jobs):
            img = images[k]
            crop = crop_for_box(b, (w, h), (img.shape[1], img.shape[0]), cfg.margin)
            crop_image(img, crop, batch[j])
            maps.append(crop)
        self.counts.crops += len(jobs)
        self.counts.flipped += len(jobs) if cfg.flip else 0
        found = self.base.infer(model, batch, maps, flip=cfg.flip)
        for (k, b), f in zip(jobs, found, strict=True):
            out[k].append(pick_person(f, b))
        return out


def _unique(picked: Sequence[Person2D | None]) -> list[Person2D | None]:
    """``picked`` with each person found by two crops kept once (the higher score); the
    other becomes None."""
    out = list(picked)
    for i in range(len(out)):
        for j in range(i + 1, len(out)):
            a, b = out[i], out[j]
            if a is not None and b is not None and same_person(a, b):
                if a.score >= b.score:
                    out[j] = None
                else:
                    out[i] = None
    return out


# Windows costing this share of the full pass's input pixels or more: the full pass runs.
FULL_SHARE = 0.8


def _match(
    boxes: Sequence[np.ndarray], others: Sequence[np.ndarray], min_iou: float = 0.3
) -> list[int | None]:
    """Per box of ``boxes``, the index of its box in ``others`` (greedy by IoU >=
    ``min_iou``, each used once), or None."""
    out: list[int | None] = [None] * len(boxes)
    if not len(boxes) or not len(others):
        return out
    ob = np.asarray(others, float).reshape(-1, 4)
    iou = np.stack([box_iou(np.asarray(b, float), ob) for b in boxes])
    used = set()
    for flat in np.argsort(-iou, axis=None):
        i, j = divmod(int(flat), len(ob))
        if iou[i, j] < min_iou:
            break
        if out[i] is None and j not in used:
            out[i] = j
            used.add(j)
    return out


def _window_people(
    found: list[list[Person2D]],
    wins: list[Window],
    lb: Letterbox,
    pred: list[np.ndarray],
    scores: list[float],
    keep_score: float,
) -> tuple[list[Person2D] | None, str]:
    """The people of a view from its windows' detections ``found`` (per window), or None
    and the reason when the view needs a full pass: a predicted person (``pred``, image
    pixels) found in no window ("missing"), found at an edge of its window inside the
    image ("edge": it may go on outside), or with a score below ``keep_score`` times its
    last one (``scores``; "score"). A person nobody predicted is kept unless cut by a
    window edge; one seen by two windows is kept once."""
    cands: list[tuple[Person2D, bool]] = []
    for w, people in zip(wins, found, strict=True):
        for p in people:
            cands.append((p, at_inner_edge(p.bbox(), w, lb.src_size)))
    kept: list[tuple[Person2D, bool]] = []
    for p, edge in sorted(cands, key=lambda c: -c[0].score):
        if not any(same_person(p, q) for q, _ in kept):
            kept.append((p, edge))
    match = _match(pred, [p.bbox() for p, _ in kept])
    for i, j in enumerate(match):
        if j is None:
            return None, "missing"
        if kept[j][1]:
            return None, "edge"
        if kept[j][0].score < keep_score * scores[i]:
            return None, "score"
    mine = {j for j in match if j is not None}
    return [p for j, (p, edge) in enumerate(kept) if j in mine or not edge], ""


def _next_state(
    frame: int,
    last_full: int,
    people: list[Person2D],
    old: _ViewState | None,
    max_gap: int = 1,
) -> _ViewState:
    """A view's state after ``frame``: its people's boxes and scores, and each one's
    motion per frame since the view's last detected frame, at most ``max_gap`` frames
    back (its box matched to the predicted one; clipped to a fifth of its size per frame;
    zero for a person new or after a longer gap)."""
    boxes = [p.bbox() for p in people]
    moves = [np.zeros(4) for _ in boxes]
    gap = frame - old.frame if old is not None else 0
    if old is not None and 0 < gap <= max_gap and old.boxes:
        pred = [b + gap * m for b, m in zip(old.boxes, old.moves, strict=True)]
        for i, j in enumerate(_match(boxes, pred)):
            if j is not None:
                size = np.tile(boxes[i][2:] - boxes[i][:2], 2)
                step = (boxes[i] - old.boxes[j]) / gap
                moves[i] = np.clip(step, -0.2 * size, 0.2 * size)
    return _ViewState(frame, last_full, boxes, moves, [float(p.score) for p in people])
