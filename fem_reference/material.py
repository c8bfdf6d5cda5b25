"""J2 plasticity with logarithmic (Hencky) elastic strain and the exponential map (Simo 1992).

Plane strain: the in-plane 2x2 part of every tensor plus its zz component. The state at a
quadrature point is the elastic left Cauchy-Green tensor ``be`` = (xx, yy, xy, zz) and the
equivalent plastic strain ``eqps``; both are plain arrays, so a remesh can transfer them.

Every function here is written with analytic operations only (no abs, no eigen solver, no
branch on an imaginary part), so it can be evaluated with complex numbers: ``stress_update``
with a complex-perturbed deformation gradient returns, in the imaginary part, the exact
derivative of the *algorithmic* stress (complex-step differentiation, Squire & Trapp 1998).
That is how the solver gets its consistent tangent: exact to round-off, for every hardening
law, without hand-coding the spectral derivatives of log and exp.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

LOCAL_TOL = 1e-13  # local Newton: |f| <= LOCAL_TOL * sigma_y
LOCAL_MAX_ITER = 60


def elastic_moduli(material: dict) -> tuple[float, float]:
    """Shear and bulk modulus from E and nu."""
    e, nu = material["youngs_modulus"], material["poisson_ratio"]
    return e / (2.0 * (1.0 + nu)), e / (3.0 * (1.0 - 2.0 * nu))


def yield_stress(material: dict, eqps):
    """sigma_y(eqps) and its slope d sigma_y / d eqps (arrays, real or complex)."""
    law = material["hardening"]
    s0 = material["yield_stress"]
    if law == "none":
        return s0 + 0.0 * eqps, 0.0 * eqps
    if law == "linear":
        h = material["hardening_modulus"]
        return s0 + h * eqps, h + 0.0 * eqps
    k, n = material["swift_k"], material["swift_n"]
    eps0 = material.get("swift_eps0") or (s0 / k) ** (1.0 / n)
    base = eps0 + eqps
    return k * base**n, n * k * base ** (n - 1.0)


def _series_or(y, small, series, closed):
    """Evaluate an analytic function of y by its series below `small`, else closed form."""
    y_small = np.where(y.real < small, y, small)  # keep each branch in its own domain
    y_big = np.where(y.real < small, 2 * small, y)
    with np.errstate(all="ignore"):
        return np.where(y.real < small, series(y_small), closed(y_big))


def _atanh_sqrt_over_sqrt(y):
    """atanh(sqrt(y)) / sqrt(y) = sum y^k / (2k + 1): analytic in y."""
    def series(y):
        out = np.zeros_like(y) + 1.0 / 21.0
        for k in range(9, -1, -1):
            out = 1.0 / (2 * k + 1) + y * out
        return out

    def closed(y):
        r = np.sqrt(y)
        return np.arctanh(r) / r

    return _series_or(y, 1e-2, series, closed)


def _cosh_sqrt(y):
    def series(y):
        out = np.zeros_like(y) + 1.0
        for k in range(10, 0, -1):
            out = 1.0 + y * out / ((2 * k) * (2 * k - 1))
        return out

    return _series_or(y, 1e-2, series, lambda y: np.cosh(np.sqrt(y)))


def _sinh_sqrt_over_sqrt(y):
    def series(y):
        out = np.zeros_like(y) + 1.0
        for k in range(10, 0, -1):
            out = 1.0 + y * out / ((2 * k + 1) * (2 * k))
        return out

    def closed(y):
        r = np.sqrt(y)
        return np.sinh(r) / r

    return _series_or(y, 1e-2, series, closed)


def log_sym2(a, b, c):
    """ln of the symmetric positive 2x2 [[a, c], [c, b]] = alpha I + beta A (no eigen solve)."""
    m = 0.5 * (a + b)
    d = 0.5 * (a - b)
    det = a * b - c * c
    g = _atanh_sqrt_over_sqrt((d * d + c * c) / (m * m))
    alpha = 0.5 * np.log(det) - g
    beta = g / m
    return alpha + beta * a, alpha + beta * b, beta * c


def exp_sym2(a, b, c):
    """exp of the symmetric 2x2 [[a, c], [c, b]]."""
    m = 0.5 * (a + b)
    d = 0.5 * (a - b)
    y = d * d + c * c
    em = np.exp(m)
    ch = _cosh_sqrt(y)
    sh = _sinh_sqrt_over_sqrt(y)
    return em * (ch + sh * d), em * (ch - sh * d), em * sh * c


def return_map(material: dict, q_trial, eqps_n, real_return=None):
    """Plastic multiplier of the radial return: q_trial - 3 G dg - sigma_y(eqps_n + dg) = 0.

    Safeguarded Newton on the real parts (bracket [0, q_trial / 3G], bisection when a step
    leaves it), then two Newton steps in the input's own number type, which carry the exact
    derivative through a complex perturbation. Returns (dgamma, yielding mask).
    real_return: (dgamma, mask) of the real parts when already known (skips the real solve).
    """
    shear, _ = elastic_moduli(material)
    if real_return is not None:
        dg, plastic = (np.asarray(a) for a in real_return)
        return _complex_steps(material, q_trial, eqps_n, dg, plastic, shear)
    qr = np.real(q_trial)
    er = np.real(eqps_n)
    sy0, _ = yield_stress(material, er)
    plastic = qr > sy0
    dg = np.zeros_like(qr)
    if not plastic.any():
        return np.zeros_like(q_trial), plastic
    q = qr[plastic]
    e = er[plastic]
    lo = np.zeros_like(q)
    hi = q / (3.0 * shear)
    x = np.zeros_like(q)
    # iterate only on the points not yet converged (each point's own iteration is unchanged;
    # the whole batch no longer waits on its slowest point)
    todo = np.arange(len(q))
    for _ in range(LOCAL_MAX_ITER):
        xt = x[todo]
        qt = q[todo]
        sy, slope = yield_stress(material, e[todo] + xt)
        f = qt - 3.0 * shear * xt - sy
        done = np.abs(f) <= LOCAL_TOL * qt
        if done.all():
            todo = todo[:0]
            break
        keep = ~done
        todo, xt, qt, f, slope = todo[keep], xt[keep], qt[keep], f[keep], slope[keep]
        lo[todo] = np.where(f > 0, xt, lo[todo])
        hi[todo] = np.where(f < 0, xt, hi[todo])
        step = xt + f / (3.0 * shear + slope)
        outside = (step <= lo[todo]) | (step >= hi[todo])
        x[todo] = np.where(outside, 0.5 * (lo[todo] + hi[todo]), step)
    else:
        sy, _ = yield_stress(material, e[todo] + x[todo])
        f = q[todo] - 3.0 * shear * x[todo] - sy
        if not np.all(np.abs(f) <= 1e-9 * q[todo]):
            raise FloatingPointError("local return-map Newton did not converge")
    dg[plastic] = x
    return _complex_steps(material, q_trial, eqps_n, dg, plastic, shear)


def _complex_steps(material, q_trial, eqps_n, dg, plastic, shear):
    """Two Newton steps from the real solution in the input's number type (complex: they
    carry the derivative; real: nothing to add)."""
    if not np.iscomplexobj(q_trial):
        return dg, plastic
    dgc = dg.astype(complex)
    if not plastic.any():
        return dgc, plastic
    for _ in range(2):
        sy, slope = yield_stress(material, eqps_n + dgc)
        f = q_trial - 3.0 * shear * dgc - sy
        dgc = np.where(plastic, dgc + f / (3.0 * shear + slope), 0.0)
    return dgc, plastic


def _returned_log_strain(material: dict, be_trial, eqps_n, real_return=None):
    """Deviatoric log strain after the radial return, volumetric log strain, dgamma.

    real_return: (dgamma, plastic) of the real parts, already solved (a complex evaluation
    then only adds the two Newton steps that carry the derivative)."""
    shear, _ = elastic_moduli(material)
    exx, eyy, exy = log_sym2(be_trial[..., 0], be_trial[..., 1], be_trial[..., 2])
    exx, eyy, exy = 0.5 * exx, 0.5 * eyy, 0.5 * exy
    ezz = 0.5 * np.log(be_trial[..., 3])
    vol = exx + eyy + ezz
    dxx, dyy, dzz = exx - vol / 3.0, eyy - vol / 3.0, ezz - vol / 3.0
    if material.get("plastic") and material.get("yield_stress") is not None:
        q = np.sqrt(6.0 * shear**2 * (dxx**2 + dyy**2 + dzz**2 + 2.0 * exy**2))
        dg, plastic = return_map(material, q, eqps_n, real_return)
        with np.errstate(all="ignore"):
            scale = np.where(dg.real > 0, 1.0 - 3.0 * shear * dg / np.where(dg.real > 0, q, 1),
                             1.0)
        dxx, dyy, dzz, exy = dxx * scale, dyy * scale, dzz * scale, exy * scale
    else:
        dg = np.zeros_like(vol)
        plastic = np.zeros(np.shape(vol), bool)
    return (dxx, dyy, dzz, exy), vol, dg, plastic


def _kirchhoff(material: dict, dev, vol):
    shear, bulk = elastic_moduli(material)
    dxx, dyy, dzz, exy = dev
    p = bulk * vol
    return np.stack([p + 2 * shear * dxx, p + 2 * shear * dyy, 2 * shear * exy,
                     p + 2 * shear * dzz], axis=-1)


def hencky_j2(material: dict, be_trial, eqps_n, return_mask: bool = False):
    """Kirchhoff stress, updated be and eqps from the trial elastic left Cauchy-Green tensor.

    be_trial: (..., 4) = (xx, yy, xy, zz). Returns tau (..., 4), be (..., 4), eqps, dgamma
    (and the yielding mask of the return map when return_mask).
    """
    (dxx, dyy, dzz, exy), vol, dg, plastic = _returned_log_strain(material, be_trial, eqps_n)
    eqps = eqps_n + dg
    tau = _kirchhoff(material, (dxx, dyy, dzz, exy), vol)
    bxx, byy, bxy = exp_sym2(2 * (dxx + vol / 3), 2 * (dyy + vol / 3), 2 * exy)
    bzz = np.exp(2 * (dzz + vol / 3))
    be = np.stack([bxx, byy, bxy, bzz], axis=-1)
    if return_mask:
        return tau, be, eqps, dg, plastic
    return tau, be, eqps, dg


def kirchhoff_derivative(material: dict, be_trial, eqps_n, real_return=None, step=1e-30):
    """d tau / d (be_xx, be_yy, be_xy) of the trial state, (..., 4, 3), by complex steps.

    The trial be_zz is fixed by the plane-strain kinematics, so three perturbations carry the
    whole material tangent; the exponential map back to be is not needed for it. Exact to
    round-off, like hencky_j2 with a complex trial (the same analytic operations)."""
    be = np.asarray(be_trial, float)
    pert = np.broadcast_to(be, (3,) + be.shape).astype(complex)
    for k in range(3):
        pert[k, ..., k] += 1j * step
    dev, vol, _, _ = _returned_log_strain(material, pert, np.broadcast_to(eqps_n, pert.shape[:-1]),
                                       None if real_return is None else
                                       tuple(np.broadcast_to(a, pert.shape[:-1])
                                             for a in real_return))
    tau = _kirchhoff(material, dev, vol)
    return np.moveaxis(tau.imag / step, 0, -1)


def elastic_energy(material: dict, be):
    """Stored energy density (per unit reference volume of the unstressed state)."""
    shear, bulk = elastic_moduli(material)
    exx, eyy, exy = log_sym2(be[..., 0], be[..., 1], be[..., 2])
    exx, eyy, exy = 0.5 * exx, 0.5 * eyy, 0.5 * exy
    ezz = 0.5 * np.log(be[..., 3])
    vol = exx + eyy + ezz
    dev2 = (exx - vol / 3) ** 2 + (eyy - vol / 3) ** 2 + (ezz - vol / 3) ** 2 + 2 * exy**2
    return 0.5 * bulk * vol**2 + shear * dev2


def mises(tau):
    """von Mises equivalent of a (..., 4) stress (xx, yy, xy, zz)."""
    m = (tau[..., 0] + tau[..., 1] + tau[..., 3]) / 3.0
    s2 = ((tau[..., 0] - m) ** 2 + (tau[..., 1] - m) ** 2 + (tau[..., 3] - m) ** 2
          + 2 * tau[..., 2] ** 2)
    return np.sqrt(1.5 * s2)


# ------------------------------------------------------------- compiled pointwise kernels
# The same law as above, one quadrature point at a time, in real arithmetic: the stress, the
# updated state and the exact derivative d tau / d (be_xx, be_yy, be_xy) by the chain rule
# (the log map's scalar functions differentiated in closed form, the return map linearised
# at its converged root, which is what the complex steps above compute). The vectorised,
# complex-capable functions above stay the reference: tests compare the two.
HARDENING_CODES = {"none": 0, "linear": 1, "swift": 2}


def kernel_parameters(material: dict) -> np.ndarray:
    """The material as the float array the compiled kernels read: shear, bulk, plastic (0/1),
    hardening code, sigma_0, H, K, n, eps0."""
    shear, bulk = elastic_moduli(material)
    plastic = bool(material.get("plastic")) and material.get("yield_stress") is not None
    law = material.get("hardening", "none") if plastic else "none"
    s0 = float(material["yield_stress"]) if plastic else 0.0
    k = n = eps0 = h = 0.0
    if law == "linear":
        h = float(material["hardening_modulus"])
    elif law == "swift":
        k, n = float(material["swift_k"]), float(material["swift_n"])
        eps0 = material.get("swift_eps0") or (s0 / k) ** (1.0 / n)
    return np.array([shear, bulk, float(plastic), float(HARDENING_CODES[law]), s0, h, k, n,
                     float(eps0)])


@njit(cache=True)
def _yield_point(mp, e):
    """sigma_y(e) and its slope for the kernel parameters mp (see kernel_parameters)."""
    law = mp[3]
    if law == 0.0:
        return mp[4], 0.0
    if law == 1.0:
        return mp[4] + mp[5] * e, mp[5]
    base = mp[8] + e
    # one power (the slope is n sigma_y / base), as exp(n log base): a little cheaper than
    # `**`, and called 3-4 times per plastic point
    sy = mp[6] * np.exp(mp[7] * np.log(base))
    return sy, mp[7] * sy / base


# Series coefficients of the compiled scalar functions, y^k terms for k = 0..10: atanh(sqrt y) /
# sqrt y = sum y^k / (2k + 1), cosh(sqrt y) = sum y^k / (2k)!, sinh(sqrt y) / sqrt y = sum
# y^k / (2k + 1)!. Horner on constants: the vectorised recursion divides at every term, a
# serial chain of divisions per point.
_ATANH_SERIES = np.array([1.0 / (2 * k + 1) for k in range(11)])
_COSH_SERIES = np.array([1.0 / math.factorial(2 * k) for k in range(11)])
_SINH_SERIES = np.array([1.0 / math.factorial(2 * k + 1) for k in range(11)])


@njit(cache=True)
def _atanh_ratio(y):
    """g(y) = atanh(sqrt y) / sqrt y and dg/dy (series below 1e-2, as _atanh_sqrt_over_sqrt)."""
    if y < 1e-2:
        g = _ATANH_SERIES[10]
        dg = 0.0
        for k in range(9, -1, -1):
            dg = g + y * dg  # derivative of the Horner recursion
            g = _ATANH_SERIES[k] + y * g
        return g, dg
    r = np.sqrt(y)
    g = np.arctanh(r) / r
    return g, (1.0 / (1.0 - y) - g) / (2.0 * y)


@njit(cache=True)
def _cosh_sinh_ratio(y):
    """cosh(sqrt y) and sinh(sqrt y) / sqrt y (series below 1e-2, as the vectorised ones)."""
    if y < 1e-2:
        ch = _COSH_SERIES[10]
        sh = _SINH_SERIES[10]
        for k in range(9, -1, -1):
            ch = _COSH_SERIES[k] + y * ch
            sh = _SINH_SERIES[k] + y * sh
        return ch, sh
    r = np.sqrt(y)
    return np.cosh(r), np.sinh(r) / r


@njit(cache=True)
def _log_sym2_point(a, b, c, dlog, derivatives):
    """ln [[a, c], [c, b]] = (lxx, lyy, lxy); dlog[i, j] = d l_i / d (a, b, c)_j on return
    when `derivatives` (a residual alone does not need them)."""
    m = 0.5 * (a + b)
    d = 0.5 * (a - b)
    det = a * b - c * c
    y = (d * d + c * c) / (m * m)
    g, gy = _atanh_ratio(y)
    alpha = 0.5 * np.log(det) - g
    beta = g / m
    if not derivatives:
        return alpha + beta * a, alpha + beta * b, beta * c
    # derivatives of m, d, det along a, b, c
    dm = (0.5, 0.5, 0.0)
    dd = (0.5, -0.5, 0.0)
    ddet = (b, a, -2.0 * c)
    dc = (0.0, 0.0, 1.0)
    for j in range(3):
        dy = (2.0 * d * dd[j] + 2.0 * c * dc[j]) / (m * m) - 2.0 * y * dm[j] / m
        dgj = gy * dy
        dalpha = 0.5 * ddet[j] / det - dgj
        dbeta = dgj / m - g * dm[j] / (m * m)
        dlog[0, j] = dalpha + dbeta * a + beta * (1.0 if j == 0 else 0.0)
        dlog[1, j] = dalpha + dbeta * b + beta * (1.0 if j == 1 else 0.0)
        dlog[2, j] = dbeta * c + beta * dc[j]
    return alpha + beta * a, alpha + beta * b, beta * c


@njit(cache=True)
def _return_point(mp, q, eqps_n):
    """Plastic multiplier of the radial return at one point (safeguarded Newton, the same
    iteration as return_map); (dgamma, plastic, converged, d sigma_y / d eqps at eqps_n +
    dgamma)."""
    shear = mp[0]
    sy, slope = _yield_point(mp, eqps_n)
    if not q > sy:
        return 0.0, False, True, slope
    lo, hi, x = 0.0, q / (3.0 * shear), 0.0
    for it in range(LOCAL_MAX_ITER):
        if it > 0:  # at x = 0 the yield check's sigma_y is the one
            sy, slope = _yield_point(mp, eqps_n + x)
        f = q - 3.0 * shear * x - sy
        if abs(f) <= LOCAL_TOL * q:
            return x, True, True, slope
        if f > 0:
            lo = x
        if f < 0:
            hi = x
        step = x + f / (3.0 * shear + slope)
        x = 0.5 * (lo + hi) if (step <= lo or step >= hi) else step
    sy, slope = _yield_point(mp, eqps_n + x)
    return x, True, abs(q - 3.0 * shear * x - sy) <= 1e-9 * q, slope


@njit(cache=True)
def hencky_point(mp, be, eqps_n, tau, be_new, dtau, dlog, tangent, trial_state=True):
    """Hencky J2 at one point: tau (4) and be_new (4) written, dtau (4, 3) = d tau / d (be_xx,
    be_yy, be_xy) when tangent; returns (eqps, dgamma, plastic, converged). Without
    `trial_state` be_new is left untouched (a residual alone, e.g. a line-search trial, needs
    tau only).

    Parameters
    ----------
    mp : (9,) float array, kernel_parameters(material)
    be : (4,) trial elastic left Cauchy-Green tensor (xx, yy, xy, zz)
    eqps_n : committed equivalent plastic strain
    tau, be_new : (4,) outputs
    dtau : (4, 3) output (left untouched unless tangent)
    dlog : (3, 3) scratch (the caller's: no allocation per point)
    tangent, trial_state : bool
    """
    shear, bulk = mp[0], mp[1]
    lxx, lyy, lxy = _log_sym2_point(be[0], be[1], be[2], dlog, tangent)
    exx, eyy, exy = 0.5 * lxx, 0.5 * lyy, 0.5 * lxy
    ezz = 0.5 * np.log(be[3])
    vol = exx + eyy + ezz
    dxx, dyy, dzz = exx - vol / 3.0, eyy - vol / 3.0, ezz - vol / 3.0
    dg, plastic, ok = 0.0, False, True
    q = 0.0
    slope = 0.0
    if mp[2] > 0.0:
        q = np.sqrt(6.0 * shear * shear * (dxx * dxx + dyy * dyy + dzz * dzz + 2.0 * exy * exy))
        dg, plastic, ok, slope = _return_point(mp, q, eqps_n)
    scale = 1.0 - 3.0 * shear * dg / q if dg > 0.0 else 1.0
    sxx, syy, szz, sxy = dxx * scale, dyy * scale, dzz * scale, exy * scale
    p = bulk * vol
    tau[0] = p + 2.0 * shear * sxx
    tau[1] = p + 2.0 * shear * syy
    tau[2] = 2.0 * shear * sxy
    tau[3] = p + 2.0 * shear * szz
    if trial_state:
        v3 = vol / 3.0
        bxx_m = 2.0 * (sxx + v3)
        byy_m = 2.0 * (syy + v3)
        bxy_m = 2.0 * sxy
        m = 0.5 * (bxx_m + byy_m)
        d = 0.5 * (bxx_m - byy_m)
        ch, sh = _cosh_sinh_ratio(d * d + bxy_m * bxy_m)
        em = np.exp(m)
        be_new[0] = em * (ch + sh * d)
        be_new[1] = em * (ch - sh * d)
        be_new[2] = em * sh * bxy_m
        be_new[3] = np.exp(2.0 * (szz + v3))
    if tangent:
        for j in range(3):
            dexx, deyy, dexy = 0.5 * dlog[0, j], 0.5 * dlog[1, j], 0.5 * dlog[2, j]
            dvol = dexx + deyy
            ddxx, ddyy, ddzz = dexx - dvol / 3.0, deyy - dvol / 3.0, -dvol / 3.0
            dscale = 0.0
            if dg > 0.0:
                dq = 6.0 * shear * shear * (dxx * ddxx + dyy * ddyy + dzz * ddzz
                                            + 2.0 * exy * dexy) / q
                ddg = dq / (3.0 * shear + slope)
                dscale = -3.0 * shear * (ddg / q - dg * dq / (q * q))
            dp = bulk * dvol
            dtau[0, j] = dp + 2.0 * shear * (dscale * dxx + scale * ddxx)
            dtau[1, j] = dp + 2.0 * shear * (dscale * dyy + scale * ddyy)
            dtau[2, j] = 2.0 * shear * (dscale * exy + scale * dexy)
            dtau[3, j] = dp + 2.0 * shear * (dscale * dzz + scale * ddzz)
    return eqps_n + dg, dg, plastic, ok
