"""SPH reliability: each stop condition ends the run with exit 3, a diagnosis and no history row
after the failure; checkpoints resume bit for bit; the thread count and the summary extras."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import sph
from sph import material, solver
from verification.case import load_case
from verification.harness import EXIT_FAILED, EXIT_OK, run_case
from verification.rundir import RunWriter

ROOT = Path(__file__).resolve().parent.parent
COARSE = ["sph.spacing=2e-3"]


def check_failed_run(out: Path, code: int, summary: dict, words: tuple[str, ...]):
    """Exit 3, summary status "failed" with the diagnosis, every history row finite and at or
    before the failure time named in the diagnosis."""
    assert code == EXIT_FAILED
    stored = json.loads((out / "summary.json").read_text())
    assert stored["status"] == "failed" and summary["status"] == "failed"
    reason = stored["reason"]
    for w in ("step", "t = ") + words:
        assert w in reason, (w, reason)
    t_fail = float(reason.split("t = ")[1].split(" s")[0])
    if (out / "history.csv").exists():
        h = pd.read_csv(out / "history.csv")
        assert (h.time <= t_fail).all()
        assert np.isfinite(h.select_dtypes("number").to_numpy()).all()
    return reason


def cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "verification", *args], cwd=ROOT,
                          capture_output=True, text=True, env=env)


def test_particle_inside_a_die_stops_through_the_cli(tmp_path):
    """Dies slammed at 20 km/s without a ramp: a particle centre ends up behind the upper die's
    surface; `run` exits 3, the diagnosis names step, time, particle and its signed gap."""
    out = tmp_path / "run"
    done = cli("run", "homogeneous_compression", "--solver", "sph", "--quiet", "--out", str(out),
               "--set", COARSE[0], "--set", "dies.upper.velocity=[0.0, -2e4]",
               "--set", "dies.lower.velocity=[0.0, 2e4]", "--set", "sph.ramp_time=0.0")
    summary = json.loads((out / "summary.json").read_text())
    check_failed_run(out, done.returncode, summary, ("particle", "inside die", "signed gap"))
    assert "Traceback" not in done.stderr


def test_energy_error_stops_the_run(tmp_path):
    """An energy tolerance of 1e-6 (the balance is good to ~0.4 % early in the ramp): the energy
    check stops the run with exit 3 naming step, time and every energy term."""
    case = load_case("homogeneous_compression", COARSE + ["sph.energy_tolerance=1e-6"])
    out = tmp_path / "run"
    code, summary = run_case(case, "sph", out, quiet=True)
    check_failed_run(out, code, summary, ("energy error", "external work", "kinetic",
                                          "plastic", "contact"))


def test_speed_limit_stops_the_run(tmp_path, monkeypatch):
    """The > 10 c check, with the limit lowered to 1e-5 c (so the die's own push trips it): exit
    3, the diagnosis names the particle, its position and speed against the limit."""
    monkeypatch.setattr(solver, "SPEED_LIMIT", 1e-5)
    case = load_case("homogeneous_compression", COARSE)
    out = tmp_path / "run"
    code, summary = run_case(case, "sph", out, quiet=True)
    check_failed_run(out, code, summary, ("particle", "moves at", "m/s, faster than"))


def test_non_finite_stress_stops_the_run(tmp_path, monkeypatch):
    """A NaN put into one particle's stress at step 2000 (after 6 history rows): exit 3, the
    diagnosis names the first non-finite particle and its values; no row at or after it."""
    from numba import njit

    real = material.stress_update
    calls = {"n": 0}

    @njit
    def poison(body):
        body.stress[7, 1] = np.nan

    def poisoned(body, *args):
        out = real(body, *args)
        calls["n"] += 1
        if calls["n"] >= 2000:
            poison(body)
        return out

    monkeypatch.setattr(material, "stress_update", poisoned)
    case = load_case("homogeneous_compression", COARSE)
    out = tmp_path / "run"
    code, summary = run_case(case, "sph", out, quiet=True)
    reason = check_failed_run(out, code, summary, ("particle", "non-finite"))
    assert "nan" in reason  # (the NaN has reached the neighbours of particle 7 by then)
    assert len(pd.read_csv(out / "history.csv")) >= 2  # rows before it were kept


def test_summary_extras_and_threads(tmp_path, monkeypatch):
    """Frictionless coarse compression: the summary carries the threads used (1 below 4000
    particles, SPH_NUM_THREADS when set), quasi_static True with max_kinetic_ratio < 1 %, and
    a die penetration 0 < max_penetration < 5 % of a spacing (penalty springs: 0.15 % of a
    spacing at 300 MPa per particle)."""
    monkeypatch.delenv("SPH_NUM_THREADS", raising=False)
    case = load_case("homogeneous_compression", COARSE)
    out = tmp_path / "run"
    code, summary = run_case(case, "sph", out, quiet=True)
    assert code == EXIT_OK
    stored = json.loads((out / "summary.json").read_text())
    assert stored["threads"] == 1
    assert stored["quasi_static"] is True
    assert 0.0 <= stored["max_kinetic_ratio"] < 0.01
    assert 0.0 < stored["max_penetration"] < 0.05 * 2e-3


def test_thread_count_does_not_follow_machine_load(monkeypatch):
    """The thread count is a function of the run alone: SPH_NUM_THREADS wins; else 1 below
    PARALLEL_FROM particles and numba's count above it, whatever the load average says."""
    import numba

    top = numba.config.NUMBA_NUM_THREADS
    monkeypatch.delenv("SPH_NUM_THREADS", raising=False)
    for load in (0.0, 50.0):
        monkeypatch.setattr(os, "getloadavg", lambda load=load: (load, load, load))
        assert solver.choose_threads(100) == 1
        assert solver.choose_threads(10 * solver.PARALLEL_FROM) == top
    monkeypatch.setenv("SPH_NUM_THREADS", "1")
    assert solver.choose_threads(10 * solver.PARALLEL_FROM) == 1


def test_checkpoint_resume_in_process_is_bit_for_bit(tmp_path, monkeypatch):
    """Disk at 2.28 mm with friction 0.2 (the stick state is part of the checkpoint) to 20 %:
    a run stopped right after its checkpoint at the 6th output row and resumed gives the same
    history as an uninterrupted run, bit for bit (same thread count: 1)."""
    overrides = ["sph.spacing=2.28e-3", "contact.friction=0.2", "loading.reduction=0.2",
                 "loading.snapshots=[0.1, 0.2]"]
    case = load_case("disk_compression", overrides)
    whole = tmp_path / "whole"
    code, _ = run_case(case, "sph", whole, quiet=True)
    assert code == EXIT_OK

    class Stop(Exception):
        pass

    saves = {"n": 0}
    real_save = RunWriter.save_checkpoint

    def save_then_die(self, state):
        real_save(self, state)
        saves["n"] += 1
        if saves["n"] == 6:
            raise Stop

    monkeypatch.setenv("WORKBENCH_CHECKPOINT_S", "0")
    monkeypatch.setattr(RunWriter, "save_checkpoint", save_then_die)
    part = tmp_path / "part"
    problem = case.problem()
    writer = RunWriter(part, "sph", case.resolved_toml(), quiet=True, checkpoint_interval_s=0)
    writer.target = problem["loading"]["reduction"]
    with pytest.raises(Stop):
        sph.run(problem, writer)
    state = np.load(part / "checkpoint.npz")
    assert "s_step_contact_friction_ft_upper" in state.files
    monkeypatch.setattr(RunWriter, "save_checkpoint", real_save)
    code, _ = run_case(case, "sph", part, quiet=True, resume=True)
    assert code == EXIT_OK
    assert (whole / "history.csv").read_text() == (part / "history.csv").read_text()
    assert (whole / "markers.csv").read_text() == (part / "markers.csv").read_text()
