"""Rigid dies: point-to-polyline penalty contact with Coulomb stick/slip friction.

Each die is its surface polyline, translated by the die displacement; the die body lies on
its `side` ("above" | "below"). Contact points are the 3 Gauss points of every quadratic
boundary edge of the workpiece, each with its reference length w_q (so a uniform pressure is
carried exactly, and a corner node is loaded only by the edge that touches). Normal:
F_N = k_n w_q <-g>, g the signed distance to the nearest die segment (positive outside the
die); the point force goes to the edge's nodes with the edge shape functions. Friction: a
tangential penalty k_t w_q on the slip since the last converged increment, returned onto
|F_T| <= mu F_N (stick / slip), with its exact linearisation (the slip branch is
non-symmetric). Without friction no tangential work is done at all.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from numba import njit

from .quadrature import edge_shape, gauss3

# Largest kink (angle between adjacent segment normals) of a die polyline that the contact
# normal is blended across: a sampled arc (chord angles of a few degrees) is smoothed, a
# designed corner is not.
SMOOTH_KINK_DEG = 15.0


class DieSegments(NamedTuple):
    """A die surface polyline of m segments, as the compiled gap pass reads it."""

    t: np.ndarray  # (m, 2) segment vectors
    length: np.ndarray  # (m,) their lengths
    nrm: np.ndarray  # (m, 2) unit normals, out of the die
    vertex_normal: np.ndarray  # (m + 1, 2) unit mean normals at the vertices
    blend: np.ndarray  # (m + 1,) lengths over which the normal blends into the vertex normal


class NearestDie(NamedTuple):
    """Per contact point: the nearest die so far, updated die by die by _die_gaps."""

    distance: np.ndarray  # (n,) distance to the nearest die surface
    gap: np.ndarray  # (n,) signed gap to it (positive outside)
    normal: np.ndarray  # (n, 2) its blended normal
    tangent: np.ndarray  # (n, 2) and tangent
    which: np.ndarray  # (n,) int: its index, -1 for none


def _segments(surface, side) -> DieSegments:
    """Segment vectors, lengths, normals (out of the die), vertex normals and blend lengths of
    a die surface polyline (translation-invariant: computed once per die)."""
    t = surface[1:] - surface[:-1]
    length = np.hypot(*t.T)
    that = t / length[:, None]
    nrm = np.column_stack([that[:, 1], -that[:, 0]])  # points out of an "above" die
    if side == "below":
        nrm = -nrm
    vertex_normal = np.vstack([nrm[:1], nrm[:-1] + nrm[1:], nrm[-1:]])
    vertex_normal /= np.hypot(*vertex_normal.T)[:, None]
    kink = np.degrees(np.arccos(np.clip((nrm[:-1] * nrm[1:]).sum(1), -1.0, 1.0)))
    blend = np.zeros(len(length) + 1)  # 0: no blending (the ends, sharp corners, straight joints)
    smooth = (kink > 0.0) & (kink < SMOOTH_KINK_DEG)
    blend[1:-1] = np.where(smooth, 0.5 * np.minimum(length[:-1], length[1:]), 0.0)
    return DieSegments(t, length, nrm, vertex_normal, blend)


@njit(cache=True)
def _nearest_segments(x, p0, t, length2, segment, along, offset, dist2):
    """For each point x[i] the nearest segment j of a polyline (segment j: p0[j] + s t[j],
    0 <= s <= 1): j, s, the offset x - (p0 + s t) and its squared length. The first of equal
    distances (numpy's argmin: the first NaN, if any). Per point, not a points x segments
    array: a sampled fillet has many segments, and that array would be most of the work.

    Parameters
    ----------
    x : (n, 2) points; p0, t : (m, 2) segment starts and vectors; length2 : (m,) |t|^2
    segment : (n,) int output; along, dist2 : (n,) outputs; offset : (n, 2) output
    """
    for i in range(x.shape[0]):
        best = np.inf
        found = False
        for j in range(p0.shape[0]):
            r0 = x[i, 0] - p0[j, 0]
            r1 = x[i, 1] - p0[j, 1]
            s = (r0 * t[j, 0] + r1 * t[j, 1]) / length2[j]
            if s < 0.0:
                s = 0.0
            elif s > 1.0:
                s = 1.0
            d0 = r0 - s * t[j, 0]
            d1 = r1 - s * t[j, 1]
            dist = d0 * d0 + d1 * d1
            nan = dist != dist
            if nan or not found or dist < best:
                best, found = dist, True
                segment[i], along[i], dist2[i] = j, s, dist
                offset[i, 0], offset[i, 1] = d0, d1
                if nan:
                    break


@njit(cache=True)
def _die_gaps(x, surface, segments, sign, k, nearest):
    """RigidContact.gaps for die k (its surface polyline translated to `surface`): the points x
    whose nearest die so far is k take its gap, blended normal and tangent (one compiled
    pass instead of a few dozen small array operations per die and call).

    Parameters
    ----------
    x : (n, 2) points; surface : (m + 1, 2) die vertices
    segments : DieSegments of the die
    sign : +1 (die above) or -1 (below); k : the die's index
    nearest : NearestDie so far, updated where die k is nearer
    """
    t, length, nrm, vertex_normal, blend = segments
    best, gap, normal, tangent, which = nearest
    n = x.shape[0]
    m = t.shape[0]
    segment = np.empty(n, dtype=np.int64)
    along_s, dist2 = np.empty(n), np.empty(n)
    offset = np.empty((n, 2))
    _nearest_segments(x, surface[:m], t, length**2, segment, along_s, offset, dist2)
    first, last = surface[0, 0], surface[m, 0]
    for i in range(n):
        j = segment[i]
        along = along_s[i] * length[j]
        b0, b1 = blend[j], blend[j + 1]
        w0 = 0.0
        if b0 > 0.0:
            w0 = min(max(1.0 - along / max(b0, 1e-300), 0.0), 1.0)
        w1 = 0.0
        if b1 > 0.0:
            w1 = min(max(1.0 - (length[j] - along) / max(b1, 1e-300), 0.0), 1.0)
        n0 = (nrm[j, 0] + w0 * (vertex_normal[j, 0] - nrm[j, 0])
              + w1 * (vertex_normal[j + 1, 0] - nrm[j, 0]))
        n1 = (nrm[j, 1] + w0 * (vertex_normal[j, 1] - nrm[j, 1])
              + w1 * (vertex_normal[j + 1, 1] - nrm[j, 1]))
        size = np.hypot(n0, n1)
        n0, n1 = n0 / size, n1 / size
        distance = np.sqrt(dist2[i])
        if x[i, 0] >= first and x[i, 0] <= last and distance < best[i]:
            best[i] = distance
            gap[i] = offset[i, 0] * n0 + offset[i, 1] * n1
            normal[i, 0], normal[i, 1] = n0, n1
            tangent[i, 0], tangent[i, 1] = sign * -n1, sign * n0
            which[i] = k


class RigidContact:
    def __init__(self, edges, X, dies, friction, k_normal, friction_ratio, size):
        self.edges = np.asarray(edges)  # (B, 3) node ids (end, middle, end)
        xi, wq = gauss3()
        self.N, dN = edge_shape(xi)  # (3 points, 3 nodes)
        jac = np.hypot(*np.einsum("qa,bak->kbq", dN, X[self.edges]))
        self.weights = (jac * wq[None]).ravel()  # (B * 3,) reference length of each point
        # the mesh node nearest each contact point (Gauss points 0, 1, 2 of an edge lie
        # nearest its end 0, middle and end 1 nodes): what a diagnosis names
        self.nodes = self.edges.reshape(-1).copy()
        self.dies = [dict(name=d["name"], side=d["side"],
                          surface=np.asarray(d["surface"], float)) for d in dies]
        for die in self.dies:
            die["segments"] = _segments(die["surface"], die["side"])
        self.mu = float(friction)
        self.kn = float(k_normal)
        self.kt = float(k_normal * friction_ratio)
        self.size = float(size)
        n = len(self.nodes)
        self.ft = np.zeros(n)  # committed tangential force on each contact node
        self.die_of = np.full(n, -1)  # die each node touched at the last converged increment
        self.die_disp = {d["name"]: np.zeros(2) for d in self.dies}

    def gaps(self, x, die_disp):
        """Signed gap, normal, tangent and die index of each point x (nearest die).

        The normal is the nearest segment's, blended towards the vertex normal (the mean of the
        two segment normals) within half the shorter adjacent segment of each vertex whose kink
        is under SMOOTH_KINK_DEG: a sampled fillet then has a continuous normal (the segment
        normal jumps by the chord angle whenever a contact point's nearest segment changes,
        and Newton cycles between the two). Sharp corners keep their jump; a straight die is
        unchanged."""
        n = len(x)
        nearest = NearestDie(np.full(n, np.inf), np.full(n, np.inf), np.zeros((n, 2)),
                             np.zeros((n, 2)), np.full(n, -1))
        x = np.ascontiguousarray(x, dtype=float)
        for k, die in enumerate(self.dies):
            surface = die["surface"] + np.asarray(die_disp.get(die["name"], (0.0, 0.0)))
            # the blend weights fall off over the blend lengths from each smoothed vertex
            _die_gaps(x, surface, die["segments"], 1.0 if die["side"] != "below" else -1.0,
                      k, nearest)
        return nearest.gap, nearest.normal, nearest.tangent, nearest.which

    def evaluate(self, x_nodes, x_committed, die_disp, tangent=True, as_blocks=False):
        """Contact forces on the workpiece (ndof) and K_c = -d f_c / d u, at positions x.

        as_blocks: K_c as (edges touching, their (n, 6, 6) matrices over the edge dofs) instead
        of a sparse matrix (the model adds them into its fixed sparsity pattern)."""
        ndof = 2 * len(x_nodes)
        x = self.points(x_nodes)
        gap, nrm, tan, which = self.gaps(x, die_disp)
        active = gap < 0.0
        w = self.weights
        fn = np.where(active, -self.kn * w * np.where(active, gap, 0.0), 0.0)
        force = fn[:, None] * nrm
        blocks = np.zeros((len(x), 2, 2)) if tangent else None
        if tangent:
            blocks[active] += self.kn * w[active, None, None] * np.einsum(
                "ni,nj->nij", nrm[active], nrm[active])
        ft = np.zeros(len(x))
        slip_work = 0.0
        stick = np.zeros(len(x), bool)
        slip_sign = np.zeros(len(x))
        if self.mu > 0.0:
            prev = np.where(which == self.die_of, self.ft, 0.0)
            # each die's move since the last converged increment; the last row (which = -1,
            # no die) is zero
            moves = np.zeros((len(self.dies) + 1, 2))
            for k, die in enumerate(self.dies):
                moves[k] = (np.asarray(die_disp.get(die["name"], (0, 0)))
                            - self.die_disp[die["name"]])
            ddie = moves[which]
            slip = ((x - self.points(x_committed) - ddie) * tan).sum(1)
            trial = prev - self.kt * w * slip
            limit = self.mu * fn
            stick = active & (np.abs(trial) <= limit)
            slide = active & ~stick
            slip_sign = np.sign(trial)
            ft = np.where(stick, trial, np.where(slide, slip_sign * limit, 0.0))
            force += ft[:, None] * tan
            slip_work = float(-(ft * slip).sum())  # friction work of this increment (>= 0)
            if tangent:
                blocks[stick] += self.kt * w[stick, None, None] * np.einsum(
                    "ni,nj->nij", tan[stick], tan[stick])
                blocks[slide] += (self.mu * self.kn * w[slide] * slip_sign[slide])[:, None, None] \
                    * np.einsum("ni,nj->nij", tan[slide], nrm[slide])
        nb = len(self.edges)
        edofs = np.stack([2 * self.edges, 2 * self.edges + 1], axis=-1).reshape(nb, 6)
        fe = np.einsum("qa,bqk->bak", self.N, force.reshape(nb, 3, 2)).reshape(nb, 6)
        f = np.bincount(edofs.ravel(), fe.ravel(), minlength=ndof)
        K = None
        if tangent:
            hit = np.flatnonzero(active.reshape(nb, 3).any(1))
            ke = np.einsum("qa,qc,bqkl->bakcl", self.N, self.N,
                           blocks.reshape(nb, 3, 2, 2)[hit]).reshape(len(hit), 6, 6)
            if as_blocks:
                K = (hit, ke)
            else:
                d = edofs[hit]
                rows = np.repeat(d, 6, axis=1).ravel()
                cols = np.tile(d, (1, 6)).ravel()
                K = sp.csr_matrix((ke.ravel(), (rows, cols)), shape=(ndof, ndof))
        die_force = {}
        for k, die in enumerate(self.dies):
            sel = active & (which == k)
            die_force[die["name"]] = -force[sel].sum(0)  # force on the die
        pen = np.where(active, -gap, 0.0)
        info = dict(gap=gap, which=which, active=active, fn=fn, ft=ft, stick=stick,
                    die_force=die_force, die_disp={k: np.array(v, float)
                                                   for k, v in die_disp.items()},
                    penetration=float(pen.max(initial=0.0)), force=force, x=x,
                    penalty_energy=float((0.5 * self.kn * w * pen**2).sum()),
                    slip_work=slip_work)
        return f, K, info

    def points(self, x_nodes):
        """Current positions (B * 3, 2) of the contact points."""
        return np.einsum("qa,bak->bqk", self.N, x_nodes[self.edges]).reshape(-1, 2)

    def commit(self, info):
        self.ft = np.where(info["active"], info["ft"], 0.0)
        self.die_of = np.where(info["active"], info["which"], -1)
        for name, d in info["die_disp"].items():
            self.die_disp[name] = np.array(d, float)
