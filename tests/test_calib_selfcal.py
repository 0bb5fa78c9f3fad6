"""Self-calibration from people: a known synthetic rig recovered from noisy 2D keypoints
of two people (plus a bystander and false detections), the world frame, refine, the
command line, bad input; and the Pose2Sim demo (needs_data)."""

from pathlib import Path

import numpy as np
import pytest

from closecap import cli
from closecap.calib import read_calibration
from closecap.calib.bundle import BoneTerms, _problem, bundle_adjust, project_params
from closecap.calib.rigscore import score_rig
from closecap.calib.selfcal import (
    Levers,
    Observations,
    _check_spread,
    default_threshold,
    refine_calibration,
    rig_change,
    self_calibrate,
    tracklets,
)
from closecap.calib.worldframe import to_world
from closecap.cameras import Camera, project
from closecap.commands.calibrate import body_proportions, match_views
from closecap.errors import CalibrationError, InputError
from closecap.eval.rigs import make_camera, ring_rig
from closecap.io.openpose import openpose_name, write_openpose_frame
from closecap.types import Person2D

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DEMO = DATA / "pose2sim" / "Demo_MultiPerson"

# COCO-17 standing template (x right, y forward, z up), metres, for a 1.70 m person with
# the default body model's limb proportions (upper arm 0.158, forearm 0.140, thigh 0.228,
# shank 0.231 of the height; ankles 0.056 of it above the floor).
TEMPLATE = np.array(
    [
        [0.00, 0.08, 1.60],
        [-0.03, 0.07, 1.63],
        [0.03, 0.07, 1.63],
        [-0.07, 0.02, 1.61],
        [0.07, 0.02, 1.61],
        [-0.18, 0.0, 1.42],
        [0.18, 0.0, 1.42],
        [-0.22, 0.02, 1.154],
        [0.22, 0.02, 1.154],
        [-0.24, 0.06, 0.922],
        [0.24, 0.06, 0.922],
        [-0.10, 0.0, 0.875],
        [0.10, 0.0, 0.875],
        [-0.10, 0.02, 0.488],
        [0.10, 0.02, 0.488],
        [-0.10, -0.02, 0.095],
        [0.10, -0.02, 0.095],
    ]
)


def person(height, centre, heading, wave):
    """(17, 3) keypoints of a person of ``height`` m standing at centre (x, y), turned
    by ``heading`` rad, arms raised by ``wave`` rad (about the shoulder)."""
    p = TEMPLATE * (height / 1.70)
    for s, e, w in ((5, 7, 9), (6, 8, 10)):
        a = -np.sign(p[s, 0]) * wave  # both arms swing out sideways
        Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        p[[e, w]] = (p[[e, w]] - p[s]) @ Ry.T + p[s]
    c, s = np.cos(heading), np.sin(heading)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return p @ Rz.T + [centre[0], centre[1], 0]


def scene(frames=60, seed=0):
    """(F, 3 people, 17, 3): two people walking around each other, one bystander."""
    t = np.arange(frames) / 30.0
    out = np.zeros((frames, 3, 17, 3))
    for f, ti in enumerate(t):
        a = 0.8 * ti
        out[f, 0] = person(1.80, (0.9 * np.cos(a), 0.9 * np.sin(a)), a + np.pi / 2, np.sin(3 * ti))
        out[f, 1] = person(1.62, (-0.7 * np.cos(a), -0.5 * np.sin(a)), a, 0.8 * np.cos(2 * ti))
        out[f, 2] = person(1.75, (2.2, -1.8), 2.0, 0.0)  # a bystander, standing still
    return out


def observe(cams, X, noise_px=1.5, seed=0, bystander_views=(0, 1), false_every=7):
    """Observations of points X (F, Q, 17, 3): pixel noise, people in a shuffled order,
    the bystander only in some views, a false detection now and then."""
    rng = np.random.default_rng(seed)
    F, Q = X.shape[:2]
    V, P = len(cams), Q + 1
    xy = np.zeros((V, F, P, 17, 2))
    conf = np.zeros((V, F, P, 17))
    for v, c in enumerate(cams):
        for f in range(F):
            who = [q for q in range(Q) if q < 2 or v in bystander_views]
            slots = rng.permutation(P)[: len(who)]
            for q, slot in zip(who, slots, strict=True):
                px = project(c, X[f, q]) + rng.normal(0, noise_px, (17, 2))
                inside = (px[:, 0] > 0) & (px[:, 0] < c.width) & (px[:, 1] > 0)
                xy[v, f, slot] = px
                conf[v, f, slot] = np.where(inside, rng.uniform(0.6, 1.0, 17), 0)
            if false_every and f % false_every == 0:
                slot = [s for s in range(P) if conf[v, f, s].sum() == 0][0]
                xy[v, f, slot] = rng.uniform([0, 0], [c.width, c.height], (17, 2))
                conf[v, f, slot] = 0.5
    return Observations(tuple(c.name for c in cams), xy, conf)


def similarity(A, B):
    """s, R, t minimising |s R A + t - B| over rows."""
    ma, mb = A.mean(0), B.mean(0)
    U, S, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.sum((A - ma) ** 2)
    return s, R, mb - s * R @ ma


def rig_errors(est, truth):
    """Centre errors (m) and rotation errors (deg) after a similarity alignment, scale."""
    A = np.array([c.center for c in est])
    B = np.array([c.center for c in truth])
    s, R, t = similarity(A, B)
    centre = np.linalg.norm(s * A @ R.T + t - B, axis=1)
    rot = []
    for e, g in zip(est, truth, strict=True):
        cosang = (np.trace(e.R @ R.T @ g.R.T) - 1) / 2
        rot.append(np.degrees(np.arccos(np.clip(cosang, -1, 1))))
    return centre, np.array(rot), s


def rig4():
    return ring_rig(4, radius=4.5, height=2.0, size=(1280, 960), fov_deg=60, height_jitter=0.3)


@pytest.fixture(scope="module")
def synthetic():
    cams = rig4()
    X = scene()
    return cams, X, observe(cams, X)


def test_project_params_matches_cameras():
    rng = np.random.default_rng(0)
    c = make_camera(
        "c", np.array([3.0, 1.0, 2.0]), np.zeros(3), dist=(-0.2, 0.05, 0.001, 0.002, 0.01)
    )
    X = rng.normal(size=(50, 3))
    import cv2

    rvec = np.tile(cv2.Rodrigues(c.R)[0].ravel(), (50, 1))
    intr = np.tile([c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2], *c.dist], (50, 1))
    ours = project_params(rvec, np.tile(c.t, (50, 1)), intr, X)
    assert np.allclose(ours, project(c, X), atol=1e-8)


def test_bundle_jacobian_matches_central_differences():
    rng = np.random.default_rng(2)
    cams = rig4()[:3]
    cams[1] = make_camera("b", cams[1].center, np.zeros(3), (1280, 960), 60, (-0.1, 0.02, 0, 0, 0))
    X = rng.normal(size=(6, 3)) * 0.5 + [0, 0, 1]
    view = np.repeat(np.arange(3), 6)
    point = np.tile(np.arange(6), 3)
    xy = np.concatenate([project(c, X) for c in cams]) + rng.normal(0, 1, (18, 2))
    w = rng.uniform(0.5, 1, 18)
    res, jac, x0, *_ = _problem(cams, view, point, xy, X, w, (0,), True)
    J = jac(x0).toarray()
    h = 1e-6
    num = np.stack([(res(x0 + h * e) - res(x0 - h * e)) / (2 * h) for e in np.eye(len(x0))], axis=1)
    assert np.allclose(J, num, rtol=1e-5, atol=1e-4 * np.abs(num).max())


def test_bundle_jacobian_with_bone_terms_matches_central_differences():
    rng = np.random.default_rng(3)
    cams = rig4()[:3]
    X = rng.normal(size=(6, 3)) * 0.5 + [0, 0, 1]
    view = np.repeat(np.arange(3), 6)
    point = np.tile(np.arange(6), 3)
    xy = np.concatenate([project(c, X) for c in cams]) + rng.normal(0, 1, (18, 2))
    bones = BoneTerms(np.array([0, 2, 4]), np.array([1, 3, 5]), np.array([0, 0, 1]), 40.0)
    res, jac, x0, *_ = _problem(cams, view, point, xy, X, None, (0,), True, bones)
    assert len(res(x0)) == 2 * 18 + 3 and len(x0) == 6 * 2 + 3 * 3 + 18 + 2
    J = jac(x0).toarray()
    h = 1e-6
    num = np.stack([(res(x0 + h * e) - res(x0 - h * e)) / (2 * h) for e in np.eye(len(x0))], axis=1)
    assert np.allclose(J, num, rtol=1e-5, atol=1e-4 * np.abs(num).max())


def test_bundle_errors_of_unweighted_observations_are_their_true_errors():
    cams = rig4()[:2]
    X = np.random.default_rng(6).normal(size=(8, 3)) * 0.4 + [0, 0, 1]
    view = np.repeat(np.arange(2), 8)
    point = np.tile(np.arange(8), 2)
    xy = np.concatenate([project(c, X) for c in cams])
    xy[3] += [6.0, 8.0]  # 10 px off, and left out (weight 0)
    w = np.ones(16)
    w[3] = 0
    res = bundle_adjust(cams, view, point, xy, X, w, fixed=(0, 1))
    assert res.errors_before[3] == pytest.approx(10.0, abs=1e-6)
    assert res.errors_after[3] == pytest.approx(10.0, abs=0.5)


def test_bone_terms_keep_a_length_the_views_cannot_fix():
    """A point seen by one camera only lies anywhere on its ray; the bone term places it
    at the bone's length from its partner, which is held constant over the frames."""
    cams = rig4()[:2]
    rng = np.random.default_rng(4)
    A = rng.normal(size=(5, 3)) * 0.3 + [0, 0, 1]  # seen by both cameras
    d = rng.normal(size=(5, 3))
    B = A + 0.4 * d / np.linalg.norm(d, axis=1, keepdims=True)  # 0.4 m away, seen by one
    X = np.vstack([A, B])
    view = np.r_[np.zeros(10, int), np.ones(5, int)]
    point = np.r_[np.arange(10), np.arange(5)]
    xy = np.concatenate([project(cams[0], X), project(cams[1], A)])
    ray = X[5:] - cams[0].center
    start = X.copy()
    start[5:] = cams[0].center + 1.1 * ray  # slid along the ray: same pixel in camera 0
    bones = BoneTerms(np.arange(5), np.arange(5, 10), np.zeros(5, int), 500.0)
    res = bundle_adjust(cams, view, point, xy, start, fixed=(0, 1), bones=bones)
    lengths = np.linalg.norm(res.points[5:] - res.points[:5], axis=1)
    assert np.ptp(lengths) < 0.01, lengths
    free = bundle_adjust(cams, view, point, xy, start, fixed=(0, 1))
    assert np.ptp(np.linalg.norm(free.points[5:] - free.points[:5], axis=1)) > 0.05


def test_bundle_adjust_recovers_a_perturbed_camera():
    rng = np.random.default_rng(1)
    cams = rig4()
    X = rng.normal(size=(400, 3)) * 0.6 + [0, 0, 1]
    view = np.repeat(np.arange(4), len(X))
    point = np.tile(np.arange(len(X)), 4)
    xy = np.concatenate([project(c, X) for c in cams]) + rng.normal(0, 0.5, (4 * len(X), 2))
    moved = list(cams)
    c = cams[2]
    moved[2] = Camera(c.name, c.K, c.dist, c.R, c.t + [0.05, -0.03, 0.04], c.width, c.height)
    moved[1] = Camera(cams[1].name, cams[1].K, cams[1].dist, cams[1].R, cams[1].t, 1280, 960)
    res = bundle_adjust(moved, view, point, xy, X + rng.normal(0, 0.02, X.shape), fixed=(0, 1))
    assert np.linalg.norm(res.cameras[2].center - cams[2].center) < 0.005
    assert np.median(res.errors_after) < 1.0 < np.median(res.errors_before)


def test_tracklets_follow_people_in_shuffled_order(synthetic):
    cams, X, obs = synthetic
    labels = tracklets(obs.xy[2], obs.conf[2])
    # the two moving people keep one label each over the whole sequence
    counts = np.unique(labels[labels >= 0], return_counts=True)[1]
    assert sorted(counts)[-2:] == [len(X), len(X)]


@pytest.mark.slow
def test_recovers_a_known_rig_from_two_people(synthetic):
    cams, X, obs = synthetic
    res = self_calibrate(cams, obs)
    centre, rot, _ = rig_errors(res.cameras, cams)
    assert centre.max() < 0.01, centre
    assert rot.max() < 0.2, rot
    assert np.median(res.bundle.errors_after) < 2.5
    # world frame: metric with the people's heights, floor at z = 0, z up
    body = body_proportions()
    world, P, frame = to_world(res.cameras, res.points, body, [1.80, 1.62])
    _, _, s = rig_errors(world, cams)
    assert abs(s - 1) < 0.03
    for w, g in zip(world, cams, strict=True):
        assert abs(w.center[2] - g.center[2]) < 0.08  # camera heights above the floor
    assert abs(np.nanmedian(P[..., 15:17, 2]) - 0.095) < 0.03  # ankles 9.5 cm above it
    assert "--person-height" in frame.scale_from


@pytest.mark.slow
def test_refine_moves_a_shifted_camera_back(synthetic):
    cams, X, obs = synthetic
    moved = list(cams)
    c = cams[3]
    moved[3] = Camera(c.name, c.K, c.dist, c.R, c.t + [0.06, 0.03, -0.04], c.width, c.height)
    res = refine_calibration(moved, obs, thr_px=20.0)
    centre, rot, s = rig_errors(res.cameras, cams)
    assert centre.max() < 0.02 and rot.max() < 0.3
    assert np.median(res.bundle.errors_after) < np.median(res.bundle.errors_before)


@pytest.mark.slow
def test_left_out_joints_are_measured_with_the_adjusted_cameras(synthetic):
    """The nose and shoulders (3 of 17 keypoints) are not adjusted; their errors after are
    against points triangulated with the adjusted cameras, not their stale first points
    (which put the 90th percentile at 8-9 px here)."""
    cams, X, obs = synthetic
    moved = list(cams)
    c = cams[3]
    moved[3] = Camera(c.name, c.K, c.dist, c.R, c.t + [0.25, 0.1, -0.15], c.width, c.height)
    res = refine_calibration(moved, obs, thr_px=20.0)
    for v in range(4):
        e = res.bundle.errors_after[res.bundle.view == v]
        assert np.percentile(e, 90) < 3.5, (v, np.percentile(e, [50, 90]))


def biased_shoulders(obs, px=25.0, seed=5):
    """obs with each view's shoulders moved by its own offset (px pixels): a bias of the
    detector that depends on the side the person is seen from."""
    rng = np.random.default_rng(seed)
    xy = obs.xy.copy()
    for v in range(len(obs.names)):
        a = rng.uniform(0, 2 * np.pi, 2)
        xy[v, :, :, 5:7] += px * np.stack([np.cos(a), np.sin(a)], -1)
    return Observations(obs.names, xy, obs.conf)


@pytest.mark.slow
def test_shoulders_are_left_out_by_default(synthetic):
    cams, X, obs = synthetic
    biased = biased_shoulders(obs)
    default = refine_calibration(cams, biased, thr_px=20.0)
    every = refine_calibration(cams, biased, thr_px=20.0, levers=Levers(drop_joints=()))
    centre_d, rot_d, _ = rig_errors(default.cameras, cams)
    centre_e, rot_e, _ = rig_errors(every.cameras, cams)
    assert centre_d.max() < 0.015 and rot_d.max() < 0.25, (centre_d, rot_d)
    assert centre_e.max() > 1.5 * centre_d.max(), (centre_e, centre_d)


@pytest.mark.slow
def test_refine_intrinsics_corrects_a_focal_length(synthetic):
    cams, X, obs = synthetic
    wrong = list(cams)
    c = cams[1]
    K = c.K.copy()
    K[:2, :2] *= 1.04
    wrong[1] = Camera(c.name, K, c.dist, c.R, c.t, c.width, c.height)
    res = refine_calibration(wrong, obs, thr_px=20.0, refine_intrinsics=True)
    assert abs(res.cameras[1].K[0, 0] / c.K[0, 0] - 1) < 0.01
    centre, rot, _ = rig_errors(res.cameras, cams)
    assert centre.max() < 0.02


@pytest.mark.slow
def test_refine_reaches_the_same_rig_from_two_starts(synthetic):
    """The people are paired again with each round's rig: from the true rig and from a rig
    with a camera 25 cm off (whose first pairing differs), the same optimum; both scored
    on the same people, the same errors; errors before are the input's, one per
    observation."""
    cams, X, obs = synthetic
    moved = list(cams)
    c = cams[2]
    moved[2] = Camera(c.name, c.K, c.dist, c.R, c.t + [0.2, -0.1, 0.1], c.width, c.height)
    a = refine_calibration(cams, obs)
    b = refine_calibration(moved, obs)
    deg, rel = rig_change(a.cameras, b.cameras)
    assert deg < 0.02 and rel < 1e-3, (deg, rel)
    assert len(b.bundle.errors_before) == len(b.bundle.errors_after) == len(b.bundle.view)
    assert np.median(b.bundle.errors_before) > 2 * np.median(b.bundle.errors_after)
    ea, eb, em = (score_rig(r, obs, a.people) for r in (a.cameras, b.cameras, moved))
    assert len(ea) == len(eb) == len(em)
    assert abs(np.median(ea) - np.median(eb)) < 0.02 * np.median(ea)
    assert np.median(em) > 1.5 * np.median(ea)


def test_refine_and_self_calibration_share_one_default_threshold():
    """The adjustment from Calib.qca.txt used 25 px, the self-calibration 1.2 % of the
    diagonal (26.5 px on the demo's 1088x1920 views): their errors were measured on
    different observations."""
    import inspect

    cams = rig4()
    assert inspect.signature(refine_calibration).parameters["thr_px"].default is None
    assert inspect.signature(self_calibrate).parameters["thr_px"].default is None
    assert default_threshold(cams) == pytest.approx(0.012 * np.hypot(1280, 960))


def test_floor_from_the_ankles_of_three_or_more_views():
    """A bystander seen by two cameras only, triangulated 30 cm below the floor (as on
    Pose2Sim's demos): the floor stays under the people seen by every camera; without the
    camera counts it sinks by the bystander's error."""
    cams = rig4()
    P = scene(60)
    P[:, 2, :, 2] -= 0.30
    support = np.full(P.shape[:3], 4)
    support[:, 2] = 2
    body = body_proportions()
    walkers = P[:, :2, 15:17, 2]  # their ankles' true heights above the floor
    for sup, off in ((support, 0.02), (None, None)):
        world, Pw, frame = to_world(cams, P, body, [1.75], support=sup)
        err = np.median(Pw[:, :2, 15:17, 2] / frame.scale - walkers)
        if off is None:
            assert err > 0.2, err  # the old floor: under the bystander's ankles
        else:
            assert abs(err) < off, err
            # the origin under the people, not pulled towards the bystander
            assert np.linalg.norm(np.nanmean(Pw[:, :2, 11:13, :2], axis=(0, 1, 2))) < 0.3


def test_too_few_frames(synthetic):
    cams, X, obs = synthetic
    short = Observations(obs.names, obs.xy[:, :5], obs.conf[:, :5])
    with pytest.raises(InputError, match="at least 10"):
        self_calibrate(cams, short)


@pytest.mark.slow
def test_camera_that_shares_no_people_is_named(synthetic):
    cams, X, obs = synthetic
    conf = obs.conf.copy()
    xy = obs.xy.copy()
    rng = np.random.default_rng(5)
    # cam04 sees someone else entirely: random people, unrelated to the others
    xy[3] = rng.uniform(100, 900, xy[3].shape)
    bad = Observations(obs.names, xy, conf)
    with pytest.raises(InputError, match="cam04"):
        self_calibrate(cams, bad)


def test_camera_that_sees_nobody():
    cams = rig4()
    obs = observe(cams, scene(20))
    conf = obs.conf.copy()
    conf[1] = 0
    with pytest.raises(InputError, match="cam02.*sees no person"):
        self_calibrate(cams, Observations(obs.names, obs.xy, conf))


def test_degenerate_points_are_refused():
    rng = np.random.default_rng(0)
    planar = np.column_stack([rng.normal(size=(200, 2)), np.zeros(200)])
    with pytest.raises(InputError, match="plane"):
        _check_spread(planar)
    line = np.outer(rng.normal(size=200), [1.0, 2.0, 0.5])
    with pytest.raises(InputError, match="line"):
        _check_spread(line)


def test_views_without_intrinsics_are_named():
    cams = rig4()[:3]
    assert [c.name for c in match_views(["cam01", "Cam_2", "3"], cams, "x")] == [
        "cam01",
        "cam02",
        "cam03",
    ]
    with pytest.raises(CalibrationError, match="cam09"):
        match_views(["cam01", "cam09"], cams, "intr.toml")


def _write_keypoints(obs, root):
    for v, name in enumerate(obs.names):
        for f in range(obs.conf.shape[1]):
            people = []
            for p in range(obs.conf.shape[2]):
                if obs.conf[v, f, p].sum() > 0:
                    kp = np.zeros((23, 3))
                    kp[:17, :2] = obs.xy[v, f, p]
                    kp[:17, 2] = obs.conf[v, f, p]
                    people.append(Person2D(kp))
            write_openpose_frame(root / name / openpose_name(name, f), people, "coco23")


@pytest.mark.slow
def test_cli_extrinsics_and_refine(tmp_path, synthetic, capsys):
    cams, X, obs = synthetic
    _write_keypoints(obs, tmp_path / "kp")
    intr = [Camera(c.name, c.K, c.dist, np.eye(3), np.zeros(3), c.width, c.height) for c in cams]
    from closecap.calib import write_calibration

    write_calibration(intr, tmp_path / "intr.toml")
    out = tmp_path / "ext.toml"
    args = ["--keypoints", str(tmp_path / "kp"), "--intrinsics", str(tmp_path / "intr.toml")]
    assert (
        cli.main(["calib", "extrinsics", *args, "--out", str(out), "--person-height", "1.8,1.62"])
        == 0
    )
    text = capsys.readouterr().out
    assert "scale from --person-height" in text and "cam04" in text
    centre, rot, s = rig_errors(read_calibration(out), cams)
    assert centre.max() < 0.01 and abs(s - 1) < 0.03
    refined = tmp_path / "refined.toml"
    rargs = ["--calib", str(out), "--keypoints", str(tmp_path / "kp"), "--out", str(refined)]
    assert cli.main(["calib", "refine", *rargs]) == 0
    assert "centre shift" in capsys.readouterr().out
    centre2, _, _ = rig_errors(read_calibration(refined), cams)
    assert centre2.max() < 0.01
    # bad input: one line, exit 2, nothing written
    bad = tmp_path / "bad.toml"
    few = ["--frames", "0:5"]
    assert cli.main(["calib", "extrinsics", *args, *few, "--out", str(bad)]) == 2
    assert not bad.exists()


@pytest.mark.needs_data
@pytest.mark.slow
def test_demo_multiperson_from_yolo_keypoints(tmp_path):
    """Demo_MultiPerson: intrinsics from Calib.qca.txt, poses from the people seen by the
    default detector on every second of the first 100 frames. The result is the optimum
    an adjustment of these keypoints reaches from Calib.qca.txt itself (on all 100 frames
    about 5 cm mean, 8 cm and 2.5 degrees at worst from the Qualisys rig; see
    BENCHMARKS.md)."""
    calib = DEMO / "calibration" / "Calib.qca.txt"
    if not calib.exists():
        pytest.skip("demo data not available")
    pytest.importorskip("onnxruntime")
    from closecap.commands.calibrate import load_observations
    from closecap.detect import DetectConfig, create_detector
    from closecap.detect.runner import detect_views
    from closecap.io.frames import find_view_paths

    try:
        detector = create_detector("onnx", None, DetectConfig())
    except Exception as err:  # no exported weights on this machine
        pytest.skip(f"no detector: {err}")
    names, paths = find_view_paths(DEMO / "videos")
    out = tmp_path / "kp"
    detect_views(paths, detector, out, names=names, progress=False, frames=range(0, 100, 2))
    obs = load_observations(out, None)
    ref = read_calibration(calib)
    cams = match_views(obs.names, ref, calib)
    res = self_calibrate(cams, obs)
    centre, rot, _ = rig_errors(res.cameras, cams)
    assert centre.mean() < 0.12 and centre.max() < 0.18, centre
    assert rot.max() < 4.5, rot
    fixed = refine_calibration(cams, obs)  # the same optimum from the reference
    assert np.median(res.bundle.errors_after) <= 1.1 * np.median(fixed.bundle.errors_after)


def test_one_blas_thread_sets_and_restores():
    import ctypes

    from closecap.commands.calibrate import one_blas_thread

    libs = set()
    with open("/proc/self/maps") as fh:
        libs = {line.split()[-1] for line in fh if "openblas64_" in line.lower()}
    if not libs:
        pytest.skip("NumPy without a bundled OpenBLAS here")
    get = getattr(ctypes.CDLL(sorted(libs)[0]), "scipy_openblas_get_num_threads64_", None)
    if get is None:
        pytest.skip("unknown OpenBLAS build")
    before = get()
    with one_blas_thread():
        assert get() == 1
        assert np.allclose(np.eye(3) @ np.ones(3), 1)
    assert get() == before
