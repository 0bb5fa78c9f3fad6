"""The interpenetration terms of the fit (beyond the paper): one per proxy, both
:class:`closecap.fit.energy.EnergyTerm`.

Units ``a``, ``b`` of a coupled pair (two people of one frame) whose keypoint boxes,
grown by ``GATE_M``, are disjoint cost nothing. Otherwise :class:`SurfaceContacts` (the
default, for models with a mesh) gives a row ``sqrt(w) depth`` per surface point of one
body inside the other (:mod:`closecap.fit.contact`) and :class:`SphereCollisions` a row
``sqrt(w) overlap`` per overlapping pair of the spheres on the keypoints
(:mod:`closecap.fit.collision`); w is ``ContactConfig.weight``, per squared metre.
"""

from __future__ import annotations

import numpy as np

from closecap.body import BodyModel
from closecap.fit import collision, contact
from closecap.fit.config import ContactConfig, Stage
from closecap.fit.energy import Layout, NormalEquations, Point

GATE_M = 0.25  # metres: the body surface lies within this of its keypoints' box
CONTACT_BAND_M = 0.05  # metres: surface points this far outside the other body are linearised
RELINEARISE_M = 0.05  # metres of relative keypoint motion after which contacts are refound
NEAR_M = 0.35  # metres: keypoint pairs farther apart than this may move more
# Linearisations of the surface rows per problem (then the nearest is reused): more follow
# large steps better, each costs a contact search (docs/fitting.md).
MAX_LINEARISATIONS = 1


def meeting_pairs(X: np.ndarray, pairs, pad: float) -> list[tuple[int, int]]:
    """The pairs (a, b) whose keypoint boxes (of X (B, K, 3)), each grown by ``pad``,
    overlap."""
    lo = (X.min(1) - pad).tolist()
    hi = (X.max(1) + pad).tolist()
    return [
        (a, b)
        for a, b in pairs
        if all(
            la <= hb and lb <= ha for la, ha, lb, hb in zip(lo[a], hi[a], lo[b], hi[b], strict=True)
        )
    ]


class SphereCollisions:
    """Sphere proxy: rows of :func:`closecap.fit.collision.collision_rows` per meeting
    pair; radii (S,) sphere radii (None: :data:`closecap.fit.collision.SPHERE_RADII`)."""

    name = "collision"

    def __init__(self, pairs, config: ContactConfig, radii: np.ndarray | None = None):
        self.pairs, self.config, self.radii = list(pairs), config, radii

    def weight(self, stage: Stage) -> float:
        return self.config.weight

    def add(self, at: Point, weight: float, ne: NormalEquations | None) -> float:
        cost = 0.0
        pairs = meeting_pairs(at.X, self.pairs, GATE_M)
        if not pairs:
            return cost
        if ne is None:
            centres = collision.sphere_centres(at.X)
            for a, b in pairs:
                over = collision.overlap_pairs(
                    centres[a], centres[b], self.config.margin, self.radii
                )[2]
                cost += 0.5 * weight * float(over @ over)
            return cost
        centres, dcentres = collision.sphere_centres(at.X, at.dX)
        for a, b in pairs:
            r, Ja, Jb = collision.collision_rows(
                centres[a],
                dcentres[a],
                centres[b],
                dcentres[b],
                weight,
                self.config.margin,
                self.radii,
            )
            cost += ne.add_pair(a, b, r, Ja, Jb)
        return cost


class SurfaceContacts:
    """Surface proxy, rows linearised: the contacts (and the points up to
    CONTACT_BAND_M outside the other body) and their Jacobians are found at a point x0
    and reused as ``r = r0 + J (x - x0)`` with the hinge applied. With
    MAX_LINEARISATIONS > 1 they are found again once an offset between a keypoint of one
    person and one of the other changed by more than RELINEARISE_M (or, for keypoints
    farther apart than NEAR_M, by more than their distance minus NEAR_M); by default once
    per problem (one warm-start frame). The rows' weight is ``config.weight``."""

    name = "collision"

    def __init__(self, model: BodyModel, layout: Layout, pairs, config: ContactConfig):
        self.model, self.layout, self.pairs, self.config = model, layout, list(pairs), config
        # the last few linearisations (x0, pairs, rows, relative keypoints, slack): a
        # rejected far trial step must not evict the one the solver comes back to
        self.linearisations: list[tuple] = []

    def weight(self, stage: Stage) -> float:
        return self.config.weight

    def add(self, at: Point, weight: float, ne: NormalEquations | None) -> float:
        pairs = meeting_pairs(at.X, self.pairs, GATE_M)
        if not pairs:
            return 0.0
        x = at.x
        lins = [lin for lin in self.linearisations if lin[1] == pairs]
        if len(lins) == 1 and MAX_LINEARISATIONS == 1:
            return self._linear_rows(pairs, x, lins[0], ne)  # the common case: no checks
        rel = np.stack([at.X[a][:, None] - at.X[b][None] for a, b in pairs])
        moved = [
            np.max(np.linalg.norm(rel - lin[3], axis=-1) - lin[4], initial=0.0) for lin in lins
        ]
        k = int(np.argmin(moved)) if moved else -1
        if k < 0 or (moved[k] > 0 and len(lins) < MAX_LINEARISATIONS):
            slack = np.maximum(np.linalg.norm(rel, axis=-1) - NEAR_M, RELINEARISE_M)
            new = (np.array(x, copy=True), pairs, self.contact_rows(pairs, x), rel, slack)
            self.linearisations = lins = [new] + lins
            k = 0
        return self._linear_rows(pairs, x, lins[k], ne)

    def _linear_rows(self, pairs, x, lin, ne: NormalEquations | None) -> float:
        """Add the linearised rows of ``lin`` at x (hinge applied; ne None: none); returns
        the cost."""
        x0, _, rows, _, _ = lin
        L = self.layout
        cost = 0.0
        for (a, b), (r0, Ja, Jb, products) in zip(pairs, rows, strict=True):
            if r0.size == 0:
                continue
            if b == a + 1 and L.P == L.block:
                # adjacent blocks, no shape columns: one Jacobian over both (the common
                # case of two people), one product, one block of H
                cost += self._adjacent_rows(a, x, x0, r0, Ja, Jb, products, ne)
                continue
            r = r0 + Ja @ (L.local(x, a) - L.local(x0, a)) + Jb @ (L.local(x, b) - L.local(x0, b))
            on = r > 0
            if not on.any():
                continue
            ro = r[on]
            cost += 0.5 * float(ro @ ro)
            if ne is None:  # the cost only
                continue
            key = on.tobytes()
            if key not in products:  # J^T J of an active set: the same over most steps
                ja, jb = Ja[on], Jb[on]
                products[key] = (ja, jb, ja.T @ ja, jb.T @ jb, ja.T @ jb)
            ja, jb, Haa, Hbb, Hab = products[key]
            ne.scatter(a, a, Haa, ja.T @ ro)
            ne.scatter(b, b, Hbb, jb.T @ ro)
            ne.scatter(a, b, Hab, None)
            ne.scatter(b, a, Hab.T, None)
        return cost

    def _adjacent_rows(self, a, x, x0, r0, Ja, Jb, products, ne) -> float:
        """:meth:`_linear_rows` of the pair (a, a + 1) when the local columns are the blocks:
        rows r = r0 + [Ja Jb] (x - x0) over the two blocks; returns the cost."""
        s = slice(a * self.layout.block, (a + 2) * self.layout.block)
        jab = products.get("jab")
        if jab is None:
            jab = products["jab"] = np.hstack([Ja, Jb])
        r = r0 + jab @ (x[s] - x0[s])
        on = r > 0
        if not on.any():
            return 0.0
        ro = r[on]
        if ne is not None:
            key = on.tobytes()
            if key not in products:  # J^T J of an active set: the same over most steps
                j = jab[on]
                products[key] = (j, j.T @ j)
            j, jtj = products[key]
            H, g = ne.full()
            H[s, s] += jtj
            g[s] += j.T @ ro
        return 0.5 * float(ro @ ro)

    def contact_rows(self, pairs, x):
        """(r, Ja, Jb, {}) per pair at x in local columns, band rows included (r <= 0); the
        dict caches normal-equation products per active set."""
        cfg, L = self.config, self.layout
        proxy = contact.surface_proxy(self.model, cfg.samples)
        used = sorted({u for pair in pairs for u in pair})
        pose_body, betas, Rh, Th = L.unpack(x)
        poses = np.concatenate([np.zeros((len(used), 3)), pose_body[used]], axis=1)
        posed = contact.pose_surface(proxy, poses, betas[used], Rh[used], Th[used])
        slot = {u: k for k, u in enumerate(used)}
        out: list[tuple[np.ndarray, np.ndarray, np.ndarray, dict]] = []
        for a, b in pairs:
            r, Ja, Jb = contact.contact_rows(
                proxy,
                posed,
                slot[a],
                slot[b],
                cfg.weight,
                cfg.margin,
                cfg.max_depth,
                betas_a=L.beta_slices[a] is not None,
                betas_b=L.beta_slices[b] is not None,
                band=CONTACT_BAND_M,
            )
            out.append((r, Ja[:, L.cols], Jb[:, L.cols], {}))
        return out


def collision_term(model: BodyModel, layout: Layout, pairs, config: ContactConfig, radii=None):
    """The interpenetration term of ``config.proxy`` ("surface" needs a model with a
    usable mesh, else spheres), or None without pairs or weight."""
    if not pairs or config.weight <= 0:
        return None
    if config.proxy == "surface" and contact.has_surface(model):
        return SurfaceContacts(model, layout, pairs, config)
    return SphereCollisions(pairs, config, radii)
