"""The two SPH pair passes of a step, and the per-particle artificial stress tensor.

Pass 1 (`velocity_gradient`) evaluates the kernel gradients once per neighbour entry and
stores them; pass 2 (`momentum`) reuses them, so only the first pass pays for square roots and
kernel evaluations. Sums gather over each particle's own neighbour row (no write conflicts),
so both run in parallel. Conventions: x_ij = x_i - x_j, grad_i W_ij = g_ij x_ij with
g_ij = W'(r)/r; stress rows hold [xx, yy, xy, zz], tension positive; velocity gradients
[dvx/dx, dvx/dy, dvy/dx, dvy/dy].
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .images import image_offset, image_velocity
from .kernels import kernel_dw, kernel_w

# fast-math without the no-NaN/no-Inf assumptions, so a blow-up still propagates as NaN to the
# health checks of the integrator
FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}


@njit(cache=True, inline="always")
def _bounded_inverse(a, b, d, lam_min):
    """Inverse of the symmetric 2x2 matrix [[a, b], [b, d]] with eigenvalues >= lam_min."""
    tr = 0.5 * (a + d)
    df = 0.5 * (a - d)
    rad = math.sqrt(df * df + b * b)
    l1 = tr + rad
    l2 = tr - rad
    if l2 >= lam_min:
        det = a * d - b * b
        return d / det, -b / det, a / det
    if rad < 1e-300:
        l1 = max(l1, lam_min)
        return 1.0 / l1, 0.0, 1.0 / l1
    # eigenvector of l1: (l1 - d, b) or (b, l1 - a), the same direction; take the one whose
    # large entry has no cancellation: l1 - d = rad + df for df >= 0, l1 - a = rad - df else
    if df >= 0.0:
        ex, ey = l1 - d, b
    else:
        ex, ey = b, l1 - a
    nrm = math.sqrt(ex * ex + ey * ey)
    ex /= nrm
    ey /= nrm
    i1 = 1.0 / max(l1, lam_min)
    i2 = 1.0 / max(l2, lam_min)
    # inverse = i1 e e^T + i2 (I - e e^T)
    return (i2 + (i1 - i2) * ex * ex, (i1 - i2) * ex * ey, i2 + (i1 - i2) * ey * ey)


@njit(cache=True, parallel=True, fastmath=FAST)
def velocity_gradient(body, nb, im, h, kind, correct, lam_min, want_art, w_spacing, art_n,
                      use_ghosts):
    """Pass 1: kernel gradients and the (optionally renormalised) velocity gradient.

    L_i = [sum_j V_j (v_j - v_i) (x) grad_i W_ij] . B_i, with B_i = I (no correction) or the
    inverse of the moment matrix M_i = sum_j V_j (x_j - x_i) (x) grad_i W_ij (symmetric for
    radial kernels; eigenvalues bounded below by `lam_min`), which makes L exact for any
    linear velocity field, at free surfaces too.

    Parameters
    ----------
    body : records.Particles
        One body: reads x, v, m, rho; writes L (velocity gradient) and B (the correction
        matrix [xx, xy, yy], identity without correction, for the momentum pass).
    nb : records.Neighbours
        Its neighbour table; writes grad (g_ij = W'(r_ij)/r_ij per entry, 0 outside the
        support) and, when `want_art`, art_factor ((W(r_ij)/W(spacing))^n).
    im : records.Images
        Mirror images (`contact.select_ghosts`): the image of particle j (gdie[j] >= 0) sits
        at x_j - 2 ggap_j gn_j with velocity gvd_j + Q (v_j - gvd_j), Q = I - 2 n n^T
        (free-slip symmetry about gvd_j: the die velocity once landed, v_j before), weighted
        by gw_j (its volume fraction: images switch on smoothly as the particle comes into
        contact); in general it has gk_j images, slot q at x_j + goff_jq mirrored about
        gsn_jq with weight gsw_jq (`images.image_offset`). Writes Lg, the images' part of L (for
        the energy bookkeeping: it feeds internal energy without a particle force).
    h : float
        Smoothing length, m.
    kind : int
        Kernel code.
    correct : bool
        Apply the renormalisation.
    lam_min : float
        Lower bound of the moment matrix eigenvalues.
    want_art : bool
        Write the artificial-stress factors.
    w_spacing : float
        W at the initial spacing.
    art_n : float
        Artificial stress exponent.
    use_ghosts : bool
        Add the mirror images of the particles that have one.
    """
    x = body.x
    v = body.v
    m = body.m
    rho = body.rho
    L = body.L
    B = body.B
    nbr = nb.nbr
    count = nb.count
    grad = nb.grad
    art_factor = nb.art_factor
    gdie = im.gdie
    gvd = im.gvd
    gk = im.gk
    goff = im.goff
    gsn = im.gsn
    gsw = im.gsw
    gnear = im.gnear
    Lg = im.Lg
    n = x.shape[0]
    supp2 = 4.0 * h * h
    for i in prange(n):
        gxx = 0.0
        gxy = 0.0
        gyx = 0.0
        gyy = 0.0
        mxx = 0.0
        mxy = 0.0
        myy = 0.0
        hxx = 0.0
        hxy = 0.0
        hyx = 0.0
        hyy = 0.0
        xi0 = x[i, 0]
        xi1 = x[i, 1]
        for kk in range(count[i]):
            j = nbr[i, kk]
            dx0 = xi0 - x[j, 0]
            dx1 = xi1 - x[j, 1]
            r2 = dx0 * dx0 + dx1 * dx1
            if r2 >= supp2 or r2 == 0.0:
                grad[i, kk] = 0.0
                if want_art:
                    art_factor[i, kk] = 0.0
            else:
                r = math.sqrt(r2)
                g = kernel_dw(r, h, kind) / r
                grad[i, kk] = g
                if want_art:
                    q = kernel_w(r, h, kind) / w_spacing
                    if art_n == 4.0:
                        q2 = q * q
                        art_factor[i, kk] = q2 * q2
                    else:
                        art_factor[i, kk] = q ** art_n
                vj = m[j] / rho[j]
                wx = g * dx0
                wy = g * dx1
                dv0 = v[j, 0] - v[i, 0]
                dv1 = v[j, 1] - v[i, 1]
                gxx += vj * dv0 * wx
                gxy += vj * dv0 * wy
                gyx += vj * dv1 * wx
                gyy += vj * dv1 * wy
                mxx -= vj * dx0 * wx
                mxy -= vj * dx0 * wy
                myy -= vj * dx1 * wy
        # the mirror images of i's neighbours and of i itself (entry kk == count[i])
        for kk in range(count[i] + 1 if use_ghosts and gnear[i] else 0):
            j = nbr[i, kk] if kk < count[i] else np.int64(i)
            if gdie[j] < 0:
                continue
            for sl in range(gk[j]):
                dx0, dx1, r2 = image_offset(xi0, xi1, x, j, goff, sl)
                if r2 >= supp2 or r2 == 0.0:
                    continue
                n0 = gsn[sl, j, 0]
                n1 = gsn[sl, j, 1]
                r = math.sqrt(r2)
                g = kernel_dw(r, h, kind) / r
                vj = gsw[sl, j] * m[j] / rho[j]
                wx = g * dx0
                wy = g * dx1
                u0, u1 = image_velocity(v, gvd, j, n0, n1)
                dv0 = u0 - v[i, 0]
                dv1 = u1 - v[i, 1]
                hxx += vj * dv0 * wx
                hxy += vj * dv0 * wy
                hyx += vj * dv1 * wx
                hyy += vj * dv1 * wy
                mxx -= vj * dx0 * wx
                mxy -= vj * dx0 * wy
                myy -= vj * dx1 * wy
        gxx += hxx
        gxy += hxy
        gyx += hyx
        gyy += hyy
        if correct:
            bxx, bxy, byy = _bounded_inverse(mxx, mxy, myy, lam_min)
        else:
            bxx = 1.0
            bxy = 0.0
            byy = 1.0
        B[i, 0] = bxx
        B[i, 1] = bxy
        B[i, 2] = byy
        L[i, 0] = gxx * bxx + gxy * bxy
        L[i, 1] = gxx * bxy + gxy * byy
        L[i, 2] = gyx * bxx + gyy * bxy
        L[i, 3] = gyx * bxy + gyy * byy
        if use_ghosts:
            Lg[i, 0] = hxx * bxx + hxy * bxy
            Lg[i, 1] = hxx * bxy + hxy * byy
            Lg[i, 2] = hyx * bxx + hyy * bxy
            Lg[i, 3] = hyx * bxy + hyy * byy


@njit(cache=True, parallel=True)
def image_power(m, rho, stress, Lg):
    """sum_i V_i sigma_i : Lg_i, W: the stress power of the mirror images' part of the velocity
    gradient (internal energy that no particle force pays for: the die's work)."""
    total = 0.0
    for i in prange(m.shape[0]):
        total += m[i] / rho[i] * (stress[i, 0] * Lg[i, 0] + stress[i, 1] * Lg[i, 3]
                                  + stress[i, 2] * (Lg[i, 1] + Lg[i, 2]))
    return total


@njit(cache=True, parallel=True)
def artificial_stress_tensor(stress, rho, eps, R):
    """Gray-Monaghan-Swift artificial stress R_i (in-plane), written into R (N, 3).

    In the principal frame of the in-plane stress, R' = -eps sigma'/rho^2 for each tensile
    principal stress sigma' > 0 and 0 otherwise; rotated back: R = [xx, yy, xy].
    """
    n = stress.shape[0]
    for i in prange(n):
        sxx = stress[i, 0]
        syy = stress[i, 1]
        sxy = stress[i, 2]
        c = 0.5 * (sxx + syy)
        d = 0.5 * (sxx - syy)
        rad = math.sqrt(d * d + sxy * sxy)
        s1 = c + rad
        s2 = c - rad
        if s1 <= 0.0:
            R[i, 0] = 0.0
            R[i, 1] = 0.0
            R[i, 2] = 0.0
            continue
        theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
        ct = math.cos(theta)
        st = math.sin(theta)
        inv = -eps / (rho[i] * rho[i])
        r1 = inv * s1
        r2 = inv * s2 if s2 > 0.0 else 0.0
        R[i, 0] = r1 * ct * ct + r2 * st * st
        R[i, 1] = r1 * st * st + r2 * ct * ct
        R[i, 2] = (r1 - r2) * st * ct


@njit(cache=True, parallel=True)
def stress_flux(stress, B, rho, T):
    """T_i = sigma_i B_i / rho_i (in-plane, [xx, xy, yx, yy]) for the momentum pass."""
    n = stress.shape[0]
    for i in prange(n):
        r = 1.0 / rho[i]
        sxx = stress[i, 0]
        syy = stress[i, 1]
        sxy = stress[i, 2]
        bxx = B[i, 0]
        bxy = B[i, 1]
        byy = B[i, 2]
        T[i, 0] = (sxx * bxx + sxy * bxy) * r
        T[i, 1] = (sxx * bxy + sxy * byy) * r
        T[i, 2] = (sxy * bxx + syy * bxy) * r
        T[i, 3] = (sxy * bxy + syy * byy) * r


@njit(cache=True, parallel=True, fastmath=FAST)
def momentum(body, nb, im, mat, h, kind, alpha, beta, reconstruct, want_art, use_ghosts,
             hourglass):
    """Pass 2: momentum equation, Monaghan viscosity and artificial stress.

    dv_i/dt = (1/rho_i) sum_j V_j (S_i + S_j) . grad_i W_ij                       (a_phys)
            + sum_j m_j (R_ij f_ij^n - Pi_ij I) . grad_i W_ij                      (a_num)

    S_i = sigma_i B_i = rho_i T_i, V_j = m_j / rho_j. The pair force V_i V_j (S_i + S_j) .
    grad_i W_ij does exactly the work -sum_i V_i sigma_i : L_i of the pass-1 velocity gradient
    L_i = sum_j V_j (v_j - v_i) (x) B_i grad_i W_ij (Bonet & Lok 1999), so energy is conserved
    with or without the correction, and it is antisymmetric in i, j, so momentum is conserved
    to round-off whatever the densities (a factor m_j S_i / rho_i^2 in place of V_j S_i /
    rho_i leaves a force sigma grad(rho) / rho on each particle).
    Pi_ij = (-alpha c mu + beta mu^2) / rho_bar for mu < 0,
    mu = h u_ij . x_ij / (r^2 + 0.01 h^2), u_ij = v_i - v_j (minus (L_i + L_j)/2 . x_ij when
    `reconstruct`, so a linear velocity field is not damped).

    Parameters
    ----------
    body : records.Particles
        One body: reads x, v, m, rho, L, T (from `stress_flux`), R (the artificial stress,
        ignored unless `want_art`), and X0, F for the hourglass control; writes a_phys and
        a_num (accelerations from the stress and from the numerical terms, m/s^2).
    nb : records.Neighbours
        Its neighbour table with the pass-1 factors grad and art_factor.
    im : records.Images
        Mirror images (see `velocity_gradient`; ghost pairs are evaluated here, not stored);
        an image carries T' = Q T Q. Writes fg, the force on each particle from the images
        of die d, N/m (part of the die's reaction).
    mat : records.MaterialParameters
        The body's material: sound speed c, Young's modulus E (hourglass control).
    h : float
        Smoothing length, m.
    kind : int
        Kernel code.
    alpha, beta : float
        Viscosity coefficients.
    reconstruct : bool
        Viscosity on the velocity minus its linear part.
    want_art : bool
    use_ghosts : bool
    hourglass : float
        Stiffness-based hourglass control (Ganzenmueller 2015), 0 = off: for pairs that were
        neighbours in the reference configuration, the pair error
        delta = ((F_i + F_j)/2 X_ij - x_ij) . e_ij (e_ij = x_ij / |x_ij|) is resisted by
        f_i = hourglass E V_i V_j W(|X_ij|) delta / |X_ij|^2 e_ij (symmetric pair force, part
        of a_num). It removes the zero-energy modes the corrected collocation admits.
    """
    x = body.x
    v = body.v
    m = body.m
    rho = body.rho
    T = body.T
    L = body.L
    R = body.R
    a_phys = body.a_phys
    a_num = body.a_num
    X0 = body.X0
    F = body.F
    nbr = nb.nbr
    count = nb.count
    grad = nb.grad
    art_factor = nb.art_factor
    gdie = im.gdie
    gk = im.gk
    goff = im.goff
    gsn = im.gsn
    gsw = im.gsw
    gnear = im.gnear
    fg = im.fg
    c = mat.c
    young = mat.E
    n = x.shape[0]
    supp2 = 4.0 * h * h
    eta2 = 0.01 * h * h
    for i in prange(n):
        tixx = T[i, 0]
        tixy = T[i, 1]
        tiyx = T[i, 2]
        tiyy = T[i, 3]
        ax = 0.0
        ay = 0.0
        nx = 0.0
        ny = 0.0
        ri = 1.0 / rho[i]
        if use_ghosts:
            for d in range(fg.shape[0]):
                fg[d, i, 0] = 0.0
                fg[d, i, 1] = 0.0
        for kk in range(count[i]):
            j = nbr[i, kk]
            g = grad[i, kk]
            if g != 0.0:
                dx0 = x[i, 0] - x[j, 0]
                dx1 = x[i, 1] - x[j, 1]
                wx = g * dx0
                wy = g * dx1
                mj = m[j]
                rij = rho[i] / rho[j]  # V_j S_i = m_j (rho_i / rho_j) T_i
                ax += mj * ((rij * tixx + T[j, 0]) * wx + (rij * tixy + T[j, 1]) * wy)
                ay += mj * ((rij * tiyx + T[j, 2]) * wx + (rij * tiyy + T[j, 3]) * wy)
                u0 = v[i, 0] - v[j, 0]
                u1 = v[i, 1] - v[j, 1]
                if reconstruct:
                    u0 -= 0.5 * ((L[i, 0] + L[j, 0]) * dx0 + (L[i, 1] + L[j, 1]) * dx1)
                    u1 -= 0.5 * ((L[i, 2] + L[j, 2]) * dx0 + (L[i, 3] + L[j, 3]) * dx1)
                vr = u0 * dx0 + u1 * dx1
                pxx = 0.0
                pyy = 0.0
                pxy = 0.0
                if vr < 0.0:
                    mu = h * vr / (dx0 * dx0 + dx1 * dx1 + eta2)
                    pi = (-alpha * c * mu + beta * mu * mu) / (0.5 * (rho[i] + rho[j]))
                    pxx = -pi
                    pyy = -pi
                if want_art:
                    f = art_factor[i, kk]
                    pxx += (R[i, 0] + R[j, 0]) * f
                    pyy += (R[i, 1] + R[j, 1]) * f
                    pxy += (R[i, 2] + R[j, 2]) * f
                nx += mj * (pxx * wx + pxy * wy)
                ny += mj * (pxy * wx + pyy * wy)
                if hourglass > 0.0:
                    D0 = X0[i, 0] - X0[j, 0]
                    D1 = X0[i, 1] - X0[j, 1]
                    R2 = D0 * D0 + D1 * D1
                    if R2 < supp2:
                        rref = math.sqrt(R2)
                        p0 = 0.5 * ((F[i, 0] + F[j, 0]) * D0 + (F[i, 1] + F[j, 1]) * D1)
                        p1 = 0.5 * ((F[i, 2] + F[j, 2]) * D0 + (F[i, 3] + F[j, 3]) * D1)
                        r = math.sqrt(dx0 * dx0 + dx1 * dx1)
                        e0 = dx0 / r
                        e1 = dx1 / r
                        delta = (p0 - dx0) * e0 + (p1 - dx1) * e1
                        coef = (hourglass * young * (m[j] / rho[j])
                                * kernel_w(rref, h, kind) * delta / R2 / rho[i])
                        nx += coef * e0
                        ny += coef * e1
        # the mirror images of i's neighbours and of i itself (entry kk == count[i])
        for kk in range(count[i] + 1 if use_ghosts and gnear[i] else 0):
            j = nbr[i, kk] if kk < count[i] else np.int64(i)
            if gdie[j] < 0:
                continue
            for sl in range(gk[j]):
                dx0, dx1, r2 = image_offset(x[i, 0], x[i, 1], x, j, goff, sl)
                if r2 >= supp2 or r2 == 0.0:
                    continue
                n0 = gsn[sl, j, 0]
                n1 = gsn[sl, j, 1]
                r = math.sqrt(r2)
                g = kernel_dw(r, h, kind) / r
                wx = g * dx0
                wy = g * dx1
                q00 = 1.0 - 2.0 * n0 * n0
                q01 = -2.0 * n0 * n1
                q11 = 1.0 - 2.0 * n1 * n1
                a00 = q00 * T[j, 0] + q01 * T[j, 2]
                a01 = q00 * T[j, 1] + q01 * T[j, 3]
                a10 = q01 * T[j, 0] + q11 * T[j, 2]
                a11 = q01 * T[j, 1] + q11 * T[j, 3]
                s00 = a00 * q00 + a01 * q01
                s01 = a00 * q01 + a01 * q11
                s10 = a10 * q00 + a11 * q01
                s11 = a10 * q01 + a11 * q11
                c0 = m[i] * gsw[sl, j] * m[j] * ri
                rij = rho[i] / rho[j]
                fg[gdie[j], i, 0] += c0 * ((rij * tixx + s00) * wx + (rij * tixy + s01) * wy)
                fg[gdie[j], i, 1] += c0 * ((rij * tiyx + s10) * wx + (rij * tiyy + s11) * wy)
        a_phys[i, 0] = ax * ri
        a_phys[i, 1] = ay * ri
        a_num[i, 0] = nx
        a_num[i, 1] = ny


@njit(cache=True)
def kernel_moments(x, vol, nbr, count, h, kind, correct, lam_min):
    """Kernel moments per particle, for tests and diagnostics.

    Returns
    -------
    zeroth : (N,) sum_j V_j W_ij (self term included)
    grad0 : (N, 2) sum_j V_j grad~_i W_ij (grad~ = B_i grad when `correct`)
    first : (N, 4) sum_j V_j x_ij (x) grad~_i W_ij as [xx, xy, yx, yy]
    """
    n = x.shape[0]
    zeroth = np.empty(n)
    grad0 = np.zeros((n, 2))
    first = np.zeros((n, 4))
    for i in range(n):
        s = vol[i] * kernel_w(0.0, h, kind)
        gx = 0.0
        gy = 0.0
        fxx = 0.0
        fxy = 0.0
        fyx = 0.0
        fyy = 0.0
        for k in range(count[i]):
            j = nbr[i, k]
            dx0 = x[i, 0] - x[j, 0]
            dx1 = x[i, 1] - x[j, 1]
            r = math.sqrt(dx0 * dx0 + dx1 * dx1)
            if r >= 2.0 * h or r == 0.0:
                continue
            s += vol[j] * kernel_w(r, h, kind)
            g = kernel_dw(r, h, kind) / r
            wx = g * dx0
            wy = g * dx1
            gx += vol[j] * wx
            gy += vol[j] * wy
            fxx += vol[j] * dx0 * wx
            fxy += vol[j] * dx0 * wy
            fyx += vol[j] * dx1 * wx
            fyy += vol[j] * dx1 * wy
        zeroth[i] = s
        if correct:
            bxx, bxy, byy = _bounded_inverse(-fxx, -fxy, -fyy, lam_min)
            # corrected gradient grad~ = B grad: the row vector (wx, wy) times B (symmetric)
            gx, gy = gx * bxx + gy * bxy, gx * bxy + gy * byy
            fxx, fxy, fyx, fyy = (fxx * bxx + fxy * bxy, fxx * bxy + fxy * byy,
                                  fyx * bxx + fyy * bxy, fyx * bxy + fyy * byy)
        grad0[i, 0] = gx
        grad0[i, 1] = gy
        first[i, 0] = fxx
        first[i, 1] = fxy
        first[i, 2] = fyx
        first[i, 3] = fyy
    return zeroth, grad0, first
