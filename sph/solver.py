"""Orchestration: bodies, dies, the ordered physics steps of a scene, the time loop, output.

A step is a small object with a `name` and `__call__(sim)`; the scene builds only the steps
it needs (no plasticity step for an elastic body, no artificial-stress step when it is off,
a frictionless contact step when mu = 0), and each step's wall time is measured, so
`summary.json` lists the steps that ran and their shares. Bodies are never summed together in
SPH sums: each body has its own neighbour table and pair passes, and bodies meet only through
contact steps: `RigidContactStep` against the rigid dies, `BodyContactStep` against the
elastic particle dies (each a body of its own, `ElasticDie`).

Time stepping (leapfrog, velocities at half steps): at t^n the kinematics pass takes the
velocity gradient of v^{n-1/2} on x^n, the material step advances stress and density over the
previous step dt_{n-1}, the momentum pass and the contact steps give a^n, then
v^{n+1/2} = v^{n-1/2} + (dt_{n-1} + dt_n)/2 a^n and x^{n+1} = x^n + dt_n v^{n+1/2}.
"""

from __future__ import annotations

import math
import time

import numpy as np

from . import contact, integrate, kernels, lattice, material, passes, projection, records
from .errors import InputError, PhysicalFailure
from .parameters import COURANT_LIMIT

SPEED_LIMIT = 10.0  # particles faster than this many sound speeds stop the run
ENERGY_CHECK_EVERY = 20  # steps between energy-error checks (and at every output row)


PARALLEL_FROM = 4000  # particles; below this one thread is faster (fork/join cost per pass)


def choose_threads(n_particles: int) -> int:
    """Threads for a run, a function of the run alone (so the same case gives the same
    numbers: the parallel energy and power sums depend on the thread count):
    SPH_NUM_THREADS if set, else 1 below PARALLEL_FROM particles (fork/join cost per pass),
    else numba's thread count (NUMBA_NUM_THREADS, the machine's cores by default). Machine
    load does not enter: the numbers would then depend on what else runs. The thread count
    used is written into the summary as `threads`."""
    import os

    import numba

    top = numba.config.NUMBA_NUM_THREADS
    env = os.environ.get("SPH_NUM_THREADS")
    if env:
        return max(1, min(top, int(env)))
    if n_particles < PARALLEL_FROM:
        return 1
    return top


# ----------------------------------------------------------------------------- set-up pieces
class Material:
    """Elastic constants and hardening of one material dict (docs/contracts.md)."""

    def __init__(self, d: dict):
        e, nu = float(d["youngs_modulus"]), float(d["poisson_ratio"])
        self.name = d.get("name", "")
        self.E, self.nu = e, nu
        self.G = e / (2.0 * (1.0 + nu))
        self.K = e / (3.0 * (1.0 - 2.0 * nu))
        self.M = self.K + 4.0 * self.G / 3.0  # P-wave modulus
        self.rho0 = float(d["density"])
        self.c = math.sqrt(self.M / self.rho0)
        self.plastic = bool(d.get("plastic", d.get("yield_stress") is not None))
        self.y0 = float(d["yield_stress"]) if self.plastic else 0.0
        law = d.get("hardening", "none") if self.plastic else "none"
        self.law = material.HARDENING_CODES[law]
        self.hmod = float(d.get("hardening_modulus") or 0.0)
        self.sk = float(d.get("swift_k") or 0.0)
        self.sn = float(d.get("swift_n") or 0.0)
        if law == "swift":
            self.se0 = float(d.get("swift_eps0") or (self.y0 / self.sk) ** (1.0 / self.sn))
        else:
            self.se0 = 0.0
        self.parameters = records.MaterialParameters(
            G=self.G, K=self.K, E=self.E, c=self.c, y0=self.y0, law=int(self.law),
            hmod=self.hmod, sk=self.sk, sn=self.sn, se0=self.se0)

    def hardening_args(self):
        return (self.y0, self.law, self.hmod, self.sk, self.sn, self.se0)


class Ramp:
    """Die velocity factor f(t) = (1 - cos(pi t / T)) / 2 for t < T, then 1; S = int f dt."""

    def __init__(self, T: float):
        self.T = float(T)

    def factor(self, t: float) -> float:
        if self.T <= 0.0 or t >= self.T:
            return 1.0
        return 0.5 * (1.0 - math.cos(math.pi * t / self.T))

    def integral(self, t: float) -> float:
        T = self.T
        if T <= 0.0:
            return t
        if t >= T:
            return 0.5 * T + (t - T)
        return 0.5 * t - T * math.sin(math.pi * t / T) / (2.0 * math.pi)

    def time_for(self, s: float) -> float:
        """Inverse of `integral`."""
        T = self.T
        if T <= 0.0:
            return s
        if s >= 0.5 * T:
            return s + 0.5 * T
        lo, hi = 0.0, T
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if self.integral(mid) < s:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)


class RigidDie:
    """A rigid die: its surface in its own frame, a segment grid, the prescribed motion."""

    def __init__(self, d: dict, ramp: Ramp, reach: float, cell: float):
        self.name = d["name"]
        self.side = d["side"]
        self.V = np.asarray(d["velocity"], dtype=float)
        self.ramp = ramp
        self.grid = contact.SegmentGrid(d["surface"], d["side"], reach, cell)
        self.grid_record = records.die_grid(self.grid)
        # only a die with a concave corner gives images across its other faces
        self.concave_corners = bool(np.any(self.grid.vertex_turn < 0.0))
        self.force = np.zeros(2)  # force on the workpiece particles at the last step
        self.impulse = np.zeros(2)  # sum of force x travel since `take_impulses`
        self.n_contact = 0
        self.n_stick = 0

    def displacement(self, t):
        return self.V * self.ramp.integral(t)

    def velocity(self, t):
        return self.V * self.ramp.factor(t)


class ElasticDie:
    """An elastic particle die (`model = "elastic"`): a particle body of its own
    material on the contracts lattice of `dies[i].body`, elastic only, with its own neighbour
    table. Its back rows (particles farther than thickness - spacing from the surface) are
    driven at the die velocity with the solver's ramp; its surface rows (within one spacing of
    the surface polyline) carry the contact with the workpiece. `force` is the force on the
    workpiece (the negative of the sum of contact forces on the die), as for a rigid die."""

    def __init__(self, d: dict, ramp: Ramp, spacing: float, h: float, skin: float):
        self.name = d["name"]
        self.side = d["side"]
        self.V = np.asarray(d["velocity"], dtype=float)
        self.ramp = ramp
        poly = np.asarray(d["body"], dtype=float)
        pts, volumes = lattice.lattice_volumes(np.asarray(d["body"], dtype=float), spacing)
        self.body = Body(d["name"], pts, Material(d["material"]), spacing, h, skin, volumes)
        surface = np.asarray(d["surface"], dtype=float)
        dist = contact.polyline_distance(pts, surface)
        thickness = float(d["thickness"])
        back = dist > thickness - spacing
        self.back = np.flatnonzero(back).astype(np.int64)
        self.surface_idx = np.flatnonzero((dist < spacing) & ~back).astype(np.int64)
        grid = contact.SegmentGrid(surface, self.side, 2.0 * spacing, spacing)
        default = np.array([0.0, -1.0]) if self.side == "above" else np.array([0.0, 1.0])
        n0 = np.tile(default, (len(self.surface_idx), 1))
        for s, j in enumerate(self.surface_idx):
            f, g, a, b, _ = contact.closest_on_surface(pts[j, 0], pts[j, 1], *grid_args(grid))
            if f:
                n0[s] = (a, b)
        self.n0 = np.ascontiguousarray(n0)
        self.dcon = np.minimum(0.5 * spacing,
                               lattice.outline_distance(pts[self.surface_idx], poly))
        self.surface = records.surface(self.surface_idx, self.n0, self.dcon,
                                       contact.surface_neighbours(pts[self.surface_idx],
                                                                  self.n0, spacing))
        self.force = np.zeros(2)
        self.impulse = np.zeros(2)  # sum of force x travel since `take_impulses`
        self.n_contact = 0
        self.n_stick = 0
        self.drive_force = np.zeros(2)  # force of the drive on the back rows, last step

    def displacement(self, t):
        return self.V * self.ramp.integral(t)

    def velocity(self, t):
        return self.V * self.ramp.factor(t)


def grid_args(g):
    return (g.seg, g.normal, g.origin, g.cell, g.nx, g.ny, g.start, g.items,
            g.x_range[0], g.x_range[1])


def elastic_die_particles(d: dict, spacing: float) -> np.ndarray:
    """The particles of an elastic die: the contracts lattice on `dies[i].body`."""
    return lattice.lattice(np.asarray(d["body"], dtype=float), spacing)


class Body:
    """One particle body: state arrays, its neighbour table and per-entry pass factors."""

    def __init__(self, name: str, positions: np.ndarray, mat: Material, spacing: float,
                 h: float, skin: float, volumes: np.ndarray):
        n = len(positions)
        self.name = name
        self.mat = mat
        self.spacing = spacing
        self.h = h
        self.skin = skin
        self.X0 = np.ascontiguousarray(positions, dtype=float)
        self.x = self.X0.copy()
        self.v = np.zeros((n, 2))
        self.rho = np.full(n, mat.rho0)
        self.m = mat.rho0 * np.asarray(volumes, dtype=float)
        # a full cell's mass: the contact laws scale their springs by m / m_cell so that a
        # clipped outline particle keeps a full one's contact frequency (and the time step)
        self.m_cell = mat.rho0 * spacing * spacing
        self.stress = np.zeros((n, 4))
        self.eqps = np.zeros(n)
        self.F = np.tile(np.array([1.0, 0.0, 0.0, 1.0]), (n, 1))
        self.L = np.zeros((n, 4))
        self.B = np.zeros((n, 3))
        self.T = np.zeros((n, 4))
        self.R = np.zeros((n, 3))
        self.a_phys = np.zeros((n, 2))
        self.a_num = np.zeros((n, 2))
        self.fc = np.zeros((n, 2))
        # mirror images behind rigid dies (none: gdie = -1)
        self.gdie = np.full(n, -1, np.int64)
        self.gn = np.zeros((n, 2))
        self.ggap = np.zeros(n)
        self.gvd = np.zeros((n, 2))
        self.gw = np.zeros(n)
        self.gk = np.zeros(n, np.int64)
        self.goff = np.zeros((records.IMAGE_SLOTS, n, 2))
        self.gsn = np.zeros((records.IMAGE_SLOTS, n, 2))
        self.gsw = np.zeros((records.IMAGE_SLOTS, n))
        self.gnear = np.zeros(n, np.bool_)
        self.fg = np.zeros((1, n, 2))
        self.Lg = np.zeros((n, 4))
        self.max_neighbours = 64
        self.x_built = None
        self.rebuilds = 0
        self.neighbours_mean = 0.0
        # the kernels' views of these arrays: the arrays are updated in place, never
        # replaced, except the neighbour table (a new record at each rebuild) and fg
        self.particles = records.particles(
            self.x, self.v, self.m, self.rho, self.X0, self.stress, self.eqps, self.F,
            self.L, self.B, self.T, self.R, self.a_phys, self.a_num, self.fc)
        self.neighbours = None
        self.images = None
        self.set_image_dies(1)

    def set_image_dies(self, dies: int) -> None:
        """Room for the image forces of `dies` dies (fg), and the images record on it."""
        self.fg = np.zeros((dies, len(self.x), 2))
        self.images = records.images(self.gdie, self.gn, self.ggap, self.gvd, self.gw,
                                     self.Lg, self.fg, self.gk, self.goff, self.gsn,
                                     self.gsw, self.gnear)

    def ensure_neighbours(self) -> None:
        if self.x_built is not None:
            moved = kernels.max_displacement(self.x, self.x_built)
            if 2.0 * moved < self.skin:
                return
        radius = 2.0 * self.h + self.skin
        while True:
            nbr, count = kernels.build_neighbours(self.x, radius, self.max_neighbours)
            if count.max() <= self.max_neighbours:
                break
            self.max_neighbours = int(count.max()) + 16
        # rows only as wide as this build needs: the pair passes then stream three compact
        # (N, width) tables (indices, kernel gradients, artificial-stress factors) instead
        # of mostly empty ones (about 20 of 64 entries used at h = 1.3 dx)
        width = max(1, int(count.max()))
        self.nbr = np.ascontiguousarray(nbr[:, :width]) if width < nbr.shape[1] else nbr
        self.count = count
        self.grad = np.zeros((len(self.x), width))
        self.art_factor = np.zeros((len(self.x), width))
        self.neighbours = records.neighbours(self.nbr, self.count, self.grad, self.art_factor)
        self.x_built = self.x.copy()
        self.rebuilds += 1
        self.neighbours_mean = float(count.mean())


# ------------------------------------------------------------------------------- the steps
class Step:
    name = "step"

    def __init__(self):
        self.seconds = 0.0

    def __call__(self, sim):
        raise NotImplementedError

    def state(self) -> dict:
        """State this step carries from one step to the next (checkpoints)."""
        return {}

    def restore(self, state: dict) -> None:
        pass


class NeighbourStep(Step):
    name = "neighbours"

    def __call__(self, sim):
        for body in sim.bodies:
            body.ensure_neighbours()


class KinematicsStep(Step):
    """Pass 1: kernel gradients, velocity gradient (renormalised if asked)."""

    name = "kinematics"

    def __call__(self, sim):
        p = sim.params
        for b in sim.bodies:
            passes.velocity_gradient(b.particles, b.neighbours, b.images, b.h, sim.kernel,
                                     p["kernel_correction"], p["correction_min_eigenvalue"],
                                     sim.want_art, sim.w_spacing,
                                     p["artificial_stress_exponent"], sim.use_ghosts)


class StressStep(Step):
    """Jaumann rotation, elastic predictor and (plastic bodies) the radial return, or the
    paper's Prandtl-Reuss tangent (`sph.update = "prandtl_reuss"`) with its drift off the
    yield surface measured every step (`sim.drift_max`: max |q / sigma_y - 1| since the last
    output row; `sim.drift_max_run`: over the run)."""

    def __init__(self, plastic: bool, update: str = "radial_return", pr_return: bool = False):
        super().__init__()
        self.plastic = plastic
        self.prandtl_reuss = plastic and update == "prandtl_reuss"
        self.pr_return = bool(pr_return)
        if self.prandtl_reuss:
            self.name = "prandtl_reuss_update"
        else:
            self.name = "elastoplastic_update" if plastic else "elastic_update"

    def __call__(self, sim):
        e_el = 0.0
        for b in sim.bodies:
            mt = b.mat
            if self.prandtl_reuss and mt.plastic:
                if not hasattr(b, "drift"):
                    b.drift = np.zeros(len(b.x))
                e, wp = material.stress_update_prandtl_reuss(
                    b.particles, sim.dt_prev, mt.parameters, True, self.pr_return, b.drift)
                dmax = float(np.max(np.abs(b.drift))) if len(b.drift) else 0.0
                sim.drift_max = max(sim.drift_max, dmax)
                sim.drift_max_run = max(sim.drift_max_run, dmax)
            else:
                e, wp = material.stress_update(b.particles, sim.dt_prev, mt.parameters,
                                               self.plastic and mt.plastic)
            e_el += e
            sim.plastic_work += wp
        sim.elastic_energy = e_el
        if sim.use_ghosts:
            b = sim.workpiece
            sim.ghost_power = passes.image_power(b.m, b.rho, b.stress, b.Lg)


class ArtificialStressStep(Step):
    name = "artificial_stress"

    def __call__(self, sim):
        eps = sim.params["artificial_stress_epsilon"]
        for b in sim.bodies:
            passes.artificial_stress_tensor(b.stress, b.rho, eps, b.R)


class MomentumStep(Step):
    """Pass 2: symmetric momentum, artificial viscosity (and artificial stress)."""

    name = "momentum"

    def __call__(self, sim):
        p = sim.params
        for b in sim.bodies:
            passes.stress_flux(b.stress, b.B, b.rho, b.T)
            passes.momentum(b.particles, b.neighbours, b.images, b.mat.parameters, b.h,
                            sim.kernel, p["viscosity_alpha"], p["viscosity_beta"],
                            p["viscosity_reconstruction"], sim.want_art, sim.use_ghosts,
                            p["hourglass_control"])
            if sim.use_ghosts:
                np.sum(b.fg, axis=0, out=b.fc)
            else:
                b.fc[:] = 0.0


class DieGeometryStep(Step):
    """Closest points, gaps and normals against every rigid die; the mirror images."""

    name = "die_geometry"

    def __init__(self, sim):
        super().__init__()
        n, nd = len(sim.workpiece.x), len(sim.dies) + len(sim.elastic_dies)
        # each particle's two surface particles of each elastic die, the second one's share
        self.partner = [np.full((n, 2), -1, np.int64) for _ in sim.elastic_dies]
        self.partner_share = [np.zeros(n) for _ in sim.elastic_dies]
        self.found = np.zeros((nd, n), dtype=np.bool_)
        self.gap = np.zeros((nd, n))
        self.nrm = np.zeros((nd, n, 2))
        self.deff = np.zeros((nd, n))
        self.curv = np.zeros((nd, n))
        self.vdie = np.zeros((nd, 2))
        self.landed_share = np.zeros(n)
        self.contact_stress = np.zeros((n, 3))  # the images' release test (contact_stress)
        self.proximity = [records.proximity(self.found[k], self.gap[k], self.nrm[k],
                                            self.deff[k], self.curv[k]) for k in range(nd)]
        sim.workpiece.set_image_dies(nd)
        self.candidates = [None] * nd
        self.cand_u = [None] * nd
        self.cand_build = -1

    def update_candidates(self, sim, k, d, u):
        """Particles inside the die's grid box (plus the skin), rebuilt with the neighbour
        table or when the die has moved half a skin since."""
        b = sim.workpiece
        g = d.grid
        lo = g.origin - b.skin
        hi = g.origin + np.array([g.nx, g.ny]) * g.cell + b.skin
        p = b.x - u
        inside = np.all((p > lo) & (p < hi), axis=1)
        self.candidates[k] = np.flatnonzero(inside).astype(np.int64)
        self.cand_u[k] = u.copy()

    def state(self) -> dict:
        out = {"cand_build": self.cand_build}
        for k, (c, u) in enumerate(zip(self.candidates, self.cand_u, strict=True)):
            if c is not None:
                out[f"cand{k}"] = c
                out[f"cand_u{k}"] = u
        return out

    def restore(self, state: dict) -> None:
        self.cand_build = int(state["cand_build"])
        for k in range(len(self.candidates)):
            if f"cand{k}" in state:
                self.candidates[k] = np.asarray(state[f"cand{k}"], dtype=np.int64)
                self.cand_u[k] = np.asarray(state[f"cand_u{k}"], dtype=float)

    def __call__(self, sim):
        b = sim.workpiece
        rebuilt = b.rebuilds != self.cand_build
        self.cand_build = b.rebuilds
        shifts = []
        for k, d in enumerate(sim.dies):
            u = d.displacement(sim.t)
            shifts.append(u)
            last = self.cand_u[k]  # two values: a numpy reduction costs more than its work
            if rebuilt or last is None or \
                    2.0 * max(abs(u[0] - last[0]), abs(u[1] - last[1])) >= b.skin:
                self.update_candidates(sim, k, d, u)
            self.vdie[k] = d.velocity(sim.t)
            contact.die_geometry(b.particles, sim.dcon, d.grid_record, u[0], u[1],
                                 sim.die_reach, self.proximity[k], self.candidates[k])
        nr = len(sim.dies)
        # an elastic die reaches the particles a rigid one does: its surface particle sits
        # up to its contact distance (half a spacing) behind the surface and half a surface
        # spacing aside, so the partner search is 1.5 spacings wider than the gap reach
        search = sim.die_reach + 1.5 * sim.spacing
        for e, d in enumerate(sim.elastic_dies):
            k = nr + e
            db = d.body
            self.vdie[k] = db.v[d.surface_idx].mean(axis=0)
            contact.body_geometry(b.particles, sim.dcon, db.particles, d.surface,
                                  sim.die_reach, search, self.proximity[k], self.partner[e],
                                  self.partner_share[e])
        if sim.use_ghosts:
            contact.contact_stress(b.particles, b.neighbours, self.found, self.gap, self.deff,
                                   sim.h, sim.kernel, self.contact_stress)
            contact.select_ghosts(b.particles, b.neighbours, sim.spacing, self.found,
                                  self.gap, self.nrm, self.deff, self.curv, nr,
                                  self.vdie, 2.0 * sim.h, b.images, self.landed_share,
                                  self.contact_stress, sim.release_stress)
            for k, d in enumerate(sim.dies):
                if d.concave_corners:
                    contact.corner_images(b.particles, b.neighbours, sim.spacing,
                                          self.found[k], self.deff[k], d.grid_record,
                                          shifts[k][0], shifts[k][1], k, 2.0 * sim.h,
                                          b.images, self.contact_stress,
                                          sim.release_stress)
            contact.mark_image_neighbours(b.neighbours, b.images)
            for e, d in enumerate(sim.elastic_dies):
                # an image against an elastic die moves with the die where it stands: its
                # partners' velocity, not the surface row's mean, blended with the
                # particle's own as it lands (no strain before touch)
                on = np.flatnonzero(b.gdie == nr + e)
                pj, pq = self.partner[e][on, 0], self.partner[e][on, 1]
                tau = self.partner_share[e][on, None]
                local = (1.0 - tau) * d.body.v[pj] + tau * d.body.v[pq]
                share = self.landed_share[on, None]
                b.gvd[on] = b.v[on] + share * (local - b.v[on])


def contact_law(sim, mu: float, die_body=None) -> records.ContactLaw:
    """The penalty law of a contact step: the run's stiffnesses and damping, this mu, and the
    full-cell masses its springs are scaled by (the die body's: inf for a rigid die)."""
    return records.ContactLaw(k=sim.k_contact, zeta=sim.params["contact_damping"], mu=mu,
                              kt=sim.k_tangent, friction=mu > 0.0,
                              m_cell=sim.workpiece.m_cell,
                              m_cell_die=math.inf if die_body is None else die_body.m_cell)


class FrictionStateMixin:
    """Checkpoint state of a contact step: its stick tractions per die (`self.ft`) and,
    against elastic dies, its friction strengths (`self.strength`)."""

    def state(self) -> dict:
        if not self.friction:
            return {}
        out = {f"ft_{k}": v for k, v in self.ft.items()}
        out.update({f"fs_{k}": v for k, v in getattr(self, "strength", {}).items()})
        return out

    def restore(self, state: dict) -> None:
        for k, v in state.items():
            target = self.ft if k.startswith("ft_") else self.strength
            target[k[3:]][...] = v


class RigidContactStep(FrictionStateMixin, Step):
    """Workpiece against every rigid die: penalty normal force, Coulomb friction."""

    def __init__(self, sim, friction: float, geometry: DieGeometryStep):
        super().__init__()
        self.mu = float(friction)
        self.friction = self.mu > 0.0
        self.name = "contact_friction" if self.friction else "contact"
        self.geo = geometry
        self.law = contact_law(sim, self.mu)
        b = sim.workpiece
        self.ft = {d.name: np.zeros((len(b.x), 2)) for d in sim.dies}
        self.no_ghost = np.zeros((len(b.x), 2))

    def __call__(self, sim):
        b = sim.workpiece
        t = sim.t
        g = self.geo
        for k, d in enumerate(sim.dies):
            vd = g.vdie[k]
            fx, fy, ncon, nstick, pen, bad, gap = contact.penalty_contact(
                b.particles, g.proximity[k], vd[0], vd[1], self.law,
                max(sim.dt_prev, sim.dt_estimate), self.ft[d.name],
                b.fg[k] if sim.use_ghosts else self.no_ghost)
            d.force[:] = (fx, fy)
            if sim.use_ghosts:
                d.force += contact.total_force(b.fg[k])
            d.n_contact, d.n_stick = ncon, nstick
            sim.max_penetration = max(sim.max_penetration, pen)
            if bad >= 0:
                raise PhysicalFailure(
                    f"step {sim.step_index}, t = {t:.6g} s: particle {bad} of "
                    f"'{b.name}' at ({b.x[bad, 0]:.6g}, {b.x[bad, 1]:.6g}) m is inside die "
                    f"'{d.name}' (signed gap {gap:.3g} m below its surface)")


class BodyContactStep(FrictionStateMixin, Step):
    """Workpiece against every elastic particle die (`contact.body_contact`): the rigid dies'
    penalty normal law and Coulomb stick spring, between a workpiece particle and the die
    body's surface interpolated between its nearest surface particle and that one's neighbour
    (its partners, from `DieGeometryStep`); equal and opposite forces on the two bodies, the
    mirror images' forces on the workpiece included. A workpiece particle whose centre
    crosses the die body's surface stops the run."""

    def __init__(self, sim, friction: float, geometry: DieGeometryStep):
        super().__init__()
        self.geo = geometry
        self.mu = float(friction)
        self.friction = self.mu > 0.0
        self.name = "body_contact_friction" if self.friction else "body_contact"
        self.laws = [contact_law(sim, self.mu, d.body) for d in sim.elastic_dies]
        n = len(sim.workpiece.x)
        self.ft = {d.name: np.zeros((n, 2)) for d in sim.elastic_dies}
        self.strength = {d.name: np.zeros(n) for d in sim.elastic_dies}
        # the friction strength's memory time (`contact.body_contact`)
        self.memory = contact.FRICTION_MEMORY * 2.0 * sim.h / sim.c_max
        self.no_ghost = np.zeros((n, 2))

    def __call__(self, sim):
        w = sim.workpiece
        g = self.geo
        nr = len(sim.dies)
        dt = max(sim.dt_prev, sim.dt_estimate)
        relax = -math.expm1(-dt / self.memory)
        for e, d in enumerate(sim.elastic_dies):
            b = d.body
            fx, fy, ncon, nstick, pen, bad, gap = contact.body_contact(
                w.particles, b.particles, d.surface, g.proximity[nr + e], g.partner[e],
                g.partner_share[e], self.laws[e], dt, self.ft[d.name],
                w.fg[nr + e] if sim.use_ghosts else self.no_ghost, self.strength[d.name],
                relax)
            d.force[:] = (fx, fy)
            d.n_contact, d.n_stick = ncon, nstick
            sim.max_penetration = max(sim.max_penetration, pen)
            if bad >= 0:
                raise PhysicalFailure(
                    f"step {sim.step_index}, t = {sim.t:.6g} s: particle {bad} of "
                    f"'{w.name}' at ({w.x[bad, 0]:.6g}, {w.x[bad, 1]:.6g}) m is inside the "
                    f"elastic die '{d.name}' (signed gap {gap:.3g} m below its surface)")


class VolumeProjectionStep(Step):
    """The paper's plastic volume projection (`sph.volume_projection`, module `projection`),
    after the kick: the yielded particles' velocity is made divergence-free; the kinetic
    energy it removes is booked as numerical work. `sph.projection_operator`: "exact" (the
    smallest kinetic-energy change that zeroes the solver's own divergence on the unknowns)
    or "shao_lo" (the paper's Laplacian). The unknowns are the yielded particles with
    div r >= `projection_min_support` (1.5: all but the free-surface row; use 1.9 with
    shao_lo: at 1.5 its near-surface unknowns, where its Laplacian and gradient do not match,
    drove the homogeneous case unstable, energy error -34 % at 5 % reduction, 2 mm).
    Iterations and residual of every solve are kept (`iterations`, `residuals` since the
    last output row; run totals)."""

    name = "volume_projection"

    def __init__(self, sim):
        super().__init__()
        p = sim.params
        self.tol = float(p["projection_tolerance"])
        self.eta = float(p["projection_eta"])
        self.maxiter = int(p["projection_max_iterations"])
        self.min_support = float(p["projection_min_support"])
        self.operator = p["projection_operator"]
        self.iterations = []
        self.residuals = []
        self.unknowns = 0
        self.solves = 0
        self.iterations_total = 0
        self.residual_max = 0.0
        self.not_converged = 0
        self.preconditioners = {}  # id(body) -> projection.Preconditioner

    def yielded(self, b) -> np.ndarray:
        mt = b.mat
        if not mt.plastic:
            return np.zeros(len(b.x), dtype=bool)
        e = b.eqps
        if mt.law == 0:
            sy = np.full(len(e), mt.y0)
        elif mt.law == 1:
            sy = mt.y0 + mt.hmod * e
        else:
            sy = mt.sk * (mt.se0 + e) ** mt.sn
        return (e > 0.0) & (material.von_mises(b.stress) >= sy * (1.0 - 1e-6))

    def __call__(self, sim):
        dt = sim.dt_last
        if dt <= 0.0:
            return
        for b in sim.bodies:
            yielded = self.yielded(b)
            if not yielded.any():
                continue
            divr = projection.free_surface(b.x, b.m, b.rho, b.nbr, b.count, b.h, sim.kernel)
            free = divr < self.min_support
            kept = self.preconditioners.setdefault(id(b), projection.Preconditioner())
            if self.operator == "exact":
                dv, its, res, nu = projection.project_exact(b, sim.kernel, yielded, free, dt,
                                                            self.tol, self.maxiter, kept)
            else:
                dv, its, res, nu = projection.project(b, sim.kernel, yielded, free, dt,
                                                      self.eta, self.tol, self.maxiter, kept)
            if nu == 0:
                continue
            ke0 = 0.5 * float(np.sum(b.m * (b.v ** 2).sum(axis=1)))
            b.v += dv
            b.x += dt * dv
            ke1 = 0.5 * float(np.sum(b.m * (b.v ** 2).sum(axis=1)))
            sim.numerical_work += ke0 - ke1
            sim.kinetic_energy += ke1 - ke0
            self.iterations.append(its)
            self.residuals.append(res)
            self.unknowns = nu
            self.solves += 1
            self.iterations_total += its
            self.residual_max = max(self.residual_max, res)
            if not res <= self.tol * 10.0:
                self.not_converged += 1


# ---------------------------------------------------------------------------- the simulation
class Simulation:
    """One SPH run of a problem dict (docs/contracts.md)."""

    def __init__(self, problem: dict):
        self.problem = problem
        p = self.params = dict(problem["sph"])
        self.kernel = kernels.KERNEL_CODES[p["kernel"]]
        self.spacing = float(p["spacing"])
        self.h = p["smoothing_ratio"] * self.spacing
        self.w_spacing = float(kernels.kernel_values(np.array([self.spacing]), self.h,
                                                     self.kernel)[0][0])
        wp = problem["workpiece"]
        mat = Material(wp["material"])
        pts, volumes = lattice.lattice_volumes(np.asarray(wp["boundary"]), self.spacing)
        self.workpiece = Body("workpiece", pts, mat, self.spacing, self.h,
                              p["neighbour_skin"] * self.spacing, volumes)
        skin = p["neighbour_skin"] * self.spacing
        self.elastic_dies = [ElasticDie(d, Ramp(p["ramp_time"]), self.spacing, self.h, skin)
                             for d in problem["dies"] if d["model"] == "elastic"]
        self.bodies = [self.workpiece] + [d.body for d in self.elastic_dies]
        import numba

        numba.set_num_threads(choose_threads(sum(len(b.x) for b in self.bodies)))
        self.c_max = max(b.mat.c for b in self.bodies)
        # the contact springs scale with each particle's mass (`contact_law`): the lightest
        # full cell sets the contact oscillation's time step
        self.m_min = min(b.m_cell for b in self.bodies)
        self.M_max = max(b.mat.M for b in self.bodies)
        self.k_contact = p["contact_stiffness"] * self.M_max
        self.k_tangent = p["friction_stiffness"] * self.k_contact
        # the width and height take the half extent: the staircase reach of `dcon` lies
        # towards the outline only
        self.dcon, self.half_extent = lattice.contact_distances(
            pts, np.asarray(wp["boundary"]), self.spacing, p["contact_distance"])
        loading = problem["loading"]
        self.h0 = float(loading["h0"])
        self.closing = float(loading["closing_speed"])
        self.ramp = Ramp(p["ramp_time"])
        # the die geometry must reach every particle that can get a mirror image: 2h beyond
        # its contact distance (a layer up to twice its initial thickness)
        self.die_reach = 2.0 * self.h + 2.0 * max(p["contact_distance"] * self.spacing,
                                                  float(self.dcon.max()))
        self.dies = [RigidDie(d, self.ramp, self.die_reach, self.spacing)
                     for d in problem["dies"] if d["model"] == "rigid"]
        for d in self.elastic_dies:
            d.ramp = self.ramp
        self.all_dies = self.dies + self.elastic_dies
        self.force_die = next(d for d in self.all_dies if d.name == loading["force_die"])
        self.want_art = bool(p["artificial_stress"])
        self.v_die_max = max(float(np.linalg.norm(d.V)) for d in self.all_dies)
        self.use_ghosts = bool(p["wall_ghosts"])
        # the wall-normal compression at which a particle's images stand in full
        self.release_stress = contact.RELEASE_SHARE * (mat.y0 if mat.plastic
                                                       else 1e-3 * mat.G)
        geometry = DieGeometryStep(self)
        self.steps = [NeighbourStep(), geometry, KinematicsStep(),
                      StressStep(mat.plastic, p["update"], p["prandtl_reuss_return"])]
        if self.want_art:
            self.steps.append(ArtificialStressStep())
        self.steps.append(MomentumStep())
        self.steps.append(RigidContactStep(self, problem["contact"]["friction"], geometry))
        if self.elastic_dies:
            self.steps.append(BodyContactStep(self, problem["contact"]["friction"], geometry))
        # steps after the kick (built only when the scene asks for them)
        self.post_kick = []
        if p["volume_projection"] and mat.plastic:
            self.post_kick.append(VolumeProjectionStep(self))
        # state of the time loop
        self.t = 0.0
        self.dt_prev = 0.0
        self.dt_estimate = self.auto_dt(self.v_die_max)
        self.step_index = 0
        self.plastic_work = 0.0
        self.ghost_power = 0.0
        self.elastic_energy = 0.0
        self.external_work = 0.0
        self.contact_work = 0.0
        self.numerical_work = 0.0
        self.kinetic_energy = 0.0
        self.vmax = 0.0
        self.dt_last = 0.0
        self.max_penetration = 0.0  # largest d_i - gap of a touching particle, m
        self.drift_max = 0.0  # Prandtl-Reuss: max |q / sigma_y - 1| since the last row
        self.drift_max_run = 0.0
        # the dies' travel (kick step x ramp factor) since `take_impulses`, s, and its
        # first moment in time, s^2
        self.impulse_time = 0.0
        self.impulse_moment = 0.0
        self.integrate_seconds = 0.0
        self.area0 = float(np.sum(self.workpiece.m / self.workpiece.rho))

    # -- checkpoint state ------------------------------------------------------------------
    SCALARS = ("t", "dt_prev", "dt_last", "step_index", "plastic_work", "ghost_power",
               "elastic_energy", "external_work", "contact_work", "numerical_work",
               "kinetic_energy", "vmax", "max_penetration", "drift_max", "drift_max_run",
               "impulse_time", "impulse_moment")
    BODY_ARRAYS = ("x", "v", "rho", "stress", "eqps", "F", "fc")

    def state(self) -> dict:
        """Everything the next step depends on, as a flat dict of arrays and scalars (the
        neighbour table is rebuilt from the positions it was built at: the same table)."""
        out = {f"sim_{k}": getattr(self, k) for k in self.SCALARS}
        for bi, b in enumerate(self.bodies):
            for k in self.BODY_ARRAYS:
                out[f"b{bi}_{k}"] = getattr(b, k)
            out[f"b{bi}_max_neighbours"] = b.max_neighbours
            out[f"b{bi}_rebuilds"] = b.rebuilds
            if b.x_built is not None:
                out[f"b{bi}_x_built"] = b.x_built
        for k, d in enumerate(self.dies):
            out[f"die{k}_force"] = d.force
            out[f"die{k}_n_contact"] = d.n_contact
            out[f"die{k}_n_stick"] = d.n_stick
        for k, d in enumerate(self.all_dies):
            out[f"die{k}_impulse"] = d.impulse
        for step in self.steps:
            for k, v in step.state().items():
                out[f"step_{step.name}_{k}"] = v
        return out

    def restore(self, state: dict) -> None:
        for k in self.SCALARS:
            v = state[f"sim_{k}"]
            setattr(self, k, int(v) if k == "step_index" else float(v))
        for bi, b in enumerate(self.bodies):
            for k in self.BODY_ARRAYS:
                getattr(b, k)[...] = state[f"b{bi}_{k}"]
            b.max_neighbours = int(state[f"b{bi}_max_neighbours"])
            if f"b{bi}_x_built" in state:
                x_now = b.x
                b.x = np.ascontiguousarray(state[f"b{bi}_x_built"], dtype=float)
                b.x_built = None
                b.ensure_neighbours()
                b.x = x_now
            b.rebuilds = int(state[f"b{bi}_rebuilds"])
        for k, d in enumerate(self.dies):
            d.force[:] = state[f"die{k}_force"]
            d.n_contact = int(state[f"die{k}_n_contact"])
            d.n_stick = int(state[f"die{k}_n_stick"])
        for k, d in enumerate(self.all_dies):
            d.impulse[:] = state[f"die{k}_impulse"]
        for step in self.steps:
            prefix = f"step_{step.name}_"
            step.restore({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)})

    # -- time step -----------------------------------------------------------------------
    def stability_bound(self, vmax: float) -> float:
        """Largest accepted dt: COURANT_LIMIT h/(c + |v|max) and the contact oscillation."""
        courant = COURANT_LIMIT * self.h / (self.c_max + vmax)
        contact_dt = COURANT_LIMIT * 2.0 * math.sqrt(self.m_min / (self.k_contact + self.M_max))
        return min(courant, contact_dt)

    def auto_dt(self, vmax: float) -> float:
        fixed = self.params["time_step"]
        if fixed > 0.0:
            return fixed
        return self.params["cfl"] / COURANT_LIMIT * self.stability_bound(vmax)

    # -- loading ---------------------------------------------------------------------------
    def stroke(self, t: float) -> float:
        return self.closing * self.ramp.integral(t)

    def time_for_reduction(self, r: float) -> float:
        return self.ramp.time_for(r * self.h0 / self.closing)


    # -- one step ----------------------------------------------------------------------------
    def compute_rates(self) -> None:
        """Every physics step at t^n: accelerations and contact forces of all bodies."""
        for step in self.steps:
            t0 = time.perf_counter()
            step(self)
            step.seconds += time.perf_counter() - t0

    def kick_drift(self, dt: float) -> None:
        """Leapfrog update with dt_n = dt, energy bookkeeping and the health checks."""
        t0 = time.perf_counter()
        dt_kick = 0.5 * (self.dt_prev + dt)
        ke = 0.0
        p_con = 0.0
        p_num = 0.0
        vmax = 0.0
        w_drive = 0.0
        for d in self.elastic_dies:
            # back rows driven at the ramped die velocity: the drive force is what makes
            # v^{n+1/2} = V f(t^n + dt/2); its work enters the external work
            b, idx = d.body, d.back
            vp = d.V * self.ramp.factor(self.t + 0.5 * dt)
            need = (b.m[idx, None] * ((vp[None, :] - b.v[idx]) / dt_kick - b.a_phys[idx]
                                      - b.a_num[idx]) - b.fc[idx])
            b.fc[idx] += need
            d.drive_force = need.sum(axis=0)
            w_drive += float(np.sum(need * (b.v[idx] + vp[None, :]))) * 0.5 * dt_kick
        for b in self.bodies:
            pc, pn, k, vm, bad, imax = integrate.kick_drift(b.x, b.v, b.m, b.a_phys, b.a_num,
                                                            b.fc, b.stress, dt_kick, dt)
            where = f"step {self.step_index}, t = {self.t:.6g} s"
            if bad >= 0:
                raise PhysicalFailure(
                    f"{where}: particle {bad} of '{b.name}' has a non-finite "
                    f"velocity or stress (v = {b.v[bad].tolist()}, stress = "
                    f"{b.stress[bad].tolist()})")
            if not math.isfinite(vm) or vm > SPEED_LIMIT * b.mat.c:
                raise PhysicalFailure(
                    f"{where}: particle {imax} of '{b.name}' at ({b.x[imax, 0]:.6g}, "
                    f"{b.x[imax, 1]:.6g}) m moves at {vm:.4g} m/s, faster than "
                    f"{SPEED_LIMIT:g} c = {SPEED_LIMIT * b.mat.c:.4g} m/s")
            ke += k
            p_con += pc
            p_num += pn
            vmax = max(vmax, vm)
        w_ext = sum(float(d.force @ d.velocity(self.t)) for d in self.dies) * dt_kick
        # each die's force over this kick weighted by the die's travel (its work over its
        # stroke; after the ramp, its momentum exchange): the history's force is the mean
        # over a window around the row, continuous as contact spreads
        travel = self.ramp.factor(self.t) * dt_kick
        for d in self.all_dies:
            d.impulse += d.force * travel
        self.impulse_time += travel
        self.impulse_moment += travel * (self.t + 0.25 * (dt - self.dt_prev))
        w_ext += w_drive
        self.external_work += w_ext
        self.contact_work += w_ext - (p_con + self.ghost_power) * dt_kick
        self.numerical_work -= p_num * dt_kick  # energy the numerical terms dissipate
        self.kinetic_energy = ke
        self.vmax = vmax
        self.integrate_seconds += time.perf_counter() - t0
        for step in self.post_kick:
            t1 = time.perf_counter()
            step(self)
            step.seconds += time.perf_counter() - t1

    def energy_error(self) -> float:
        """(W_ext - KE - E_el - W_p - W_contact - W_num) / max(W_ext, floor)."""
        residual = (self.external_work - self.kinetic_energy - self.elastic_energy
                    - self.plastic_work - self.contact_work - self.numerical_work)
        floor = 0.5 * self.M_max * 1e-8 * self.area0  # energy of a 1e-4 uniform strain
        return residual / max(abs(self.external_work), floor)

    def check_energy(self) -> float:
        err = self.energy_error()
        tol = self.params["energy_tolerance"]
        if not math.isfinite(err) or abs(err) > tol:
            raise PhysicalFailure(
                f"step {self.step_index}, t = {self.t:.6g} s: energy error {err:.4g} exceeds "
                f"{tol:g} (external work {self.external_work:.6g} J/m, kinetic "
                f"{self.kinetic_energy:.6g}, elastic {self.elastic_energy:.6g}, plastic "
                f"{self.plastic_work:.6g}, contact {self.contact_work:.6g}, numerical "
                f"{self.numerical_work:.6g} J/m)")
        return err

    # -- measurements ------------------------------------------------------------------------
    @staticmethod
    def normal_tangential(die, force: np.ndarray) -> tuple[float, float]:
        """(normal, tangential) of the workpiece's force on a die from `force`, the die's force
        on the workpiece: along the die's face normal into the die (+y above, -y below:
        positive in compression, the FEM's `force`) and along +x."""
        sign = 1.0 if die.side == "above" else -1.0
        return -sign * float(force[1]), -float(force[0])

    def take_impulses(self) -> tuple[list, float, float]:
        """([impulse of each of all_dies], travel, mid time) since the last call, and a fresh
        start: the impulse is the sum of the die's force times its travel, the kick step
        times the ramp's velocity factor (N s/m: its work over its stroke times the travel;
        the momentum it gave the workpiece once the ramp is over), the travel their sum
        (s), the mid time their travel-weighted time."""
        out = [d.impulse.copy() for d in self.all_dies]
        span = self.impulse_time
        mid = self.impulse_moment / span if span > 0.0 else self.t
        for d in self.all_dies:
            d.impulse[:] = 0.0
        self.impulse_time = 0.0
        self.impulse_moment = 0.0
        return out, span, mid

    def dynamic_kinetic_energy(self) -> float:
        """Kinetic energy less the elastic dies' drive motion (J/m): each die body's
        1/2 sum m |v - V|^2 in place of 1/2 sum m |v|^2, since a die sliding or closing at its
        prescribed speed V is loading, not inertia (the quasi-static check)."""
        ke = self.kinetic_energy
        for d in self.elastic_dies:
            V = d.velocity(self.t)
            m = d.body.m
            ke -= float(V @ (m @ d.body.v)) - 0.5 * float(m.sum()) * float(V @ V)
        return ke

    def extents(self) -> tuple[float, float]:
        """Width, height: the extents of the particle body's faces. Each particle's face sits
        d_i (half a spacing, capped at its initial distance to the outline: the contact
        distance without the staircase reach, which lies towards the outline only) beyond its
        centre, a material layer that deforms with the particle: along
        axis e the face is at x_i + d_i |F_i^T e| (the layer-thickness ratio, as for the
        contact distance). Under homogeneous strain this is the initial half spacing stretched
        with the body; on a bulging free surface it is the local stretch of the surface layer,
        not the body's mean stretch (which overstated the disk's width change by
        dx (ext/ext0 - 1), 4 % of h0 at 2.28 mm and 50 %)."""
        b = self.workpiece
        F = b.F
        out = []
        for ax in (0, 1):
            # |F^T e_ax|: e_x -> (F_xx, F_xy), e_y -> (F_yx, F_yy)
            layer = self.half_extent * np.hypot(F[:, 2 * ax], F[:, 2 * ax + 1])
            out.append(float(np.max(b.x[:, ax] + layer) - np.min(b.x[:, ax] - layer)))
        return out[0], out[1]

    def area(self) -> float:
        b = self.workpiece
        return float(np.sum(b.m / b.rho))

    def physics_steps(self) -> list[dict]:
        entries = [(s.name, s.seconds) for s in self.steps + self.post_kick]
        entries.append(("integrate", self.integrate_seconds))
        total = sum(sec for _, sec in entries) or 1.0
        return [dict(name=n, seconds=round(sec, 6), share=round(sec / total, 4))
                for n, sec in entries]


def check(problem: dict) -> None:
    """Raise InputError for values the SPH solver cannot run (before any output exists)."""
    p = problem["sph"]
    for d in problem["dies"]:
        if d["model"] not in ("rigid", "elastic"):
            raise InputError(f"dies.{d['name']}.model",
                             f"\"{d['model']}\": use \"rigid\" or \"elastic\"")
        if d["model"] == "elastic":
            key = f"dies.{d['name']}"
            if d.get("material") is None or d.get("body") is None or not d.get("thickness"):
                raise InputError(f"{key}.model", "an elastic die needs a material and a "
                                 "thickness (its particle body)")
            mat = d["material"]
            if mat.get("plastic") or mat.get("yield_stress") is not None:
                raise InputError(f"{key}.material", "elastic dies are elastic only: give "
                                 "their material no yield_stress")
            pts = elastic_die_particles(d, p["spacing"])
            dist = contact.polyline_distance(pts, np.asarray(d["surface"], dtype=float))
            back = dist > float(d["thickness"]) - p["spacing"]
            if len(pts) < 4 or back.all() or not ((dist < p["spacing"]) & ~back).any():
                raise InputError("sph.spacing",
                                 f"{p['spacing']:g} m gives elastic die '{d['name']}' "
                                 f"({d['thickness']:g} m thick) {len(pts)} particles and no "
                                 "free surface row in front of its driven back rows: use a "
                                 "smaller spacing or a thicker die")
    wp = problem["workpiece"]
    pts = lattice.lattice(np.asarray(wp["boundary"]), p["spacing"])
    extent = pts.max(axis=0) - pts.min(axis=0) if len(pts) else np.zeros(2)
    if len(pts) < 9 or (extent < 2.0 * p["spacing"]).any():
        raise InputError("sph.spacing", f"{p['spacing']:g} m gives {len(pts)} particles: "
                         "need at least 3 across the workpiece in x and y")
    if problem["loading"]["closing_speed"] <= 0.0:
        raise InputError("dies", "dies must close")
    sim_like = _bound_only(problem)
    if p["time_step"] > 0.0 and p["time_step"] > sim_like:
        raise InputError("sph.time_step",
                         f"{p['time_step']:g} s is above the stability bound {sim_like:.4g} s "
                         f"(min of {COURANT_LIMIT} h/(c + |v_die|max) and the contact bound "
                         f"{COURANT_LIMIT} * 2 sqrt(m/(k + K + 4G/3)))")


def _bound_only(problem: dict) -> float:
    """The stability bound of `Simulation.stability_bound` at rest, from the problem alone:
    c and K + 4G/3 of the stiffest body (elastic dies included), the lightest particle."""
    p = problem["sph"]
    mats = [Material(problem["workpiece"]["material"])]
    mats += [Material(d["material"]) for d in problem["dies"] if d["model"] == "elastic"]
    h = p["smoothing_ratio"] * p["spacing"]
    vmax = max(float(np.linalg.norm(d["velocity"])) for d in problem["dies"])
    c = max(mt.c for mt in mats)
    M = max(mt.M for mt in mats)
    courant = COURANT_LIMIT * h / (c + vmax)
    m = min(mt.rho0 for mt in mats) * p["spacing"] ** 2
    k = p["contact_stiffness"] * M
    return min(courant, COURANT_LIMIT * 2.0 * math.sqrt(m / (k + M)))


def stability_bound(problem: dict) -> float:
    """Largest accepted fixed sph.time_step for the problem (s)."""
    return _bound_only(problem)
