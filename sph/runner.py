"""The time loop of a run: events (history rows, snapshots, the end), output, progress.

A row's die forces (`force`, the force die's normal force as the FEM writes it, and each
die's force_normal_<die>, force_tangential_<die>) are the dies' mean forces over their travel
from the mid reduction before the row to the one after it (their work over their stroke
there; their impulse over the window's time once the ramp is over): continuous as contact
spreads and centred on the row, where one step's sample (`force_instant`) jumps as particles
land. A row is written when its window closes; the last row's half window is carried to
the row along the line from the row before."""

from __future__ import annotations

import json
import math
import time

import numpy as np

from . import kernels
from .errors import PhysicalFailure
from .solver import ENERGY_CHECK_EVERY, Simulation, choose_threads  # noqa: F401


def marker_weights(X0: np.ndarray, markers: np.ndarray, h: float, kind: int):
    """Linear moving-least-squares weights in the reference configuration.

    u(X_m) = sum_j c_j u_j reproduces any linear displacement field exactly, also on the
    outline where the kernel is cut by the free surface.

    Returns
    -------
    list of (indices, coefficients)
    """
    out = []
    for xm in np.asarray(markers, dtype=float).reshape(-1, 2):
        d = X0 - xm
        r = np.linalg.norm(d, axis=1)
        idx = np.flatnonzero(r < 2.0 * h)
        if len(idx) == 0:
            idx = np.array([int(np.argmin(r))])
        w = kernels.kernel_values(r[idx], h, kind)[0]
        w = np.maximum(w, 1e-12 * w.max() if w.max() > 0 else 1.0)
        P = np.column_stack([np.ones(len(idx)), d[idx]])
        A = (P * w[:, None]).T @ P
        if len(idx) >= 3 and np.linalg.cond(A) < 1e10:
            coeff = w * (P @ np.linalg.solve(A, np.array([1.0, 0.0, 0.0])))
        else:
            coeff = w / w.sum()
        out.append((idx, coeff))
    return out


class Runner:
    """Drives a `Simulation` to loading.reduction, writing through the run writer."""

    def __init__(self, problem: dict, writer=None):
        self.problem = problem
        self.writer = writer
        self.sim = Simulation(problem)
        sim = self.sim
        loading = problem["loading"]
        self.target = float(loading["reduction"])
        interval = sim.params["output_interval"]
        reductions = set(np.round(np.arange(0.0, self.target, interval), 12).tolist())
        snaps = [float(s) for s in np.asarray(loading["snapshots"], dtype=float)]
        reductions |= set(snaps)
        reductions.add(self.target)
        self.snapshot_at = set(snaps) | {0.0, self.target}
        self.events = sorted(reductions)
        # a row's force is the dies' mean force over their travel from the mid reduction
        # before the row to the one after it (centred: no lag as the force rises), so the
        # loop also stops there (event_rows None) to split the impulses
        self.event_times, self.event_rows = [], []
        for k, r in enumerate(self.events):
            if k > 0:
                mid = 0.5 * (self.events[k - 1] + r)
                self.event_times.append(sim.time_for_reduction(mid))
                self.event_rows.append(None)
            self.event_times.append(sim.time_for_reduction(r))
            self.event_rows.append(r)
        self.pending = None  # (row, impulses, span) of a row waiting for its window's end
        self.last_force = None  # (time, force of each die) of the last completed row
        self.markers = np.asarray(loading["markers"], dtype=float).reshape(-1, 2)
        self.marker_w = marker_weights(sim.workpiece.X0, self.markers, sim.h, sim.kernel)
        self.rows = []
        self.warned = False
        self.quasi_static_violations = 0
        self.output_seconds = 0.0
        self.max_energy_error = 0.0
        self.max_kinetic_ratio = 0.0

    # ---------------------------------------------------------------------- outputs
    def marker_positions(self) -> np.ndarray:
        b = self.sim.workpiece
        u = b.x - b.X0
        out = np.empty((len(self.marker_w), 2))
        for k, (idx, c) in enumerate(self.marker_w):
            out[k] = self.markers[k] + c @ u[idx]
        return out

    def row(self, reduction: float) -> dict:
        sim = self.sim
        b = sim.workpiece
        width, height = sim.extents()
        instant = sim.normal_tangential(sim.force_die, sim.force_die.force)[0]
        internal = sim.elastic_energy + sim.plastic_work
        ratio = sim.dynamic_kinetic_energy() / internal if internal > 0 else 0.0
        area = sim.area()
        row = dict(
            time=sim.t, stroke=sim.stroke(sim.t), reduction=reduction, force=instant,
            force_instant=instant, force_tangential=0.0,
            width=width, height=height, area=area, eqps_max=float(b.eqps.max()),
            kinetic_energy=sim.kinetic_energy, internal_energy=internal,
            plastic_work=sim.plastic_work, external_work=sim.external_work,
            energy_error=sim.energy_error(), elastic_energy=sim.elastic_energy,
            contact_work=sim.contact_work, numerical_work=sim.numerical_work,
            kinetic_ratio=ratio, area_change=area / sim.area0 - 1.0,
            eqps_mean=float(np.sum(b.eqps * b.m / b.rho) / area), dt=sim.dt_last,
            step=sim.step_index,
        )
        for st in sim.post_kick:
            if st.name == "volume_projection":
                row["ppe_solves"] = len(st.iterations)
                row["ppe_iterations_max"] = max(st.iterations, default=0)
                row["ppe_residual_max"] = max(st.residuals, default=0.0)
                row["ppe_unknowns"] = st.unknowns
                st.iterations, st.residuals = [], []
        if any(st.name == "prandtl_reuss_update" for st in sim.steps):
            row["yield_drift_max"] = sim.drift_max
            sim.drift_max = 0.0
        friction = any(st.name in ("contact_friction", "body_contact_friction")
                       for st in sim.steps)
        self.fill_forces(row, [d.force for d in sim.all_dies])  # until the window closes
        for die in sim.all_dies:
            row[f"contact_{die.name}"] = die.n_contact
            if friction:
                row[f"stick_{die.name}"] = die.n_stick
        return row

    def point_data(self) -> dict:
        """The snapshot fields of the workpiece, named as in docs/contracts.md."""
        b = self.sim.workpiece
        from .material import von_mises

        s = b.stress
        return dict(
            eqps=b.eqps.copy(), stress_xx=s[:, 0].copy(), stress_yy=s[:, 1].copy(),
            stress_xy=s[:, 2].copy(), stress_zz=s[:, 3].copy(), displacement=b.x - b.X0,
            velocity=b.v.copy(), density=b.rho.copy(), volume=b.m / b.rho,
            pressure=-(s[:, 0] + s[:, 1] + s[:, 3]) / 3, stress_mises=von_mises(s),
            contact_distance=self.sim.dcon.copy(),
        )

    def fill_forces(self, row: dict, forces) -> None:
        """The force columns of a row from each die's force on the workpiece (all_dies
        order): force_normal_<die>, force_tangential_<die>, and the force die's as `force`
        and `force_tangential`."""
        sim = self.sim
        for die, f in zip(sim.all_dies, forces, strict=True):
            fn, ft = sim.normal_tangential(die, f)
            row[f"force_normal_{die.name}"] = fn
            row[f"force_tangential_{die.name}"] = ft
            if die is sim.force_die:
                row["force"], row["force_tangential"] = fn, ft

    def output(self, reduction: float, final: bool = False) -> None:
        """A history row at this step: markers and snapshots now, the row itself once its
        force window closes (`split`; the final row at once)."""
        t0 = time.perf_counter()
        sim = self.sim
        row = self.row(reduction)
        self.max_energy_error = max(self.max_energy_error, abs(row["energy_error"]))
        after_ramp = sim.t > sim.ramp.T
        if after_ramp:
            self.max_kinetic_ratio = max(self.max_kinetic_ratio, row["kinetic_ratio"])
            if row["kinetic_ratio"] > sim.params["quasi_static_ratio"]:
                self.quasi_static_violations += 1
                if not self.warned and self.writer is not None:
                    self.writer.log(
                        f"WARNING: not quasi-static at reduction {reduction:.4f}: kinetic / "
                        f"internal energy = {row['kinetic_ratio']:.3g} > "
                        f"{sim.params['quasi_static_ratio']:g}")
                self.warned = True
        impulses, span, mid = sim.take_impulses()
        if self.writer is not None:
            if len(self.markers):
                self.writer.markers(sim.t, reduction, self.marker_positions())
            if any(abs(reduction - s) < 1e-12 for s in self.snapshot_at):
                self.writer.snapshot(reduction, sim.t, sim.workpiece.x.copy(),
                                     self.point_data())
            self.writer.progress(reduction, f"F={row['force_instant']:.4g} N/m "
                                 f"dE={row['energy_error']:+.2%} dt={sim.dt_last:.3g}s")
        if final:
            self.complete(row, self.final_forces(impulses, span, mid))
        else:
            self.pending = (row, impulses, span)
        self.output_seconds += time.perf_counter() - t0

    def split(self) -> None:
        """The mid reduction after a row: its force window is closed, the row written."""
        impulses, span, _ = self.sim.take_impulses()
        row, before, span0 = self.pending
        self.pending = None
        total = span0 + span
        if total > 0.0:
            forces = [(a + b) / total for a, b in zip(before, impulses, strict=True)]
        else:
            forces = [d.force.copy() for d in self.sim.all_dies]
        self.complete(row, forces)

    def final_forces(self, impulses, span: float, mid: float) -> list:
        """The last row has only the half window before it: its mean force, carried from
        the half window's (travel-weighted) mid time to the row along the line from the
        previous row's."""
        sim = self.sim
        if span <= 0.0:
            return [d.force.copy() for d in sim.all_dies]
        mean = [a / span for a in impulses]
        if self.last_force is None or not mid > self.last_force[0]:
            return mean
        t0, before = self.last_force
        c = (sim.t - mid) / (mid - t0)
        return [m + (m - f) * c for m, f in zip(mean, before, strict=True)]

    def complete(self, row: dict, forces) -> None:
        self.fill_forces(row, forces)
        self.last_force = (row["time"], [np.asarray(f, dtype=float).copy() for f in forces])
        self.rows.append(row)
        if self.writer is not None:
            self.writer.history(row)

    # ---------------------------------------------------------------------- checkpoints
    RUNNER_SCALARS = ("warned", "quasi_static_violations", "max_energy_error",
                      "max_kinetic_ratio")

    def state(self, ev: int) -> dict:
        """The run's state right after an output row (the writer stores the rows with it)."""
        out = self.sim.state()
        out["run_ev"] = ev
        for k in self.RUNNER_SCALARS:
            out[f"run_{k}"] = getattr(self, k)
        out["run_last_row"] = np.array(json.dumps(self.rows[-1]))
        out["run_last_force_time"] = self.last_force[0]
        out["run_last_force"] = np.array(self.last_force[1])
        return out

    def restore(self, state: dict) -> int:
        """Restore a checkpoint; returns the index of the next event."""
        self.sim.restore(state)
        for k in self.RUNNER_SCALARS:
            v = state[f"run_{k}"]
            setattr(self, k, type(getattr(self, k))(v.item() if hasattr(v, "item") else v))
        self.rows = [json.loads(str(state["run_last_row"]))]
        self.last_force = (float(state["run_last_force_time"]),
                           [np.array(f) for f in state["run_last_force"]])
        self.pending = None
        return int(state["run_ev"])

    # ---------------------------------------------------------------------- the loop
    def run(self) -> dict:
        sim = self.sim
        started = time.perf_counter()
        if self.writer is not None:
            self.writer.log(f"sph: {len(sim.workpiece.x)} particles, h = {sim.h:.4g} m, "
                            f"dt ~ {sim.dt_estimate:.4g} s, steps: "
                            f"{[s.name for s in sim.steps]}")
        ev = 0
        t_end = self.event_times[-1]
        tol = 1e-6 * max(sim.dt_estimate, 1e-30)
        sim.dt_last = 0.0
        state = self.writer.resume_state() if hasattr(self.writer, "resume_state") else None
        if state is not None:
            ev = self.restore(state)
            if self.writer is not None:
                self.writer.log(f"sph: resumed at step {sim.step_index}, t = {sim.t:.6g} s")
        while True:
            sim.compute_rates()
            at_event = abs(sim.t - self.event_times[ev]) <= tol
            nxt = self.event_times[ev + 1] if at_event and ev + 1 < len(self.event_times) \
                else self.event_times[ev]
            dt = sim.auto_dt(sim.vmax)
            landing = False
            if nxt - sim.t > tol:
                remaining = nxt - sim.t
                if remaining <= dt:
                    dt = remaining
                    landing = True
                elif remaining < 2.0 * dt:
                    dt = 0.5 * remaining  # no sliver step before an event
            sim.dt_last = dt
            sim.kick_drift(dt)
            if (at_event or sim.step_index % ENERGY_CHECK_EVERY == 0) and sim.t > 0.25 * sim.ramp.T:
                sim.check_energy()
            if at_event:
                final = ev == len(self.event_times) - 1
                if self.event_rows[ev] is None:
                    self.split()
                else:
                    self.output(self.event_rows[ev], final)
                if final:
                    break
                ev += 1
            sim.t = nxt if landing else sim.t + dt
            if sim.t > t_end * (1 + 1e-9) + tol:
                raise PhysicalFailure(f"step {sim.step_index}: passed the end time {t_end}")
            sim.dt_prev = dt
            sim.step_index += 1
            # checkpoints between windows only (no row waiting for its force)
            if at_event and self.pending is None and self.writer is not None \
                    and hasattr(self.writer, "checkpoint_due") and self.writer.checkpoint_due():
                self.writer.save_checkpoint(self.state(ev))
        wall = time.perf_counter() - started
        last = self.rows[-1]
        steps = sim.physics_steps()
        steps.append(dict(name="output", seconds=round(self.output_seconds, 6),
                          share=round(self.output_seconds / max(wall, 1e-9), 4)))
        n = len(sim.workpiece.x)
        out = dict(
            n_particles=n, bodies={b.name: len(b.x) for b in sim.bodies},
            steps=sim.step_index + 1, physics_steps=steps,
            smoothing_length=sim.h, spacing=sim.spacing,
            dt_mean=sim.t / max(sim.step_index, 1),
            neighbours_mean=sim.workpiece.neighbours_mean,
            neighbour_rebuilds=sim.workpiece.rebuilds,
            particle_steps_per_s=n * (sim.step_index + 1) / max(wall, 1e-9),
            loop_wall_s=wall,
            final_force=last["force"], final_reduction=last["reduction"],
            area_change=last["area_change"], eqps_max=last["eqps_max"],
            energy_error_final=last["energy_error"], energy_error_max=self.max_energy_error,
            kinetic_ratio_max_after_ramp=self.max_kinetic_ratio,
            quasi_static_rows_violated=self.quasi_static_violations,
            max_kinetic_ratio=self.max_kinetic_ratio,
            quasi_static=self.quasi_static_violations == 0,
            max_penetration=sim.max_penetration,
        )
        if any(st.name == "prandtl_reuss_update" for st in sim.steps):
            out["yield_drift_max"] = sim.drift_max_run
        for st in sim.post_kick:
            if st.name == "volume_projection":
                out.update(ppe_solves=st.solves, ppe_residual_max=st.residual_max,
                           ppe_iterations_mean=st.iterations_total / max(st.solves, 1),
                           ppe_not_converged=st.not_converged)
        return out


def run(problem: dict, writer=None) -> dict:
    """Run the problem to loading.reduction; returns the summary extras."""
    import numba

    before = numba.get_num_threads()
    runner = Runner(problem, writer)  # sets the thread count for its size
    threads = numba.get_num_threads()
    try:
        extras = runner.run()
    finally:
        numba.set_num_threads(before)
    extras["numba_threads"] = threads
    extras["threads"] = threads
    if not math.isfinite(extras["final_force"]):
        raise PhysicalFailure("final force is not finite")
    return extras
