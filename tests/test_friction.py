"""Friction compared, not only run: Coulomb's law on a sliding block and the slab method's
friction hill on a pressed block, for both solvers, and SPH against FEM.

Both solvers are driven through their run entry points (sph.runner.Runner,
fem_reference.forming.FormingRun); a subclass only copies each die's force vector into the
history row, whose `force` holds the normal component (both solvers; the SPH also writes
each die's normal and tangential force, interval impulses, as force_normal_<die> and
force_tangential_<die>).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import sph.runner
from fem_reference.forming import FormingRun
from verification.case import load_case
from verification.exact import slab_compression_force, slab_pressure_factor
from verification.rundir import RunWriter

sys.path.insert(0, str(Path(__file__).parent))


class SphRecording(sph.runner.Runner):
    """The SPH runner with each die's force on the workpiece in every history row."""

    def row(self, reduction):
        row = super().row(reduction)
        for d in self.sim.all_dies:
            row[f"f_{d.name}"] = d.force.copy()
        return row


class FemRecording(FormingRun):
    """The FEM run with each die's force on the workpiece in every history row."""

    def record(self, r, out):
        row = super().record(r, out)
        self.rows.append(dict(row, **{f"f_{k}": -f for k, f in self.s.die_force.items()}))
        return row


def run_rows(solver: str, case_name: str, overrides, tmp_path):
    """(problem, history rows with die force vectors) of one run."""
    case = load_case(case_name, list(overrides))
    problem = case.problem()
    if solver == "sph":
        runner = SphRecording(problem)
        runner.run()
        return problem, runner.rows
    writer = RunWriter(tmp_path / "run", "fem", case.resolved_toml(), quiet=True)
    run = FemRecording(problem, writer)
    run.rows = []
    run.run()
    return problem, run.rows


# ---------------------------------------------------------------- Coulomb's law, sliding
@pytest.mark.parametrize("mu", [0.1, 0.3])
@pytest.mark.parametrize("solver", ["sph", "fem"])
def test_sliding_block_friction_force_is_mu_times_the_normal_force(solver, mu, tmp_path):
    """Dies sliding sideways (1 m/s) over an elastic block they press (closing 0.05 m/s):
    every contact point slips, so on each die |F_t| = mu F_n within 1 % (max_abs relative
    over the rows of the steady sliding phase: after the SPH's velocity ramp, from a quarter
    of the stroke on), F_t drags the block along the die's sliding, and F_n compresses it
    and grows with the stroke."""
    problem, rows = run_rows(solver, "block_sliding", [f"contact.friction={mu}"], tmp_path)
    ramp = problem["sph"]["ramp_time"] if solver == "sph" else 0.0
    target = problem["loading"]["reduction"]
    steady = [r for r in rows if r["time"] > ramp and r["reduction"] >= 0.25 * target]
    assert len(steady) >= 5
    for die in problem["dies"]:
        f = np.array([r[f"f_{die['name']}"] for r in steady])
        inward = 1.0 if die["side"] == "below" else -1.0  # the die pushes the block this way
        normal, tangential = inward * f[:, 1], f[:, 0]
        assert (normal > 0).all() and (np.diff(normal) > 0).all()
        assert np.abs(np.abs(tangential) / (mu * normal) - 1.0).max() <= 0.01
        assert (np.sign(tangential) == np.sign(die["velocity"][0])).all()
    if solver == "sph":  # no contact particle sticks once the dies slide at full speed
        assert all(r[f"stick_{d['name']}"] == 0 for r in steady for d in problem["dies"])
        # the history's per-die impulses obey the same law, and `force` is the force die's
        # normal force, as the FEM's (not its component along the sliding die's velocity)
        for die in problem["dies"]:
            fn = np.array([r[f"force_normal_{die['name']}"] for r in steady])
            ft = np.array([r[f"force_tangential_{die['name']}"] for r in steady])
            assert (fn > 0).all()
            assert np.abs(np.abs(ft) / (mu * fn) - 1.0).max() <= 0.01
        force_die = problem["loading"]["force_die"]
        assert all(r["force"] == r[f"force_normal_{force_die}"] for r in rows)


@pytest.mark.slow  # elastic particle dies: a few times the rigid run
def test_sliding_block_on_elastic_sph_dies_friction_force_is_mu_times_the_normal_force(
        tmp_path):
    """The sliding block of the test above (mu = 0.3) between elastic steel particle dies
    (friction capped on the full normal load, the mirror images' included, as on a rigid
    die): |F_t| = mu F_n within 1 % (max_abs relative over the steady rows) on each die, and
    the history's per-die normal and tangential forces (interval impulses) likewise. With
    an instantaneous cap (no memory of the normal load) the block went unstable at the
    default step: Coulomb sliding between two elastic solids is ill-posed
    (`contact.body_contact`)."""
    sets = ["contact.friction=0.3", "dies.upper.model=elastic", "dies.lower.model=elastic"]
    problem, rows = run_rows("sph", "block_sliding", sets, tmp_path)
    target = problem["loading"]["reduction"]
    steady = [r for r in rows if r["time"] > problem["sph"]["ramp_time"]
              and r["reduction"] >= 0.25 * target]
    for die in problem["dies"]:
        f = np.array([r[f"f_{die['name']}"] for r in steady])
        assert np.abs(np.abs(f[:, 0]) / (0.3 * np.abs(f[:, 1])) - 1.0).max() <= 0.01
        name = die["name"]
        fn = np.array([r[f"force_normal_{name}"] for r in steady])
        ft = np.array([r[f"force_tangential_{name}"] for r in steady])
        assert (fn > 0).all()
        assert np.abs(np.abs(ft) / (0.3 * fn) - 1.0).max() <= 0.01


# ------------------------------------------------------------ the slab method's friction hill
def test_slab_method_limits():
    """The slab factor is 1 without friction, 1 + mu w/2h to first order in mu w/h, the
    sliding-friction exponential (h/(mu w)) (exp(mu w/h) - 1) while mu p < k everywhere, and
    1 + w/4h at sticking friction (mu >= 1/2) (relative 1e-12 where exact)."""
    assert slab_pressure_factor(0.0, 4.0, 1.0) == 1.0
    assert slab_pressure_factor(1e-4, 4.0, 1.0) == pytest.approx(1 + 2e-4, rel=1e-7)
    for mu, w in ((0.1, 4.0), (0.3, 1.0), (0.3, 1.7)):
        assert slab_pressure_factor(mu, w, 1.0) == pytest.approx(np.expm1(mu * w) / (mu * w),
                                                                 rel=1e-12)
    for mu in (0.5, 0.8):
        assert slab_pressure_factor(mu, 4.0, 1.0) == pytest.approx(2.0, rel=1e-12)
    # past the sliding/sticking transition the sticking zone lowers the exponential's mean
    assert np.expm1(1.2) / 1.2 > slab_pressure_factor(0.3, 4.0, 1.0) > 1.5
    with pytest.raises(ValueError, match="mu >= 0"):
        slab_pressure_factor(-0.1, 1.0, 1.0)


# The wide block to 10 % (before the FEM's first remesh at this mesh size, after which its
# friction force dips by ~4 % for about 1 % of reduction), both solvers at a 1 mm resolution.
BLOCK_SETS = ("loading.reduction=0.1", "loading.snapshots=[0.1]")
BLOCK_FROM = 0.05  # rows compared from this reduction on (past the elastic-plastic transition)
# max_abs relative of F / F_slab - 1 over the rows: the slab method's own error, measured as
# the FEM at 0.5 mm against it (mu 0.1: 0.7 %, mu 0.3: 5.8 %, the slab method above), plus
# 2 % for either solver's discretisation at this resolution.
SLAB_TOLERANCE = {0.1: 0.03, 0.3: 0.08}
# max_abs relative of F_sph / F_fem - 1 over the rows (the disk case's default force norm).
SPH_FEM_TOLERANCE = {0.1: 0.02, 0.3: 0.05}


@pytest.fixture(scope="module")
def pressed_block(tmp_path_factory):
    """(problem, rows) of the wide block per (solver, mu), each run made once."""
    made = {}

    def get(solver, mu):
        if (solver, mu) not in made:
            sets = BLOCK_SETS + (f"contact.friction={mu}",)
            made[solver, mu] = run_rows(solver, "block_friction", sets,
                                        tmp_path_factory.mktemp(f"{solver}{mu}"))
        return made[solver, mu]

    return get


def force_curve(rows):
    r = np.array([row["reduction"] for row in rows])
    f = np.array([row["force"] for row in rows])
    keep = r >= BLOCK_FROM - 1e-12
    return r[keep], f[keep]


@pytest.mark.parametrize("mu", [0.1, 0.3])
@pytest.mark.parametrize("solver", ["sph", "fem"])
def test_pressed_block_force_follows_the_slab_method(solver, mu, pressed_block):
    """The wide block (w/h = 4) pressed with friction: the force of every row from 5 % to
    10 % reduction within SLAB_TOLERANCE of the slab method's (max_abs relative), and the
    friction increment over the exact frictionless force at least half the slab's."""
    problem, rows = pressed_block(solver, mu)
    r, force = force_curve(rows)
    load = problem["loading"]
    material = problem["workpiece"]["material"]
    slab = slab_compression_force(material, load["h0"], load["width0"], r, mu)
    frictionless = slab_compression_force(material, load["h0"], load["width0"], r, 0.0)
    assert len(r) >= 4
    assert np.abs(force / slab - 1.0).max() <= SLAB_TOLERANCE[mu]
    assert ((force - frictionless) > 0.5 * (slab - frictionless)).all()


@pytest.mark.parametrize("mu", [0.1, 0.3])
def test_pressed_block_sph_force_matches_fem(mu, pressed_block):
    """SPH against FEM on the pressed block: the SPH force of every row from 5 % to 10 %
    reduction within SPH_FEM_TOLERANCE of the FEM's at the same reduction (max_abs relative;
    the FEM curve interpolated linearly between its rows)."""
    r, f_sph = force_curve(pressed_block("sph", mu)[1])
    fem = pressed_block("fem", mu)[1]
    r_fem = np.array([row["reduction"] for row in fem])
    f_fem = np.array([row["force"] for row in fem])
    assert np.abs(f_sph / np.interp(r, r_fem, f_fem) - 1.0).max() <= SPH_FEM_TOLERANCE[mu]


# ------------------------------------------------------------------------- the disk, in verify
DISK_SNAPSHOTS = (0.1, 0.2, 0.3, 0.4, 0.5)


def friction_factor(case: str, solver: str) -> np.ndarray:
    """F(mu) / F(0) at DISK_SNAPSHOTS: the disk with friction over the frictionless disk, both
    at verify's coarse rung of the same solver (read from, or made into, the verify cache)."""
    from cached import read_run, verify_run  # the verify run cache (tests/cached.py)

    forces = []
    for name in (case, "disk_compression"):
        history = read_run(verify_run(name, solver, rung="coarse"))[2]
        forces.append(np.interp(DISK_SNAPSHOTS, history["reduction"], history["force"]))
    return forces[0] / forces[1]


@pytest.mark.slow  # reads (or makes) the coarse disk runs of make verify
@pytest.mark.parametrize("case", ["disk_friction_mu01", "disk_friction_mu03"])
def test_disk_friction_factor_sph_matches_fem(case):
    """No slab estimate of the disk's friction increment is established, so SPH is held to
    the FEM: each solver's force with friction over its own frictionless force (so neither is
    charged for its frictionless error) agrees within 10 %, the coarse rung's force tolerance
    (max_abs relative over the snapshots 10-50 %), and friction raises the force in both."""
    sph_factor, fem_factor = friction_factor(case, "sph"), friction_factor(case, "fem")
    assert (fem_factor[2:] > 1.0).all() and (sph_factor[2:] > 1.0).all()
    assert np.abs(sph_factor / fem_factor - 1.0).max() <= 0.10
