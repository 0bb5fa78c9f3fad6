"""Distributed runs: the stages of ``closecap run`` as Ray tasks over time chunks.

:func:`run_distributed` runs one job on local worker processes (``workers``) or on a Ray
cluster (``address``); the time chunks and what each task does are in
:mod:`closecap.pipeline.chunks`. The outputs are the files of :func:`run_pipeline` (the
same names and layout; identities identical, 3D points within a millimetre).

Resumable: the manifest records the finished chunks of each stage (stages named
``<stage>@<size>+<overlap>``, so another chunk size starts them afresh) next to the
finished frames; a rerun after a kill of the driver redoes only unfinished chunks. A task
whose worker dies is retried by Ray (``MAX_RETRIES``); every file is written atomically,
so a retried chunk writes the same files again, nothing twice.

Ray is an optional extra (``pip install closecap[ray]``), imported only here, by the
functions that need it: the default, single-process ``closecap run`` never imports it.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import time
from pathlib import Path

import closecap
from closecap.detect.runner import ViewStats, detect_record
from closecap.errors import CloseCapError, InputError
from closecap.io.atomic import atomic_write_json
from closecap.io.jsonfile import load_json
from closecap.io.progress import progress_bar
from closecap.pipeline.chunks import (
    CHUNK_FRAMES,
    CHUNK_OVERLAP,
    STAGING,
    Stitcher,
    TrackSummary,
    fit_state_file,
    plan_chunks,
    remove_staging,
    stats_of,
)
from closecap.pipeline.config import RunConfig
from closecap.pipeline.export_chunks import chunked_exporter
from closecap.pipeline.ray_tasks import (
    check_node,
    detect_task,
    export_task,
    fit_task,
    masks_task,
    relabel_task,
    track_task,
    warm_task,
)
from closecap.pipeline.report_masks import masks_path, wanted
from closecap.pipeline.run import RunResult, StagesJob, run_pipeline
from closecap.pipeline.timing import StageTime
from closecap.track.records import track_file

log = logging.getLogger(__name__)

MAX_RETRIES = 3  # times Ray reruns a task whose worker process died
INSTALL_FIX = "pip install closecap[ray]"
ADDRESS_TIMEOUT = 10.0  # seconds to wait for the head's port to accept a connection


def run_distributed(
    job: RunConfig,
    workers: int | None = None,
    address: str | None = None,
    chunk_frames: int = CHUNK_FRAMES,
    chunk_overlap: int = CHUNK_OVERLAP,
    progress: bool = True,
) -> RunResult:
    """Run ``job`` (as :func:`closecap.pipeline.run.run_pipeline` does) with its detect,
    track and fit stages as Ray tasks over time chunks of ``chunk_frames`` frames
    (warm-ups of ``chunk_overlap`` frames); the export runs in this process.

    workers: start a local Ray instance with this many worker processes (one core each);
    address: instead, join the Ray cluster there (``host:port`` of its head, or "auto").
    When Ray is already initialised in this process (``ray.is_initialized()``, e.g. a
    batch of takes sharing its workers), it is used as it is and left running; otherwise
    the instance or connection made here is shut down at the end.
    progress: one bar per stage over its chunks (log lines when False or not a terminal).

    Raises CloseCapError (one line: the fix) when Ray is not installed, the address does
    not answer, or a node of the cluster cannot see the inputs or the output folder.
    """
    ray = import_ray()
    started = connect(ray, workers, address)
    try:
        # a local instance (--workers; one node, this machine's): its workers see what the
        # driver sees (no node check, which would start one more worker process), and they
        # import closecap and load the detector while the driver checks the inputs
        local = address is None and _this_machine_only(ray)
        engine = _Engine(ray, chunk_frames, chunk_overlap, progress, check_nodes=not local)
        if local:
            engine.warm_up(job)
        exporter = chunked_exporter(engine.size, engine.run_tasks)
        return run_pipeline(job, progress=progress, engine=engine, exporter=exporter)
    finally:
        if started:
            ray.shutdown()


def import_ray():
    """The ``ray`` module, or CloseCapError naming the extra that installs it."""
    try:
        import ray  # optional extra: only distributed runs need it (module docstring)
    except ImportError:
        raise CloseCapError(
            "--workers and --ray run on Ray, which is not installed", fix=INSTALL_FIX
        ) from None
    return ray


def connect(ray, workers: int | None, address: str | None) -> bool:
    """Initialise Ray for a run; returns whether this call did (and must shut it down)."""
    if ray.is_initialized():
        return False
    quiet = {"logging_level": logging.WARNING, "log_to_driver": False}
    if address:
        shown = "" if address == "auto" else f" --address {address}"
        fix = f"start one (ray start --head) and check it with: ray status{shown}"
        why = _unreachable(address)
        if why is not None:
            raise CloseCapError(f"no Ray cluster answers at {address} ({why})", fix=fix)
        try:
            ray.init(address=address, **quiet)
        except (ConnectionError, RuntimeError, ValueError, TimeoutError) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise CloseCapError(
                f"no Ray cluster answers at {address} ({first[:160]})", fix=fix
            ) from None
        return True
    n = int(workers or os.cpu_count() or 1)
    if n < 1:
        raise InputError(f"--workers must be 1 or more, got {n}", fix="e.g. --workers 2")
    try:
        ray.init(num_cpus=n, include_dashboard=False, **quiet)
    except Exception as err:  # noqa: BLE001 - Ray raises bare Exception when its start fails
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CloseCapError(
            f"a local Ray instance for --workers {n} did not start ({first[:160]})",
            fix="check free memory and space in /tmp (Ray's logs: /tmp/ray/session_latest/logs),"
            " or run without --workers",
        ) from None
    return True


def _this_machine_only(ray) -> bool:
    """Whether the Ray instance has one node, the one this process (the driver) runs on."""
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return len(nodes) == 1 and nodes[0].get("NodeID") == ray.get_runtime_context().get_node_id()


def _unreachable(address: str, timeout: float = ADDRESS_TIMEOUT) -> str | None:
    """Why nothing listens at ``host:port`` (None when something does, or for "auto" and
    other forms Ray resolves itself): ``ray.init`` waits minutes for an address that does
    not answer."""
    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return None
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            return None
    except OSError as err:
        return err.strerror or type(err).__name__


# ---- the driver -------------------------------------------------------------------------------
class _Engine:
    """The detect, track and fit stages of one job as Ray tasks (``run_pipeline``'s engine).

    One loop hands the cluster's workers the tasks whose inputs are ready, the later stages
    first (the fits of consecutive chunks form a chain, which goes on while other workers
    detect later chunks): a chunk's tracking needs the detections of it and of the chunk
    before (its warm-up); its relabelling the identities stitched in chunk order; its fit
    the relabelled tracks and the fit of the chunk before. At most one task per worker is
    handed out at a time, so the order is this loop's.
    """

    def __init__(self, ray, size: int, overlap: int, progress: bool, check_nodes: bool = True):
        if size < 1:
            raise InputError(f"--chunk-frames must be 1 or more, got {size}", fix="e.g. 500")
        if not 0 <= overlap < size:
            raise InputError(
                f"--chunk-overlap must be 0 or more and below --chunk-frames ({size}), "
                f"got {overlap}",
                fix="e.g. --chunk-overlap 30",
            )
        self.ray, self.size, self.overlap = ray, int(size), int(overlap)
        self.progress = progress and sys.stderr.isatty()

        def remote(fn):
            return ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(fn)

        self.tasks = {
            "detect": remote(detect_task),
            "track": remote(track_task),
            "relabel": remote(relabel_task),
            "fit": remote(fit_task),
            "masks": remote(masks_task),
            "export": remote(export_task),
        }
        self.check = ray.remote(num_cpus=0, max_retries=MAX_RETRIES)(check_node)
        self.check_nodes = check_nodes
        # per run folder, over the jobs of one run (detection in two parts): the chunk
        # records --from reset already, the detection's stats so far (and, per (chunk,
        # view) detected in part first, the frames of that part), and the detection tasks
        # still running when the first part ended (the second part waits for them)
        self.was_reset: dict[Path, set[str]] = {}
        self.detected: dict[Path, dict] = {}  # {"detector": name, "stats": [ViewStats], "part"}
        self.carry: dict[Path, dict] = {}  # object ref -> (chunk, view)
        self.warming: list = []  # the warm-up tasks' refs (kept until the run ends)

    def warm_up(self, cfg: RunConfig) -> None:
        """One task per worker that starts it (:func:`warm_task`), not waited for: they
        run while the driver checks the inputs (a local instance started for this run,
        whose every CPU runs one worker)."""
        cpus = max(1, int(self.ray.cluster_resources().get("CPU", 1)))
        task = self.ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(warm_task)
        self.warming = [task.remote(cfg) for _ in range(cpus)]

    def __call__(self, job: StagesJob) -> list[StageTime]:
        if self.check_nodes:
            self._check_nodes(job)
        return _Run(self, job).run()

    def run_tasks(self, name: str, fn, shared: tuple, calls: dict, done) -> None:
        """A :class:`~closecap.pipeline.export_chunks.TaskRunner` on Ray: at most one task
        per worker at a time, the arguments in ``shared`` sent to the object store once."""
        task = self.tasks["export"]
        refs = [self.ray.put(x) for x in (fn, *shared)]
        cpus = max(1, int(self.ray.cluster_resources().get("CPU", 1)))
        waiting, finished = list(calls.items()), 0
        running: dict = {}
        bar = progress_bar(len(calls), f"export {name}", self.progress, "chunk")
        try:
            while waiting or running:
                while waiting and len(running) < cpus:
                    key, args = waiting.pop(0)
                    running[task.remote(*refs, *args)] = key
                ready, _ = self.ray.wait(list(running), num_returns=1)
                key = running.pop(ready[0])
                done(key, self.get(ready[0]))
                finished += 1
                bar.set_postfix_str(f"{len(running)}/{cpus} workers busy", refresh=False)
                bar.update(1)
                if not self.progress:
                    log.info("export %s: %d/%d chunks, %d/%d workers busy", name,
                             finished, len(calls), len(running), cpus)  # fmt: skip
        finally:
            bar.close()

    def _check_nodes(self, job: StagesJob) -> None:
        """Every alive node sees the inputs and the output folder and runs this version."""
        from ray.util.scheduling_strategies import (  # optional extra (module docstring)
            NodeAffinitySchedulingStrategy,
        )

        cfg = job.cfg
        given = [*(cfg.videos or cfg.images), *([cfg.keypoints] if cfg.keypoints else [])]
        paths = [str(Path(p).resolve()) for p in [cfg.calib, *given]]
        out = str(Path(job.out).resolve())
        nodes = [n for n in self.ray.nodes() if n.get("Alive")]
        refs = [
            self.check.options(
                scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
            ).remote(paths, out)
            for n in nodes
        ]
        for n, found in zip(nodes, self.get(refs), strict=True):
            where = f"{n.get('NodeManagerAddress')} ({found['node']})"
            if found["missing"] is not None:
                raise InputError(
                    f"Ray node {where} cannot see {found['missing']}",
                    path=found["missing"],
                    fix="every node needs the inputs and --out at the same paths "
                    "(a network file system mounted at the same place)",
                )
            if found["version"] != closecap.__version__:
                raise CloseCapError(
                    f"Ray node {where} runs closecap {found['version']}, "
                    f"this one {closecap.__version__}",
                    fix="install the same closecap version on every node",
                )

    def get(self, refs):
        """``ray.get``, with a task's CloseCapError raised as itself (one line)."""
        try:
            return self.ray.get(refs)
        except self.ray.exceptions.RayTaskError as err:
            cause = getattr(err, "cause", None)
            if isinstance(cause, CloseCapError):
                raise cause from None
            raise


# which ready task a free worker gets first ("masks": the report's, once every chunk is tracked)
_ORDER = ("fit", "masks", "relabel", "track", "detect")


class _Run:
    """The state of one job's chunks while its tasks run (see :class:`_Engine`)."""

    def __init__(self, engine: _Engine, job: StagesJob):
        self.engine, self.job, self.ray = engine, job, engine.ray
        self.plan = plan = f"{engine.size}+{engine.overlap}"
        self.chunks = plan_chunks(job.frames, engine.size, engine.overlap)
        self.names = [c.name for c in job.cams]
        m = self.m = job.manifest
        cfg = job.cfg
        if cfg.redo:  # --from STAGE: its chunks (and those of the stages after it) too
            already = engine.was_reset.setdefault(Path(job.out), set())
            for s in (s for s in job.stages if s not in already):
                m.reset(f"{s}@{plan}")
                for v in range(len(job.cams)):
                    m.reset(f"{s}@{plan}:{v}")
                already.add(s)
        n = len(self.chunks)
        self.staging = job.out / STAGING
        # what is left to do, per stage: keys of chunks (detect: (chunk, view))
        self.todo: dict[str, set] = {k: set() for k in _ORDER}
        self.times = {k: 0.0 for k in _ORDER}
        self.frames = dict.fromkeys(("detect", "track", "fit"), 0)
        self.people = dict.fromkeys(("detect", "track", "fit"), 0)
        self.detected = engine.detected.setdefault(
            Path(job.out), {"detector": "?", "stats": [], "part": {}}
        )
        self.detect_stats: list[ViewStats] = self.detected["stats"]
        # detect_only (the frames the calibration's refinement needs first): the first part
        # detects those frames of the chunks holding them ("part"), then, on workers left
        # free, the other detections in chunk order ("ahead"), which go on while the driver
        # refines (carried over to the second part, which waits for them)
        self.part: dict[tuple[int, int], list[int]] = {}
        self.ahead: list[tuple[int, int]] = []
        self.running_ahead: set = set()  # object refs of "ahead" tasks
        if "detect" in job.stages and cfg.keypoints is None:
            only = job.detect_only
            left = [
                (c.index, v)
                for c in self.chunks
                for v in range(len(self.names))
                if not m.is_done(f"detect@{plan}:{v}", c.index)
            ]
            if only is None:
                self.todo["detect"] = set(left)
            else:
                for c, v in left:
                    frames = [f for f in self.chunks[c].frames if any(f in b for b in only)]
                    if frames:
                        self.part[(c, v)] = frames
                self.todo["detect"] = set(self.part)
                self.ahead = left
        carried = engine.carry.pop(Path(job.out), {})
        self.summaries: dict[int, TrackSummary] = {}
        self.done_track: set[int] = set()
        self.stitched = 0  # chunks before this one have their identities
        self.stitcher = Stitcher(cfg.track)
        self.mappings: dict[int, dict[int, int]] = {}
        if "track" in job.stages and not all(m.is_done("track", f) for f in job.frames):
            self._resume_track()
        if "fit" in job.stages and not all(m.is_done("fit", f) for f in job.frames):
            done = [
                m.is_done(f"fit@{plan}", c.index)
                and all(m.is_done("fit", f) for f in c.frames)
                and fit_state_file(job.out, plan, c).is_file()
                for c in self.chunks
            ]
            first = next(i for i, d in enumerate(done) if not d)  # the chain goes on here
            self.todo["fit"] = set(range(first, n))
            (job.out / "fit_state.npz").unlink(missing_ok=True)  # a single-process resume
        if "export" in job.stages and wanted(cfg):  # the report's masks, ahead of the export
            masks_path(job.out).unlink(missing_ok=True)
            self.todo["masks"] = {0}
        self.cams = self.ray.put(job.cams)
        self.model = self.ray.put(job.model) if self.todo["fit"] else None
        self.running: dict = {}  # object ref -> (stage, key)
        self.busy: dict[str, set] = {k: set() for k in _ORDER}
        self.bars: dict = {}
        self.t0: dict[str, float] = {}
        for ref, key in carried.items():  # detections the first part left running
            self.todo["detect"].discard(key)
            self.running[ref] = ("detect", key)
            self.busy["detect"].add(key)
            self.t0.setdefault("detect", time.perf_counter())

    def _resume_track(self) -> None:
        """The chunks to track: from the first unfinished one on, reading back the
        stitcher's state after the chunks before it (and after finished ones later on)."""
        m, plan = self.m, self.plan
        done = [
            m.is_done(f"track@{plan}", c.index) and all(m.is_done("track", f) for f in c.frames)
            for c in self.chunks
        ]
        first = next(i for i, d in enumerate(done) if not d)
        self.done_track = {i for i, d in enumerate(done) if d and i > first}
        if first > 0:
            path = self.staging / f"stitch-{plan}-{first - 1:06d}.json"
            state = load_json(path) if path.is_file() else None
            if state is None:
                first, self.done_track = 0, set()
            else:
                self.stitcher = Stitcher(self.job.cfg.track, state)
        self.stitched = first
        self.todo["track"] = set(range(first, len(self.chunks))) - self.done_track
        self.todo["relabel"] = set(self.todo["track"])

    # -- readiness -----------------------------------------------------------------------------
    def _ready(self, stage: str, key) -> bool:
        if stage == "detect":
            return True
        if stage == "track":
            return all(
                (c, v) not in self.todo["detect"] and (c, v) not in self.busy["detect"]
                for c in (key - 1, key)
                if c >= 0
                for v in range(len(self.names))
            )
        if stage == "relabel":
            return key in self.mappings
        if stage == "masks":  # the tracks of every chunk are written
            return not any(self.todo[s] or self.busy[s] for s in ("track", "relabel"))
        assert stage == "fit"
        before = key - 1
        return (
            key not in self.todo["relabel"]
            and key not in self.busy["relabel"]
            and key not in self.todo["track"]
            and before not in self.todo["fit"]
            and before not in self.busy["fit"]
        )

    def _submit(self, stage: str, key) -> None:
        job, task = self.job, self.engine.tasks[stage]
        out = job.out
        if stage == "detect":
            c, v = key
            frames = self.part.get(key)  # the refinement's frames of the chunk, first
            ref = task.remote(job.cfg, self.cams, v, self.chunks[c], out, frames)
        elif stage == "track":
            ov = self.engine.overlap
            ref = task.remote(job.cfg, self.cams, self.chunks[key], ov, job.num_frames, out)
        elif stage == "relabel":
            ref = task.remote(out, self.chunks[key], self.mappings.pop(key), self.names)
        elif stage == "masks":
            ref = task.remote(job.cfg, self.cams, out, job.frames)
        else:
            c = self.chunks[key]
            previous = None if key == 0 else fit_state_file(out, self.plan, self.chunks[key - 1])
            state = fit_state_file(out, self.plan, c)
            last = key == len(self.chunks) - 1
            args = (job.frames, job.starts, out, previous, state, last)
            ref = task.remote(job.cfg, self.cams, self.model, c, *args)
        self.todo[stage].discard(key)
        self.busy[stage].add(key)
        self.running[ref] = (stage, key)
        if stage != "masks":
            self.t0.setdefault(stage, time.perf_counter())

    # -- results -------------------------------------------------------------------------------
    def _finish(self, stage: str, key, result) -> None:
        m, plan = self.m, self.plan
        self.busy[stage].discard(key)
        if stage == "masks":  # read back by the export's report
            return
        if stage == "detect":
            c, v = key
            self.detected["detector"], vs = result
            partial = self.part.pop(key, None)
            earlier = self.detected["part"]
            if partial is not None and len(partial) < len(self.chunks[c].frames):
                earlier[key] = len(partial)  # the rest of the chunk is detected later
            else:  # the whole chunk: its frames detected in the first part were skipped
                if key in self.ahead:  # all its frames were the part's
                    self.ahead.remove(key)
                n = earlier.pop(key, 0)
                vs.frames, vs.skipped = vs.frames - n, max(0, vs.skipped - n)
                m.mark(f"detect@{plan}:{v}", c)
            self.detect_stats.append(vs)
            self.frames["detect"] += vs.written
        elif stage == "track":
            self.summaries[key] = result
            self.people["track"] += result.people
            self.frames["track"] += len(self.chunks[key].frames)
            self._stitch()
        elif stage == "relabel":
            m.mark_all("track", self.chunks[key].frames)
            m.mark(f"track@{plan}", key)
        else:
            written, people = result
            m.mark_all("fit", written)
            m.mark(f"fit@{plan}", key)
            self.frames["fit"] += len(written)
            self.people["fit"] += people
        shown = "track" if stage == "relabel" and "track" in self.t0 else stage
        self.times[shown] = time.perf_counter() - self.t0[shown]  # first task to the last

    def _stitch(self) -> None:
        """Give identities to the tracked chunks that are next in order."""
        while self.stitched < len(self.chunks):
            i = self.stitched
            path = self.staging / f"stitch-{self.plan}-{i:06d}.json"
            if i in self.done_track:  # finished earlier: its state after it was kept
                state = load_json(path) if path.is_file() else None
                if state is None:
                    raise CloseCapError(
                        "the tracking of an earlier distributed run cannot be continued",
                        path=path,
                        fix="add --from track to redo the tracking",
                    )
                self.stitcher = Stitcher(self.job.cfg.track, state)
            elif i in self.summaries:
                self.mappings[i] = self.stitcher.stitch(self.chunks[i], self.summaries.pop(i))
                atomic_write_json(path, self.stitcher.state())
            else:
                return
            self.stitched += 1

    # -- the loop ------------------------------------------------------------------------------
    def run(self) -> list[StageTime]:
        job = self.job
        if self.todo["fit"] and "track" not in job.stages:
            missing = [f for f in job.frames if not track_file(job.out / "tracks", f).is_file()]
            if missing:
                raise InputError(
                    f"tracks of frame {missing[0]} are missing",
                    path=track_file(job.out / "tracks", missing[0]),
                    fix="run the track stage first (closecap run ... --from track)",
                )
        cpus = max(1, int(self.ray.cluster_resources().get("CPU", 1)))
        totals = {k: len(v) for k, v in self.todo.items()}
        totals["detect"] += len(self.ahead) + len(self.running)  # tasks: parts count too
        shown = [k for k in ("detect", "track", "fit") if totals[k]]
        for i, k in enumerate(shown):
            self.bars[k] = progress_bar(totals[k], k, self.engine.progress, "chunk", i)
        done = dict.fromkeys(_ORDER, 0)
        try:
            while any(self.todo.values()) or len(self.running) > len(self.running_ahead):
                for stage in _ORDER:
                    for key in sorted(self.todo[stage]):
                        if len(self.running) >= cpus:
                            break
                        if self._ready(stage, key):
                            self._submit(stage, key)
                self._detect_ahead(cpus)
                if not self.running:
                    raise AssertionError(f"no task can start: {self.todo}")
                ready, _ = self.ray.wait(list(self.running), num_returns=1)
                self.running_ahead.discard(ready[0])
                stage, key = self.running.pop(ready[0])
                self._finish(stage, key, self.engine.get(ready[0]))
                done[stage] += 1
                shown_stage = "track" if stage == "relabel" else stage
                busy = len(self.running)
                bar = self.bars.get(shown_stage)
                if bar is not None and stage != "track":  # a chunk's tracks: once relabelled
                    bar.set_postfix_str(f"{busy}/{cpus} workers busy", refresh=False)
                    bar.update(1)
                if not self.engine.progress and stage not in ("track", "masks"):
                    n = done[stage]
                    log.info(
                        "%s: %d/%d chunks, %d/%d workers busy",
                        shown_stage,
                        n,
                        totals[stage],
                        busy,
                        cpus,
                    )
        finally:
            for bar in self.bars.values():
                bar.close()
        # the detections ahead still running, and more queued for the workers while the
        # driver refines: the next part waits for them
        self._detect_ahead(2 * cpus)
        if self.running:
            self.engine.carry[Path(job.out)] = {r: k for r, (_, k) in self.running.items()}
        self.m.save()
        return self._timings()

    def _detect_ahead(self, limit: int) -> None:
        """The first part of a detection: while fewer than ``limit`` tasks run, detect the
        next whole chunks (in chunk order) whose part is not pending."""
        while self.ahead and len(self.running) < limit:
            key = next((k for k in self.ahead if k not in self.part), None)
            if key is None:
                return
            self.ahead.remove(key)
            self._submit("detect", key)
            self.running_ahead.add(next(reversed(self.running)))

    def _timings(self) -> list[StageTime]:
        job, out = self.job, []
        if "detect" in job.stages and job.cfg.keypoints is None:
            if self.detect_stats:
                stats = stats_of(self.names, self.detect_stats)
                record = detect_record(self.detected["detector"], stats, job.num_frames)
                atomic_write_json(job.out / "keypoints2d" / "detect_info.json", record, indent=1)
            n = self.frames["detect"] // max(1, len(self.names))
            out.append(StageTime("detect", self.times["detect"], n))
        for s in ("track", "fit"):
            if s in job.stages:
                out.append(StageTime(s, self.times[s], self.frames[s], self.people[s]))
        remove_staging(job.out)
        return out
