"""Self-contact of the workpiece outline: fold faces that meet press on each other.

Point-to-segment penalty, two-pass: every contact point (the 3 Gauss points of a quadratic
boundary edge, as for the dies) against the outline's chords (each P2 edge as its two
straight halves), half the penalty per pass so that two flat faces in contact see the die
contact's stiffness. Normal: g = (x_q - x_i) . n, n the chord's outward normal; the
energy 1/2 k w g^2 while g < 0, with its exact second derivative over the point's 3 nodes
and the chord's 2 (g d^2 g included). Friction: a tangential penalty on the relative slip
of the point against the chord since the last commit, returned onto |F_T| <= mu F_N, its
linearisation without the terms from the turning of the chord's tangent.

A pair counts only if the point and the chord lie more than EXCLUDE_ARC element sizes apart
along the outline (a face never contacts itself or its neighbours), their outward normals
oppose, and the point was not already deep behind the chord at the last commit (a thin neck
of material is not a contact). Outlines farther than ARM element sizes from themselves
(checked at each commit) skip the search entirely.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .quadrature import edge_shape, gauss3

EXCLUDE_ARC = 3.0  # pairs closer than this many element sizes along the outline: no contact
ARM = 1.5  # the search runs while some non-neighbouring pair is closer than this x size
REACH = 0.5  # a point deeper than this x size behind a chord is not touching it
COMMITTED_DEPTH = 0.1  # ... nor one this deep behind it at the last commit (a thin neck)


def _loop_arcs(edges, X):
    """Loop label and arc length (reference configuration) at the start of each edge, and
    each loop's perimeter, following the edges end to start."""
    start = {int(e[0]): k for k, e in enumerate(edges)}
    length = (np.hypot(*(X[edges[:, 1]] - X[edges[:, 0]]).T)
              + np.hypot(*(X[edges[:, 2]] - X[edges[:, 1]]).T))
    loop = np.full(len(edges), -1)
    arc = np.zeros(len(edges))
    perimeters = []
    for first in range(len(edges)):
        if loop[first] >= 0:
            continue
        k, s = first, 0.0
        while loop[k] < 0:
            loop[k], arc[k] = len(perimeters), s
            s += length[k]
            k = start.get(int(edges[k, 2]), first)
        perimeters.append(s)
    return loop, arc, length, np.array(perimeters)


class SelfContact:
    """Penalty contact of the outline with itself (see the module docstring)."""

    def __init__(self, edges, X, friction, k_normal, friction_ratio, size):
        self.edges = np.asarray(edges)
        xi, wq = gauss3()
        self.N, self.dN = edge_shape(xi)
        jac = np.hypot(*np.einsum("qa,bak->kbq", self.dN, X[self.edges]))
        self.weights = (jac * wq[None]).ravel()
        nb = len(self.edges)
        self.seg = np.concatenate([self.edges[:, [0, 1]], self.edges[:, [1, 2]]])
        self.seg_edge = np.concatenate([np.arange(nb), np.arange(nb)])
        loop, arc, length, self.perimeter = _loop_arcs(self.edges, X)
        self.point_loop = np.repeat(loop, 3)
        self.point_arc = (arc[:, None] + xi[None] * length[:, None]).ravel()
        self.seg_loop = loop[self.seg_edge]
        self.seg_arc = arc[self.seg_edge] + np.repeat([0.25, 0.75], nb) * length[self.seg_edge]
        self.mu = float(friction)
        self.kn = float(k_normal)
        self.kt = float(k_normal * friction_ratio)
        self.size = float(size)
        npts = len(self.weights)
        self.ft = np.zeros(npts)  # committed tangential force of each point
        self.seg_of = np.full(npts, -1)  # the chord it touched then
        self.max_penetration = 0.0  # largest committed penetration (m)
        self.active_commits = 0  # commits with some pair in contact
        self.armed = self.near(X)

    # ------------------------------------------------------------------------- geometry
    def points(self, x_nodes):
        return np.einsum("qa,bak->bqk", self.N, x_nodes[self.edges]).reshape(-1, 2)

    def point_normals(self, x_nodes):
        tan = np.einsum("qa,bak->bqk", self.dN, x_nodes[self.edges]).reshape(-1, 2)
        return np.column_stack([tan[:, 1], -tan[:, 0]]) / np.hypot(*tan.T)[:, None]

    def candidates(self, x_nodes, reach):
        """(point, chord) pairs within `reach` of each other, far enough apart along the
        outline, facing each other: arrays p, k, xi, g and the chord tangent, normal, length."""
        xq = self.points(x_nodes)
        a, b = x_nodes[self.seg[:, 0]], x_nodes[self.seg[:, 1]]
        t = b - a
        length = np.hypot(*t.T)
        half = 0.5 * float(length.max())
        m = cKDTree(xq).sparse_distance_matrix(cKDTree(0.5 * (a + b)), half + reach,
                                               output_type="ndarray")
        p, k = m["i"].astype(np.int64), m["j"].astype(np.int64)
        arc = np.abs(self.point_arc[p] - self.seg_arc[k])
        per = self.perimeter[self.point_loop[p]]
        arc = np.minimum(arc, per - arc)
        keep = (self.point_loop[p] != self.seg_loop[k]) | (arc > EXCLUDE_ARC * self.size)
        p, k = p[keep], k[keep]
        tau = t[k] / length[k, None]
        nrm = np.column_stack([tau[:, 1], -tau[:, 0]])
        r = xq[p] - a[k]
        xi = (r * tau).sum(1) / length[k]
        g = (r * nrm).sum(1)
        facing = (self.point_normals(x_nodes)[p] * nrm).sum(1) < 0.0
        ok = facing & (xi >= 0.0) & (xi <= 1.0) & (np.abs(g) < reach)
        return p[ok], k[ok], xi[ok], g[ok], tau[ok], nrm[ok], length[k[ok]]

    def near(self, x_nodes) -> bool:
        """Whether some non-neighbouring part of the outline is within ARM sizes of another."""
        return len(self.candidates(x_nodes, ARM * self.size)[0]) > 0

    def pairs(self, x_nodes, x_committed):
        """The nearest touching chord of each point (at most one per point), as candidates."""
        p, k, xi, g, tau, nrm, length = self.candidates(x_nodes, REACH * self.size)
        # the same pair at the last commit: a point already deep behind the chord is a neck
        xc = self.points(x_committed)[p] - x_committed[self.seg[k, 0]]
        tc = x_committed[self.seg[k, 1]] - x_committed[self.seg[k, 0]]
        gc = (xc[:, 0] * tc[:, 1] - xc[:, 1] * tc[:, 0]) / np.hypot(*tc.T)
        ok = gc > -COMMITTED_DEPTH * self.size
        p, k, xi, g, tau, nrm, length = (v[ok] for v in (p, k, xi, g, tau, nrm, length))
        order = np.lexsort((np.abs(g), p))
        first = order[np.r_[True, p[order][1:] != p[order][:-1]]] if len(order) else order
        return tuple(v[first] for v in (p, k, xi, g, tau, nrm, length))

    # ------------------------------------------------------------------------- forces
    def evaluate(self, x_nodes, x_committed, tangent=True):
        """Forces on the body (ndof), the tangent -df/du as COO (rows, cols, values; None
        without tangent) and an info dict (pairs, penetration, energy, slip work)."""
        f = np.zeros(2 * len(x_nodes))
        p, k, xi, g, tau, nrm, length = self.pairs(x_nodes, x_committed)
        act = g < 0.0
        p, k, xi, g, tau, nrm, length = (v[act] for v in (p, k, xi, g, tau, nrm, length))
        n = len(p)
        kw = 0.5 * self.kn * self.weights[p]  # two passes, half the penalty each
        # 6-vectors over (point, chord start, chord end): dg, the slip direction, d(chord)
        Ng = np.concatenate([nrm, -(1 - xi)[:, None] * nrm, -xi[:, None] * nrm], axis=1)
        T = np.concatenate([tau, -(1 - xi)[:, None] * tau, -xi[:, None] * tau], axis=1)
        D = np.concatenate([np.zeros((n, 2)), -nrm, nrm], axis=1)
        fn = -kw * g
        fric = self._friction(x_nodes - x_committed, p, k, T, fn)
        force6 = fn[:, None] * Ng + fric["ft"][:, None] * T
        nodes, expand = self._expansion(p, k, xi)
        dofs = np.stack([2 * nodes, 2 * nodes + 1], axis=-1).reshape(n, 10)
        np.add.at(f, dofs.ravel(), np.einsum("nij,nj->ni", expand, force6).ravel())
        coo = None
        if tangent:
            def outer(a, b):
                return np.einsum("ni,nj->nij", a, b)

            # d^2 g = -(T D + D T) / L - g D D / L^2 (the chord's normal turning, xi moving)
            K6 = kw[:, None, None] * (outer(Ng, Ng) + g[:, None, None] * (
                -(outer(T, D) + outer(D, T)) / length[:, None, None]
                - (g / length**2)[:, None, None] * outer(D, D)))
            K6 += fric["k_stick"][:, None, None] * outer(T, T)
            K6 += (self.mu * kw * fric["slide_sign"])[:, None, None] * outer(T, Ng)
            K10 = np.einsum("nai,nij,nbj->nab", expand, K6, expand)
            coo = (np.repeat(dofs, 10, axis=1).ravel(), np.tile(dofs, (1, 10)).ravel(),
                   K10.ravel())
        info = dict(point=p, segment=k, ft=fric["ft"], penetration=float(-g.min(initial=0.0)),
                    pairs=n, penalty_energy=float((0.5 * kw * g**2).sum()),
                    slip_work=fric["work"], normal_force=fn)
        return f, coo, info

    def _friction(self, dx_nodes, p, k, T, fn):
        """Tangential force of each touching pair (stick: penalty on the relative slip since
        the commit; slip: mu fn), its stick stiffness, the sign of sliding (0 when stuck)
        and the increment's friction work."""
        n = len(p)
        out = dict(ft=np.zeros(n), k_stick=np.zeros(n), slide_sign=np.zeros(n), work=0.0)
        if self.mu <= 0.0 or n == 0:
            return out
        slip = (T * self._point_and_chord(dx_nodes, p, k)).sum(1)
        prev = np.where(self.seg_of[p] == k, self.ft[p], 0.0)
        kt = 0.5 * self.kt * self.weights[p]
        trial = prev - kt * slip
        limit = self.mu * fn
        stick = np.abs(trial) <= limit
        sign = np.sign(trial)
        out["ft"] = np.where(stick, trial, sign * limit)
        out["k_stick"] = np.where(stick, kt, 0.0)
        out["slide_sign"] = np.where(stick, 0.0, sign)
        out["work"] = float(-(out["ft"] * slip).sum())
        return out

    def _expansion(self, p, k, xi):
        """The 5 nodes of each pair (point's edge, then chord) and the (10, 6) map of the
        6-vector over (point, chord start, chord end) onto their dofs."""
        n = len(p)
        edge, q = p // 3, p % 3
        nodes = np.concatenate([self.edges[edge], self.seg[k]], axis=1)
        expand = np.zeros((n, 10, 6))
        eye = np.eye(2)
        for a in range(3):
            expand[:, 2 * a:2 * a + 2, 0:2] = self.N[q, a][:, None, None] * eye
        expand[:, 6:8, 2:4] = eye
        expand[:, 8:10, 4:6] = eye
        return nodes, expand

    def _point_and_chord(self, dx_nodes, p, k):
        """A nodal field at each pair's point and chord ends, as the 6-vector."""
        at_point = np.einsum("na,nak->nk", self.N[p % 3], dx_nodes[self.edges[p // 3]])
        return np.concatenate([at_point, dx_nodes[self.seg[k, 0]], dx_nodes[self.seg[k, 1]]],
                              axis=1)

    def pattern_pairs(self, x_nodes):
        """Dof (rows, cols) of every pair within ARM sizes: the tangent's pattern holds them
        ahead of contact, so that it is rebuilt only when contact spreads further."""
        p, k, xi, *_ = self.candidates(x_nodes, ARM * self.size)
        nodes = np.concatenate([self.edges[p // 3], self.seg[k]], axis=1)
        dofs = np.stack([2 * nodes, 2 * nodes + 1], axis=-1).reshape(len(p), 10)
        return np.repeat(dofs, 10, axis=1).ravel(), np.tile(dofs, (1, 10)).ravel()

    def commit(self, x_nodes, info):
        """The converged increment's friction state, its penetration; re-armed from the new
        positions."""
        self.ft[:] = 0.0
        self.seg_of[:] = -1
        if info is not None and info["pairs"]:
            self.ft[info["point"]] = info["ft"]
            self.seg_of[info["point"]] = info["segment"]
            self.max_penetration = max(self.max_penetration, info["penetration"])
            self.active_commits += 1
        self.armed = self.near(x_nodes)
