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
   skeleton and fitted from scratch first, and so is one whose left and right the
   tracker swapped since its previous fit (a mirrored track corrected).
3. All people of a frame are then refined together in one stage with the
   interpenetration penalty and per-view robust weights.
4. No jumps, feet that stay (:mod:`closecap.fit.motion`): a keypoint may not move faster
   than ``temporal.speed_limit_mps`` from the person's latest fit (up to
   ``MAX_WARM_GAP`` frames back) unless its triangulated point does, and a foot planted on
   the floor (estimated from the first window's skeletons) keeps its horizontal place.

Resumable runs: :meth:`SequenceFitter.state_arrays` gives the fitter's state after an
emitted frame as flat arrays (every person's shape, latest fit, velocity, skeleton and
recent errors, and the floor) and :meth:`SequenceFitter.restore_state` puts it back, so
a run resumed after that frame continues exactly as the uninterrupted one (same bytes).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence

import numpy as np

from closecap.body import BodyModel
from closecap.cameras import Camera, Rig
from closecap.fit import collision
from closecap.fit.config import FitConfig
from closecap.fit.energy import EnergyTerm, joint_limit_prior, pose_prior_term
from closecap.fit.feet import FlatFootTerm, LegPlaneTerm, foot_pose_columns, rest_sole, unseen_feet
from closecap.fit.frame import (
    PersonObs,
    PersonState,
    Timer,
    fit_from_scratch,
    fit_jointly,
    prepare_person,
)
from closecap.fit.motion import (
    FEET,
    Floor,
    FootContactTerm,
    SpeedLimitTerm,
    planted_points,
    relabelled,
)
from closecap.fit.shape import estimate_shape
from closecap.fit.silhouette import person_targets, refine_shape
from closecap.fit.sparse_prior import sparse_pose_prior
from closecap.types import BodyParams, FrameBodies, FrameTracks

log = logging.getLogger(__name__)

MAX_WARM_GAP = 5  # frames: a person lost for longer is fitted from scratch again
STATE_VERSION = 2  # layout of state_arrays(); a file of another version is not restored
_STATE_FIELDS = ("betas", "pose_body", "Rh", "Th", "velocity", "keypoints", "skeleton")


class SequenceFitter:
    """Online fitter holding per-person state; see :func:`fit_sequence`.

    keep_states: after each emitted frame, keep a copy of the state (see
        :meth:`state_arrays`) until :meth:`pop_state` takes it (resumable runs).
    fps: frames per second of the input (the speed limit's time step).
    masks: frame -> FrameMasks or None; silhouette_weight: their weight in the sequence
        shape's refinement (0 = none); frame_silhouette_weight: their weight in every
        frame's fit, limbs only (:func:`closecap.fit.frame.fit_jointly`; 0 = none).
    """

    def __init__(
        self,
        cams: Rig | Sequence[Camera],
        model: BodyModel,
        config: FitConfig | None = None,
        prior: EnergyTerm | None = None,
        keep_states: bool = False,
        masks=None,
        silhouette_weight: float = 1.0,
        fps: float = 30.0,
        frame_silhouette_weight: float = 0.0,
    ):
        self.cams = list(cams)
        self.fps = float(fps) if fps and fps > 0 else 30.0
        self.floor: Floor | None = None
        self.model = model
        self.config = config or FitConfig.for_mode("default")
        self.rig = Rig.from_cameras(self.cams)
        if prior is None:  # the config's, with the GMM for people seen by few views
            prior = sparse_pose_prior(self.config, pose_prior_term(model, self.config.prior))
        self.prior = prior
        self.limits = joint_limit_prior(model, self.config.prior.joint_limit_weight)
        self.radii = None
        if self.config.contact.weight > 0:
            self.radii = collision.model_radii(model)
        self.states: dict[int, PersonState] = {}
        self.buffer: list[tuple[FrameTracks, list[PersonObs]]] = []
        self.errors: dict[int, list[float]] = {}  # recent reprojection errors per person
        self.D = (int(model.num_joints) - 1) * 3
        self.keep_states = keep_states
        # masks: frame -> FrameMasks or None; their silhouettes refine the sequence shape
        # (silhouette_weight > 0) and pull each frame's limbs (frame_silhouette_weight > 0)
        self.masks, self.silhouette_weight = masks, float(silhouette_weight)
        self.frame_silhouette_weight = float(frame_silhouette_weight)
        self._kept: dict[int, dict[str, np.ndarray]] = {}
        self._rest_sole: np.ndarray | None = None  # the rest body's toe heights (fit.feet)

    # -- streaming ---------------------------------------------------------------
    def push(self, tracks: FrameTracks) -> list[FrameBodies]:
        obs = self._prepare(tracks)
        cfg = self.config
        if cfg.mode == "paper" or cfg.shape == "frame":
            return [self._emit(tracks.frame, obs)]
        few = self.config.min_views
        needs = any(self._shape(p.id) is None for p in obs if p.num_views >= few)
        if self.buffer or needs:
            self.buffer.append((tracks, obs))
            if len(self.buffer) >= max(1, cfg.shape_window):
                return self.flush()
            return []
        return [self._emit(tracks.frame, obs)]

    def flush(self) -> list[FrameBodies]:
        if not self.buffer:
            return []
        if self.floor is None:
            self.floor = Floor.estimate(
                [p.keypoints3d for _, obs in self.buffer for p in obs], self.config.min_conf
            )
        per_person: dict[int, list[PersonObs]] = {}
        for _, obs in self.buffer:
            for p in obs:  # (a person held by one view has no say in the shape)
                if self._shape(p.id) is None and p.num_views >= self.config.min_views:
                    per_person.setdefault(p.id, []).append(p)
        for pid, plist in per_person.items():
            t = Timer()
            height = self.config.prior.person_height(pid)
            betas, blocks = estimate_shape(
                self.model, self.rig, self.prior, plist, self.config, self.limits, height
            )
            if self.masks is not None and self.silhouette_weight > 0:
                betas = self._silhouette_shape(pid, plist, betas, blocks)
            log.debug("shape of person %d from %d frames in %.0f ms", pid, len(plist), t.ms())
            st = self.states.setdefault(pid, PersonState(betas=None))
            st.betas = betas
        out = [self._emit(tr.frame, obs) for tr, obs in self.buffer]
        self.buffer = []
        return out

    def _silhouette_shape(self, pid: int, plist: list[PersonObs], betas, blocks: dict):
        """The shape of person ``pid`` refined with the masks of its sampled frames
        (:func:`closecap.fit.silhouette.refine_shape`); ``betas`` where none has a mask."""
        skeletons = {tr.frame: {p.id: p.keypoints3d for p in obs} for tr, obs in self.buffer}
        samples, targets = [], []
        for p in plist:
            fm = self.masks(p.frame) if p.frame in blocks else None
            if fm is None:
                continue
            t = person_targets(self.cams, self.rig, fm, skeletons[p.frame])[pid]
            if any(v is not None for v in t):
                samples.append(p)
                targets.append(t)
        if not samples:
            return betas
        start = np.stack([blocks[p.frame] for p in samples])
        args = (self.model, self.rig, self.prior, samples, betas, start, targets, self.config)
        return refine_shape(*args, self.limits, self.silhouette_weight)[0]

    # -- state of a resumable run ----------------------------------------------------
    def state_arrays(self, frame: int) -> dict[str, np.ndarray]:
        """The state after emitting ``frame``, as flat float64/int64 arrays (an npz).

        Holds, per person id ``i``: ``p<i>.frame`` and, where set, ``p<i>.betas`` (nb,),
        ``.pose_body`` (D,), ``.Rh``/``.Th`` (3,) radians/metres, ``.velocity`` (D+6,),
        ``.keypoints`` (K, 3) metres, ``.skeleton`` (K, 4) the tracker's skeleton of that
        frame, ``.errors`` (<=10,) pixels; ``floor`` (4,) (:class:`Floor`) once known.
        Taken between frames of a shape window it also holds the shapes estimated for the
        window's later frames, which a resumed fitter therefore fits directly, as the
        uninterrupted one does.
        """
        arrays: dict[str, np.ndarray] = {
            "version": np.array(STATE_VERSION),
            "frame": np.array(int(frame)),
            "ids": np.array(sorted(set(self.states) | set(self.errors)), np.int64),
        }
        if self.floor is not None:
            arrays["floor"] = self.floor.as_array()
        for pid, st in self.states.items():
            arrays[f"p{pid}.frame"] = np.array(int(st.frame))
            for name in _STATE_FIELDS:
                value = getattr(st, name)
                if value is not None:
                    arrays[f"p{pid}.{name}"] = np.array(value, float)
        for pid, hist in self.errors.items():
            arrays[f"p{pid}.errors"] = np.array(hist, float)
        return arrays

    def restore_state(self, arrays) -> int:
        """Put back a state from :meth:`state_arrays`; returns the frame it was taken after.

        Raises ValueError when the arrays are not such a state (another version, missing
        keys): the caller then fits from the start instead.
        """
        try:
            if int(arrays["version"]) != STATE_VERSION:
                raise ValueError(f"fitter state version {int(arrays['version'])}")
            frame = int(arrays["frame"])
            keys = set(arrays.keys())
            states: dict[int, PersonState] = {}
            errors: dict[int, list[float]] = {}
            for pid in (int(i) for i in arrays["ids"]):
                if f"p{pid}.frame" in keys:
                    fields: dict[str, np.ndarray | None] = {
                        name: np.array(arrays[f"p{pid}.{name}"], float)
                        for name in _STATE_FIELDS
                        if f"p{pid}.{name}" in keys
                    }
                    fields.setdefault("betas", None)
                    states[pid] = PersonState(frame=int(arrays[f"p{pid}.frame"]), **fields)
                if f"p{pid}.errors" in keys:
                    errors[pid] = [float(e) for e in arrays[f"p{pid}.errors"]]
        except KeyError as err:
            raise ValueError(f"fitter state lacks {err}") from None
        self.states, self.errors, self.buffer = states, errors, []
        self.floor = Floor.from_array(arrays["floor"]) if "floor" in keys else None
        self._kept.clear()
        return frame

    def pop_state(self, frame: int) -> dict[str, np.ndarray] | None:
        """The state kept after emitting ``frame`` (``keep_states=True``), removed."""
        return self._kept.pop(int(frame), None)

    # -- internals -----------------------------------------------------------------
    def _emit(self, frame: int, obs: list[PersonObs]) -> FrameBodies:
        # people held by fewer views than min_views: only with a fit to start from (the
        # states are those of the frames emitted before this one)
        obs = [p for p in obs if p.num_views >= self.config.min_views or self._held(p)]
        bodies = self._fit_frame(frame, obs)
        if self.keep_states:
            self._kept[frame] = self.state_arrays(frame)
        return bodies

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

    def _held(self, p: PersonObs) -> bool:
        """A person seen by fewer than ``min_views`` views is fitted (``sparse.single_view``)
        only with its sequence shape and a fit of the last ``MAX_WARM_GAP`` frames to
        start from: the temporal prior then holds what the one view does not see."""
        st = self.states.get(p.id)
        return (
            self.config.sparse.single_view
            and self.config.shape == "sequence"
            and st is not None
            and st.betas is not None
            and st.pose_body is not None
            and 0 < p.frame - st.frame <= MAX_WARM_GAP
        )

    def _relabelled(self, p: PersonObs) -> bool:
        """True when the tracker swapped person ``p``'s left and right since its latest
        fit (:func:`closecap.fit.motion.relabelled`): that fit is a mirror image."""
        st = self.states.get(p.id)
        if st is None or st.skeleton is None:
            return False
        return relabelled(st.skeleton, p.keypoints3d, self.config.min_conf)

    def _fit_frame(self, frame: int, obs: list[PersonObs]) -> FrameBodies:
        cfg = self.config
        if not obs:
            return FrameBodies(frame=frame, people=())
        if cfg.mode == "paper":
            return FrameBodies(frame=frame, people=tuple(self._fit_paper(p) for p in obs))
        extras: dict[int, dict] = {}
        states = []
        mirrored: set[int] = set()  # people whose latest fit is a mirror image (once per frame)
        for p in obs:
            t = Timer()
            st = self.states.get(p.id)
            if self._relabelled(p):
                mirrored.add(p.id)
            warm = (
                st is not None
                and st.pose_body is not None
                and frame - st.frame <= MAX_WARM_GAP
                and frame > st.frame
                and p.id not in mirrored
            )
            init, iters = "warm", 0
            if not warm:
                init, betas = "scratch", None if st is None or cfg.shape == "frame" else st.betas
                b, blocks, _, iters = self._scratch(p, betas)
                # a shape that could not be estimated over a window: keep this one
                st = PersonState.from_block(
                    blocks[0], b if betas is None and cfg.shape == "sequence" else betas
                )
            extras[p.id] = dict(init=init, iterations=iters, time_ms=t.ms(), cpu_ms=t.cpu_ms())
            assert st is not None  # warm: the state kept; else the scratch fit
            states.append(st)
        t = Timer()
        terms = self._motion_terms(frame, obs, mirrored)  # (the same for a refit)
        sil = self._frame_targets(frame, obs)
        fitted, err, iters = self._jointly(frame, obs, states, terms, sil)
        if cfg.recover_factor > 0 and self._recover(frame, obs, states, err, extras):
            fitted, err, more = self._jointly(frame, obs, states, terms, sil)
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
            keep = keep_betas if cfg.shape == "sequence" else None
            self.states[p.id] = PersonState.from_block(block, keep, frame, vel, kps, p.keypoints3d)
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
            if extras[p.id]["init"] != "warm" or len(hist) < 3 or p.num_views < 2:
                continue  # (one view: a refit from scratch has no depth to go by)
            if err[i] <= max(cfg.recover_factor * float(np.median(hist)), cfg.robust.sigma_min_px):
                continue
            _, blocks, e_new, it = self._scratch(p, st.betas)
            extras[p.id]["iterations"] += it
            log.debug(
                "frame %d person %d: warm fit %.1f px, refit %.1f px", frame, p.id, err[i], e_new[0]
            )
            if e_new[0] < err[i]:
                states[i] = PersonState.from_block(blocks[0], st.betas)
                extras[p.id]["init"] = "recovered"
                replaced = True
        return replaced

    def _scratch(self, p: PersonObs, betas):
        """:func:`fit_from_scratch` of one observation (betas None: its own shape)."""
        m, cfg = self.model, self.config
        h = cfg.prior.person_height(p.id) if betas is None else None
        return fit_from_scratch(m, self.rig, self.prior, [p], betas, cfg, None, self.limits, h)

    def _jointly(
        self,
        frame: int,
        obs: list[PersonObs],
        states: list[PersonState],
        terms: list[EnergyTerm],
        silhouettes=None,
    ):
        """:func:`fit_jointly` of a frame's people, the warm stage, with the frame's
        motion terms (:meth:`_motion_terms`) and limb silhouettes (:meth:`_frame_targets`)."""
        m, cfg, collide = self.model, self.config, self.config.contact.weight > 0
        stage = cfg.warm_stage
        args = (m, self.rig, self.prior, obs, states, cfg, frame, stage, collide, self.limits)
        w = self.frame_silhouette_weight
        return fit_jointly(*args, self.radii, terms, silhouettes, w)

    def _frame_targets(self, frame: int, obs: list[PersonObs]):
        """Per observation the silhouette targets of the frame's masks (per view a
        ViewTarget or None), or None when the per-frame term is off or there is no mask."""
        if self.masks is None or self.frame_silhouette_weight <= 0 or not obs:
            return None
        fm = self.masks(frame)
        if fm is None:
            return None
        skeletons = {p.id: p.keypoints3d for p in obs}
        targets = person_targets(self.cams, self.rig, fm, skeletons)
        out = [targets[p.id] for p in obs]
        return out if any(v is not None for t in out for v in t) else None

    def _motion_terms(
        self, frame: int, obs: list[PersonObs], mirrored: set[int]
    ) -> list[EnergyTerm]:
        """The speed-limit, foot-contact, flat-foot and leg-plane terms of a frame's people
        (module docstring), against each person's latest fit before this frame (the
        leg-plane rows only here: in the shape window's fits they moved the shape); none
        against the fits of the people in ``mirrored`` (:meth:`_relabelled`)."""
        tc, K = self.config.temporal, None
        prev, limit, planted, feet = [], [], [], False
        flat = np.zeros((len(obs), 2), bool)  # planted feet whose toes and heel are unseen
        for p in obs:
            st = self.states.get(p.id)
            K = len(p.keypoints3d)
            gap = frame - st.frame if st is not None and st.keypoints is not None else 0
            if (
                st is None
                or st.keypoints is None
                or not 0 < gap <= MAX_WARM_GAP
                or p.id in mirrored  # the latest fit is a mirror image
            ):
                prev.append(np.zeros((K, 3)))
                limit.append(np.full(K, np.inf))
                planted.append(np.zeros(K, bool))
                continue
            lim = np.full(K, tc.speed_limit_mps * gap / self.fps)
            if st.skeleton is not None:  # the triangulated points moved this far
                a, b = st.skeleton, p.keypoints3d
                both = (a[:, 3] > self.config.min_conf) & (b[:, 3] > self.config.min_conf)
                both &= np.isfinite(a).all(1) & np.isfinite(b).all(1)
                moved = np.linalg.norm(b[:, :3] - a[:, :3], axis=1)
                lim = np.where(both, np.maximum(lim, moved), lim)
            prev.append(st.keypoints)
            limit.append(lim)
            on = np.zeros(K, bool)
            if self.floor is not None and gap == 1:
                on = planted_points(st.keypoints, self.floor, tc.foot_contact_height)
            feet |= bool(on.any())
            planted.append(on)
            if on.any():
                unseen = unseen_feet(p.conf[None])[0]
                flat[len(planted) - 1] = unseen & [on[FEET[0][0]], on[FEET[1][0]]]
        terms: list[EnergyTerm] = []
        if K is None:
            return terms
        plane = LegPlaneTerm.for_units(
            self.model.joint_names,
            np.stack([p.conf for p in obs]),
            self.config.prior.foot_plane_weight,
        )
        if plane is not None:
            terms.append(plane)
        prev_a = np.stack(prev)
        if tc.speed_limit_mps > 0 and tc.speed_weight > 0:
            lim_a = np.stack(limit)
            if np.isfinite(lim_a).any():
                terms.append(SpeedLimitTerm(prev_a, lim_a, tc.speed_weight))
        if feet and tc.foot_weight > 0:
            assert self.floor is not None  # feet are planted only on a known floor
            up = self.floor.up
            terms.append(
                FootContactTerm(prev_a, np.stack(planted), up, tc.foot_sigma_m, tc.foot_weight)
            )
            if tc.foot_flat_weight > 0 and flat.any():
                if self._rest_sole is None:
                    self._rest_sole = rest_sole(self.model)
                cols = foot_pose_columns(self.model.joint_names)
                terms.append(FlatFootTerm(flat, up, self._rest_sole, tc.foot_flat_weight, cols))
        return terms

    def _fit_paper(self, p: PersonObs) -> BodyParams:
        t = Timer()
        betas, blocks, err, iters = self._scratch(p, None)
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
    model: BodyModel,
    config: FitConfig | None = None,
    prior: EnergyTerm | None = None,
    fps: float = 30.0,
) -> Iterator[FrameBodies]:
    """Fit the body model to every tracked person of every frame (streaming).

    tracks: FrameTracks in frame order (e.g. from ``closecap.track.track_sequence``).
    cams: the views' cameras (a :class:`closecap.cameras.Rig` or the cameras), in the
        order of ``TrackedPerson.keypoints2d``.
    model: a BodyModel (``num_joints``, ``num_betas``, ``keypoints_jacobian``).
    config: :class:`FitConfig` (default: ``FitConfig.for_mode("default")``).
    prior: optional pose prior term instead of the config's (e.g.
        ``energy.ResidualPosePrior(gmm)`` or ``energy.GaussianPosePrior(D, sigma)``).
    fps: frames per second of the input (the speed limit's time step).

    Yields one FrameBodies per input frame, in order. In the default mode up to
    ``config.shape_window`` frames are held back while shapes are estimated.
    """
    fitter = SequenceFitter(cams, model, config, prior, fps=fps)
    for ft in tracks:
        yield from fitter.push(ft)
    yield from fitter.flush()
