"""Total-Lagrangian (from the last meshed configuration) quasi-static J2 solid on P2 triangles.

Kinematics: F = I + Grad u on the reference mesh (the mesh as generated; a remesh makes the
deformed configuration the new reference, remesh.py). Volumetric locking is removed with an
element-mean dilatation (F-bar, de Souza Neto et al. 1996): F_bar = (J_bar / J)^(1/2) F in
plane strain, J_bar the element mean of J, so P2 displacement + P0 dilatation (a stable pair).
The internal force is int P : Grad(du) dV with P = J sigma(F_bar) F^-T.

Stress: Hencky J2 with the exponential map (material.py), objective for any rotation. The
state per quadrature point (be, eqps, F_bar_n) is committed only when an increment converges.

Consistent tangent: the first Piola stress P(F, J_bar) and its exact derivatives along the four
components of F and J_bar come from one compiled pass per quadrature point (the material
differentiated in closed form, the kinematics by the chain rule; tests hold it to complex steps
through the vectorised first_piola to 1e-10); the F-bar coupling through J_bar is then
assembled element by element.

Scikit-fem supplies the mesh, the P2 basis (gradients, quadrature weights, dof numbering) and
the L2 forms used for recovery. The passes over quadrature points and elements (F, the stress,
the element forces and tangents) are compiled loops on numba's threads (choose_threads), each
point and element done by one thread, so their numbers do not depend on the thread count.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit, prange

from . import material as mat
from .contact import RigidContact
from .quadrature import edge_shape, gauss3
from .self_contact import SelfContact

CSTEP = 1e-30  # complex-step size: no subtractive cancellation, so any tiny value works


class Inverted(Exception):
    def __init__(self, element: int, jacobian: float):
        self.element, self.jacobian = element, jacobian
        super().__init__(f"element {element} inverted (J = {jacobian:.3g})")


@dataclass
class State:
    """Committed state at quadrature points (plain arrays: what a remesh transfers)."""

    be: np.ndarray  # (E, Q, 4) elastic left Cauchy-Green, (xx, yy, xy, zz)
    eqps: np.ndarray  # (E, Q)
    fbar_inv: np.ndarray  # (E, Q, 2, 2) inverse of F_bar at the last converged increment
    tau: np.ndarray  # (E, Q, 4) Kirchhoff stress
    jbar: np.ndarray  # (E, Q) J used by the stress (element mean when F-bar is on)

    @classmethod
    def initial(cls, ne: int, nq: int) -> State:
        be = np.zeros((ne, nq, 4))
        be[..., [0, 1, 3]] = 1.0
        eye = np.broadcast_to(np.eye(2), (ne, nq, 2, 2)).copy()
        return cls(be, np.zeros((ne, nq)), eye, np.zeros((ne, nq, 4)), np.ones((ne, nq)))

    def copy(self) -> State:
        return State(*(a.copy() for a in (self.be, self.eqps, self.fbar_inv, self.tau,
                                           self.jbar)))


# ----------------------------------------------------------------------- pointwise physics
def inv2(F):
    det = F[..., 0, 0] * F[..., 1, 1] - F[..., 0, 1] * F[..., 1, 0]
    inv = np.empty_like(F)
    inv[..., 0, 0] = F[..., 1, 1] / det
    inv[..., 1, 1] = F[..., 0, 0] / det
    inv[..., 0, 1] = -F[..., 0, 1] / det
    inv[..., 1, 0] = -F[..., 1, 0] / det
    return inv, det


def mul2(A, B):
    """Batched 2x2 product, written out (much faster than matmul on tiny matrices)."""
    C = np.empty(np.broadcast_shapes(A.shape, B.shape), dtype=np.result_type(A, B))
    C[..., 0, 0] = A[..., 0, 0] * B[..., 0, 0] + A[..., 0, 1] * B[..., 1, 0]
    C[..., 0, 1] = A[..., 0, 0] * B[..., 0, 1] + A[..., 0, 1] * B[..., 1, 1]
    C[..., 1, 0] = A[..., 1, 0] * B[..., 0, 0] + A[..., 1, 1] * B[..., 1, 0]
    C[..., 1, 1] = A[..., 1, 0] * B[..., 0, 1] + A[..., 1, 1] * B[..., 1, 1]
    return C


def _trial_be(F, jbar, state: State, fbar: bool):
    """F^-1, J, the J the stress uses, F_bar and the trial elastic left Cauchy-Green tensor
    f be_n f^T (f = F_bar F_bar_n^-1), real or complex."""
    finv, J = inv2(F)
    if fbar:
        Fb = np.sqrt(jbar / J)[..., None, None] * F
    else:
        Fb, jbar = F, J
    f = mul2(Fb, state.fbar_inv)
    b = state.be
    # trial be = f be_n f^T, symmetric: written out
    f00, f01, f10, f11 = f[..., 0, 0], f[..., 0, 1], f[..., 1, 0], f[..., 1, 1]
    bxx, byy, bxy = b[..., 0], b[..., 1], b[..., 2]
    r0x, r0y = f00 * bxx + f01 * bxy, f00 * bxy + f01 * byy  # row 0 of f be
    r1x, r1y = f10 * bxx + f11 * bxy, f10 * bxy + f11 * byy
    trial = np.stack([r0x * f00 + r0y * f01, r1x * f10 + r1y * f11, r0x * f10 + r0y * f11,
                      np.broadcast_to(b[..., 3], f00.shape)], axis=-1)
    return finv, J, jbar, Fb, trial


def _piola(tau, J, jbar, finv):
    """P = (J / J_stress) tau F^-T (tau the Kirchhoff stress of F_bar)."""
    t2 = np.empty(tau.shape[:-1] + (2, 2), dtype=tau.dtype)
    t2[..., 0, 0], t2[..., 1, 1] = tau[..., 0], tau[..., 1]
    t2[..., 0, 1] = t2[..., 1, 0] = tau[..., 2]
    return (J / jbar)[..., None, None] * mul2(t2, np.swapaxes(finv, -1, -2))


def first_piola(material: dict, F, jbar, state: State, fbar: bool, return_mask: bool = False):
    """P = J sigma(F_bar) F^-T and the trial state, at every quadrature point.

    F: (..., E, Q, 2, 2); jbar: (..., E, Q) (ignored, J used, when fbar is False).
    """
    finv, J, jbar, Fb, trial = _trial_be(F, jbar, state, fbar)
    tau, be, eqps, dg, mask = mat.hencky_j2(material, trial, np.broadcast_to(state.eqps, J.shape),
                                            return_mask=True)
    out = dict(tau=tau, be=be, eqps=eqps, dgamma=dg, J=J, jbar=jbar, Fb=Fb)
    if return_mask:
        out.update(trial=trial, yielding=mask)
    return _piola(tau, J, jbar, finv), out


def first_piola_tangent(material: dict, F, jbar, state: State, fbar: bool):
    """P, dP/dF (E, Q, 2, 2, 2, 2), dP/dJ_bar (E, Q, 2, 2) and the trial state.

    The compiled kernel below, one pass per point: the material (log map, return map)
    differentiated in closed form with respect to the three trial be components, the
    kinematics F, J_bar -> F_bar -> trial be -> P by the chain rule, for the four directions
    of dF and for dJ_bar. Equal to complex steps through the whole of first_piola to round-off
    (test_fem_assembly)."""
    P, L, Nj, out = piola_compiled(material, F, jbar, state, fbar, True)
    out.pop("yielding")
    return P, L, Nj, out


# Smallest det / mean^2 of a trial elastic left Cauchy-Green tensor's in-plane block that the
# kernel accepts (an eigenvalue ratio of ~1e-12; the log map's series needs det > 0).
INADMISSIBLE = 1e-12


# Points per chunk of the parallel loops: each chunk allocates its scratch once (an allocation
# per point would cost as much as the point).
CHUNK = 256


class PiolaInputs(NamedTuple):
    """What the compiled stress pass reads at each of n quadrature points."""

    F: np.ndarray  # (n, 2, 2) deformation gradients
    jbar: np.ndarray  # (n,) J of the stress (the element mean with F-bar)
    be_n: np.ndarray  # (n, 4) committed elastic left Cauchy-Green tensor
    eqps_n: np.ndarray  # (n,) committed equivalent plastic strain
    fbar_inv: np.ndarray  # (n, 2, 2) inverse of the committed F_bar


class PiolaOutputs(NamedTuple):
    """What the compiled stress pass writes: P always, L and Nj with the tangent (else one
    dummy point), the trial state tau .. Fb with trial_state (else one dummy point)."""

    P: np.ndarray  # (n, 2, 2) first Piola stress
    L: np.ndarray  # (n, 2, 2, 2, 2) dP/dF
    Nj: np.ndarray  # (n, 2, 2) dP/dJ_bar
    tau: np.ndarray  # (n, 4) Kirchhoff stress
    be: np.ndarray  # (n, 4) updated elastic left Cauchy-Green tensor
    eqps: np.ndarray  # (n,)
    dgamma: np.ndarray  # (n,) plastic multiplier of the increment
    plastic: np.ndarray  # (n,) bool: the return map yielded
    Fb: np.ndarray  # (n, 2, 2) F_bar


@njit(cache=True, parallel=True)
def _piola_kernel(mp, points, fbar, tangent, trial_state, out):
    """first_piola / first_piola_tangent at every point, compiled and threaded over chunks of
    points (each point's result is independent of the thread count).

    Parameters
    ----------
    mp : (9,) material.kernel_parameters
    points : PiolaInputs
    fbar, tangent, trial_state : bool
    out : PiolaOutputs; L and Nj written only when tangent, tau to Fb only when trial_state
        (a residual alone needs P only)

    Returns -2 - i for the first point i whose trial state is inadmissible (a singular trial
    be), else the last point whose return map did not converge, else -1.
    """
    n = points.F.shape[0]
    chunks = (n + CHUNK - 1) // CHUNK
    status = np.full(chunks, -1, dtype=np.int64)
    for c in prange(chunks):
        status[c] = _piola_points(mp, points, fbar, tangent, trial_state, out, c * CHUNK,
                                  min(n, (c + 1) * CHUNK))
    for c in range(chunks):
        if status[c] <= -2:
            return status[c]
    bad = -1
    for c in range(chunks):
        bad = max(bad, status[c])
    return bad


@njit(cache=True)
def _piola_points(mp, points, fbar, tangent, trial_state, out, start, stop):
    """_piola_kernel on the points start..stop-1 (one pass per point); returns that range's
    status as _piola_kernel defines it."""
    F, jbar, be_n, eqps_n, fbar_inv = points
    P, L, Nj, tau, be, eqps, dgamma, plastic, Fb = out
    bad = -1
    dtau = np.zeros((4, 3))
    dlog = np.empty((3, 3))
    trial = np.empty(4)
    tp = np.empty(4)
    bp = np.empty(4)
    for i in range(start, stop):
        f00, f01, f10, f11 = F[i, 0, 0], F[i, 0, 1], F[i, 1, 0], F[i, 1, 1]
        J = f00 * f11 - f01 * f10
        # F^-T
        it00, it01, it10, it11 = f11 / J, -f10 / J, -f01 / J, f00 / J
        jb = jbar[i] if fbar else J
        s = np.sqrt(jb / J) if fbar else 1.0
        g00, g01, g10, g11 = s * f00, s * f01, s * f10, s * f11  # F_bar
        a = fbar_inv[i]
        # f = F_bar F_bar_n^-1
        h00 = g00 * a[0, 0] + g01 * a[1, 0]
        h01 = g00 * a[0, 1] + g01 * a[1, 1]
        h10 = g10 * a[0, 0] + g11 * a[1, 0]
        h11 = g10 * a[0, 1] + g11 * a[1, 1]
        bxx, byy, bxy = be_n[i, 0], be_n[i, 1], be_n[i, 2]
        # f be_n
        r00, r01 = h00 * bxx + h01 * bxy, h00 * bxy + h01 * byy
        r10, r11 = h10 * bxx + h11 * bxy, h10 * bxy + h11 * byy
        trial[0] = r00 * h00 + r01 * h01
        trial[1] = r10 * h10 + r11 * h11
        trial[2] = r00 * h10 + r01 * h11
        trial[3] = be_n[i, 3]
        mean = 0.5 * (trial[0] + trial[1])
        if not (mean > 0.0 and trial[3] > 0.0
                and trial[0] * trial[1] - trial[2] * trial[2] > INADMISSIBLE * mean * mean):
            # the trial be has (to round-off) a zero eigenvalue: its logarithm divides by
            # zero. Only a wild trial configuration (a far line-search point, a predictor
            # moved onto a new mesh) gets here: treated as an inverted element
            return -2 - i
        e, dg, pl, ok = mat.hencky_point(mp, trial, eqps_n[i], tp, bp, dtau, dlog,
                                            tangent, trial_state)
        if not ok:
            bad = i
        c = J / jb
        t00, t11, t01 = tp[0], tp[1], tp[2]
        # T F^-T
        q00 = t00 * it00 + t01 * it10
        q01 = t00 * it01 + t01 * it11
        q10 = t01 * it00 + t11 * it10
        q11 = t01 * it01 + t11 * it11
        P[i, 0, 0], P[i, 0, 1], P[i, 1, 0], P[i, 1, 1] = c * q00, c * q01, c * q10, c * q11
        if trial_state:
            for k in range(4):
                tau[i, k] = tp[k]
                be[i, k] = bp[k]
            eqps[i], dgamma[i], plastic[i] = e, dg, pl
            Fb[i, 0, 0], Fb[i, 0, 1], Fb[i, 1, 0], Fb[i, 1, 1] = g00, g01, g10, g11
        if not tangent:
            continue
        itv = (it00, it01, it10, it11)
        for d in range(5):
            # d F_bar and d (J / J_bar) along direction d (E_kl = e_k e_l^T, d = 2k + l;
            # d = 4: J_bar)
            if d < 4:
                kk, ll = d // 2, d % 2
                if fbar:
                    w = -0.5 * s * itv[d]
                    e00, e01, e10, e11 = w * f00, w * f01, w * f10, w * f11
                    if kk == 0 and ll == 0:
                        e00 += s
                    elif kk == 0:
                        e01 += s
                    elif ll == 0:
                        e10 += s
                    else:
                        e11 += s
                    dcd = J * itv[d] / jb
                else:
                    e00 = 1.0 if d == 0 else 0.0
                    e01 = 1.0 if d == 1 else 0.0
                    e10 = 1.0 if d == 2 else 0.0
                    e11 = 1.0 if d == 3 else 0.0
                    dcd = 0.0
            else:
                if not fbar:
                    Nj[i, 0, 0] = Nj[i, 0, 1] = Nj[i, 1, 0] = Nj[i, 1, 1] = 0.0
                    continue
                w = 0.5 * s / jb
                e00, e01, e10, e11 = w * f00, w * f01, w * f10, w * f11
                dcd = -J / (jb * jb)
            # df = dF_bar F_bar_n^-1
            k00 = e00 * a[0, 0] + e01 * a[1, 0]
            k01 = e00 * a[0, 1] + e01 * a[1, 1]
            k10 = e10 * a[0, 0] + e11 * a[1, 0]
            k11 = e10 * a[0, 1] + e11 * a[1, 1]
            # H = (f be_n) df^T; d trial = H + H^T
            H00 = r00 * k00 + r01 * k01
            H01 = r00 * k10 + r01 * k11
            H10 = r10 * k00 + r11 * k01
            H11 = r10 * k10 + r11 * k11
            db0, db1, db2 = 2.0 * H00, 2.0 * H11, H01 + H10
            u00 = dtau[0, 0] * db0 + dtau[0, 1] * db1 + dtau[0, 2] * db2
            u11 = dtau[1, 0] * db0 + dtau[1, 1] * db1 + dtau[1, 2] * db2
            u01 = dtau[2, 0] * db0 + dtau[2, 1] * db1 + dtau[2, 2] * db2
            # dP = c dT F^-T + dc T F^-T (+ c T dF^-T along F)
            p00 = c * (u00 * it00 + u01 * it10) + dcd * q00
            p01 = c * (u00 * it01 + u01 * it11) + dcd * q01
            p10 = c * (u01 * it00 + u11 * it10) + dcd * q10
            p11 = c * (u01 * it01 + u11 * it11) + dcd * q11
            if d < 4:
                # dF^-T along E_kl = -F^-T E_kl^T F^-T = -(F^-T e_l)(e_k^T F^-T)
                ll_col = (itv[ll], itv[2 + ll])  # column l of F^-T
                kk_row = (itv[2 * kk], itv[2 * kk + 1])  # row k of F^-T
                m00 = -ll_col[0] * kk_row[0]
                m01 = -ll_col[0] * kk_row[1]
                m10 = -ll_col[1] * kk_row[0]
                m11 = -ll_col[1] * kk_row[1]
                p00 += c * (t00 * m00 + t01 * m10)
                p01 += c * (t00 * m01 + t01 * m11)
                p10 += c * (t01 * m00 + t11 * m10)
                p11 += c * (t01 * m01 + t11 * m11)
                L[i, 0, 0, kk, ll] = p00
                L[i, 0, 1, kk, ll] = p01
                L[i, 1, 0, kk, ll] = p10
                L[i, 1, 1, kk, ll] = p11
            else:
                Nj[i, 0, 0], Nj[i, 0, 1], Nj[i, 1, 0], Nj[i, 1, 1] = p00, p01, p10, p11
    return bad


@njit(cache=True, parallel=True)
def _gradients(dN, u, enodes, F, J):
    """F[e, q] = I + sum_a u[enodes[e, a]] (x) dN[e, q, a] and J = det F at every point.

    Parameters
    ----------
    dN : (E, Q, 6, 2) reference shape-function gradients; u : (N, 2) nodal displacements;
    enodes : (E, 6) element nodes
    F : (E, Q, 2, 2) and J : (E, Q) outputs
    """
    for e in prange(dN.shape[0]):
        for q in range(dN.shape[1]):
            for i in range(2):
                for j in range(2):
                    acc = 1.0 if i == j else 0.0
                    for a in range(6):
                        acc += u[enodes[e, a], i] * dN[e, q, a, j]
                    F[e, q, i, j] = acc
            J[e, q] = F[e, q, 0, 0] * F[e, q, 1, 1] - F[e, q, 0, 1] * F[e, q, 1, 0]


@njit(cache=True)
def _scatter_add(slots, values, out):
    """out[slots[i]] += values[i], in the order of i (np.bincount's sum, without its array of
    the pattern's size per call)."""
    for i in range(slots.size):
        out[slots[i]] += values[i]


@njit(cache=True, parallel=True)
def _gather(source, index, constant, out):
    """out[i] = source[index[i]], or constant[i] where index[i] < 0."""
    for i in prange(index.size):
        j = index[i]
        out[i] = source[j] if j >= 0 else constant[i]


@njit(cache=True, parallel=True)
def _element_forces(dN, w, P, re):
    """re[e, 2a + k] = sum_q sum_j w[e, q] P[e, q, k, j] dN[e, q, a, j]: int P : Grad(N_a e_k)
    dV.

    Parameters
    ----------
    dN : (E, Q, 6, 2); w : (E, Q) quadrature weights; P : (E, Q, 2, 2) first Piola stress
    re : (E, 12) output
    """
    for e in prange(dN.shape[0]):
        for a in range(6):
            for k in range(2):
                acc = 0.0
                for q in range(dN.shape[1]):
                    wq = w[e, q]
                    acc += ((wq * P[e, q, k, 0]) * dN[e, q, a, 0]
                            + (wq * P[e, q, k, 1]) * dN[e, q, a, 1])
                re[e, 2 * a + k] = acc


@njit(cache=True, parallel=True)
def _element_stiffness(dN, w, L, Nj, F, volume, fbar, ke):
    """Element tangents ke[e, 2a + k, 2b + l] = sum_q w dN_a,j L[k, j, l, n] dN_b,n, plus with
    F-bar the coupling through the element-mean J: g h^T, g[2a + k] = sum_q w Nj[k, j] dN_a,j
    (dP / dJ_bar) and h[2b + l] = sum_q w cof(F)[l, n] dN_b,n / volume (dJ_bar / du).

    Parameters
    ----------
    dN : (E, Q, 6, 2); w : (E, Q) quadrature weights; L : (E, Q, 2, 2, 2, 2) dP/dF
    Nj, F : (E, Q, 2, 2) dP/dJ_bar and the deformation gradient; volume : (E,); fbar : bool
    ke : (E, 12, 12) output
    """
    nq = dN.shape[1]
    for e in prange(dN.shape[0]):
        wl = np.empty((2, 2, 2, 2))
        g = np.zeros(12)
        h = np.zeros(12)
        for r in range(12):
            for c in range(12):
                ke[e, r, c] = 0.0
        for q in range(nq):
            wq = w[e, q]
            for k in range(2):
                for j in range(2):
                    for l in range(2):
                        for n in range(2):
                            wl[k, j, l, n] = wq * L[e, q, k, j, l, n]
            for a in range(6):
                da0, da1 = dN[e, q, a, 0], dN[e, q, a, 1]
                for k in range(2):
                    # row (a, k) of B^T (w L): t[l, n] = sum_j dN_a,j w L[k, j, l, n]
                    t00 = da0 * wl[k, 0, 0, 0] + da1 * wl[k, 1, 0, 0]
                    t01 = da0 * wl[k, 0, 0, 1] + da1 * wl[k, 1, 0, 1]
                    t10 = da0 * wl[k, 0, 1, 0] + da1 * wl[k, 1, 1, 0]
                    t11 = da0 * wl[k, 0, 1, 1] + da1 * wl[k, 1, 1, 1]
                    r = 2 * a + k
                    for b in range(6):
                        db0, db1 = dN[e, q, b, 0], dN[e, q, b, 1]
                        ke[e, r, 2 * b] += t00 * db0 + t01 * db1
                        ke[e, r, 2 * b + 1] += t10 * db0 + t11 * db1
                    if fbar:
                        g[r] += wq * (Nj[e, q, k, 0] * da0 + Nj[e, q, k, 1] * da1)
                        # cofactor of F: row k is (F11, -F10) for k = 0, (-F01, F00) for 1
                        if k == 0:
                            c0, c1 = F[e, q, 1, 1], -F[e, q, 1, 0]
                        else:
                            c0, c1 = -F[e, q, 0, 1], F[e, q, 0, 0]
                        h[r] += wq * (c0 * da0 + c1 * da1) / volume[e]
        if fbar:
            for r in range(12):
                for c in range(12):
                    ke[e, r, c] += g[r] * h[c]


def piola_compiled(material: dict, F, jbar, state: State, fbar: bool, tangent: bool,
                   trial_state: bool = True):
    """P (and dP/dF, dP/dJ_bar when tangent) and the trial state by the compiled kernel: the
    same values as first_piola / first_piola_tangent (tests hold them to 1e-10). Without
    trial_state `out` holds J and jbar only (a residual alone: the exponential map back to
    be is skipped)."""
    shape = F.shape[:-2]
    n = int(np.prod(shape))
    mp = mat.kernel_parameters(material)
    P = np.empty((n, 2, 2))
    L = np.empty((n, 2, 2, 2, 2)) if tangent else np.empty((1, 2, 2, 2, 2))
    Nj = np.empty((n, 2, 2)) if tangent else np.empty((1, 2, 2))
    m = n if trial_state else 1
    tau, be = np.empty((m, 4)), np.empty((m, 4))
    eqps, dg = np.empty(m), np.empty(m)
    plastic = np.empty(m, dtype=np.bool_)
    Fb = np.empty((m, 2, 2))
    Fr = np.ascontiguousarray(F, dtype=float).reshape(n, 2, 2)
    jr = np.ascontiguousarray(np.broadcast_to(jbar, shape), dtype=float).reshape(n)
    points = PiolaInputs(Fr, jr, np.ascontiguousarray(state.be).reshape(n, 4),
                         np.ascontiguousarray(np.broadcast_to(state.eqps, shape)).reshape(n),
                         np.ascontiguousarray(state.fbar_inv).reshape(n, 2, 2))
    bad = _piola_kernel(mp, points, fbar, tangent, trial_state,
                        PiolaOutputs(P, L, Nj, tau, be, eqps, dg, plastic, Fb))
    if bad <= -2:
        point = -2 - bad
        element = int(np.unravel_index(point, shape)[0]) if len(shape) > 1 else point
        raise Inverted(element, float(np.linalg.det(Fr[point])))
    if bad >= 0:
        raise FloatingPointError("local return-map Newton did not converge")
    J = Fr[:, 0, 0] * Fr[:, 1, 1] - Fr[:, 0, 1] * Fr[:, 1, 0]
    out = dict(J=J.reshape(shape), jbar=(jr if fbar else J).reshape(shape).copy())
    if trial_state:
        out.update(tau=tau.reshape(shape + (4,)), be=be.reshape(shape + (4,)),
                   eqps=eqps.reshape(shape), dgamma=dg.reshape(shape),
                   Fb=Fb.reshape(shape + (2, 2)), yielding=plastic.reshape(shape))
    if not tangent:
        return P.reshape(shape + (2, 2)), out
    return (P.reshape(shape + (2, 2)), L.reshape(shape + (2, 2, 2, 2)),
            Nj.reshape(shape + (2, 2)), out)


# Quadrature points from which the compiled element passes run on numba's threads: below it
# a parallel region's fork and join cost more than the pass saves.
PARALLEL_FROM = 4000


def choose_threads(n_points: int) -> int:
    """Threads of the compiled element passes: FEM_NUM_THREADS if set, else 1 below
    PARALLEL_FROM quadrature points, else numba's thread count (NUMBA_NUM_THREADS, the cores).
    Every point is computed by one thread alone and the sums over elements are serial, so the
    numbers do not depend on the count. PARDISO's factorisation uses as many (linear.py), unless
    MKL_NUM_THREADS says otherwise; its round-off does depend on the count."""
    import numba

    top = numba.config.NUMBA_NUM_THREADS
    env = os.environ.get("FEM_NUM_THREADS")
    if env:
        return max(1, min(top, int(env)))
    return top if n_points >= PARALLEL_FROM else 1


# ----------------------------------------------------------------------------- the model
@dataclass
class Loads:
    """Everything that drives one increment: die displacements, pressure, prescribed dofs."""

    die_displacement: dict = field(default_factory=dict)  # die name -> (2,) from t = 0
    pressure: float = 0.0
    prescribed: np.ndarray | None = None  # values at Model.fixed dofs


class Model:
    """A P2 plane-strain solid with optional dies, pressure facets and Dirichlet dofs."""

    def __init__(self, mesh, material: dict, *, intorder: int = 4, fbar: bool = True,
                 fixed_dofs=None, pressure_facets=None, dies=None, friction: float = 0.0,
                 contact_penalty: float = 10.0, friction_penalty: float = 1.0,
                 contact_size: float | None = None, gauge: bool = False,
                 linear_solver: str = "auto", self_contact: bool = False):
        from skfem import Basis, ElementTriP2

        from .linear import resolve

        self.mesh = mesh
        self.material = dict(material)
        self.plastic = bool(material.get("plastic")) and material.get("yield_stress") is not None
        self.fbar = fbar
        self.basis = Basis(mesh, ElementTriP2(), intorder=intorder)
        b = self.basis
        self.X = b.doflocs.T.copy()  # (N, 2) node positions: vertices, then mid-sides
        self.nn = len(self.X)
        self.ndof = 2 * self.nn
        self.enodes = b.element_dofs.T.copy()  # (E, 6)
        self.ne, self.nq = b.dx.shape
        self.w = b.dx.copy()  # (E, Q) quadrature weight * det(reference Jacobian)
        self.dN = np.stack([b.basis[a][0].grad for a in range(6)], axis=0)  # (6, 2, E, Q)
        self.dN = np.ascontiguousarray(np.transpose(self.dN, (2, 3, 0, 1)))  # (E, Q, 6, 2)
        self.volume = self.w.sum(1)  # (E,)
        edofs = np.stack([2 * self.enodes, 2 * self.enodes + 1], axis=-1).reshape(self.ne, 12)
        self.edofs = edofs
        self._edofs_flat = np.ascontiguousarray(edofs.reshape(-1))
        self._rows = np.repeat(edofs, 12, axis=1).ravel()
        self._cols = np.tile(edofs, (1, 12)).ravel()
        self.state = State.initial(self.ne, self.nq)
        self.u = np.zeros(self.ndof)
        self.fixed = np.unique(np.asarray(fixed_dofs if fixed_dofs is not None else [], int))
        self.free = np.setdiff1d(np.arange(self.ndof), self.fixed)
        self._boundary()
        self.pressure_matrix = (self._pressure_matrix(pressure_facets)
                                if pressure_facets is not None else None)
        self.contact = None
        if dies:
            h = contact_size or float(np.sqrt(self.volume.mean() * 2.0))
            self.contact = RigidContact(self.boundary_edges, self.X, dies,
                                        friction, contact_penalty * material["youngs_modulus"]
                                        / h, friction_penalty, h)
        self.self_contact = None
        if self_contact:
            h = contact_size or float(np.sqrt(self.volume.mean() * 2.0))
            self.self_contact = SelfContact(self.boundary_edges, self.X, friction,
                                            contact_penalty * material["youngs_modulus"] / h,
                                            friction_penalty, h)
        self._extra = None  # dof (rows, cols) the pattern holds for self-contact pairs
        self._fallbacks_before = 0  # solve fallbacks of patterns replaced by a rebuild
        self.gauge = self._gauge_rows() if gauge else None
        self._gauge_free = None
        self.contact_time = 0.0  # wall time spent in contact evaluation (for the benchmark)
        self._pattern = None  # fixed sparsity of K and of the bordered solve (built on use)
        self.linear_solver = resolve(linear_solver)  # "superlu" | "pardiso"
        # smallest angle of each element as meshed (the remesh trigger measures its loss)
        self.threads = choose_threads(self.ne * self.nq)
        self.meshed_angles = self.quality(np.zeros(self.ndof))

    # ------------------------------------------------------------------- boundary geometry
    def _boundary(self):
        m = self.mesh
        facets = m.boundary_facets()
        v = m.facets[:, facets].T  # (B, 2) vertex ids
        mid = m.nvertices + facets
        # orient each boundary edge so the body lies on its left (CCW traversal)
        elem = m.f2t[0, facets]
        third = np.array([np.setdiff1d(m.t[:, e], v[k])[0] for k, e in enumerate(elem)])
        a, c, o = self.X[v[:, 0]], self.X[v[:, 1]], self.X[third]
        left = ((c - a)[:, 0] * (o - a)[:, 1] - (c - a)[:, 1] * (o - a)[:, 0]) > 0
        v[~left] = v[~left][:, ::-1]
        self.boundary_edges = np.column_stack([v[:, 0], mid, v[:, 1]])  # (B, 3) P2 edge nodes
        self.boundary_facets = facets
        nodes = np.unique(self.boundary_edges)
        # tributary lengths int N_a dS (3-point Gauss on each quadratic edge)
        xi, wq = gauss3()
        N, dN = edge_shape(xi)
        Xe = self.X[self.boundary_edges]  # (B, 3, 2)
        jac = np.hypot(*np.einsum("qa,bak->kbq", dN, Xe))  # (B, Q)
        contrib = np.einsum("qa,bq,q->ba", N, jac, wq)
        weights = np.zeros(self.nn)
        np.add.at(weights, self.boundary_edges, contrib)
        self.boundary_nodes = nodes
        self.boundary_weights = weights[nodes]

    def _pressure_matrix(self, facet_mask):
        """M with f_ext = -p M x: follower pressure on the chosen boundary edges (exact)."""
        edges = self.boundary_edges[np.asarray(facet_mask, bool)]
        xi, wq = gauss3()
        N, dN = edge_shape(xi)
        rot = np.array([[0.0, 1.0], [-1.0, 0.0]])  # outward normal * ds = rot @ dx/dxi
        block = np.einsum("q,qa,qb,kl->akbl", wq, N, dN, rot).reshape(6, 6)
        d = np.stack([2 * edges, 2 * edges + 1], axis=-1).reshape(len(edges), 6)
        rows = np.repeat(d, 6, axis=1).ravel()
        cols = np.tile(d, (1, 6)).ravel()
        vals = np.tile(block.ravel(), len(edges))
        return sp.csr_matrix((vals, (rows, cols)), shape=(self.ndof, self.ndof))

    def _gauge_rows(self):
        """Rigid translation in x and rotation held at zero (free modes between frictionless
        dies), taken as int u dV and the skew part of the volume-weighted affine fit
        u ~ c + A (X - Xc). Any homogeneous stretch or shear about the centroid, and any
        solution symmetric about a vertical axis through it, satisfies both exactly."""
        b = self.basis
        N = np.stack([np.asarray(b.basis[a][0]) for a in range(6)], axis=-1)  # (E, Q, 6)
        Xq = np.moveaxis(np.asarray(b.global_coordinates()), 0, -1)  # (E, Q, 2)
        Xc = (self.w[..., None] * Xq).sum((0, 1)) / self.w.sum()
        R = Xq - Xc
        M = np.einsum("eq,eqi,eqj->ij", self.w, R, R)
        vol = np.zeros(self.nn)
        np.add.at(vol, self.enodes, np.einsum("eq,eqa->ea", self.w, N))
        mom = np.zeros((self.nn, 2))
        np.add.at(mom, self.enodes, np.einsum("eq,eqa,eqj->eaj", self.w, N, R))
        g = mom @ np.linalg.inv(M)  # A = sum_a u_a g_a^T
        C = np.zeros((2, self.ndof))
        C[0, 0::2] = vol / self.w.sum()
        C[1, 0::2] = -0.5 * g[:, 1]
        C[1, 1::2] = 0.5 * g[:, 0]
        return C

    def gauge_on_free(self):
        """The gauge rows on the free dofs, C, and (C C^T)^-1 (both fixed for a mesh)."""
        if self._gauge_free is None:
            C = np.ascontiguousarray(self.gauge[:, self.free])
            self._gauge_free = (C, np.linalg.inv(C @ C.T))
        return self._gauge_free

    # -------------------------------------------------------------------------- kinematics
    def deformation_gradient(self, u, with_jacobian=False):
        import numba

        numba.set_num_threads(self.threads)  # per calling thread: another model may differ
        F = np.empty((self.ne, self.nq, 2, 2))
        J = np.empty((self.ne, self.nq))
        _gradients(self.dN, np.ascontiguousarray(u, dtype=float).reshape(-1, 2), self.enodes,
                   F, J)
        return (F, J) if with_jacobian else F

    def deformation_gradient_checked(self, u):
        """F and J = det F at every point; raises Inverted where J <= 0 (or not finite)."""
        F, J = self.deformation_gradient(u, with_jacobian=True)
        if not (J.min() > 0 and J.max() < np.inf):
            bad = np.where(np.isfinite(J), J, -np.inf)
            e = int(np.unravel_index(np.argmin(bad), J.shape)[0])
            raise Inverted(e, float(J.min()))
        return F, J

    def element_mean_j(self, J):
        return (self.w * J).sum(1) / self.volume

    def positions(self, u=None):
        u = self.u if u is None else u
        return self.X + u.reshape(-1, 2)

    # ---------------------------------------------------------------------------- assembly
    def evaluate(self, u, loads: Loads, tangent: bool = True, state: State | None = None,
                 trial_state: bool = True):
        """Residual (and tangent) at displacement u under loads; trial state in `out` (unless
        not trial_state: a line-search trial needs the residual alone)."""
        state = self.state if state is None else state
        F, J = self.deformation_gradient_checked(u)
        jbar_e = self.element_mean_j(J)
        jbar = np.broadcast_to(jbar_e[:, None], J.shape)
        if tangent:
            P, L, Nj, out = piola_compiled(self.material, F, jbar, state, self.fbar, True,
                                           trial_state)
        else:
            P, out = piola_compiled(self.material, F, jbar, state, self.fbar, False,
                                    trial_state)
        out.pop("yielding", None)
        out["F"] = F
        fself, kself = self._self_contact(u, tangent, out)
        re = np.empty((self.ne, 12))
        _element_forces(self.dN, self.w, P, re)
        fint = np.zeros(self.ndof)
        _scatter_add(self._edofs_flat, re.reshape(-1), fint)  # np.bincount's order and sum
        fext = np.zeros(self.ndof)
        K = None
        if tangent:
            ke = np.empty((self.ne, 12, 12))
            _element_stiffness(self.dN, self.w, np.ascontiguousarray(L), np.ascontiguousarray(Nj),
                               F, self.volume, self.fbar, ke)
            pattern = None
            if self.pressure_matrix is None:
                pattern = self._sparsity(kself)
            if pattern is None:
                K = sp.csr_matrix((ke.ravel(), (self._rows, self._cols)),
                                  shape=(self.ndof, self.ndof))
            else:
                kdata = np.zeros(pattern.nnz)
                _scatter_add(pattern.element_slots, ke.reshape(-1), kdata)
        if self.pressure_matrix is not None and loads.pressure != 0.0:
            x = self.positions(u).ravel()
            fext -= loads.pressure * (self.pressure_matrix @ x)
            if tangent:
                K = K + loads.pressure * self.pressure_matrix
        fcon = np.zeros(self.ndof)
        if self.contact is not None:
            t0 = time.perf_counter()
            blocks = tangent and K is None
            fcon, kc, cinfo = self.contact.evaluate(self.positions(u), self.positions(self.u),
                                                    loads.die_displacement, tangent,
                                                    as_blocks=blocks)
            out["contact"] = cinfo
            if blocks:
                hit, kce = kc
                _scatter_add(pattern.edge_slots[hit].reshape(-1),
                             np.ascontiguousarray(kce).reshape(-1), kdata)
            elif tangent:
                K = K + kc
            self.contact_time += time.perf_counter() - t0
        if kself is not None:
            if pattern is not None:
                _scatter_add(pattern.slots(*kself[:2]), np.ascontiguousarray(kself[2]), kdata)
            else:
                K = K + sp.csr_matrix((kself[2], kself[:2]), shape=(self.ndof, self.ndof))
        if tangent and K is None:
            K = pattern.matrix(kdata)
        if fself is not None:
            fcon = fcon + fself
            if "contact" in out:
                info = out["self_contact"]
                out["contact"]["penalty_energy"] += info["penalty_energy"]
                out["contact"]["slip_work"] += info["slip_work"]
        out["fint"], out["fext"], out["fcon"] = fint, fext, fcon
        return fint - fext - fcon, K, out

    # ----------------------------------------------------------------------- linear solve
    @property
    def solve_fallbacks(self) -> int:
        """PARDISO solves of this model redone by SuperLU (Sparsity.solve)."""
        return self._fallbacks_before + (self._pattern.fallbacks if self._pattern is not None
                                         else 0)

    def _self_contact(self, u, tangent, out):
        """Self-contact forces and tangent entries (COO) at u, None while the outline is not
        near itself; its penalty energy and slip work join the die contact's (the energy
        account reads them there)."""
        sc = self.self_contact
        if sc is None or not sc.armed:
            return None, None
        t0 = time.perf_counter()
        f, coo, info = sc.evaluate(self.positions(u), self.positions(self.u), tangent)
        out["self_contact"] = info
        self.contact_time += time.perf_counter() - t0
        return f, coo

    def _sparsity(self, extra=None):
        """The fixed pattern of K (element blocks and every boundary edge's contact block),
        built once: assembly is then a bincount into it, and the bordered free-dof matrix of
        the solve a gather from it, instead of a COO -> CSR conversion, a sum of two sparse
        matrices, two slicings and a block assembly on every Newton iteration.

        extra: the self-contact tangent's (rows, cols, values); a pattern without some of its
        entries is rebuilt with them and every pair near contact (SelfContact.pattern_pairs),
        which it then keeps."""
        if (extra is not None and self._pattern is not None
                and not self._pattern.holds(*extra[:2])):
            near = self.self_contact.pattern_pairs(self.positions())
            rows = [extra[0], near[0]] + ([self._extra[0]] if self._extra else [])
            cols = [extra[1], near[1]] + ([self._extra[1]] if self._extra else [])
            self._extra = (np.concatenate(rows), np.concatenate(cols))
            self._fallbacks_before += self._pattern.fallbacks
            self._pattern = None
        if self._pattern is None:
            edge_blocks = None
            if self.contact is not None:
                e = self.contact.edges
                d = np.stack([2 * e, 2 * e + 1], axis=-1).reshape(len(e), 6)
                edge_blocks = (np.repeat(d, 6, axis=1), np.tile(d, (1, 6)))
            self._pattern = Sparsity(self.ndof, self._rows, self._cols, edge_blocks,
                                     self.free, self.gauge, self.linear_solver, self.threads,
                                     self._extra)
            if extra is not None and not self._pattern.holds(*extra[:2]):
                return self._sparsity(extra)
        return self._pattern

    def solve_linear(self, K, rhs):
        """Solve K du = rhs on the free dofs (bordered by the gauge rows when they are on)."""
        f = self.free
        pattern = self._pattern
        if pattern is not None and getattr(K, "fem_pattern", None) is pattern:
            x = pattern.solve(K.data, rhs)
            du = np.zeros(self.ndof)
            du[f] = x
            return du
        Kff = K[f][:, f]
        if self.gauge is not None:
            C = sp.csr_matrix(self.gauge[:, f])
            A = sp.bmat([[Kff, C.T], [C, None]], format="csc")
            x = spla.spsolve(A, np.concatenate([rhs[f], np.zeros(2)]),
                             permc_spec="MMD_AT_PLUS_A")[: len(f)]
        else:
            x = spla.spsolve(Kff.tocsc(), rhs[f], permc_spec="MMD_AT_PLUS_A")
        du = np.zeros(self.ndof)
        du[f] = x
        return du

    def commit(self, u, out):
        self.u = u.copy()
        s = self.state
        s.be = out["be"].copy()
        s.eqps = np.array(out["eqps"], dtype=float)
        s.tau = out["tau"].copy()
        s.jbar = np.array(out["jbar"], dtype=float)
        s.fbar_inv = inv2(out["Fb"])[0]
        if self.contact is not None:
            self.contact.commit(out["contact"])
        if self.self_contact is not None:
            self.self_contact.commit(self.positions(u), out.get("self_contact"))

    # ----------------------------------------------------------------------- diagnostics
    def cauchy(self, state: State | None = None):
        s = self.state if state is None else state
        return s.tau / s.jbar[..., None]

    def quality(self, u=None):
        """Minimum interior angle (degrees) of each element's vertex triangle, and min J."""
        x = self.positions(u)
        t = self.mesh.t.T
        p = x[t]
        ang = []
        for i in range(3):
            a = p[:, (i + 1) % 3] - p[:, i]
            b = p[:, (i + 2) % 3] - p[:, i]
            cosang = (a * b).sum(1) / (np.hypot(*a.T) * np.hypot(*b.T))
            ang.append(np.degrees(np.arccos(np.clip(cosang, -1, 1))))
        return np.min(ang, axis=0)

    def area(self, u=None):
        """Current area: the mesh's own quadrature weights times J (not `w`, which after a
        remesh carries the volume ratio to the original body)."""
        F = self.deformation_gradient(self.u if u is None else u)
        J = F[..., 0, 0] * F[..., 1, 1] - F[..., 0, 1] * F[..., 1, 0]
        return float((self.basis.dx * J).sum())

    def nodal_average(self, values):
        """Quadrature-point values (E, Q, ...) to nodes: per-element linear least-squares fit
        evaluated at the element's nodes, averaged over the elements sharing each node."""
        E = self._recovery_matrix()
        v = np.asarray(values, float)
        flat = v.reshape(self.ne, self.nq, -1)
        at_nodes = np.einsum("aq,eqc->eac", E, flat)
        total = np.zeros((self.nn, flat.shape[-1]))
        np.add.at(total, self.enodes, at_nodes)
        count = np.bincount(self.enodes.ravel(), minlength=self.nn)[:, None]
        return (total / count).reshape((self.nn,) + v.shape[2:])

    def _recovery_matrix(self):
        if not hasattr(self, "_rec"):
            xq = self.basis.quadrature[0]  # (2, Q) reference coordinates
            V = np.column_stack([np.ones(self.nq), xq[0], xq[1]])
            nodes = np.array([[0, 0], [1, 0], [0, 1], [0.5, 0], [0.5, 0.5], [0, 0.5]], float)
            Vn = np.column_stack([np.ones(6), nodes[:, 0], nodes[:, 1]])
            self._rec = Vn @ np.linalg.pinv(V)
        return self._rec


# Diagonal pivot threshold of the factorisation in the fixed symmetric order: a diagonal entry
# is kept as pivot unless it is below this fraction of its column's largest entry (the gauge
# rows' zero diagonal fills in before it is reached, so pivoting is rare). SuperLU's supernode
# relaxation 1 and panel size 4 (defaults ~10) suit the small, sparse factors of a 2D mesh.
PIVOT_THRESHOLD = 0.01


class Sparsity:
    """A fixed CSR pattern of the tangent and the bordered matrix of the solve.

    K (ndof x ndof) holds every element block and every boundary edge's 6 x 6 contact block;
    the solve's matrix [[K_ff, C^T], [C, 0]] (C: the gauge rows on the free dofs, when on) is
    a CSR matrix whose data is gathered from K's data and C's nonzeros by one precomputed
    index. Same matrices as the general path (up to the summation order of duplicates)."""

    def __init__(self, ndof, rows, cols, edge_blocks, free, gauge, backend="superlu",
                 threads=1, extra=None):
        self.ndof = ndof
        self.backend = backend
        self.threads = threads  # of PARDISO's factorisation
        self._pardiso = None
        self.fallbacks = 0  # PARDISO solves redone by SuperLU (residual above the bound)
        r, c = [np.asarray(rows).ravel()], [np.asarray(cols).ravel()]
        n_elem = r[0].size
        if edge_blocks is not None:
            r.append(edge_blocks[0].ravel())
            c.append(edge_blocks[1].ravel())
        if extra is not None:  # self-contact pairs (after the edges: their slots stay)
            r.append(np.asarray(extra[0]).ravel())
            c.append(np.asarray(extra[1]).ravel())
        key = np.concatenate(r).astype(np.int64) * ndof + np.concatenate(c)
        unique, slot = np.unique(key, return_inverse=True)
        self.keys = unique
        self.nnz = len(unique)
        self.element_slots = slot[:n_elem]
        n_edge = edge_blocks[0].size if edge_blocks is not None else 0
        self.edge_slots = (slot[n_elem:n_elem + n_edge].reshape(-1, 36)
                           if edge_blocks is not None else np.zeros((0, 36), int))
        prow, pcol = unique // ndof, unique % ndof
        self.indices = pcol.astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(prow, minlength=ndof))]
                                     ).astype(np.int32)
        # bordered matrix over the free dofs: row j of K_ff, then column nf + k holds row k of
        # C (C^T); row nf + k holds C[k, j] in every column j
        free = np.asarray(free)
        nf = len(free)
        self.free = free
        index = np.full(ndof, -1)
        index[free] = np.arange(nf)
        keep = (index[prow] >= 0) & (index[pcol] >= 0)
        kr, kc = index[prow[keep]], index[pcol[keep]]
        src = np.flatnonzero(keep)  # positions in K.data
        C = None if gauge is None else np.asarray(gauge)[:, free]
        self.ngauge = 0 if C is None else C.shape[0]
        cr, cc, cv = [kr], [kc], [np.zeros(len(kr))]
        cs = [src]
        if C is not None:
            for k in range(self.ngauge):
                j = np.flatnonzero(C[k])
                # C^T: row j, column nf + k; C: row nf + k, column j
                cr += [j, np.full(len(j), nf + k)]
                cc += [np.full(len(j), nf + k), j]
                cv += [C[k, j], C[k, j]]
                cs += [np.full(len(j), -1), np.full(len(j), -1)]
        cr, cc, cv, cs = (np.concatenate(a) for a in (cr, cc, cv, cs))
        # row by row (CSR), so that its gather reads K's CSR data in storage order
        order = np.lexsort((cc, cr))  # by row, then column
        n = nf + self.ngauge
        self.b_indices = cc[order].astype(np.int32)
        self.b_indptr = np.concatenate([[0], np.cumsum(np.bincount(cr, minlength=n))]
                                       ).astype(np.int32)
        self.b_src = cs[order]  # position in K.data of each entry, -1: a gauge entry
        self.b_const = np.where(self.b_src >= 0, 0.0, cv[order])
        self.b_shape = (n, n)
        self._bordered = None  # the matrix PARDISO factors, its data refilled
        self._entries = (cr, cc, cv, cs)
        self.order = None  # fill-reducing ordering of the bordered matrix, from its pattern

    def _reorder(self, data):
        """Order the bordered matrix once (SuperLU's MMD on A^T + A: it depends on the pattern
        only, which is fixed) and gather every later matrix with its rows and columns in that
        order, factored in natural order with diagonal pivoting (SymmetricMode, threshold
        PIVOT_THRESHOLD): partial pivoting on the column-permuted matrix lets the fill grow
        as the tangent loses diagonal dominance with plastic flow."""
        lu = spla.splu(self.bordered(data).tocsc(), permc_spec="MMD_AT_PLUS_A")
        q = np.argsort(lu.perm_c)  # q[k] = original index at position k
        inv = np.empty_like(q)
        inv[q] = np.arange(len(q))
        cr, cc, cv, cs = self._entries
        r2, c2 = inv[cr], inv[cc]
        order = np.lexsort((r2, c2))
        self.p_indices = r2[order].astype(np.int32)
        self.p_indptr = np.concatenate([[0], np.cumsum(np.bincount(c2, minlength=len(q)))]
                                       ).astype(np.int32)
        src = cs[order]
        self.p_from_k = np.flatnonzero(src >= 0)
        self.p_src = src[self.p_from_k]
        self.p_const = np.where(src >= 0, 0.0, cv[order])
        self.order = q

    def solve(self, data, rhs):
        """Free-dof solution of the bordered system with K's data (CSR of this pattern)."""
        if self.backend == "pardiso":
            from .linear import PARDISO_RESIDUAL, REFINE_ABOVE, REFINEMENT_STEPS, PardisoLU

            if self._pardiso is None:
                self._pardiso = PardisoLU(self.threads)
            if self._bordered is None:
                self._bordered = self.bordered(data)
            else:
                _gather(data, self.b_src, self.b_const, self._bordered.data)
            A, b = self._bordered, self.bordered_rhs(rhs)
            self._pardiso.factor(A)
            x = self._pardiso.solve(b)
            r = b - A @ x
            norm_b = np.sqrt(np.einsum("i,i->", b, b))
            for _ in range(REFINEMENT_STEPS):
                norm_r = np.sqrt(np.einsum("i,i->", r, r))
                if norm_r <= REFINE_ABOVE * norm_b:
                    break
                x = x + self._pardiso.solve(r)
                r = b - A @ x
            # a perturbed pivot that refinement did not recover: SuperLU's pivoting instead
            if np.sqrt(np.einsum("i,i->", r, r)) <= PARDISO_RESIDUAL * norm_b:
                return x[: len(self.free)]
            self.fallbacks += 1
        if self.order is None:
            self._reorder(data)
        values = self.p_const.copy()
        values[self.p_from_k] = data[self.p_src]
        A = sp.csc_matrix((values, self.p_indices, self.p_indptr), shape=self.b_shape)
        lu = spla.splu(A, permc_spec="NATURAL", diag_pivot_thresh=PIVOT_THRESHOLD,
                       options=dict(SymmetricMode=True), relax=1, panel_size=4)
        y = lu.solve(self.bordered_rhs(rhs)[self.order])
        x = np.empty_like(y)
        x[self.order] = y
        return x[: len(self.free)]

    def slots(self, rows, cols):
        """Positions in K.data of the entries (rows, cols), all held (holds)."""
        return np.searchsorted(self.keys, np.asarray(rows, np.int64) * self.ndof + cols)

    def holds(self, rows, cols) -> bool:
        """Whether the pattern has every entry (rows, cols)."""
        key = np.asarray(rows, np.int64) * self.ndof + cols
        at = np.minimum(np.searchsorted(self.keys, key), self.nnz - 1)
        return bool(np.all(self.keys[at] == key))

    def matrix(self, data):
        K = sp.csr_matrix((data, self.indices, self.indptr), shape=(self.ndof, self.ndof))
        K.fem_pattern = self  # solve_linear takes the gather path for this matrix
        return K

    def bordered(self, data):
        values = np.empty(len(self.b_src))
        _gather(data, self.b_src, self.b_const, values)
        return sp.csr_matrix((values, self.b_indices, self.b_indptr), shape=self.b_shape)

    def bordered_rhs(self, rhs):
        return np.concatenate([rhs[self.free], np.zeros(self.ngauge)])
