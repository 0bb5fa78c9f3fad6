"""The export stage of a chunked run (``--workers`` / ``--ray``): per time chunk, merged.

The files are those of :func:`closecap.pipeline.export.stage_export` (byte for byte, given
the same fits), but the work on frames is done by tasks per time chunk, in four phases,
and this process (the driver) never holds a person's whole-take arrays but small ones
(per frame: present, reprojection error, confidence, shape; the people's paths):

1. ``gather``: a chunk's fitted frames (``smpl/``, ``diagnostics/``) into a part file;
2. ``bodies``: the exported people's bodies in the chunk (after the merges and drops of
   the people's choice, absent frames holding the last body as the single process does),
   their model keypoints and glTF rotations, and the chunk's meshes (``--meshes``);
3. ``text``: the chunk's BVH motion rows and TRC rows (after the world's up is known);
4. ``pictures``: the overlay thumbnails of the chunk's worst frames; the renders (one
   task); with ``--overlays all`` one task for the whole take (one video per view).

Between the phases the driver works out the take's numbers from the small arrays (each
person's shape: the median over the take; the people chosen; the up direction) and at the
end joins the parts into ``people/*.npz``, ``bvh/``, ``trc/``, ``c3d/``, ``scene.glb``
(appending them chunk after chunk), then the report. Resumable: the manifest records the
finished chunks of each phase (``export@<size>+<overlap>:<phase>#<digest of its
take-wide inputs>``); a rerun after a kill of the driver redoes only the unfinished ones.
Part files live in ``OUT/.export-parts/`` until the end.
"""

from __future__ import annotations

import hashlib
import logging
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from closecap.body import BodyModel
from closecap.body.height import shape_height
from closecap.cameras import Camera
from closecap.eval.quality import body_height, silhouette_picks, silhouette_quality, step_stats
from closecap.export.bvh import bvh_header
from closecap.export.c3d import write_c3d_chunks
from closecap.export.gltf import build_glb, write_scene_glb
from closecap.export.rotations import rotation_between
from closecap.export.trc import trc_header, trc_rotation
from closecap.io.atomic import (
    atomic_write_json,
    atomic_writer,
)
from closecap.io.jsonfile import load_json
from closecap.io.npzstream import NpzWriter
from closecap.pipeline.chunks import Chunk, plan_chunks
from closecap.pipeline.config import RunConfig
from closecap.pipeline.export import (
    BODY_BLOCK,
    Pictures,
    ReportInputs,
    _remove_unchosen,
    c3d_consecutive,
    c3d_usable,
    pelvis_path,
    person_animation,
    scene_extent,
    up_from_vectors,
    up_vectors,
    worst_frames,
    write_run_report,
)
from closecap.pipeline.export_tasks import (
    bodies_at,
    bodies_task,
    chunk_people,
    gather_task,
    part_file,
    parts_dir,
    pictures_task,
    text_task,
)
from closecap.pipeline.inputs import run_fps, view_paths
from closecap.pipeline.manifest import Manifest
from closecap.pipeline.masks import RunMasks
from closecap.pipeline.people import choice_of, choose_people
from closecap.pipeline.report_masks import cached_masks, masks_path, measure_ahead
from closecap.pipeline.sequence import PersonSequence, _fill_absent
from closecap.pipeline.timing import StageTime

log = logging.getLogger(__name__)


class TaskRunner(Protocol):
    """Runs ``fn(*shared, *args)`` for every ``key: args`` of ``calls`` (anywhere: Ray's
    workers, this process) and calls ``done(key, result)`` here as each one finishes."""

    def __call__(
        self,
        name: str,
        fn: Callable,
        shared: tuple,
        calls: dict[int, tuple],
        done: Callable[[int, Any], None],
    ) -> None: ...


def run_here(name: str, fn: Callable, shared: tuple, calls: dict[int, tuple], done) -> None:
    """A :class:`TaskRunner` that runs the tasks one after another in this process."""
    for key, args in calls.items():
        done(key, fn(*shared, *args))


def chunked_exporter(size: int, runner: TaskRunner = run_here) -> Callable[..., None]:
    """:func:`closecap.pipeline.run.run_pipeline`'s ``exporter``: the export in time chunks
    of about ``size`` frames (rounded up to whole blocks of
    :data:`~closecap.pipeline.export.BODY_BLOCK`), its tasks run by ``runner``."""
    size = -(-max(1, int(size)) // BODY_BLOCK) * BODY_BLOCK  # chunks of whole blocks
    plan = str(size)

    def export(cfg, cams, out, model, frames, result, run_masks, manifest, fresh) -> None:
        chunks = plan_chunks(frames, size, 0)
        job = ChunkedExport(cfg, cams, out, model, frames, chunks, plan, manifest, runner, fresh)
        job.run(result, run_masks)

    return export


# ---- the driver ---------------------------------------------------------------------------------
def _digest(*items) -> str:
    """A short hash of ``items`` (arrays by their bytes, tuples and lists item by item)."""
    h = hashlib.sha1()

    def add(x) -> None:
        if isinstance(x, np.ndarray):
            h.update(f"{x.dtype}{x.shape}".encode() + np.ascontiguousarray(x).tobytes())
        elif isinstance(x, tuple | list):
            h.update(b"(")
            for y in x:
                add(y)
            h.update(b")")
        else:
            h.update(repr(x).encode())

    add(items)
    return h.hexdigest()[:10]


class ChunkedExport:
    """The export of one job in time chunks (module docstring); :meth:`run` does it."""

    def __init__(
        self,
        cfg: RunConfig,
        cams: Sequence[Camera],
        out: Path,
        model: BodyModel,
        frames: range,
        chunks: list[Chunk],
        plan: str,
        manifest: Manifest,
        runner: TaskRunner,
        fresh: bool,
    ):
        self.cfg, self.cams, self.out, self.model, self.frames = cfg, list(cams), out, model, frames
        self.chunks, self.plan, self.m, self.runner = chunks, plan, manifest, runner
        self.parts = parts_dir(out)
        if fresh:  # earlier stages changed the fits (or --from): no part is of these
            shutil.rmtree(self.parts, ignore_errors=True)
        self.parts.mkdir(parents=True, exist_ok=True)
        self.fps = run_fps(cfg, cams)
        self.model_ref: Any = model

    def _phase(
        self,
        phase: str,
        fn: Callable,
        shared: tuple,
        calls: dict,
        digest: str = "",
        files: Callable[[int], list[Path]] | None = None,
    ) -> dict:
        """Run the calls of ``phase`` not recorded as finished (with their part files)."""
        stage = f"export@{self.plan}:{phase}" + (f"#{digest}" if digest else "")
        files = files or (lambda i: [part_file(self.parts, phase, i)])
        todo = {
            k: a
            for k, a in calls.items()
            if not (self.m.is_done(stage, k) and all(f.is_file() for f in files(k)))
        }
        results: dict = {}

        def done(key: int, result) -> None:
            results[key] = result
            self.m.mark(stage, key)
            self.m.save()

        if todo:
            # one line per phase only where there is more than one chunk to count
            level = logging.INFO if len(calls) > 1 else logging.DEBUG
            log.log(level, "export: %s, %d of %d chunks", phase, len(todo), len(calls))
            self.runner(phase, fn, shared, todo, done)
        return results

    def run(self, result, run_masks: RunMasks) -> None:
        t0 = time.perf_counter()
        cfg, out, model, frames, opts = self.cfg, self.out, self.model, self.frames, self.cfg.export
        T, idx = len(frames), [(c.start - frames.start, c.stop - frames.start) for c in self.chunks]
        calls = {c.index: (c.index, c.frames) for c in self.chunks}
        self._phase("gather", gather_task, (out, model.num_joints, model.num_betas), calls)
        people, chosen = choose_people(self._light(), choice_of(opts))
        for line in chosen:
            log.info("export: %s", line)
        _remove_unchosen(out, {p.id for p in people})
        result.people = tuple(p.id for p in people)
        # 2. the bodies
        specs = {
            c.index: [
                {
                    "id": p.id,
                    "betas": p.betas,
                    "present": p.present[a:b],
                    "src": np.asarray(p.poses[a:b], np.int64),
                }
                for p in people
            ]
            for c, (a, b) in zip(self.chunks, idx, strict=True)
        }
        refs = self._refs(specs, idx)
        body_calls = {
            c.index: (c.index, c.frames, specs[c.index], refs[c.index]) for c in self.chunks
        }
        digest = _digest(opts.meshes, *[(p.id, p.betas, p.poses, p.present) for p in people])

        def quat_files(i):
            return [part_file(self.parts, "bodies", i)] + [
                part_file(self.parts, f"quat-p{p.id}", i, ".npy") for p in people
            ]

        shared: tuple = (out, self.model_ref, frames, opts.meshes)
        self._phase("bodies", bodies_task, shared, body_calls, digest, quat_files)
        vecs = [np.concatenate([up_vectors(k) for k in self._kps(p)]) for p in people]
        up = up_from_vectors(vecs, self.cams)
        del vecs
        W = rotation_between(up, np.array([0.0, 1.0, 0.0]))  # world -> glTF / BVH (+Y up)
        R = trc_rotation(up)
        anims = [self._animation(p, i, digest) for i, p in enumerate(people)]
        notes: list[str] = []
        # 3. the text rows
        spans: dict[int, tuple[int, int] | None] = {}
        text_specs: dict[int, list[dict]] = {c.index: [] for c in self.chunks}
        for p, a in zip(people, anims, strict=True):
            where = np.flatnonzero(p.present)
            spans[p.id] = (int(where[0]), int(where[-1]) + 1) if len(where) else None
            order = bvh_header(a.rest_joints, a.parents, T, self.fps, a.joint_names, W)[1]
            for c, (lo, hi) in zip(self.chunks, idx, strict=True):
                s: dict = {"id": p.id}
                if opts.bvh:
                    s |= {"rest_joints": a.rest_joints, "order": order}
                span = spans[p.id]
                if opts.trc and span is not None and span[0] < hi and lo < span[1]:
                    s["span"] = span
                text_specs[c.index].append(s)
        text_calls = {c.index: (c.index, c.frames, text_specs[c.index]) for c in self.chunks}
        tdigest = _digest(digest, W, R, opts.bvh, opts.trc, self.fps)

        def text_files(i: int) -> list[Path]:
            return [
                part_file(self.parts, f"{kind}-p{s['id']}", i, ".txt")
                for s in text_specs[i]
                for kind, key in (("bvh", "order"), ("trc", "span"))
                if key in s
            ]

        shared = (out, np.asarray(model.parents), W, R, self.fps, frames)
        self._phase("text", text_task, shared, text_calls, tdigest, text_files)
        # the merged files
        glb: bytes | Path = b""
        if opts.glb and anims:
            write_scene_glb(out / "scene.glb", anims, self.fps, W)
            result.outputs["scene"] = str(out / "scene.glb")
            glb = out / "scene.glb"
        elif anims and opts.report:
            glb = build_glb(anims, self.fps, W)
        for p, a in zip(people, anims, strict=True):
            if opts.bvh:
                head = bvh_header(a.rest_joints, a.parents, T, self.fps, a.joint_names, W)[0]
                self._join(
                    out / "bvh" / f"person_{p.id}.bvh",
                    head,
                    f"bvh-p{p.id}",
                    range(len(self.chunks)),
                )
            if opts.npz:
                self._npz(p)
        notes += self._markers(people, spans, R, result)
        if opts.bvh and people:
            result.outputs["bvh"] = str(out / "bvh")
        if opts.npz and people:
            result.outputs["people"] = str(out / "people")
        if opts.meshes != "none":
            result.outputs["meshes"] = str(out / "meshes")
        timing_export = time.perf_counter() - t0
        # 4. the pictures, the report's quality measures beside them in a thread here when
        # the pictures run on the workers (report_masks.measure_ahead)
        worst = worst_frames(people, opts.thumbnails_per_view)
        masks = cached_masks(cfg, self.cams, out, frames) if opts.report else None
        ahead = masks is not None and self.runner is not run_here and bool(people)
        measure = measure_ahead(lambda masks_of: self._quality(people, masks_of), masks, ahead)
        pics = self._pictures(people, up, worst, digest, notes, result)
        result.timings.insert(
            len(result.timings) - (1 if pics is not None else 0),
            StageTime("export", timing_export, len(frames)),
        )
        thumbs, videos, renders = pics or ([], [], [])
        if opts.report:
            pelvis = {p.id: self._pelvis(p, idx) for p in people}
            extent = (
                scene_extent(lambda: (k for p in people for k in self._kps(p)), up)
                if anims
                else None
            )
            write_run_report(
                ReportInputs(cfg, self.cams, out, model, frames, self.fps, people, chosen, notes),
                Pictures(thumbs, videos, renders, worst),
                (glb, W, up, extent, pelvis),
                measure,
                masks or run_masks,  # made by a task, or the run's
                result,
            )
        shutil.rmtree(self.parts, ignore_errors=True)
        masks_path(out).unlink(missing_ok=True)

    # -- take-wide numbers from the parts ----------------------------------------------------------
    def _light(self) -> list[PersonSequence]:
        """The fitted people over the take with their small arrays only; ``poses`` holds,
        per frame, the (id, run-frame index) whose body it shows (absent frames: the last
        present one, as :func:`gather_sequence` fills them), ``Rh`` and ``Th`` nothing."""
        T, nb = len(self.frames), self.model.num_betas
        acc: dict[int, dict[str, np.ndarray]] = {}
        for c in self.chunks:
            sl = slice(c.start - self.frames.start, c.stop - self.frames.start)
            with np.load(part_file(self.parts, "gather", c.index)) as z:
                for pid in (int(i) for i in z["ids"]):
                    a = acc.setdefault(
                        pid,
                        {
                            "present": np.zeros(T, bool),
                            "shapes": np.full((T, nb), np.nan),
                            "reprojection_px": np.full(T, np.nan),
                            "confidence": np.full(T, np.nan),
                        },
                    )
                    for k in a:
                        a[k][sl] = z[f"p{pid}_{k}"]
        people = []
        for pid in sorted(acc):
            a = acc[pid]
            src = np.stack([np.full(T, pid, float), np.arange(T, dtype=float)], 1)
            _fill_absent(src, a["present"])
            betas = np.nanmedian(a["shapes"][a["present"]], axis=0)
            people.append(
                PersonSequence(
                    pid,
                    np.asarray(self.frames),
                    src,
                    np.zeros((T, 0)),
                    np.zeros((T, 0)),
                    a["present"],
                    np.nan_to_num(betas),
                    a["shapes"],
                    a["reprojection_px"],
                    a["confidence"],
                )
            )
        return people

    def _refs(self, specs: dict, idx: list[tuple[int, int]]) -> dict[int, dict]:
        """Per chunk, the bodies its frames show that lie in other chunks (held ones)."""
        starts = np.array([a for a, _ in idx])
        wanted: dict[int, set[tuple[int, int]]] = {}
        for c, (a, b) in zip(self.chunks, idx, strict=True):
            for s in specs[c.index]:
                for sid, st in s["src"]:
                    if not a <= st < b:
                        wanted.setdefault(c.index, set()).add((int(sid), int(st)))
        need: dict[int, set[tuple[int, int]]] = {}
        for keys in wanted.values():
            for sid, st in keys:
                need.setdefault(int(np.searchsorted(starts, st, "right") - 1), set()).add((sid, st))
        values = {}
        for ci, keys in need.items():
            with np.load(part_file(self.parts, "gather", self.chunks[ci].index)) as z:
                for sid, st in keys:
                    r = st - idx[ci][0]
                    values[(sid, st)] = tuple(z[f"p{sid}_{k}"][r] for k in ("poses", "Rh", "Th"))
        return {c.index: {k: values[k] for k in wanted.get(c.index, ())} for c in self.chunks}

    def _read(self, phase: str, pid: int, key: str) -> Iterator[np.ndarray]:
        """``p<pid>_<key>`` of each chunk's part file of ``phase``, in frame order."""
        for c in self.chunks:
            with np.load(part_file(self.parts, phase, c.index)) as z:
                yield z[f"p{pid}_{key}"]

    def _kps(self, p: PersonSequence) -> Iterator[np.ndarray]:
        return self._read("bodies", p.id, "kps")

    def _pelvis(self, p: PersonSequence, idx: list[tuple[int, int]]) -> np.ndarray:
        pieces = zip(self._kps(p), idx, strict=True)
        return np.concatenate([pelvis_path(k, p.present[a:b]) for k, (a, b) in pieces])

    def _animation(self, p: PersonSequence, index: int, digest: str):
        J = self.model.num_joints

        def motion() -> Iterator[np.ndarray]:
            for j in range(J + 1):
                pieces, last = [], None
                for c in self.chunks:
                    q = np.load(
                        part_file(self.parts, f"quat-p{p.id}", c.index, ".npy"), mmap_mode="r"
                    )
                    q = np.array(q[j])
                    if last is not None and len(q) and np.sum(q[0] * last) < 0:
                        q = -q  # make_quat_continuous across the chunk border
                    if len(q):
                        last = q[-1]
                    pieces.append(q)
                yield np.concatenate(pieces)
            yield np.concatenate(list(self._read("bodies", p.id, "Th")))

        return person_animation(self.model, p, index, motion)

    def _join(self, path: Path, head: bytes, phase: str, chunks) -> None:
        """``path``: ``head`` then the chunks' text parts of ``phase``, in order."""
        with atomic_writer(path) as fh:
            fh.write(head)
            for i in chunks:
                with open(part_file(self.parts, phase, self.chunks[i].index, ".txt"), "rb") as src:
                    shutil.copyfileobj(src, fh)

    def _npz(self, p: PersonSequence) -> None:
        """``people/person_<id>.npz``: the arrays of the single process, appended per chunk."""
        T, J3 = len(self.frames), self.model.num_joints * 3
        with atomic_writer(self.out / "people" / f"person_{p.id}.npz") as fh:
            z = NpzWriter(fh, compressed=True)
            z.add("frames", np.asarray(self.frames))
            z.add("present", p.present)
            for key, shape in (("poses", (T, J3)), ("Rh", (T, 3)), ("Th", (T, 3))):
                z.add_pieces(key, np.dtype(float), shape, self._read("bodies", p.id, key))
            z.add("betas", p.betas)
            z.add("height_m", np.array(shape_height(self.model, p.betas)))
            z.add("shapes", p.shapes)
            z.add_pieces("keypoints3d", np.dtype(float), (T, 23, 3), self._kps(p))
            z.add("reprojection_px", p.reprojection_px)
            z.add("fps", np.array(self.fps))
            z.close()

    def _markers(self, people, spans, R, result) -> list[str]:
        """TRC (joined parts) and C3D files, as :func:`closecap.pipeline.export._write_markers`."""
        opts = self.cfg.export
        notes: list[str] = []
        want_c3d = opts.c3d and bool(people) and c3d_usable(notes)
        numbers = np.asarray(self.frames)
        for p in people:
            span = spans[p.id]
            if span is None:
                continue
            if opts.trc:
                head = trc_header(
                    span[1] - span[0], numbers[span[0]], self.fps, f"person_{p.id}.trc"
                )
                inside = [
                    i
                    for i, c in enumerate(self.chunks)
                    if span[0] < c.stop - self.frames.start
                    and c.start - self.frames.start < span[1]
                ]
                self._join(self.out / "trc" / f"person_{p.id}.trc", head, f"trc-p{p.id}", inside)
                result.outputs["trc"] = str(self.out / "trc")
            if want_c3d:
                f = numbers[span[0] : span[1]]
                want_c3d = c3d_consecutive(f, notes)
                if not want_c3d:
                    continue
                path = self.out / "c3d" / f"person_{p.id}.c3d"
                write_c3d_chunks(path, f, self._span(p, span), self.fps, R)
                result.outputs["c3d"] = str(self.out / "c3d")
        return notes

    def _span(self, p: PersonSequence, span: tuple[int, int]) -> Iterator[np.ndarray]:
        """``p``'s keypoints over the run-frame indices ``span``, chunk by chunk."""
        for c, k in zip(self.chunks, self._kps(p), strict=True):
            lo = c.start - self.frames.start
            a, b = max(span[0] - lo, 0), min(span[1] - lo, len(k))
            if b > a:
                yield k[a:b]

    def _quality(self, people: list[PersonSequence], masks_of) -> dict:
        """:func:`closecap.eval.quality.run_quality`, one person's keypoints at a time."""
        q: dict = {"height": {}, "motion": {}, "silhouette": {}}
        for p in people:
            q["height"][p.id] = body_height(self.model, p.betas)
            steps, frames, last = [], [], None
            for c, k in zip(self.chunks, self._kps(p), strict=True):
                lo = c.start - self.frames.start
                x = k[:, :17] if last is None else np.concatenate([last[None], k[:, :17]])
                first = lo if last is None else lo - 1  # the index of x[0]
                pr = p.present[first : lo + len(k)]
                both = pr[1:] & pr[:-1]
                steps.append(np.linalg.norm(np.diff(x, axis=0), axis=-1)[both])
                frames.append(np.flatnonzero(both) + first + 1)
                last = k[-1, :17] if len(k) else last
            q["motion"][p.id] = step_stats(np.concatenate(steps), np.concatenate(frames), self.fps)
        if masks_of is not None and people:
            picks = silhouette_picks(len(self.frames))
            q["silhouette"] = silhouette_quality(
                self.model,
                self.cams,
                bodies_at(self.parts, self.chunks, self.frames, people, picks),
                self.frames,
                masks_of,
            )
        return q

    # -- pictures -------------------------------------------------------------------------------
    def _pictures(self, people, up, worst, digest: str, notes: list[str], result):
        """The pictures' tasks; returns (thumbs, videos, renders), None without a renderer."""
        cfg, opts, frames = self.cfg, self.cfg.export, self.frames
        paths = view_paths(cfg, [c.name for c in self.cams])
        overlays = opts.overlays != "none" and paths is not None
        if not ((overlays or opts.renders) and people):
            return None
        t1 = time.perf_counter()
        jobs: dict[int, dict] = {}
        present_any = np.flatnonzero(np.any([p.present for p in people], axis=0))
        if overlays and opts.overlays == "all":
            specs = [{"id": p.id, "betas": p.betas, "present": p.present} for p in people]
            at = [t for t, _, _ in worst]
            jobs[0] = {
                "kind": "all",
                "frames": frames,
                "at": at,
                "specs": specs,
                "chunks": [c.index for c in self.chunks],
            }
        elif overlays and len(present_any):
            at = [t for t, _, _ in worst]
            if not at:  # write_overlays' own choice: spread over the frames with people
                k = min(opts.thumbnails_per_view, len(present_any))
                at = sorted(
                    {int(present_any[round(i)]) for i in np.linspace(0, len(present_any) - 1, k)}
                )
            for c in self.chunks:
                lo, hi = c.start - frames.start, c.stop - frames.start
                mine = sorted({t - lo for t in at if lo <= t < hi})
                if mine:
                    jobs[1 + c.index] = {
                        "kind": "thumbs",
                        "frames": c.frames,
                        "at": mine,
                        "people": chunk_people(self.parts, self.frames, people, c),
                    }
        if opts.renders and len(present_any):
            ts = sorted(
                {int(present_any[round(i)]) for i in np.linspace(0, len(present_any) - 1, 3)}
            )
            bodies = bodies_at(self.parts, self.chunks, self.frames, people, ts)
            moments = [(frames[t], [b.sequence(t) for b in bodies]) for t in ts]
            jobs[len(self.chunks) + 1] = {"kind": "renders", "moments": moments, "up": up}
        pdigest = _digest(digest, opts.overlays, opts.overlay_scale, opts.renders, up, worst)
        stage = f"export@{self.plan}:pictures#{pdigest}"
        found: dict[int, dict] = {}
        for k in list(jobs):
            path = part_file(self.parts, "pictures", k, ".json")
            if self.m.is_done(stage, k) and path.is_file():
                found[k] = load_json(path)
                del jobs[k]

        def finished(key: int, res: dict) -> None:
            found[key] = res
            atomic_write_json(part_file(self.parts, "pictures", key, ".json"), res, durable=False)
            self.m.mark(stage, key)
            self.m.save()

        if jobs:
            shared = (self.out, cfg, self.cams, self.model_ref)
            calls = {k: (j,) for k, j in jobs.items()}
            self.runner("pictures", pictures_task, shared, calls, finished)
        skipped = [r["skipped"] for r in found.values() if "skipped" in r]
        if skipped:
            log.warning("no overlays or renders: %s", skipped[0])
            notes.append(f"Overlays and renders were skipped: {skipped[0]}")
            return None
        thumbs = sorted((tuple(x) for r in found.values() for x in r["thumbs"]), key=lambda x: x[1])
        videos = [tuple(x) for r in found.values() for x in r["videos"]]
        renders = [tuple(x) for k in sorted(found) for x in found[k]["renders"]]
        if thumbs or videos:
            result.outputs["overlays"] = str(self.out / "overlays")
        if renders:
            result.outputs["renders"] = str(self.out / "renders")
        result.timings.append(StageTime("pictures", time.perf_counter() - t1, len(frames)))
        return thumbs, videos, renders
