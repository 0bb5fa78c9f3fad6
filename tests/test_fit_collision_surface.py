"""The surface interpenetration proxy (closecap.fit.contact) and GT separation."""

import numpy as np
import pytest
from test_fit_support import stick_body_model

from closecap.body import load_body_model
from closecap.eval.penetration import penetration_depths, vertex_normals
from closecap.fit import contact, interpenetration
from closecap.fit.config import ContactConfig, FitConfig, Stage, TemporalConfig
from closecap.fit.contact_resolve import SeparationConfig, separate_bodies
from closecap.fit.problem import FitProblem, Unit


@pytest.fixture(scope="module")
def model():
    return load_body_model("default")


@pytest.fixture(scope="module")
def proxy(model):
    return contact.surface_proxy(model, 400)


def _params(model, rng, n=2, scale=0.3):
    J, nb = model.num_joints, model.num_betas
    poses = rng.normal(0, scale, (n, J * 3))
    poses[:, :3] = 0
    return poses, rng.normal(0, 1, (n, nb)), rng.normal(0, 0.5, (n, 3)), rng.normal(0, 1, (n, 3))


def _face_to_face(model, gap):
    """Two rest-pose bodies facing each other (the default model faces -y), pelvis
    ``gap`` metres apart on y."""
    J, nb = model.num_joints, model.num_betas
    poses = np.zeros((2, J * 3))
    betas = np.zeros((2, nb))
    Rh = np.array([[0, 0, 0.0], [0, 0, np.pi]])
    Th = np.array([[0, 0, 0.0], [0, -gap, 0.0]])
    return poses, betas, Rh, Th


def test_proxy_is_the_outer_skin_and_cached(model, proxy):
    assert proxy.num_samples == 400
    assert contact.surface_proxy(model, 400) is proxy
    outer = contact.outer_vertices(model.faces, model.num_vertices)
    # the default mesh has eyes and teeth as separate parts: they are left out
    assert 0.9 * model.num_vertices < len(outer) < model.num_vertices
    assert np.isin(proxy.index, outer).all()
    # farthest-point sampling spreads the samples: no two closer than 1 cm
    from scipy.spatial import cKDTree

    d, _ = cKDTree(proxy.rest).query(proxy.rest, k=2)
    assert d[:, 1].min() > 0.01


def test_posed_samples_are_the_skinned_vertices(model, proxy):
    rng = np.random.default_rng(0)
    poses, betas, Rh, Th = _params(model, rng)
    posed = contact.pose_surface(proxy, poses, betas, Rh, Th)
    out = model.forward(poses, betas, Rh, Th)
    np.testing.assert_allclose(posed.points, out.vertices[:, proxy.index], atol=1e-12)
    n = vertex_normals(out.vertices[1], model.faces)[proxy.index]
    cos = np.einsum("ij,ij->i", n, posed.normals[1])
    np.testing.assert_allclose(np.linalg.norm(posed.normals, axis=-1), 1.0)
    assert np.median(cos) > 0.99 and np.mean(cos > 0.9) > 0.9
    # normals of a few samples alone are those of the full set
    idx = np.array([5, 0, 77])
    np.testing.assert_allclose(
        contact.pose_surface(proxy, poses, betas, Rh, Th).normals_of(1, idx),
        posed.normals[1, idx],
        atol=1e-15,
    )
    # the shaped samples are remembered per betas: the same shapes in a new pose, and
    # other betas give other shapes
    again = contact.pose_surface(proxy, poses + 0.1, betas, Rh, Th)
    assert again.shaped is posed.shaped and not again.shaped.flags.writeable
    other = contact.pose_surface(proxy, poses, betas + 0.5, Rh, Th)
    np.testing.assert_allclose(
        other.points, model.forward(poses, betas + 0.5, Rh, Th).vertices[:, proxy.index], atol=1e-12
    )


def test_surface_jacobian_matches_finite_differences(model, proxy):
    rng = np.random.default_rng(1)
    poses, betas, Rh, Th = _params(model, rng)
    J, nb = model.num_joints, model.num_betas
    idx = np.array([0, 7, 150, 399])
    posed = contact.pose_surface(proxy, poses, betas, Rh, Th)
    G = contact.surface_jacobian(proxy, posed, 1, idx)
    x = np.concatenate([poses[1], betas[1], Rh[1], Th[1]])

    def f(z):
        return contact.pose_surface(
            proxy, z[: J * 3], z[J * 3 : J * 3 + nb], z[J * 3 + nb : J * 3 + nb + 3], z[-3:]
        ).points[0, idx]

    h = 1e-6
    fd = np.stack([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(len(x))], -1)
    np.testing.assert_allclose(G, fd, atol=1e-8)
    G0 = contact.surface_jacobian(proxy, posed, 1, idx, betas=False)
    assert not G0[..., J * 3 : J * 3 + nb].any()
    np.testing.assert_allclose(
        np.delete(G0, np.s_[J * 3 : J * 3 + nb], -1), np.delete(G, np.s_[J * 3 : J * 3 + nb], -1)
    )


def test_find_contacts_on_a_sphere():
    rng = np.random.default_rng(2)
    nb = rng.normal(size=(2000, 3))
    nb /= np.linalg.norm(nb, axis=1, keepdims=True)
    pb = 0.1 * nb  # a 10 cm ball, outward normals
    pa = np.array([[0.0, 0, 0.095], [0, 0, 0.105], [0.08, 0, 0.0], [0.3, 0, 0]])
    c = contact.find_contacts(pa, pb, nb, max_depth=0.08)
    assert list(c.i) == [0, 2]
    np.testing.assert_allclose(c.depth, [0.005, 0.02], atol=2e-3)
    assert np.allclose(contact.find_contacts(pa, pb, nb, margin=0.01).i, [0, 1, 2])
    # a surface facing the same way as the ball's (the far side of a thin part) is ignored
    na = np.array([[0, 0, 1.0], [0, 0, 1], [-1, 0, 0], [1, 0, 0]])
    assert list(contact.find_contacts(pa, pb, nb, na=na).i) == [2]


def test_contact_rows_jacobians_match_finite_differences(model, proxy):
    poses, betas, Rh, Th = _face_to_face(model, 0.12)
    rng = np.random.default_rng(3)
    poses[:, 3:] = rng.normal(0, 0.1, (2, poses.shape[1] - 3))
    posed = contact.pose_surface(proxy, poses, betas, Rh, Th)
    r, Ja, Jb = contact.contact_rows(proxy, posed, 0, 1, weight=4.0)
    assert r.size > 10 and (r > 0).all()
    J, nb = model.num_joints, model.num_betas
    a_in_b = contact.find_contacts(
        posed.points[0], posed.points[1], posed.normals[1], na=posed.normals[0]
    )
    na = len(a_in_b.i)
    assert 0 < na < r.size

    def rows(pp, bb, rh, th):
        ps = contact.pose_surface(proxy, pp, bb, rh, th)
        return contact.contact_rows(proxy, ps, 0, 1, weight=4.0)[0]

    h = 1e-7
    P = np.concatenate([poses, betas, Rh, Th], axis=1)
    cols = (
        list(range(3, 12))
        + list(range(J * 3, J * 3 + nb))
        + list(range(P.shape[1] - 6, P.shape[1]))
    )
    for who, Jw in ((0, Ja), (1, Jb)):
        # exact where the normal does not move: translations (all rows), and the body's
        # own points against the other's fixed normals (its "in the other" rows)
        own = slice(0, na) if who == 0 else slice(na, None)
        for c in cols:
            Pp, Pm = P.copy(), P.copy()
            Pp[who, c] += h
            Pm[who, c] -= h
            args_p = (Pp[:, : J * 3], Pp[:, J * 3 : J * 3 + nb], Pp[:, -6:-3], Pp[:, -3:])
            args_m = (Pm[:, : J * 3], Pm[:, J * 3 : J * 3 + nb], Pm[:, -6:-3], Pm[:, -3:])
            rp, rm = rows(*args_p), rows(*args_m)
            assert rp.shape == r.shape and rm.shape == r.shape
            fd = (rp - rm) / (2 * h)
            sel = slice(None) if c >= P.shape[1] - 3 else own
            np.testing.assert_allclose(Jw[sel, c], fd[sel], atol=1e-5)


def test_problem_uses_the_surface_and_its_gradient(model, monkeypatch):
    """FitProblem: surface rows for a meshed model (gradient in Th = d cost), none apart."""
    rig = None  # no data term in this stage
    poses, betas, Rh, Th = _face_to_face(model, 0.15)
    K = 23
    units = [
        Unit(p, 0, np.zeros((0, K, 2)), np.zeros((0, K)), np.zeros(0), betas[p]) for p in range(2)
    ]
    cfg = FitConfig(temporal=TemporalConfig(pose_weight=0.0, trans_weight=0.0))
    stage = Stage(0.0, 0.0, data_weight=0.0)

    prob = FitProblem(model, rig, None, units, cfg, pairs=[(0, 1)])
    term = prob.term("collision")
    assert isinstance(term, interpenetration.SurfaceContacts)
    x = prob.pack(poses[:, 3:], Rh, Th)
    cost, H, g = prob.evaluate(x, stage)
    assert cost > 0
    D = prob.D
    h = 1e-7
    scale = np.abs(g).max()
    assert scale > 1.0
    for u in range(2):
        for c in range(3):
            i = u * prob.block + D + 3 + c
            xp, xm = x.copy(), x.copy()
            xp[i] += h
            xm[i] -= h
            fd = (prob.evaluate(xp, stage)[0] - prob.evaluate(xm, stage)[0]) / (2 * h)
            assert abs(fd - g[i]) <= 1e-5 * scale
    # elsewhere the rows are the linearisation's, hinge applied: r = r0 + J dx
    apart = prob.pack(poses[:, 3:], Rh, Th + np.array([[0, 0, 0], [0, -0.08, 0]]))
    c_lin = prob.evaluate(apart, stage)[0]
    for z in (x, apart):  # the cost alone (no normal equations) is the same
        assert prob.cost(z, stage) == pytest.approx(prob.evaluate(z, stage)[0], rel=1e-12)
    ((r0, Ja, Jb, _),) = term.contact_rows([(0, 1)], x)
    local = prob.local
    r = r0 + Ja @ (local(apart, 0) - local(x, 0)) + Jb @ (local(apart, 1) - local(x, 1))
    np.testing.assert_allclose(c_lin, 0.5 * np.sum(np.maximum(r, 0) ** 2), rtol=1e-9)
    # with several linearisations allowed, a move beyond the slack finds the contacts
    # again: the cost of a fresh problem there
    monkeypatch.setattr(interpenetration, "MAX_LINEARISATIONS", 3)
    relin = FitProblem(model, rig, None, units, cfg, pairs=[(0, 1)])
    relin.evaluate(x, stage)
    fresh = FitProblem(model, rig, None, units, cfg, pairs=[(0, 1)])
    np.testing.assert_allclose(
        relin.evaluate(apart, stage)[0], fresh.evaluate(apart, stage)[0], rtol=1e-12
    )
    assert len(relin.term("collision").linearisations) == 2
    # 3 m apart: gated out
    far = prob.pack(poses[:, 3:], Rh, Th + np.array([[0, 0, 0], [0, -3.0, 0]]))
    cost, H, g = prob.evaluate(far, stage)
    assert cost == 0.0 and not g.any()
    # sphere proxy on request, and for meshless models
    spheres = FitConfig(contact=ContactConfig(proxy="spheres"))
    sphere_term = FitProblem(model, rig, None, units, spheres, pairs=[(0, 1)]).term("collision")
    assert isinstance(sphere_term, interpenetration.SphereCollisions)
    assert not contact.has_surface(stick_body_model())


@pytest.mark.slow
def test_separate_bodies_pushes_the_surface_out(model):
    poses, betas, Rh, Th = _face_to_face(model, 0.22)
    before = model.forward(poses, betas, Rh, Th).vertices
    d0 = penetration_depths(before[0][::40], before[1], model.faces)
    assert d0.max() > 0.02  # the bellies overlap
    cfg = SeparationConfig(samples=1000, iterations=20)
    res = separate_bodies(model, poses, betas, Rh, Th, cfg)
    assert res.depth_before > 0.02 and res.depth_after < 0.003
    after = model.forward(res.poses, betas, res.Rh, res.Th).vertices
    d1 = penetration_depths(after[0][::40], after[1], model.faces)
    assert d1.max() < 0.25 * d0.max()
    # the bodies moved apart about as far as needed, not more
    assert res.keypoint_motion.max() < 0.1
    np.testing.assert_allclose(res.poses[:, :3], 0.0)
    # nothing to do apart
    far = separate_bodies(model, poses, betas, Rh, Th + np.array([[0, 0, 0], [0, -2, 0]]), cfg)
    assert far.iterations == 0 and far.depth_before == 0.0
    assert far.keypoint_motion.max() == 0.0


def test_config_rejects_unknown_proxy():
    from closecap.errors import CloseCapError

    with pytest.raises(CloseCapError):
        FitConfig(contact=ContactConfig(proxy="boxes"))


def test_proxy_with_pose_correctives_follows_the_mesh():
    """SMPL-layout files carry posedirs: the posed samples include them."""
    from closecap.body import build_model
    from closecap.eval.toybody import _arrays

    arr = dict(_arrays())
    rng = np.random.default_rng(5)
    nv, nj = len(arr["v_template"]), len(arr["kintree_table"][0])
    arr["posedirs"] = rng.normal(0, 0.01, (nv, 3, (nj - 1) * 9))
    toy = build_model(arr, name="toy-correctives")
    assert toy.posedirs is not None and contact.has_surface(toy)
    proxy = contact.surface_proxy(toy, 100)
    poses, betas, Rh, Th = _params(toy, rng)
    posed = contact.pose_surface(proxy, poses, betas, Rh, Th)
    out = toy.forward(poses, betas, Rh, Th)
    np.testing.assert_allclose(posed.points, out.vertices[:, proxy.index], atol=1e-12)


def test_surface_rows_with_free_shapes_and_three_people(model):
    """The general scatter of the linearised rows (shape columns, non-adjacent pairs) gives
    the same normal equations as the two-block fast path, and H, g stay those of the cost."""
    poses, betas, Rh, Th = _face_to_face(model, 0.15)
    K = 23
    # a third person far away makes the pairs (0, 1), (0, 2), (1, 2): only (0, 1) touches
    poses = np.concatenate([poses, poses[:1]])
    Rh = np.concatenate([Rh, Rh[:1]])
    Th = np.concatenate([Th, Th[:1] + [3.0, 0, 0]])
    cfg = FitConfig(temporal=TemporalConfig(pose_weight=0.0, trans_weight=0.0))
    stage = Stage(0.0, 0.0, data_weight=0.0)

    def problem(order, free):
        units = [
            Unit(
                p,
                0,
                np.zeros((0, K, 2)),
                np.zeros((0, K)),
                np.zeros(0),
                betas[0],
                shape_group=0 if free else None,
            )
            for p in order
        ]
        pairs = [(0, 1), (0, 2), (1, 2)]
        return FitProblem(model, None, None, units, cfg, num_shape_groups=int(free), pairs=pairs)

    fast = problem([0, 1, 2], False)  # the touching pair is adjacent: fast path
    slow = problem([0, 2, 1], False)  # ... now it is the pair (0, 2): general path
    x = fast.pack(poses[:, 3:], Rh, Th)
    perm = [0, 2, 1]
    xs = slow.pack(poses[perm, 3:], Rh[perm], Th[perm])
    cf, Hf, gf = fast.evaluate(x, stage)
    cs, Hs, gs = slow.evaluate(xs, stage)
    assert cf > 0 and cs == pytest.approx(cf, rel=1e-12)
    k = fast.block
    idx = np.concatenate([np.arange(u * k, (u + 1) * k) for u in perm])
    np.testing.assert_allclose(Hs, Hf[np.ix_(idx, idx)], rtol=1e-9, atol=1e-9 * np.abs(Hf).max())
    np.testing.assert_allclose(gs, gf[idx], rtol=1e-9, atol=1e-9 * np.abs(gf).max())
    # free shapes: beta columns present (general path); the pose/translation part agrees
    free = problem([0, 1, 2], True)
    xb = free.pack(poses[:, 3:], Rh, Th, betas[:1])
    cb, Hb, gb = free.evaluate(xb, stage)
    assert cb == pytest.approx(cf, rel=1e-12)
    n = 3 * k
    np.testing.assert_allclose(gb[:n], gf, rtol=1e-9, atol=1e-9 * np.abs(gf).max())
    np.testing.assert_allclose(Hb[:n, :n], Hf, rtol=1e-9, atol=1e-9 * np.abs(Hf).max())
    assert np.abs(Hb[n:, :n]).max() > 0  # the shape is coupled to the contact
    assert free.cost(xb, stage) == pytest.approx(cb, rel=1e-12)
