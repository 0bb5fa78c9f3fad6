"""The silhouette term: its gradient against finite differences, and a shape that
moves towards the one whose silhouettes it sees."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from closecap.body import load_body_model
from closecap.eval.rigs import make_camera
from closecap.fit.config import FitConfig
from closecap.fit.energy import NormalEquations, pose_prior_term
from closecap.fit.problem import FitProblem, Unit
from closecap.fit.silhouette import (
    LIMB_JOINTS,
    RESELECT_PX,
    SilhouetteTerm,
    ideal_mask,
    part_vertices,
    person_targets,
)
from closecap.fit.solver import solve
from closecap.fit.terms import Rig, project_points
from closecap.types import FrameMasks

SCALE = 0.25


@pytest.fixture(scope="module")
def model():
    return load_body_model("default")


def _body(model, betas, Th=(0.0, 0.0, 0.0)):
    poses = np.zeros((1, model.num_joints * 3))
    poses[0, 3 * 16 + 2] = -1.0  # an arm out
    Rh = np.zeros((1, 3))  # the model stands along +z
    return poses, np.asarray(betas, float)[None], Rh, np.asarray(Th, float)[None]


def _mask(cam, model, verts):
    """The true mask of a mesh at SCALE (projected triangles filled)."""
    h, w = round(cam.height * SCALE), round(cam.width * SCALE)
    from closecap.cameras import project

    q = project(cam, verts) * SCALE + 0.5 * SCALE - 0.5
    m = np.zeros((h, w), np.uint8)
    cv2.fillPoly(m, list(np.round(q[np.asarray(model.faces)] * 4).astype(np.int32)), 1, shift=2)
    return m


def _scene(model, true_betas):
    cams = [
        make_camera("a", [3.5, 0.0, 1.0], [0, 0, 0.9], size=(800, 1000)),
        make_camera("b", [0.0, 3.5, 1.2], [0, 0, 0.9], size=(800, 1000)),
    ]
    params = _body(model, true_betas)
    out = model.forward(*params)
    masks = FrameMasks(0, tuple(_mask(c, model, out.vertices[0]) for c in cams), SCALE)
    kp = np.concatenate([out.keypoints[0], np.ones((len(out.keypoints[0]), 1))], 1)
    return cams, params, masks, kp


def _problem(model, cams, kp, betas, targets, config, keypoints=False):
    """One unit with free shape; its keypoints observed (projected truth) or not."""
    rig = Rig.from_cameras(cams)
    V, K = len(cams), len(kp)
    obs = project_points(rig, kp[None, :, :3])[0][0]
    unit = Unit(
        person=0,
        frame=0,
        obs=obs,
        conf=np.full((V, K), 1.0 if keypoints else 0.0),
        sigma=np.full(V, 20.0),
        betas=np.asarray(betas, float),
        shape_group=0,
    )
    problem = FitProblem(model, rig, None, [unit], config, num_shape_groups=1)
    term = SilhouetteTerm(model, rig, problem, [targets])
    return problem, term


def _assert_gradient(term, problem, x, g, cols) -> None:
    """The term's gradient ``g`` at ``x`` matches central finite differences in ``cols``."""
    for i in cols:
        e = 1e-5
        xp, xm = x.copy(), x.copy()
        xp[i] += e
        xm[i] -= e
        fd = (
            term.add(problem._point(xp, False), 1.0, None)
            - term.add(problem._point(xm, False), 1.0, None)
        ) / (2 * e)
        assert fd == pytest.approx(g[i], rel=2e-3, abs=1e-3 * max(1.0, abs(g).max()))


def test_targets_and_ideal_mask(model):
    cams, _, masks, kp = _scene(model, np.zeros(model.num_betas))
    targets = person_targets(cams, Rig.from_cameras(cams), masks, {0: kp})[0]
    assert all(t is not None for t in targets)
    t = targets[0]
    m = masks.views[0] > 0
    assert np.mean(t.sdf[m] < 0) > 0.97  # the skeleton's region holds the whole person
    assert np.all(t.sdf[~m] > 0)
    assert ideal_mask(cams[0], masks.views[0], SCALE) is masks.views[0]  # no distortion


def test_gradient_matches_finite_differences(model):
    true_b = np.zeros(model.num_betas)
    true_b[:2] = [1.5, -1.0]
    cams, params, masks, kp = _scene(model, true_b)
    targets = person_targets(cams, Rig.from_cameras(cams), masks, {0: kp})[0]
    config = FitConfig.for_mode("default")
    problem, term = _problem(model, cams, kp, np.zeros(model.num_betas), targets, config)
    poses, _, Rh, Th = params
    x = problem.pack(poses[:, 3:], Rh, Th + [[0.02, -0.01, 0.0]], np.zeros((1, model.num_betas)))
    ne = NormalEquations(problem)
    c0 = term.add(problem._point(x, True), 1.0, ne)  # picks the outline, keeps it
    assert c0 > 0
    n_rows = sum(len(s[0]) for s in term._outline[0] if s is not None)
    assert n_rows > 20
    _, g = ne.full()
    D = problem.D
    cols = [D - 5, D + 1, D + 3, D + 5, problem.size - model.num_betas, problem.size - 1]
    _assert_gradient(term, problem, x, g, cols)


def test_silhouettes_fit_the_shape_better_than_keypoints_alone(model):
    true_b = np.zeros(model.num_betas)
    true_b[1] = 2.5
    cams, params, masks, kp = _scene(model, true_b)
    rig = Rig.from_cameras(cams)
    targets = person_targets(cams, rig, masks, {0: kp})[0]
    config = FitConfig.for_mode("default")
    stage = config.stages[-1]
    poses, _, Rh, Th = params
    ious = []
    for silhouettes in (False, True):
        problem, term = _problem(model, cams, kp, np.zeros(model.num_betas), targets, config, True)
        problem.terms.insert(1, pose_prior_term(model, config.prior))
        if silhouettes:
            problem.add_unit_term(term)
        x = problem.pack(poses[:, 3:], Rh, Th, np.zeros((1, model.num_betas)))
        res = solve(
            lambda z, p=problem: p.evaluate(z, stage), x, max_iterations=15, blocks=problem.blocks
        )
        pose_body, betas, rh, th = problem.unpack(res.x)
        verts = model.forward(np.concatenate([np.zeros((1, 3)), pose_body], 1), betas, rh, th)
        a, b = _mask(cams[0], model, verts.vertices[0]) > 0, masks.views[0] > 0
        ious.append((a & b).sum() / (a | b).sum())
    assert ious[1] > max(0.92, ious[0] + 0.01)


def test_ideal_mask_of_a_distorted_camera():
    """Regression: the remap tables of a camera with distortion are built (and cached)."""
    cam = make_camera(
        "d", [3.5, 0.0, 1.0], [0, 0, 0.9], size=(400, 500), dist=(-0.2, 0.05, 0, 0, 0)
    )
    mask = np.zeros((125, 100), np.uint8)
    mask[40:80, 30:70] = 1
    out = ideal_mask(cam, mask, SCALE)
    assert out.shape == mask.shape and out is not mask
    assert ideal_mask(cam, mask, SCALE).sum() == out.sum()
    assert 0.7 * mask.sum() < out.sum() < 1.3 * mask.sum()  # the square moved, barely resized


def test_outline_from_camera_facing_faces_is_the_whole_silhouette(model):
    """The term rasterises only the faces turned to the camera: for the closed body mesh
    their union is the silhouette of all faces."""
    from closecap.cameras import project

    cam = make_camera("a", [3.5, 0.0, 1.0], [0, 0, 0.9], size=(800, 1000))
    verts = model.forward(*_body(model, np.zeros(model.num_betas))).vertices[0]
    rig = Rig.from_cameras([cam])
    term = SilhouetteTerm(model, rig, None, [[None]])
    faces = np.asarray(model.faces)
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    front = np.einsum("fi,fi->f", fn, term.centres[0] - verts[faces[:, 0]]) * term._outward > 0
    assert 0.3 < front.mean() < 0.7
    q = project(cam, verts) * SCALE + 0.5 * SCALE - 0.5
    tri = np.round(q[faces] * 4).astype(np.int32)
    shape = (round(cam.height * SCALE), round(cam.width * SCALE))
    full, part = np.zeros(shape, np.uint8), np.zeros(shape, np.uint8)
    cv2.fillPoly(full, tri, 1, shift=2)
    cv2.fillPoly(part, tri[front], 1, shift=2)
    assert (full != part).sum() <= 0.01 * full.sum()


def test_subset_normals_by_incidence_match_the_whole_mesh(model):
    from closecap.fit.silhouette import _incidence, _vertex_normals

    verts = model.forward(*_body(model, np.zeros(model.num_betas))).vertices[0]
    faces = np.asarray(model.faces)
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    ref = np.zeros_like(verts)
    for i in range(3):
        np.add.at(ref, faces[:, i], fn)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    rows = np.array([0, 5, 1000, len(verts) - 1])
    sub = _vertex_normals(verts, faces, _incidence(faces, len(verts), rows))
    assert np.allclose(sub, ref[rows], atol=1e-12)
    assert np.allclose(_vertex_normals(verts, faces), ref, atol=1e-12)


# ---- the per-frame limb term (parts=LIMB_JOINTS) --------------------------------------------
def _limb_problem(model, cams, kp, betas, targets, config, keypoints=True, conf_mask=None):
    rig = Rig.from_cameras(cams)
    V, K = len(cams), len(kp)
    conf = np.full((V, K), 1.0 if keypoints else 0.0)
    if conf_mask is not None:
        conf[:, ~conf_mask] = 0.0
    unit = Unit(
        person=0,
        frame=0,
        obs=project_points(rig, kp[None, :, :3])[0][0],
        conf=conf,
        sigma=np.full(V, 20.0),
        betas=np.asarray(betas, float),
    )
    problem = FitProblem(model, rig, None, [unit], config)
    term = SilhouetteTerm(model, rig, problem, [targets], 1.0, LIMB_JOINTS, RESELECT_PX)
    return problem, term


def test_limb_term_rows_only_from_limb_vertices(model):
    cams, params, masks, kp = _scene(model, np.zeros(model.num_betas))
    targets = person_targets(cams, Rig.from_cameras(cams), masks, {0: kp})[0]
    config = FitConfig.for_mode("default")
    problem, term = _limb_problem(model, cams, kp, np.zeros(model.num_betas), targets, config)
    limb = part_vertices(model, LIMB_JOINTS)
    assert limb[term.idx[term.rows]].all() and 0 < len(term.rows) < 0.5 * len(term.idx)
    poses, _, Rh, Th = params
    x = problem.pack(poses[:, 3:], Rh, Th + [[0.02, -0.01, 0.0]])
    term.add(problem._point(x, True), 1.0, NormalEquations(problem))
    whole = SilhouetteTerm(model, Rig.from_cameras(cams), problem, [targets])
    whole.add(problem._point(x, True), 1.0, NormalEquations(problem))
    for (sel, c), (_, c_all) in zip(term._outline[0], whole._outline[0], strict=True):
        assert len(sel) >= 5 and 0 < len(c) < 0.6 * len(c_all)  # the torso's edge points out
    # the outline is kept while the limbs move less than RESELECT_PX, chosen again after
    kept = term._outline
    x2 = x.copy()
    x2[problem.D + 3] += 1e-4  # 0.1 mm
    term.add(problem._point(x2, True), 1.0, NormalEquations(problem))
    assert term._outline is kept
    x2[problem.D + 3] += 0.05  # 5 cm: some 15 px
    term.add(problem._point(x2, True), 1.0, NormalEquations(problem))
    assert term._outline is not kept


def test_limb_term_gradient_matches_finite_differences(model):
    cams, params, masks, kp = _scene(model, np.zeros(model.num_betas))
    targets = person_targets(cams, Rig.from_cameras(cams), masks, {0: kp})[0]
    config = FitConfig.for_mode("default")
    problem, term = _limb_problem(model, cams, kp, np.zeros(model.num_betas), targets, config)
    poses, _, Rh, Th = params
    pose = poses[:, 3:].copy()
    pose[0, 3 * 17 + 2] += 0.15  # the left elbow (joint 18) off the mask
    pose[0, 3 * 6 + 0] += 0.2  # the left ankle (joint 7)
    x = problem.pack(pose, Rh, Th + [[0.01, -0.01, 0.0]])
    ne = NormalEquations(problem)
    c0 = term.add(problem._point(x, True), 1.0, ne)
    assert c0 > 0
    _, g = ne.full()
    D = problem.D
    _assert_gradient(term, problem, x, g, (3 * 17 + 2, 3 * 6, 3 * 3 + 1, D + 1, D + 4))


def test_limb_silhouettes_turn_a_foot_the_keypoints_leave_free(model):
    """A foot turned about the ankle is not seen by the 17 COCO keypoints (no toes, no
    heel): the limb silhouettes turn it towards the true one, keypoints alone leave it."""
    cams = [
        make_camera("a", [3.5, 0.0, 1.0], [0, 0, 0.9], size=(800, 1000)),
        make_camera("b", [0.0, 3.5, 1.2], [0, 0, 0.9], size=(800, 1000)),
        make_camera("c", [-2.5, -2.5, 1.5], [0, 0, 0.9], size=(800, 1000)),
    ]
    params = list(_body(model, np.zeros(model.num_betas)))
    true = params[0].copy()
    true[0, 3 * 7 + 0] = 0.6  # the left ankle (joint 7) pitched
    out = model.forward(true, *params[1:])
    masks = FrameMasks(0, tuple(_mask(c, model, out.vertices[0]) for c in cams), SCALE)
    kp = np.concatenate([out.keypoints[0], np.ones((len(out.keypoints[0]), 1))], 1)
    coco = np.arange(len(kp)) < 17
    targets = person_targets(cams, Rig.from_cameras(cams), masks, {0: kp})[0]
    config = FitConfig.for_mode("default")
    stage = config.warm_stage
    angles = []
    for silhouettes in (False, True):
        problem, term = _limb_problem(
            model, cams, kp, np.zeros(model.num_betas), targets, config, conf_mask=coco
        )
        problem.terms.insert(1, pose_prior_term(model, config.prior))
        if silhouettes:
            problem.add_unit_term(term)
        x = problem.pack(params[0][:, 3:], params[2], params[3])
        res = solve(
            lambda z, p=problem: p.evaluate(z, stage), x, max_iterations=15, blocks=problem.blocks
        )
        angles.append(problem.unpack(res.x)[0][0, 3 * 6 + 0])
    assert abs(angles[0]) < 0.2  # keypoints alone: the foot stays near where it started
    assert angles[1] == pytest.approx(0.6, abs=0.1)  # the silhouettes pitched it to 0.6


def test_sequence_fitter_pulls_every_frames_limbs_onto_its_masks(model):
    """SequenceFitter(frame_silhouette_weight > 0) asks each frame's masks and turns a
    foot the COCO keypoints do not see; at 0 (the default) it asks for none. (The feet's
    own rows, which hold an unseen planted foot flat, are off here: they pull the other
    way.)"""
    import dataclasses

    from closecap.fit.sequence import SequenceFitter
    from closecap.types import FrameTracks, TrackedPerson

    cams = [
        make_camera("a", [3.5, 0.0, 1.0], [0, 0, 0.9], size=(800, 1000)),
        make_camera("b", [0.0, 3.5, 1.2], [0, 0, 0.9], size=(800, 1000)),
        make_camera("c", [-2.5, -2.5, 1.5], [0, 0, 0.9], size=(800, 1000)),
    ]
    rig = Rig.from_cameras(cams)
    params = list(_body(model, np.zeros(model.num_betas)))
    true = params[0].copy()
    true[0, 3 * 7 + 0] = 0.6  # the left ankle (joint 7) pitched
    out = model.forward(true, *params[1:])
    masks = FrameMasks(0, tuple(_mask(c, model, out.vertices[0]) for c in cams), SCALE)
    kp3 = np.concatenate([out.keypoints[0], np.ones((len(out.keypoints[0]), 1))], 1)
    kp3[17:, 3] = 0.0  # COCO-17: no toes, no heels
    uv = project_points(rig, kp3[None, :, :3])[0][0]  # (V, K, 2)
    kp2 = np.concatenate([uv, np.repeat(kp3[None, :, 3:], len(cams), 0)], -1)
    person = TrackedPerson(0, np.zeros(len(cams), int), kp2, kp3)
    asked: list[int] = []

    def masks_of(frame):
        asked.append(frame)
        return FrameMasks(frame, masks.views, SCALE)

    cfg = FitConfig.for_mode("default")
    cfg = dataclasses.replace(
        cfg,
        temporal=dataclasses.replace(cfg.temporal, foot_weight=0.0, foot_flat_weight=0.0),
        prior=dataclasses.replace(cfg.prior, foot_plane_weight=0.0),
    )
    pitch = []
    for w in (0.0, 1.0):
        asked.clear()
        fitter = SequenceFitter(
            cams, model, cfg, masks=masks_of, silhouette_weight=0.0, frame_silhouette_weight=w
        )
        bodies = []
        for f in range(3):
            bodies += fitter.push(FrameTracks(f, (person,)))
        bodies += fitter.flush()
        assert [b.frame for b in bodies] == [0, 1, 2]
        assert asked == ([] if w == 0 else [0, 1, 2])
        pitch.append(bodies[-1].people[0].poses[3 * 7])
    # keypoints alone leave the foot flat; the limb silhouettes pitch it a third of the
    # way to 0.6 against the pose prior of the warm stage
    assert abs(pitch[0]) < 0.1 and pitch[1] > pitch[0] + 0.15
