"""The remesh state transfer (fem_reference.remesh.transfer_state): local, bounded and
conservative on a synthetic deformed mesh, the state returned to the yield surface by the
material's return map; the accept criterion of a new mesh (its outline's corners); and
remesh_log.csv in the run folder."""

import numpy as np
import pandas as pd
import pytest

import fem_reference
from fem_reference import forming, remesh
from fem_reference.material import mises, yield_stress
from fem_reference.meshing import mesh_outline
from fem_reference.model import Model
from fem_reference.problems import arc, perfectly_plastic
from verification.case import load_case
from verification.rundir import RunWriter


def uniform(h):
    return lambda p: np.full(len(np.atleast_2d(p)), h)


def deformed_disk(stress_scale):
    """A 1.5 mm P2 mesh of a 10 mm disk, squashed and bent, with a state varying on the
    scale of the mesh: an elastic log strain whose Mises stress peaks at stress_scale x
    the yield stress, and eqps in 0..1 (zero over part of the body)."""
    material = perfectly_plastic()
    circle = arc((0.0, 0.0), 0.01, 0.0, 2 * np.pi, 400)[:-1]
    old = Model(mesh_outline(circle, uniform(1.5e-3), 6), material)
    X = old.X
    old.u = np.column_stack([0.1 * X[:, 0], -0.2 * X[:, 1] + 30 * X[:, 0] ** 2]).ravel()
    x = np.moveaxis(np.asarray(old.basis.global_coordinates()), 0, -1)
    eps = np.zeros(x.shape[:2] + (4,))
    eps[..., 0] = 1e-4 * np.sin(300 * x[..., 0])
    eps[..., 1] = -3e-4 * (1 + np.cos(200 * x[..., 1]))
    eps[..., 2] = 1e-4 * x[..., 0] / 0.01
    q = mises(remesh.kirchhoff_of_strain(material, eps))
    eps *= stress_scale * material["yield_stress"] / q.max()
    old.state.be = remesh.elastic_left_cauchy_green(eps)
    old.state.eqps = np.maximum(0.0, np.sin(400 * x[..., 0]) * np.cos(300 * x[..., 1]))
    new = Model(mesh_outline(remesh.outline(old), uniform(1.1e-3), 5), material)
    return old, new


def integrals(model):
    """(int eqps dv, int sigma dv (4,)) over the current body."""
    got = remesh.state_integrals(model)
    return got["eqps"], np.array(got["sigma"])


def test_transfer_conserves_the_integrals_and_does_not_overshoot():
    """A state inside the yield surface (Mises at most 0.8 sigma_y, so the return map does
    nothing) moved onto an unrelated mesh of the deformed outline: int eqps dv and
    int sigma dv (Euclidean norm over the components) are those of the old mesh to 1e-9,
    far inside the 0.5 % asked of a remesh; no new eqps lies above the largest old value
    around the old element holding it (its vertex patch) or below the smallest; no new
    point is outside the old mesh."""
    old, new = deformed_disk(0.8)
    _, outside = remesh.transfer_state(old, new)
    e0, s0 = integrals(old)
    e1, s1 = integrals(new)
    assert outside == 0.0
    assert abs(e1 - e0) <= 1e-9 * e0
    assert np.linalg.norm(s1 - s0) <= 1e-9 * np.linalg.norm(s0)
    cells, _, _ = remesh.locate(old, remesh.quadrature_points(new))
    lo, hi = remesh.patch_bounds(old, old.state.eqps[..., None])
    eqps = new.state.eqps.ravel()
    assert np.all(eqps <= hi[cells, 0]) and np.all(eqps >= lo[cells, 0])
    assert eqps.max() <= old.state.eqps.max()


def test_a_state_past_yield_is_returned_by_the_material_return_map():
    """The same state scaled to 1.05 sigma_y at its peak (as a map between meshes can leave
    it): after the transfer every new point is on or inside the yield surface (Mises <=
    sigma_y(eqps) to 1e-9), the points the return map moved have grown eqps by its plastic
    multiplier only (above the old local maximum by less than the 5 % stress excess over
    3 G), and int eqps dv and int sigma dv still change by less than 0.5 %."""
    old, new = deformed_disk(1.05)
    remesh.transfer_state(old, new)
    material = old.material
    tau = remesh.kirchhoff_of_strain(material, remesh.elastic_log_strain(new.state.be))
    assert np.all(mises(tau) <= (1 + 1e-9) * yield_stress(material, new.state.eqps)[0])
    e0, s0 = integrals(old)
    e1, s1 = integrals(new)
    assert abs(e1 - e0) <= 5e-3 * e0
    assert np.linalg.norm(s1 - s0) <= 5e-3 * np.linalg.norm(s0)
    cells, _, _ = remesh.locate(old, remesh.quadrature_points(new))
    _, hi = remesh.patch_bounds(old, old.state.eqps[..., None])
    shear = material["youngs_modulus"] / (2 * (1 + material["poisson_ratio"]))
    excess = 0.05 * material["yield_stress"] / (3 * shear)
    assert np.all(new.state.eqps.ravel() <= hi[cells, 0] + excess)


def test_conserve_stays_within_bounds_and_stops_at_them():
    """conserve moves values towards their bounds by one share of their room: it reaches a
    reachable target exactly, and stops at the bounds (short of the target) when the room
    is not enough."""
    v = np.array([[1.0], [2.0], [3.0]])
    lo, hi = v - 1.0, v + 1.0
    w = np.array([1.0, 2.0, 1.0])
    out = remesh.conserve(v, lo, hi, w, np.array([9.0]))
    assert (w[:, None] * out).sum() == pytest.approx(9.0, rel=1e-14)
    assert np.all(out <= hi) and np.all(out >= lo)
    capped = remesh.conserve(v, lo, hi, w, np.array([100.0]))
    assert np.array_equal(capped, hi)


def test_a_new_mesh_is_held_to_what_its_outline_corners_allow():
    """A wedge of material with a 6 deg tip (a 2 mm base, 19 mm high): no mesh of it can
    have all its angles above 6 deg (the element at the tip has at most that). The
    outline's sharpest corner, measured from the mesh (the element angles summed at each
    boundary vertex), is 6 deg to 1e-9, and check_handed_on holds the mesh to
    min(fem.min_angle, CORNER_SHARE x 6 deg) = 3 deg, not to fem.min_angle = 5 deg, which
    it could never meet."""
    height = 1e-3 / np.tan(np.radians(3.0))
    wedge = np.array([[-1e-3, 0.0], [1e-3, 0.0], [0.0, height]])
    mesh = mesh_outline(wedge, uniform(1e-3))
    corner = remesh.outline_corner_angle(mesh)
    assert corner == pytest.approx(6.0, abs=1e-9)
    model = Model(mesh, perfectly_plastic())
    assert model.quality().min() <= 6.0 + 1e-9
    problem = load_case("homogeneous_compression").problem()
    run = forming.FormingRun.__new__(forming.FormingRun)
    run.p = forming.settings(problem)
    j, angle = run.check_handed_on(model, np.zeros(model.ndof))
    assert model.angle_floor == pytest.approx(forming.CORNER_SHARE * 6.0)
    assert forming.angle_floor(model, run.p) < run.p["min_angle"]
    assert angle == pytest.approx(model.quality().min())


def test_remesh_log_csv_has_one_row_per_remesh(tmp_path):
    """The homogeneous compression on a 4 mm mesh remeshed at 20 %: remesh_log.csv in the
    run folder has exactly the columns of forming.REMESH_LOG_COLUMNS and one row, matching
    summary.json's remesh_log; across this remesh of a uniform state the area changes by
    less than 1e-6 and int eqps dv by less than 1e-6 (relative)."""
    over = ["fem.mesh_size=4e-3", "fem.remesh_at=0.2", "loading.reduction=0.3",
            "loading.snapshots=[0.3]"]
    case = load_case("homogeneous_compression", over)
    writer = RunWriter(tmp_path / "run", "fem", case.resolved_toml(), quiet=True)
    extras = fem_reference.run(case.problem(), writer)
    writer.finish("completed", extra=extras)
    table = pd.read_csv(tmp_path / "run" / "remesh_log.csv")
    assert list(table.columns) == forming.REMESH_LOG_COLUMNS == [
        "remesh", "reduction", "elements", "min_angle", "force_before", "force_after",
        "eqps_integral_before", "eqps_integral_after", "eqps_max_before", "eqps_max_after",
        "area_before", "area_after", "laps_closed"]
    assert len(table) == extras["remeshes"] == 1
    entry, row = extras["remesh_log"][0], table.iloc[0]
    assert row["remesh"] == 1 and row["elements"] == entry["elements_new"]
    assert row["force_after"] == entry["force_after"]
    assert abs(row["area_after"] / row["area_before"] - 1) < 1e-6
    assert abs(row["eqps_integral_after"] / row["eqps_integral_before"] - 1) < 1e-6
    assert extras["size_fallbacks"] == 0
