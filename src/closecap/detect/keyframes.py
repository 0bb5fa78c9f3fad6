"""Keyframes: the detector on every k-th frame of a view, people interpolated in time between.

At 30-60 fps most keypoints move a pixel or two from one frame to the next, and the run is
offline, so a frame between two keyframes can wait for the second one. Per view
(:class:`KeyframeDetector`, around a :class:`~closecap.detect.stream.StreamDetector`
running the full pass or windows):

- **Keyframes**: the view's first frame, then the frame ``keyframes`` after the view's last
  detected one, detected by the stream (the views due at one frame in one call; windows
  follow people across the skipped frames).
- **Between two keyframes** each person's keypoints, box and score are interpolated
  linearly in time between its detections at the two keyframes (people paired one to one
  by box IoU >= :data:`MIN_IOU`; each keypoint's confidence and the score: the lower of the
  two keyframes').
- The frames between are **detected anyway**, in order from the first keyframe's history
  (the stream then goes on with the second keyframe's people), where the keyframes' people
  do not pair one to one (someone lost, entering or leaving, two people merged or split:
  ``disagree``) or where a keypoint seen at both keyframes (confidence >=
  :data:`MIN_CONF`) moved more than ``keyframe_move`` pixels of the full pass's input
  between them (``move``; 0: no limit).
- **Fast motion ahead**: after frames detected anyway, and where the last two detected
  frames' largest keypoint motion per frame times ``keyframes`` exceeds ``keyframe_move``,
  the next frame is detected too (stride 1), until the motion is slow and the people agree
  again.
- A gap in a view's frames (a frame not given: its file existed, a frame failed to decode)
  settles the frames waiting (the last one detected as a keyframe) and restarts the view.

Results come out late (:meth:`KeyframeDetector.push` returns the view-frames settled so
far, :meth:`KeyframeDetector.flush` the rest): a view holds at most ``keyframes - 1``
frames' images.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from closecap.detect.geometry import box_iou, letterbox_geometry
from closecap.detect.stream import StreamDetector
from closecap.types import Person2D

# People of two keyframes pair when their boxes overlap this much (IoU).
MIN_IOU = 0.3
# Keypoints at least this confident at both keyframes count for the motion rule.
MIN_CONF = 0.5


class Ready(NamedTuple):
    """One settled view-frame: the frame index, the view's key, its image and people;
    ``filled``: interpolated between keyframes (not detected)."""

    frame: int
    key: Hashable
    image: np.ndarray
    people: list[Person2D]
    filled: bool = False


def greedy_pairs(
    a: Sequence[Person2D], b: Sequence[Person2D], min_iou: float = MIN_IOU
) -> list[tuple[int, int]]:
    """``(i, j)`` pairs of ``a[i]`` and ``b[j]``, greedy by box IoU (highest first), each
    person in at most one pair, only pairs with IoU >= ``min_iou``; in the greedy order."""
    if not a or not b:
        return []
    bb = np.array([p.bbox() for p in b], dtype=float)
    iou = np.stack([box_iou(p.bbox(), bb) for p in a])
    pairs: list[tuple[int, int]] = []
    used_a: set[int] = set()
    used_b: set[int] = set()
    for flat in np.argsort(-iou, axis=None):
        i, j = divmod(int(flat), len(b))
        if iou[i, j] < min_iou:
            break
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return pairs


def pair_people(
    a: Sequence[Person2D], b: Sequence[Person2D], min_iou: float = MIN_IOU
) -> list[tuple[int, int]] | None:
    """``(i, j)`` pairs of ``a[i]`` and ``b[j]`` (:func:`greedy_pairs`), sorted, or None
    unless everyone on both sides is paired."""
    if len(a) != len(b):
        return None
    pairs = greedy_pairs(a, b, min_iou)
    return sorted(pairs) if len(pairs) == len(a) else None


def largest_move(a: Person2D, b: Person2D, min_conf: float = MIN_CONF) -> float:
    """The largest distance (pixels) between the keypoints of ``a`` and ``b`` seen with
    confidence >= ``min_conf`` in both (0 when none is)."""
    ka = np.asarray(a.keypoints, dtype=float)
    kb = np.asarray(b.keypoints, dtype=float)
    seen = (ka[:, 2] >= min_conf) & (kb[:, 2] >= min_conf)
    if not seen.any():
        return 0.0
    return float(np.linalg.norm(ka[seen, :2] - kb[seen, :2], axis=1).max())


def interpolate(a: Person2D, b: Person2D, t: float) -> Person2D:
    """The person at ``t`` in [0, 1] of the way from ``a`` to ``b``: keypoints and box
    linear in t (pixels), each keypoint's confidence and the score the lower of the two."""
    ka = np.asarray(a.keypoints, dtype=float)
    kb = np.asarray(b.keypoints, dtype=float)
    kp = (1.0 - t) * ka + t * kb
    kp[:, 2] = np.minimum(ka[:, 2], kb[:, 2])
    box = None
    if a.box is not None and b.box is not None:
        box = (1.0 - t) * np.asarray(a.box, dtype=float) + t * np.asarray(b.box, dtype=float)
    return Person2D(keypoints=kp, box=box, score=min(float(a.score), float(b.score)))


@dataclass(frozen=True)
class Between:
    """How the frames between two keyframes are filled: ``people`` per frame (None: they
    must be detected, for ``why``: "disagree" or "move") and the keyframes' largest
    keypoint motion (pixels, 0 when nobody pairs)."""

    people: list[list[Person2D]] | None
    why: str
    move: float


def fill_between(
    a: Sequence[Person2D],
    b: Sequence[Person2D],
    steps: Sequence[float],
    max_move: float = 0.0,
    min_iou: float = MIN_IOU,
) -> Between:
    """The people at ``steps`` (fractions in (0, 1) of the way from keyframe ``a``'s people
    to keyframe ``b``'s), interpolated; or None where ``a`` and ``b`` do not pair one to
    one (:func:`pair_people`) or a keypoint moved more than ``max_move`` pixels between
    them (0: no limit)."""
    pairs = pair_people(a, b, min_iou)
    if pairs is None:
        return Between(None, "disagree", 0.0)
    move = max((largest_move(a[i], b[j]) for i, j in pairs), default=0.0)
    if max_move > 0 and move > max_move:
        return Between(None, "move", move)
    return Between([[interpolate(a[i], b[j], t) for i, j in pairs] for t in steps], "", move)


@dataclass
class _View:
    frame: int  # the last detected frame
    people: list[Person2D]  # its people
    state: object  # the stream's history of the view after it
    stride: int  # frames from it to the next keyframe
    waiting: list[tuple[int, np.ndarray]] = field(default_factory=list)  # frames after it


class KeyframeDetector:
    """A :class:`~closecap.detect.stream.StreamDetector` on keyframes only, the frames
    between interpolated (see the module docstring); ``config.keyframes`` is k and
    ``config.keyframe_move`` the motion limit in input pixels of the full pass.

    ``push(frame, keys, images)`` gives view ``keys[k]``'s image at ``frame`` and returns
    the view-frames settled so far (:class:`Ready`, any order); ``flush()`` settles the
    rest. ``detect`` / ``detect_batch``: one frame without history. ``counts`` (the
    stream's) says what ran, ``interpolated`` the view-frames filled.
    """

    def __init__(self, stream: StreamDetector):
        assert stream.config.keyframes > 1
        self.stream = stream
        self.config = stream.config
        self.name = stream.name
        self._views: dict[Hashable, _View] = {}

    def __getattr__(self, item):  # weights, timings, counts, ... of the stream
        if item == "stream":
            raise AttributeError(item)
        return getattr(self.stream, item)

    def detect(self, image: np.ndarray) -> list[Person2D]:
        return self.stream.detect(image)

    def detect_batch(self, images: Sequence[np.ndarray]) -> list[list[Person2D]]:
        return self.stream.detect_batch(images)

    def reset(self) -> None:
        """Forget every view (frames waiting are dropped)."""
        self._views.clear()
        self.stream.reset()

    def push(
        self, frame: int, keys: Sequence[Hashable], images: Sequence[np.ndarray]
    ) -> list[Ready]:
        """Give the images of views ``keys`` at ``frame`` (a view's frames in increasing
        order); returns the view-frames settled by it."""
        out: list[Ready] = []
        due: list[tuple[Hashable, np.ndarray]] = []
        for key, image in zip(keys, images, strict=True):
            view = self._views.get(key)
            if view is not None and _last(view) != frame - 1:
                out += self._settle([key])  # a gap: the stream of the view restarts
                view = None
            if view is None or frame - view.frame >= view.stride:
                due.append((key, image))
            else:
                view.waiting.append((frame, image))
        out += self._keyframes(frame, due)
        return out

    def flush(self) -> list[Ready]:
        """Settle every view's waiting frames (the last one of each detected as a
        keyframe); the views then start afresh."""
        return self._settle(list(self._views))

    # ---- internals ----------------------------------------------------------------------
    def _settle(self, keys: list[Hashable]) -> list[Ready]:
        """The waiting frames of views ``keys`` settled, their last one a keyframe
        (the views of one frame detected together); the views forgotten."""
        out: list[Ready] = []
        by_frame: dict[int, list[tuple[Hashable, np.ndarray]]] = {}
        for key in keys:
            view = self._views.get(key)
            if view is not None and view.waiting:
                frame, image = view.waiting.pop()
                by_frame.setdefault(frame, []).append((key, image))
        for frame, due in sorted(by_frame.items()):
            out += self._keyframes(frame, due)
        for key in keys:
            self._views.pop(key, None)
        return out

    def _keyframes(self, frame: int, due: list[tuple[Hashable, np.ndarray]]) -> list[Ready]:
        """Detect the views ``due`` at ``frame`` (keyframes) and settle the frames each
        view held before it."""
        if not due:
            return []
        found = self.stream.detect_stream(frame, [k for k, _ in due], [im for _, im in due])
        out: list[Ready] = []
        for (key, image), people in zip(due, found, strict=True):
            out += self._after_keyframe(key, frame, image, list(people))
        return out

    def _after_keyframe(
        self, key: Hashable, frame: int, image: np.ndarray, people: list[Person2D]
    ) -> list[Ready]:
        cfg = self.config
        counts = self.stream.counts
        after = self.stream.view_state(key)
        view = self._views.get(key)
        out: list[Ready] = []
        limit = cfg.keyframe_move / self._scale(image) if cfg.keyframe_move > 0 else 0.0
        stride = cfg.keyframes
        if view is not None:
            span = frame - view.frame
            steps = [(f - view.frame) / span for f, _ in view.waiting]
            fill = fill_between(view.people, people, steps, limit)
            if view.waiting and fill.people is None:
                # detect the frames between in order, from the first keyframe's history
                counts.why[fill.why] = counts.why.get(fill.why, 0) + len(view.waiting)
                self.stream.restore_state(key, view.state)
                for f, img in view.waiting:
                    again = self.stream.detect_stream(f, [key], [img])[0]
                    out.append(Ready(f, key, img, list(again)))
                self.stream.continue_with(key, frame, people, after)
                stride = 1
            elif view.waiting:
                counts.interpolated += len(view.waiting)
                for (f, img), ppl in zip(view.waiting, fill.people or [], strict=True):
                    out.append(Ready(f, key, img, ppl, True))
            if fill.people is None and not view.waiting:
                stride = 1  # consecutive frames that disagree: the next one is detected too
            elif limit > 0 and fill.move / span * cfg.keyframes > limit:
                stride = 1  # fast: the next keyframe would move too far
        out.append(Ready(frame, key, image, people))
        self._views[key] = _View(frame, people, self.stream.view_state(key), stride)
        return out

    def _scale(self, image: np.ndarray) -> float:
        """Input pixels of the full pass per image pixel of ``image``."""
        src = (image.shape[1], image.shape[0])
        return letterbox_geometry(src, self.stream.base.model_for(src).size).scale


def _last(view: _View) -> int:
    """The last frame a view was given."""
    return view.waiting[-1][0] if view.waiting else view.frame
