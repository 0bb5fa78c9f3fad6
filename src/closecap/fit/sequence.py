"""``fit_sequence``: stream tracked frames in, fitted bodies out.

Mode "paper": every person in every frame is fitted from scratch with its own
shape (four stages, Powell's dogleg), independently of the others.

Mode "default":
1. Shape: frames are buffered (at most ``shape_window``) until every person
   seen has a shape, estimated jointly over up to ``shape_samples`` of the
   buffered frames (:mod:`closecap.fit.shape`); it is then fixed for the
   sequence. Memory stays bounded by the window.
2. A person seen in the last few frames is warm-started from its previous fit
   and pulled towards it (temporal smoothness); a new one is placed on its 3D
   skeleton and fitted from scratch first.
3. All people of a frame are then refined together in one stage with the
   interpenetration penalty and per-view robust weights.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence

import numpy as np

from closecap.cameras import Camera
from closecap.fit import collision
from closecap.fit.config import FitConfig
from closecap.fit.frame import (
    PersonObs,
    PersonState,
    Timer,
    fit_from_scratch,
    fit_jointly,
    prepare_person,
)
from closecap.fit.shape import estimate_shape
from closecap.fit.terms import Rig, select_joint_limits, select_pose_prior
from closecap.types import BodyParams, FrameBodies, FrameTracks

log = logging.getLogger(__name__)

MAX_WARM_GAP = 5  # frames: a person lost for longer is fitted from scratch again


class SequenceFitter:
    """Online fitter holding per-person state; see :func:`fit_sequence`."""

    def __init__(self, cams, model, config: FitConfig | None = None, prior=None):
        self.cams = list(cams)
        self.model = model
        self.config = config or FitConfig.for_mode("default")
        self.rig = Rig.from_cameras(self.cams)
        self.prior = (
            prior
            if prior is not None
            else select_pose_prior(model, self.config.pose_prior, self.config.gaussian_prior_sigma)
        )
        self.limits = select_joint_limits(model, self.config.joint_limit_weight)
        self.radii = None
        if self.config.collision_weight > 0 and hasattr(model, "forward"):
            self.radii = collision.model_radii(model)
        self.states: dict[int, PersonState] = {}
        self.buffer: list[tuple[FrameTracks, list[PersonObs]]] = []
        self.errors: dict[int, list[float]] = {}  # recent reprojection errors per person
        self.D = (int(model.num_joints) - 1) * 3

    # -- streaming ---------------------------------------------------------------
    def push(self, tracks: FrameTracks) -> list[FrameBodies]:
        obs = self._prepare(tracks)
        cfg = self.config
        if cfg.mode == "paper" or cfg.shape == "frame":
            return [self._fit_frame(tracks.frame, obs)]
        needs = any(self._shape(p.id) is None for p in obs)
        if self.buffer or needs:
            self.buffer.append((tracks, obs))
            if len(self.buffer) >= max(1, cfg.shape_window):
                return self.flush()
            return []
        return [self._fit_frame(tracks.frame, obs)]

    def flush(self) -> list[FrameBodies]:
        if not self.buffer:
            return []
        per_person: dict[int, list[PersonObs]] = {}
        for _, obs in self.buffer:
            for p in obs:
                if self._shape(p.id) is None:
                    per_person.setdefault(p.id, []).append(p)
        for pid, plist in per_person.items():
            t = Timer()
            betas, _ = estimate_shape(
                self.model, self.rig, self.prior, plist, self.config, self.limits
            )
            log.debug("shape of person %d from %d frames in %.0f ms", pid, len(plist), t.ms())
            st = self.states.setdefault(pid, PersonState(betas=None))
            st.betas = betas
        out = [self._fit_frame(tr.frame, obs) for tr, obs in self.buffer]
        self.buffer = []
        return out

    # -- internals -----------------------------------------------------------------
    def _shape(self, pid: int):
        st = self.states.get(pid)
        return None if st is None else st.betas

    def _prepare(self, tracks: FrameTracks) -> list[PersonObs]:
        out = []
        for person in tracks.people:
            p = prepare_person(person, tracks.frame, self.rig, self.config)
            if p is None:
                log.debug("frame %d: person %d has too few views", tracks.frame, person.id)
                continue
            out.append(p)
        return out

    def _fit_frame(self, frame: int, obs: list[PersonObs]) -> FrameBodies:
        cfg = self.config
        if not obs:
            return FrameBodies(frame=frame, people=())
        if cfg.mode == "paper":
            return FrameBodies(frame=frame, people=tuple(self._fit_paper(p) for p in obs))
        extras: dict[int, dict] = {}
        states = []
        for p in obs:
            t = Timer()
            st = self.states.get(p.id)
            warm = (
                st is not None
                and st.pose_body is not None
                and frame - st.frame <= MAX_WARM_GAP
                and frame > st.frame
            )
            if not warm:
                betas = None if st is None or cfg.shape == "frame" else st.betas
                b, blocks, _, iters = fit_from_scratch(
                    self.model, self.rig, self.prior, [p], betas, cfg, joint_limits=self.limits
                )
                block = blocks[0]
                new = PersonState(
                    betas=betas if betas is not None else None,
                    pose_body=block[: self.D],
                    Rh=block[self.D : self.D + 3],
                    Th=block[self.D + 3 :],
                    frame=-10,
                )
                if betas is None and cfg.shape == "sequence":
                    new.betas = b  # could not be estimated over a window: keep this one
                st_fit = new
                extras[p.id] = {
                    "init": "scratch",
                    "iterations": iters,
                    "time_ms": t.ms(),
                    "cpu_ms": t.cpu_ms(),
                }
            else:
                st_fit = st
                extras[p.id] = {
                    "init": "warm",
                    "iterations": 0,
                    "time_ms": t.ms(),
                    "cpu_ms": t.cpu_ms(),
                }
            states.append(st_fit)
        t = Timer()
        fitted, err, iters = fit_jointly(
            self.model,
            self.rig,
            self.prior,
            obs,
            states,
            cfg,
            frame,
            cfg.warm_stage,
            collide=cfg.collision_weight > 0,
            joint_limits=self.limits,
            radii=self.radii,
        )
        if cfg.recover_factor > 0:
            replaced = self._recover(frame, obs, states, err, extras)
            if replaced:
                fitted, err, more = fit_jointly(
                    self.model,
                    self.rig,
                    self.prior,
                    obs,
                    states,
                    cfg,
                    frame,
                    cfg.warm_stage,
                    collide=cfg.collision_weight > 0,
                    joint_limits=self.limits,
                    radii=self.radii,
                )
                iters += more
        share, cpu_share = t.ms() / len(obs), t.cpu_ms() / len(obs)
        people = []
        for p, st, (betas, block, kps), e in zip(obs, states, fitted, err, strict=True):
            ex = extras[p.id]
            ex["iterations"] += iters
            ex["time_ms"] = round(ex["time_ms"] + share, 3)
            ex["cpu_ms"] = round(ex["cpu_ms"] + cpu_share, 3)
            ex["reprojection_px"] = float(e)
            ex["views"] = p.num_views
            keep_betas = st.betas if st.betas is not None else betas
            vel = block - st.block() if st.frame == frame - 1 else None
            self.states[p.id] = PersonState(
                betas=keep_betas if cfg.shape == "sequence" else None,
                pose_body=block[: self.D],
                Rh=block[self.D : self.D + 3],
                Th=block[self.D + 3 :],
                frame=frame,
                velocity=vel,
                keypoints=kps,
            )
            hist = self.errors.setdefault(p.id, [])
            hist.append(float(e))
            del hist[:-10]
            people.append(self._params(p.id, block, betas, ex))
        return FrameBodies(frame=frame, people=tuple(people))

    def _recover(
        self,
        frame: int,
        obs: list[PersonObs],
        states: list[PersonState],
        err: np.ndarray,
        extras: dict,
    ) -> bool:
        """Refit from scratch the warm-started people whose reprojection error jumped
        (above ``recover_factor`` x their recent median): a warm start can lock onto a
        wrong basin after fast motion or a bad frame. Keeps whichever fit is better;
        replaced states lose their temporal link. Returns whether any was replaced."""
        cfg = self.config
        replaced = False
        for i, (p, st) in enumerate(zip(obs, states, strict=True)):
            hist = self.errors.get(p.id, [])
            if extras[p.id]["init"] != "warm" or len(hist) < 3:
                continue
            if err[i] <= max(cfg.recover_factor * float(np.median(hist)), cfg.sigma_min_px):
                continue
            _, blocks, e_new, it = fit_from_scratch(
                self.model, self.rig, self.prior, [p], st.betas, cfg, joint_limits=self.limits
            )
            extras[p.id]["iterations"] += it
            log.debug(
                "frame %d person %d: warm fit %.1f px, refit %.1f px", frame, p.id, err[i], e_new[0]
            )
            if e_new[0] < err[i]:
                b = blocks[0]
                states[i] = PersonState(
                    betas=st.betas,
                    pose_body=b[: self.D],
                    Rh=b[self.D : self.D + 3],
                    Th=b[self.D + 3 :],
                    frame=-10,
                )
                extras[p.id]["init"] = "recovered"
                replaced = True
        return replaced

    def _fit_paper(self, p: PersonObs) -> BodyParams:
        t = Timer()
        betas, blocks, err, iters = fit_from_scratch(
            self.model, self.rig, self.prior, [p], None, self.config, joint_limits=self.limits
        )
        ex = {
            "init": "scratch",
            "iterations": iters,
            "time_ms": round(t.ms(), 3),
            "cpu_ms": round(t.cpu_ms(), 3),
            "reprojection_px": float(err[0]),
            "views": p.num_views,
        }
        return self._params(p.id, blocks[0], betas, ex)

    def _params(self, pid: int, block: np.ndarray, betas: np.ndarray, extra: dict) -> BodyParams:
        D = self.D
        poses = np.concatenate([np.zeros(3), block[:D]])
        return BodyParams(
            id=pid,
            poses=poses,
            shapes=np.array(betas, float),
            Rh=block[D : D + 3].copy(),
            Th=block[D + 3 :].copy(),
            extra=extra,
        )


def fit_sequence(
    tracks: Iterable[FrameTracks],
    cams: Rig | Sequence[Camera],
    model,
    config: FitConfig | None = None,
    prior=None,
) -> Iterator[FrameBodies]:
    """Fit the body model to every tracked person of every frame (streaming).

    tracks: FrameTracks in frame order (e.g. from ``closecap.track.track_sequence``).
    cams: the views' cameras (a :class:`closecap.cameras.Rig` or the cameras), in the
        order of ``TrackedPerson.keypoints2d``.
    model: a BodyModel (``num_joints``, ``num_betas``, ``keypoints_jacobian``).
    config: :class:`FitConfig` (default: ``FitConfig.for_mode("default")``).
    prior: optional pose prior override (``residuals_and_jacobian``).

    Yields one FrameBodies per input frame, in order. In the default mode up to
    ``config.shape_window`` frames are held back while shapes are estimated.
    """
    fitter = SequenceFitter(cams, model, config, prior)
    for ft in tracks:
        yield from fitter.push(ft)
    yield from fitter.flush()
