"""SPH elastic dynamics: P-wave speed; the oscillating plate of Gray, Monaghan & Swift."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sph.solver import Simulation
from verification.case import load_case


def free_body_problem(polygon, spacing, material=None, **sph):
    """A problem dict whose dies are far away: the body moves freely (elastic)."""
    problem = load_case("homogeneous_compression", [f"sph.spacing={spacing}"]).problem()
    problem["workpiece"]["boundary"] = np.asarray(polygon, dtype=float)
    mat = problem["workpiece"]["material"]
    mat.update(plastic=False, yield_stress=None, hardening="none")
    if material:
        mat.update(material)
    for d in problem["dies"]:
        d["surface"] = d["surface"] + np.array([0.0, 10.0 if d["side"] == "above" else -10.0])
    problem["sph"].update(sph)
    return problem


def step(sim, dt):
    sim.compute_rates()
    sim.dt_last = dt
    sim.kick_drift(dt)
    sim.t += dt
    sim.dt_prev = dt
    sim.step_index += 1


def test_p_wave_speed():
    """A smooth one-way pulse (velocity and the matching uniaxial-strain stress, 16 mm long)
    in a wide elastic block: its centroid on the centre line travels at the P-wave speed
    sqrt((K + 4G/3)/rho) within 2 % (least-squares slope), before any lateral release
    from the free sides reaches the centre line."""
    dx = 1e-3
    W, H = 0.09, 0.06
    poly = [[-W / 2, -H / 2], [W / 2, -H / 2], [W / 2, H / 2], [-W / 2, H / 2]]
    sim = Simulation(free_body_problem(poly, dx))
    b = sim.workpiece
    mat = b.mat
    c = mat.c
    lam = mat.K - 2 * mat.G / 3
    y0, wl, v0 = -H / 2 + 6e-3, 16e-3, 0.1
    y = b.X0[:, 1]
    inside = (y > y0) & (y < y0 + wl)
    v = np.where(inside, v0 * np.sin(np.pi * (y - y0) / wl) ** 2, 0.0)
    b.v[:, 1] = v
    b.stress[:, 1] = -mat.rho0 * c * v
    b.stress[:, 0] = b.stress[:, 3] = lam / (lam + 2 * mat.G) * b.stress[:, 1]
    column = np.flatnonzero(np.abs(b.X0[:, 0]) < 2.6 * dx)
    dt = 0.3 * sim.h / c
    t_end = 25e-3 / c
    assert (W / 2 - 3e-3) / c > t_end  # release from the sides arrives later
    times, cent = [], []
    while sim.t < t_end:
        step(sim, dt)
        vv = b.v[column, 1]
        times.append(sim.t)
        cent.append(np.sum(b.x[column, 1] * vv) / np.sum(vv))
    times, cent = np.array(times), np.array(cent)
    later = times > 0.2 * t_end
    speed = np.polyfit(times[later], cent[later], 1)[0]
    print(f"P-wave speed {speed:.1f} m/s, theory {c:.1f} m/s ({speed / c - 1:+.2%})")
    assert abs(speed / c - 1) < 0.02


def plate_period(n_thick: int, **sph) -> tuple[float, float]:
    """Measured first period of the clamped GMS plate with n_thick particles across, and
    thin-plate theory."""
    E, nu, rho = 2e6, 0.3975, 1000.0
    L, H = 0.2, 0.02
    dx = H / n_thick
    clamp = 4 * dx
    poly = [[-clamp, -H / 2], [L, -H / 2], [L, H / 2], [-clamp, H / 2]]
    sim = Simulation(free_body_problem(poly, dx, dict(youngs_modulus=E, poisson_ratio=nu,
                                                      density=rho), **sph))
    b = sim.workpiece
    kL = 1.875
    k = kL / L
    Mv = math.sin(kL) + math.sinh(kL)
    Nv = math.cos(kL) + math.cosh(kL)
    Q = 2 * (math.cos(kL) * math.sinh(kL) - math.sin(kL) * math.cosh(kL))
    x = b.X0[:, 0]
    shape = (Mv * (np.cos(k * x) - np.cosh(k * x)) - Nv * (np.sin(k * x) - np.sinh(k * x))) / Q
    c0 = math.sqrt(E / rho)
    vf = 0.01
    free = x > 0
    b.v[free, 1] = vf * c0 * shape[free] / abs(shape[free][np.argmax(x[free])])
    fixed = ~free
    omega2 = E * H ** 2 * k ** 4 / (12 * rho * (1 - nu ** 2))
    period = 2 * math.pi / math.sqrt(omega2)
    tip = np.flatnonzero(np.isclose(x, x.max()))
    dt = 0.3 * sim.h / b.mat.c
    ts, ys = [], []
    while sim.t < 1.3 * period:
        step(sim, dt)
        b.v[fixed] = 0.0
        b.x[fixed] = b.X0[fixed]
        ts.append(sim.t)
        ys.append(b.x[tip, 1].mean() - b.X0[tip, 1].mean())
    ts, ys = np.array(ts), np.array(ys)
    sign = np.sign(ys)
    cross = np.flatnonzero(sign[1:] != sign[:-1])
    tc = ts[cross] - ys[cross] * (ts[cross + 1] - ts[cross]) / (ys[cross + 1] - ys[cross])
    assert len(tc) == 2, tc  # one clean oscillation: crossings near T/2 and T
    return float(tc[-1]), period


@pytest.mark.slow  # many wave periods: in make verify, make test keeps the shorter wave checks
def test_oscillating_plate_period():
    """Gray, Monaghan & Swift (2001) plate: L 0.2 m, H 0.02 m, E 2e6 Pa, nu 0.3975,
    rho 1000, clamped over one end, V_f = 0.01, 8 particles across, with the hourglass
    control on (sph.hourglass_control = 10): first period within 6 % of thin-plate theory
    T = 2 pi / omega, omega^2 = E H^2 k^4 / (12 rho (1 - nu^2)), kL = 1.875 (T = 0.254 s).
    Measured +4.45 % here (+4.3 % with the former correction bound 0.25) and +3.9 % at 12
    across; the coefficient matters (20: -2.7 % and +0.2 %), and without it the plate is too
    soft (next test). The core's default stays 0: in plastic forming the control stiffens the
    body (measurements in sph/parameters.py)."""
    measured, theory = plate_period(8, hourglass_control=10.0)
    print(f"plate period {measured:.4f} s, theory {theory:.4f} s "
          f"({measured / theory - 1:+.2%})")
    assert abs(measured / theory - 1) < 0.06


@pytest.mark.slow
def test_oscillating_plate_without_hourglass_control_converges():
    """The same plate with the core's defaults (no hourglass control): +15 % at 8 and +9 %
    at 12 particles across — first-order convergence, the error grows with h (the corrected
    collocation admits zero-energy modes that soften bending). Asserted: the error shrinks
    with resolution, and the first-order Richardson extrapolation of the period is within
    6 % of thin-plate theory."""
    from tests.side_by_side import side_by_side

    periods = side_by_side({8: (plate_period, (8,)), 12: (plate_period, (12,))})
    (t8, theory), (t12, _) = periods[8], periods[12]
    extrapolated = t12 + (t12 - t8) * (1 / 12) / (1 / 8 - 1 / 12)
    print(f"plate period: 8 across {t8:.4f} s, 12 across {t12:.4f} s, extrapolated "
          f"{extrapolated:.4f} s, theory {theory:.4f} s")
    assert abs(t12 / theory - 1) < abs(t8 / theory - 1)
    assert abs(extrapolated / theory - 1) < 0.06
