"""SPH homogeneous plane-strain compression against the exact material-point path."""

from __future__ import annotations

import meshio
import numpy as np
import pandas as pd
import pytest

import sph
from tests.exact import homogeneous_compression
from verification.case import load_case
from verification.rundir import HISTORY_COLUMNS, RunWriter


def run_case(name, overrides, tmp_path):
    case = load_case(name, overrides)
    problem = case.problem()
    sph.check(problem)
    writer = RunWriter(tmp_path / "run", "sph", case.resolved_toml(), quiet=True)
    writer.target = problem["loading"]["reduction"]
    extras = sph.run(problem, writer)
    writer.finish("completed", "", extras)
    history = pd.read_csv(tmp_path / "run" / "history.csv")
    return problem, extras, history


@pytest.fixture(scope="module")
def homogeneous(tmp_path_factory):
    return run_case("homogeneous_compression", ["sph.spacing=1e-3"],
                    tmp_path_factory.mktemp("hom"))


def test_force_and_eqps_follow_the_exact_path(homogeneous):
    """Frictionless compression to 50 %: force within 3 % of the exact path at every history
    row (max-norm of the relative error, rows past 1 %), mean eqps within 3 % (same norm),
    width within 3 %; the area change is reported (no projection in the core)."""
    problem, extras, h = homogeneous
    mat = problem["workpiece"]["material"]
    rows = h[h.reduction >= 0.01]
    exact = homogeneous_compression(mat, problem["loading"]["h0"], problem["loading"]["width0"],
                                    rows.reduction.values)
    force_err = np.abs(rows.force.values / exact["force"] - 1)
    eqps_err = np.abs(rows.eqps_mean.values / exact["eqps"] - 1)
    width_err = np.abs(rows.width.values / exact["width"] - 1)
    print(f"force max rel err {force_err.max():.4f}, eqps {eqps_err.max():.4f}, "
          f"width {width_err.max():.4f}, area change {h.area_change.iloc[-1]:+.4%}")
    assert h.reduction.iloc[-1] == pytest.approx(0.5, abs=1e-9)
    assert force_err.max() < 0.03
    assert eqps_err.max() < 0.03
    assert width_err.max() < 0.03
    assert np.isfinite(h.area_change).all()
    assert extras["area_change"] == h.area_change.iloc[-1]


def test_energy_balance_and_quasi_static(homogeneous):
    """|energy error| < 2 % on every row after the ramp; kinetic/internal < 1 % after it;
    the interface absorbs under 1 % of the external work (frictionless die)."""
    problem, extras, h = homogeneous
    late = h[h.time > problem["sph"]["ramp_time"]]
    assert np.abs(late.energy_error).max() < 0.02
    assert late.kinetic_ratio.max() < 0.01
    assert abs(late.contact_work.iloc[-1]) < 0.01 * late.external_work.iloc[-1]
    # external work is the integral of force over stroke (trapezoid, 1 %)
    work = np.trapezoid(h.force, h.stroke)
    assert work == pytest.approx(h.external_work.iloc[-1], rel=0.01)


def test_run_directory_contract(homogeneous, tmp_path):
    """History has every column and monotone time; snapshots are VTU vertex cells with the
    required fields; summary extras list the physics steps with shares summing to 1."""
    problem, extras, h = homogeneous
    for c in HISTORY_COLUMNS:
        assert c in h.columns
    assert (np.diff(h.time) > 0).all()
    names = [s["name"] for s in extras["physics_steps"]]
    assert "elastoplastic_update" in names and "contact" in names
    assert "contact_friction" not in names  # frictionless scene pays nothing for friction
    shares = sum(s["share"] for s in extras["physics_steps"] if s["name"] != "output")
    assert shares == pytest.approx(1.0, abs=1e-3)
    assert extras["n_particles"] == 400


def test_snapshots_written(tmp_path):
    _, extras, h = run_case("homogeneous_compression",
                            ["sph.spacing=2e-3", "loading.reduction=0.1",
                             "loading.snapshots=[0.05, 0.1]"], tmp_path)
    files = sorted((tmp_path / "run" / "fields").glob("snapshot_*.vtu"))
    assert len(files) == 3  # 0, 0.05, 0.1 (= final)
    mesh = meshio.read(files[-1])
    assert mesh.cells[0].type == "vertex"
    for key in ("eqps", "stress_xx", "stress_yy", "stress_xy", "stress_zz", "displacement"):
        assert key in mesh.point_data
    markers = pd.read_csv(tmp_path / "run" / "markers.csv")
    # marker (0.01, 0.01) is the corner: x follows half the width, y half the height
    corner = markers[markers.marker == 0].iloc[-1]
    last = h.iloc[-1]
    assert corner.x == pytest.approx(last.width / 2, rel=0.02)
    assert corner.y == pytest.approx(last.height / 2, rel=0.02)


def test_coarse_block_stays_a_rectangle():
    """10 particles across, frictionless, to 50 %: the exact answer is homogeneous, so the
    block stays a rectangle. Width change within 2 % of h0 of the exact path on every row
    (measured 0.05 %), the side faces straight (x spread of the outer column 0.5 % of h0,
    measured 0.02 %), the corner and mid-side markers at the exact half width (2 % of h0,
    measured 0.03 %), and the particle positions mirror-symmetric top/bottom (1e-6 h0,
    measured 0): the symmetric dies see the block alike. Before the die-geometry reach was
    cut at a distance rather than by grid cells, the dies chose mirror images asymmetrically
    and the block sheared into a trapezoid: 4.7 % of h0, column spread 8.6 %, asymmetry 8.8 %."""
    case = load_case("homogeneous_compression", ["sph.spacing=2e-3"])
    problem = case.problem()
    runner = sph.runner.Runner(problem)
    runner.run()
    b = runner.sim.workpiece
    h0, w0 = problem["loading"]["h0"], problem["loading"]["width0"]
    rows = [r for r in runner.rows if r["reduction"] > 0]
    red = np.array([r["reduction"] for r in rows])
    width = np.array([r["width"] for r in rows])
    exact = homogeneous_compression(problem["workpiece"]["material"], h0, w0, red)
    change = width - runner.rows[0]["width"]
    assert np.max(np.abs(change - (exact["width"] - w0))) / h0 < 0.02
    outer = b.X0[:, 0] > b.X0[:, 0].max() - 1e-9
    assert np.ptp(b.x[outer, 0]) / h0 < 0.005
    half = exact["width"][-1] / 2
    corner, mid = runner.marker_positions()[:2]
    assert abs(corner[0] - half) / h0 < 0.02 and abs(mid[0] - half) / h0 < 0.02
    order = np.lexsort((b.X0[:, 1], b.X0[:, 0]))
    mirror = np.lexsort((-b.X0[:, 1], b.X0[:, 0]))
    assert np.allclose(b.X0[order, 1], -b.X0[mirror, 1], rtol=0, atol=1e-12)
    asym = np.abs(b.x[order] - b.x[mirror] * np.array([1.0, -1.0])).max()
    assert asym / h0 < 1e-6
