"""The SPH die force as the history reports it: continuous as contact spreads over the die
(each row's `force` is the die's mean force over its travel in a window centred on the row,
not one step's sample), and the same for elastic particle plates as for rigid ones; the
coarse disk's energy and die gaps from the same run."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import NamedTuple

import meshio
import numpy as np
import pandas as pd
import pytest

import sph
from sph.runner import Runner
from verification.case import load_case
from verification.rundir import RunWriter

sys.path.insert(0, str(Path(__file__).parent))

COARSE = ["sph.spacing=2.28e-3"]  # the coarse rung of the disk cases (coarse_factor 2)
WINDOW = 0.05  # reduction span of the local quadratic fit
FROM = 0.05  # smoothness asserted from this reduction on


def departure_from_local_fit(r: np.ndarray, f: np.ndarray, start: float = FROM,
                             window: float = WINDOW) -> np.ndarray:
    """f / q(r) - 1 at every row from `start` on, q the least-squares quadratic through the
    rows within a `window` of reduction centred on the row; rows whose window holds fewer
    than 4 rows (the history's last, where a quadratic would pass through them all) are
    left out."""
    out = []
    for rk, fk in zip(r, f, strict=True):
        sel = np.abs(r - rk) <= 0.5 * window + 1e-12
        if rk < start - 1e-12 or sel.sum() < 4:
            continue
        q = np.polyval(np.polyfit(r[sel], f[sel], 2), rk)
        out.append(fk / q - 1.0)
    return np.array(out)


def history(case: str, overrides) -> pd.DataFrame:
    problem = load_case(case, list(overrides)).problem()
    sph.check(problem)
    runner = Runner(problem)
    runner.run()
    return pd.DataFrame(runner.rows)


def columns(h: pd.DataFrame, *names):
    return [h[n].to_numpy() for n in names]


def test_departure_measure_sees_spikes_and_steps_and_passes_a_smooth_curve():
    """The smoothness measure at 1 % rows: a quadratic gives 0 (abs 1e-9), 1 + sqrt(r) under
    1e-4; a one-row +5 % spike or a +10 % step in it gives more than the coarse tolerance
    of 2 % (a quadratic over five or six rows takes up part of either)."""
    r = np.round(np.arange(0.0, 0.5001, 0.01), 12)
    assert np.abs(departure_from_local_fit(r, 1.0 + r + 2.0 * r ** 2)).max() < 1e-9
    smooth = 1.0 + np.sqrt(r)
    assert np.abs(departure_from_local_fit(r, smooth)).max() < 1e-4
    spike = smooth.copy()
    spike[20] *= 1.05
    assert np.abs(departure_from_local_fit(r, spike)).max() > 0.02
    step = smooth * np.where(r > 0.2, 1.1, 1.0)
    assert np.abs(departure_from_local_fit(r, step)).max() > 0.02


class CoarseDisk(NamedTuple):
    problem: dict
    extras: dict
    history: pd.DataFrame
    run_dir: Path


@pytest.fixture(scope="module")
def coarse_disk_run(tmp_path_factory) -> CoarseDisk:
    """One coarse-rung disk run to 50 % in a run folder, shared by this module's tests."""
    case = load_case("disk_compression", COARSE)
    problem = case.problem()
    run_dir = tmp_path_factory.mktemp("disk_coarse") / "run"
    writer = RunWriter(run_dir, "sph", case.resolved_toml(), quiet=True)
    writer.target = problem["loading"]["reduction"]
    extras = sph.run(problem, writer)
    writer.finish("completed", "", extras)
    return CoarseDisk(problem, extras, pd.read_csv(run_dir / "history.csv"), run_dir)


@pytest.fixture(scope="module")
def coarse_disk(coarse_disk_run) -> pd.DataFrame:
    return coarse_disk_run.history


def test_disk_coarse_energy_and_no_penetration(coarse_disk_run):
    """Disk at twice the default spacing to 50 %: |energy error| < 2 % on every row after the
    ramp, no particle centre ever inside a die (the run would stop), the final gaps >= 0."""
    problem, extras, h = coarse_disk_run.problem, coarse_disk_run.extras, coarse_disk_run.history
    late = h[h.time > problem["sph"]["ramp_time"]]
    assert h.reduction.iloc[-1] == pytest.approx(0.5, abs=1e-9)
    assert np.abs(late.energy_error).max() < 0.02
    assert extras["energy_error_max"] < 0.02
    # force grows monotonically once plastic (no contact chatter at history resolution)
    assert (np.diff(h.force[h.reduction >= 0.05]) > -0.02 * h.force.max()).all()
    # the final particle centres lie between the dies' surfaces (which close symmetrically)
    last = sorted((coarse_disk_run.run_dir / "fields").glob("snapshot_*.vtu"))[-1]
    y = meshio.read(last).points[:, 1]
    top = max(d["surface"][:, 1].max() for d in problem["dies"] if d["side"] == "above")
    face = top - 0.5 * h.stroke.iloc[-1]
    assert face - y.max() >= 0.0 and y.min() + face >= 0.0


def test_coarse_disk_force_is_smooth_as_contact_spreads(coarse_disk):
    """The disk at the coarse rung (2.28 mm, rows every 1 % reduction, 50 %): beyond 5 %
    reduction the history's force departs from a local quadratic over 5 % of reduction by
    at most 2 % (max-norm over the rows, relative), while the die's contact count grows by
    whole columns; the impulse force's mean over the rows matches the one-step samples'
    within 1 % (relative: the same force, less the landing noise)."""
    r, f, inst = columns(coarse_disk, "reduction", "force", "force_instant")
    contact = columns(coarse_disk, "contact_upper")[0]
    assert contact[-1] > contact[r >= FROM][0] + 4  # contact spreads over the rows
    dep = departure_from_local_fit(r, f)
    assert np.abs(dep).max() <= 0.02, dep
    late = r >= FROM
    assert abs(f[late].mean() / inst[late].mean() - 1.0) <= 0.01


def test_force_is_the_force_dies_normal_force(coarse_disk):
    """`force` is the upper (force) die's normal force: force_normal_upper (exactly), the
    lower die's within 1 % beyond 5 % (relative: the disk is quasi-static and symmetric),
    and no tangential force on frictionless dies (abs 1e-6 of the normal force)."""
    r, f, fu, fl, tu = columns(coarse_disk, "reduction", "force", "force_normal_upper",
                               "force_normal_lower", "force_tangential_upper")
    assert (f == fu).all()
    late = r >= FROM
    assert np.abs(fl[late] / fu[late] - 1.0).max() <= 0.01
    assert np.abs(tu[late]).max() <= 1e-6 * fu[late].max()


@pytest.mark.slow  # the default-rung disk of make verify (read from, or made into, its cache)
def test_default_disk_force_is_smooth_as_contact_spreads():
    """The disk at the default spacing (1.14 mm): beyond 5 % reduction the history's force
    departs from a local quadratic over 5 % of reduction by at most 1 % (max-norm over the
    rows, relative)."""
    from cached import read_run, verify_run

    h = read_run(verify_run("disk_compression", "sph"))[2]
    dep = departure_from_local_fit(h.reduction.to_numpy(), h.force.to_numpy())
    assert np.abs(dep).max() <= 0.01, dep


def elastic_against_rigid_force(elastic: pd.DataFrame, rigid: pd.DataFrame) -> float:
    """max over the rows beyond 10 % reduction of |F_elastic / F_rigid - 1| (the two runs
    write their rows at the same reductions)."""
    (r, fe), (r2, fr) = columns(elastic, "reduction", "force"), columns(rigid, "reduction",
                                                                         "force")
    assert (r == r2).all()
    late = r >= 0.1 - 1e-12
    return float(np.abs(fe[late] / fr[late] - 1.0).max())


@pytest.mark.slow  # two runs of the paper setting at 1 m/s: minutes each
@pytest.mark.paper
def test_elastic_plates_give_the_rigid_plates_force_coarse():
    """The paper-setting disk (elastic steel plates, 1 m/s) at the coarse rung against the
    same run with rigid plates: the force within 2 % beyond 10 % reduction (max-norm over
    the rows, relative; the plates' compliance is micrometres)."""
    elastic = history("disk_compression_paper", COARSE)
    rigid = history("disk_compression_paper", [*COARSE, "dies.upper.model=rigid",
                                               "dies.lower.model=rigid"])
    assert elastic_against_rigid_force(elastic, rigid) <= 0.02


@pytest.mark.slow  # a coarse disk between elastic plates: about 30 s
def test_elastic_plates_with_friction_give_the_rigid_plates_force_coarse():
    """The disk at mu = 0.3 (disk_friction_mu03) at the coarse rung between elastic steel
    plates against the same run with rigid plates: the force within 2 % beyond 10 %
    reduction (max-norm over the rows, relative), as without friction above. Friction
    against an elastic die has a fading memory of the normal load (`contact.body_contact`),
    a rigid die's has none."""
    rigid = history("disk_friction_mu03", COARSE)
    elastic = history("disk_friction_mu03", [*COARSE, "dies.upper.model=elastic",
                                             "dies.lower.model=elastic"])
    assert elastic_against_rigid_force(elastic, rigid) <= 0.02
