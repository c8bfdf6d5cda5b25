"""Leapfrog kick-drift with the power bookkeeping and the per-step health checks."""

from __future__ import annotations

import math

from numba import njit, prange


@njit(cache=True, parallel=True)
def kick_drift(x, v, m, a_phys, a_num, fc, stress, dt_kick, dt_drift):
    """v^{n+1/2} = v^{n-1/2} + dt_kick a^n;  x^{n+1} = x^n + dt_drift v^{n+1/2}.

    Works use the mean velocity of the kick, v_avg = (v^{n-1/2} + v^{n+1/2}) / 2, for which
    the leapfrog kinetic energy change is exactly dt_kick sum_i F_i . v_avg.

    Parameters
    ----------
    x, v : (N, 2) float arrays, in/out
    m : (N,) float array
    a_phys, a_num : (N, 2) float arrays
        Accelerations from stress and from the numerical terms (viscosity, artificial stress).
    fc : (N, 2) float array
        Contact forces, N/m.
    stress : (N, 4) float array
        Checked for non-finite values.
    dt_kick, dt_drift : float

    Returns
    -------
    tuple
        (contact power on particles, numerical power, kinetic energy at n+1/2, max speed,
        index of the first non-finite particle or -1, index of the fastest particle).
    """
    n = x.shape[0]
    p_con = 0.0
    p_num = 0.0
    ke = 0.0
    bad = n
    for i in prange(n):
        mi = m[i]
        ox = v[i, 0]
        oy = v[i, 1]
        nx = ox + dt_kick * (a_phys[i, 0] + a_num[i, 0] + fc[i, 0] / mi)
        ny = oy + dt_kick * (a_phys[i, 1] + a_num[i, 1] + fc[i, 1] / mi)
        ax = 0.5 * (ox + nx)
        ay = 0.5 * (oy + ny)
        p_con += fc[i, 0] * ax + fc[i, 1] * ay
        p_num += mi * (a_num[i, 0] * ax + a_num[i, 1] * ay)
        ke += 0.5 * mi * (nx * nx + ny * ny)
        v[i, 0] = nx
        v[i, 1] = ny
        x[i, 0] += dt_drift * nx
        x[i, 1] += dt_drift * ny
        s = nx + ny + stress[i, 0] + stress[i, 1] + stress[i, 2] + stress[i, 3]
        if not math.isfinite(s):
            bad = min(bad, i)
    vmax2 = 0.0
    imax = 0
    for i in range(n):
        s2 = v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1]
        if s2 > vmax2:
            vmax2 = s2
            imax = i
    return p_con, p_num, ke, math.sqrt(vmax2), (bad if bad < n else -1), imax
