"""The tasks of a chunked export (:mod:`closecap.pipeline.export_chunks`): plain
functions that a worker runs on one time chunk, reading and writing part files in
``OUT/.export-parts/`` (shared by every node, as the run's other files)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from closecap.body import BodyModel
from closecap.cameras import Camera
from closecap.errors import CloseCapError
from closecap.export.bvh import bvh_motion
from closecap.export.rotations import make_quat_continuous, rotvec_to_quat_xyzw
from closecap.export.trc import trc_rows
from closecap.io.atomic import atomic_write_bytes, atomic_write_npz
from closecap.pipeline.chunks import Chunk
from closecap.pipeline.config import RunConfig
from closecap.pipeline.export import people_keypoints, write_meshes
from closecap.pipeline.inputs import view_paths
from closecap.pipeline.pictures import write_overlays, write_renders
from closecap.pipeline.sequence import PersonSequence, gather_sequence
from closecap.viz.render import MeshRenderer

PARTS = ".export-parts"  # OUT/.export-parts: the chunks' part files until the merge


def parts_dir(out: Path) -> Path:
    return Path(out) / PARTS


def part_file(parts: Path, phase: str, index: int, suffix: str = ".npz") -> Path:
    return parts / f"{phase}-{index:06d}{suffix}"


# ---- the tasks (plain functions; a worker runs them) --------------------------------------------
def gather_task(out: Path, J: int, nb: int, index: int, frames: range) -> None:
    """Phase 1: the fitted people of ``frames`` (a chunk) into its gather part file."""
    arrays: dict[str, np.ndarray] = {}
    seq = gather_sequence(out, frames, J, nb)
    for p in seq:
        for k in ("poses", "Rh", "Th", "present", "shapes", "reprojection_px", "confidence"):
            arrays[f"p{p.id}_{k}"] = getattr(p, k)
    ids = np.array([p.id for p in seq], np.int64)
    atomic_write_npz(part_file(parts_dir(out), "gather", index), False, False, ids=ids, **arrays)


def bodies_task(
    out: Path,
    model: BodyModel,
    run: range,
    meshes: str,
    index: int,
    frames: range,
    specs: list[dict],
    refs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> None:
    """Phase 2: the bodies of the exported people over ``frames`` (a chunk of the run's
    frames ``run``). specs: per person (in export order) its id, betas, present (n,) and
    ``src`` (n, 2): the (fitted id, run-frame index) whose body each frame shows; refs:
    those bodies (poses, Rh, Th) that lie in other chunks."""
    parts = parts_dir(out)
    n, off = len(frames), frames.start - run.start
    with np.load(part_file(parts, "gather", index)) as z:
        own = {int(i): (z[f"p{i}_poses"], z[f"p{i}_Rh"], z[f"p{i}_Th"]) for i in z["ids"]}
    people = []
    J3 = model.num_joints * 3
    for s in specs:
        poses, Rh, Th = np.zeros((n, J3)), np.zeros((n, 3)), np.zeros((n, 3))
        for r, (sid, st) in enumerate(np.asarray(s["src"], np.int64)):
            here = own.get(int(sid)) if 0 <= st - off < n else None
            body = (here[0][st - off], here[1][st - off], here[2][st - off]) if here else None
            poses[r], Rh[r], Th[r] = body if body is not None else refs[(int(sid), int(st))]
        nan = np.full(n, np.nan)
        people.append(
            PersonSequence(
                s["id"],
                np.asarray(frames),
                poses,
                Rh,
                Th,
                s["present"],
                s["betas"],
                np.zeros((n, 0)),
                nan,
                nan,
            )
        )
    kps = people_keypoints(model, people)
    arrays: dict[str, np.ndarray] = {}
    for p in people:
        q = make_quat_continuous(rotvec_to_quat_xyzw(p.poses.reshape(n, -1, 3)))
        qr = make_quat_continuous(rotvec_to_quat_xyzw(p.Rh))
        quats = np.concatenate([q, qr[:, None]], 1).transpose(1, 0, 2)  # (J + 1, n, 4)
        np.save(part_file(parts, f"quat-p{p.id}", index, ".npy"), np.ascontiguousarray(quats))
        arrays |= {f"p{p.id}_poses": p.poses, f"p{p.id}_Rh": p.Rh, f"p{p.id}_Th": p.Th}
        arrays[f"p{p.id}_kps"] = kps[p.id]
    if meshes != "none":
        write_meshes(out, model, people, frames, meshes)
    ids = np.array([p.id for p in people], np.int64)
    atomic_write_npz(part_file(parts, "bodies", index), False, False, ids=ids, **arrays)


def text_task(
    out: Path,
    parents: np.ndarray,
    W: np.ndarray,
    R: np.ndarray,
    fps: float,
    run: range,
    index: int,
    frames: range,
    specs: list[dict],
) -> None:
    """Phase 3: the BVH motion rows (specs with ``rest_joints``, ``order``) and the TRC
    rows (specs with ``span``: the run-frame indices of the person's TRC file) of a chunk."""
    parts = parts_dir(out)
    off = frames.start - run.start
    with np.load(part_file(parts, "bodies", index)) as z:
        for s in specs:
            pid = s["id"]
            if "order" in s:
                poses = z[f"p{pid}_poses"]
                data = bvh_motion(
                    s["rest_joints"],
                    parents,
                    s["order"],
                    poses.reshape(len(poses), -1, 3),
                    z[f"p{pid}_Rh"],
                    z[f"p{pid}_Th"],
                    W,
                )
                atomic_write_bytes(part_file(parts, f"bvh-p{pid}", index, ".txt"), data, False)
            if "span" in s:
                a, b = max(s["span"][0] - off, 0), min(s["span"][1] - off, len(frames))
                numbers = np.arange(frames.start, frames.stop)[a:b]
                data = trc_rows(numbers, z[f"p{pid}_kps"][a:b], fps, R) if b > a else b""
                atomic_write_bytes(part_file(parts, f"trc-p{pid}", index, ".txt"), data, False)


def pictures_task(
    out: Path,
    cfg: RunConfig,
    cams: Sequence[Camera],
    model: BodyModel,
    job: dict,
) -> dict:
    """Phase 4, one task: ``job["kind"]`` "thumbs" (overlays of the frames ``at`` of a
    chunk), "renders" (each of ``moments``: the bodies there) or "all" (every frame's
    overlay and a video per view, over the whole take). Returns the pictures written, or
    ``skipped``: why no renderer could start."""
    try:
        renderer = _renderer()
    except CloseCapError as err:
        return {"skipped": str(err)}
    opts = cfg.export
    paths = view_paths(cfg, [c.name for c in cams])
    found: dict = {"thumbs": [], "videos": [], "renders": []}
    if job["kind"] == "renders":
        for f, people in job["moments"]:
            found["renders"] += write_renders(
                out, model, people, job["up"], renderer, frames=range(f, f + 1)
            )
    else:
        assert paths is not None  # overlays are drawn only with images
        people = job["people"] if job["kind"] == "thumbs" else _whole(out, job)
        found["thumbs"], found["videos"] = write_overlays(
            out,
            cams,
            paths,
            model,
            people,
            job["frames"],
            "thumbs" if job["kind"] == "thumbs" else "all",
            opts.overlay_scale,
            opts.thumbnails_per_view,
            renderer,
            False,
            at=job["at"],
        )
    return found


_RENDERERS: list[MeshRenderer] = []  # per worker process: one OpenGL context for its tasks


def _renderer() -> MeshRenderer:
    if not _RENDERERS:
        _RENDERERS.append(MeshRenderer())
    return _RENDERERS[0]


def _whole(out: Path, job: dict) -> list[PersonSequence]:
    """The exported people over the whole take, from the bodies' part files (in a worker:
    ``--overlays all`` draws every frame)."""
    people = []
    for s in job["specs"]:
        pieces: dict[str, list] = {"poses": [], "Rh": [], "Th": []}
        for index in job["chunks"]:
            with np.load(part_file(parts_dir(out), "bodies", index)) as z:
                for k in pieces:
                    pieces[k].append(z[f"p{s['id']}_{k}"])
        T = len(job["frames"])
        nan = np.full(T, np.nan)
        cat = {k: np.concatenate(v) for k, v in pieces.items()}
        people.append(
            PersonSequence(
                s["id"],
                np.asarray(job["frames"]),
                cat["poses"],
                cat["Rh"],
                cat["Th"],
                s["present"],
                s["betas"],
                np.zeros((T, 0)),
                nan,
                nan,
            )
        )
    return people


class Bodies:
    """A person's bodies at a few run-frame indices (dicts by index), shaped as a
    :class:`PersonSequence` for what reads only those frames."""

    def __init__(self, pid: int, betas: np.ndarray, present: np.ndarray):
        self.id, self.betas, self.present = pid, betas, present
        self.poses: dict[int, np.ndarray] = {}
        self.Rh: dict[int, np.ndarray] = {}
        self.Th: dict[int, np.ndarray] = {}

    def sequence(self, t: int) -> PersonSequence:
        """A one-frame sequence of the body at index ``t`` (zeros where absent)."""
        one = np.full(1, np.nan)
        J3 = len(next(iter(self.poses.values())))
        return PersonSequence(
            self.id,
            np.zeros(1, np.int64),
            self.poses.get(t, np.zeros(J3))[None],
            self.Rh.get(t, np.zeros(3))[None],
            self.Th.get(t, np.zeros(3))[None],
            self.present[t : t + 1],
            self.betas,
            np.zeros((1, 0)),
            one,
            one,
        )


def bodies_at(
    parts: Path, chunks: list[Chunk], frames: range, people: list[PersonSequence], ts: list[int]
) -> list[Bodies]:
    """The people's bodies at run-frame indices ``ts`` (for the silhouettes, the renders),
    from the bodies' part files of ``chunks`` (of the run's ``frames``)."""
    found = [Bodies(p.id, p.betas, p.present) for p in people]
    for c in chunks:
        here = [t for t in ts if c.start <= frames[t] < c.stop]
        if not here:
            continue
        with np.load(part_file(parts, "bodies", c.index)) as z:
            for b in found:
                for t in here:
                    r = frames[t] - c.start
                    b.poses[t] = z[f"p{b.id}_poses"][r]
                    b.Rh[t], b.Th[t] = z[f"p{b.id}_Rh"][r], z[f"p{b.id}_Th"][r]
    return found


def chunk_people(
    parts: Path, frames: range, people: list[PersonSequence], c: Chunk
) -> list[PersonSequence]:
    """The exported ``people`` over chunk ``c`` of the run's ``frames`` (their bodies from
    the chunk's part file)."""
    lo, hi = c.start - frames.start, c.stop - frames.start
    out = []
    nan = np.full(hi - lo, np.nan)
    with np.load(part_file(parts, "bodies", c.index)) as z:
        for p in people:
            out.append(
                PersonSequence(
                    p.id,
                    np.asarray(c.frames),
                    z[f"p{p.id}_poses"],
                    z[f"p{p.id}_Rh"],
                    z[f"p{p.id}_Th"],
                    p.present[lo:hi],
                    p.betas,
                    np.zeros((hi - lo, 0)),
                    nan,
                    nan,
                )  # fmt: skip
            )
    return out
