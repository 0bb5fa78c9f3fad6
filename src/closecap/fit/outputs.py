"""Per-frame output files of the fit: ``smpl/``, ``keypoints3d/`` and ``diagnostics/``.

One writer for ``closecap fit`` and the ``fit`` stage of ``closecap run``: every file is
written atomically; ``keypoints3d`` holds 25 BODY_25 rows computed from the fitted model.

:class:`FitWriter` writes them in a background thread: each file is still written
durably (fsync-ed, then renamed), but the fsync waits (1-15 ms per file on this machine's
disk, three files per frame) overlap the fit of the next frames instead of stalling it.
What a caller records after a frame (its manifest mark, the fitter's state) runs in that
thread too, after the frame's files, in frame order: a frame is recorded only once its
files are on disk, as with :func:`write_fit_frame` called in line.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from closecap.body import BodyModel
from closecap.io.atomic import atomic_write_json
from closecap.io.background import OrderedWriter
from closecap.io.easymocap import write_keypoints3d_frame, write_smpl_frame
from closecap.io.jsonfile import json_ready
from closecap.types import FrameBodies, TrackedPerson


def model_keypoints3d(model, bodies: FrameBodies) -> dict[int, np.ndarray]:
    """{id: (23, 4)} COCO23 keypoints of the fitted bodies (confidence 1), metres."""
    if not bodies.people:
        return {}
    kps = np.asarray(
        model.keypoints(
            np.stack([b.poses for b in bodies.people]),
            np.stack([b.shapes for b in bodies.people]),
            np.stack([b.Rh for b in bodies.people]),
            np.stack([b.Th for b in bodies.people]),
        )
    )
    return {
        int(b.id): np.concatenate([k, np.ones((len(k), 1))], axis=1)
        for b, k in zip(bodies.people, kps, strict=True)
    }


def track_confidences(tracks_by_id: dict[int, TrackedPerson]) -> dict[int, dict]:
    """Mean 2D keypoint confidence of each tracked person, {id: {"confidence": c}} (the
    diagnostics beside a fitted frame, for the report's plots)."""
    out = {}
    for pid, tp in tracks_by_id.items():
        c = np.asarray(tp.keypoints2d)[..., 2]
        out[pid] = {"confidence": float(c[c > 0].mean()) if (c > 0).any() else 0.0}
    return out


def write_fit_frame(
    out_dir: str | Path,
    model: BodyModel,
    bodies: FrameBodies,
    extra: dict[int, dict] | None = None,
    keypoints: dict[int, np.ndarray] | None = None,
) -> None:
    """Write one fitted frame: smpl/%06d.json, keypoints3d/%06d.json, diagnostics/%06d.json.

    extra: per person id, more diagnostics to record beside ``BodyParams.extra``;
    keypoints: :func:`model_keypoints3d` of ``bodies`` when already computed.
    """
    out_dir = Path(out_dir)
    write_smpl_frame(out_dir, bodies)
    kps = model_keypoints3d(model, bodies) if keypoints is None else keypoints
    write_keypoints3d_frame(out_dir, bodies.frame, kps)
    diag = [
        json_ready({"id": int(b.id), **b.extra, **(extra or {}).get(b.id, {})})
        for b in bodies.people
    ]
    atomic_write_json(out_dir / "diagnostics" / f"{bodies.frame:06d}.json", diag)


class FitWriter:
    """Writes fitted frames (:func:`write_fit_frame`) in one background thread, in order
    (:class:`closecap.io.background.OrderedWriter`).

    ``submit`` computes the frame's model keypoints here (the caller's thread: the body
    model is not shared with the writer) and queues the writes, then ``then`` (what the
    caller records once the files are on disk); at most ``max_pending`` frames wait, so a
    slow disk holds the caller back rather than memory growing. Leaving the ``with``
    block (or :meth:`close`) waits for every queued frame, also after an error or an
    interrupt, so only complete files and records remain; the first error of the thread
    is raised by the next ``submit`` or there.
    """

    def __init__(self, out_dir: str | Path, model: BodyModel, max_pending: int = 16):
        self.out_dir, self.model = Path(out_dir), model
        self.writer = OrderedWriter(max_pending, "closecap-fit-write")

    def _write(self, bodies, extra, keypoints, then) -> None:
        write_fit_frame(self.out_dir, self.model, bodies, extra, keypoints)
        if then is not None:
            then()

    def submit(
        self,
        bodies: FrameBodies,
        extra: dict[int, dict] | None = None,
        then: Callable[[], None] | None = None,
    ) -> None:
        """Queue ``bodies``'s files, then ``then()`` (None: nothing), after those queued
        before."""
        kps = model_keypoints3d(self.model, bodies)
        self.writer.submit(self._write, bodies, extra, kps, then)

    def close(self) -> None:
        """Wait for every queued frame; raise the first error of the thread."""
        self.writer.close()

    def __enter__(self) -> FitWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
