import numpy as np
from test_fit_support import stick_body_model

from closecap.fit.collision import (
    SPHERE_NAMES,
    SPHERE_RADII,
    SPHERE_WEIGHTS,
    collision_rows,
    model_radii,
    sphere_centres,
)


def _body(shift):
    model = stick_body_model()
    kp = model.keypoints(
        np.zeros((1, 72)), np.zeros((1, 4)), np.zeros((1, 3)), np.asarray(shift, float)[None]
    )
    return kp


def test_sphere_centres_are_convex_combinations_of_keypoints():
    np.testing.assert_allclose(SPHERE_WEIGHTS.sum(1), 1.0)  # affine: moves with the body
    hands = ["hand" in n for n in SPHERE_NAMES]
    assert (SPHERE_WEIGHTS[~np.array(hands)] >= 0).all()  # convex except the hands
    kp = _body([0, 0, 0])
    c = sphere_centres(kp)[0]
    assert c.shape == (len(SPHERE_RADII), 3)
    assert c[:, 2].min() > -0.05 and c[:, 2].max() < 1.8  # on the body, feet to head


def test_far_bodies_give_no_rows_and_overlap_is_measured():
    a, b = _body([0, 0, 0]), _body([3.0, 0, 0])
    P = 5
    d = np.zeros((1, 23, 3, P))
    ca, dca = sphere_centres(a, d)
    cb, dcb = sphere_centres(b, d)
    r, Ja, Jb = collision_rows(ca[0], dca[0], cb[0], dcb[0], weight=1.0)
    assert r.size == 0 and Ja.shape == (0, P)
    # the same body shifted by 5 cm overlaps itself almost everywhere
    c2 = sphere_centres(_body([0.05, 0, 0]))[0]
    r, _, _ = collision_rows(ca[0], dca[0], c2, dcb[0], weight=4.0)
    assert r.size >= len(SPHERE_RADII)
    assert r.max() >= 2.0 * (2 * SPHERE_RADII.max() - 0.05) - 1e-9


def test_collision_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    ca = sphere_centres(_body([0, 0, 0]))[0]
    cb = sphere_centres(_body([0.1234, 0.0517, 0.0071]))[0]
    P = 4
    dca = rng.normal(size=(len(ca), 3, P))
    dcb = rng.normal(size=(len(cb), 3, P))
    r, Ja, Jb = collision_rows(ca, dca, cb, dcb, weight=9.0)
    h = 1e-7
    for p in range(P):
        rp, _, _ = collision_rows(ca + h * dca[..., p], dca, cb, dcb, weight=9.0)
        rm, _, _ = collision_rows(ca - h * dca[..., p], dca, cb, dcb, weight=9.0)
        np.testing.assert_allclose(Ja[:, p], (rp - rm) / (2 * h), atol=1e-5)
        rp, _, _ = collision_rows(ca, dca, cb + h * dcb[..., p], dcb, weight=9.0)
        rm, _, _ = collision_rows(ca, dca, cb - h * dcb[..., p], dcb, weight=9.0)
        np.testing.assert_allclose(Jb[:, p], (rp - rm) / (2 * h), atol=1e-5)


def test_model_radii_stay_inside_bounds():
    radii = model_radii(stick_body_model())
    assert radii.shape == SPHERE_RADII.shape
    assert np.all(radii <= SPHERE_RADII + 1e-12)
    assert np.all(radii >= 0.6 * SPHERE_RADII - 1e-12)
