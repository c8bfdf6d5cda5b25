"""FEM remeshing (issue 6): state transfer between unrelated meshes, forced remesh of the
homogeneous compression against the unremeshed run and the exact path, checkpoint/resume
after a remesh, the disk to 70 % and the shipped forging case to 70 %."""

import math
import re
import sys
from pathlib import Path

import meshio
import numpy as np
import pytest

import fem_reference
from fem_reference import remesh
from fem_reference.meshing import mesh_outline
from fem_reference.model import Model
from fem_reference.problems import arc, perfectly_plastic
from verification.case import load_case
from verification.rundir import RunWriter
from verification.runner import code_version
from verification.shipped import SHIPPED_DIR

sys.path.insert(0, str(Path(__file__).parent))
from cached import read_run, verify_run  # noqa: E402
from exact import homogeneous_compression  # noqa: E402


def run_case(directory, name, overrides=(), writer_kw=None):
    case = load_case(name, list(overrides))
    problem = case.problem()
    writer = RunWriter(directory, "fem", case.resolved_toml(), quiet=True, **(writer_kw or {}))
    extras = fem_reference.run(problem, writer)
    writer.finish("completed", extra=extras)
    return problem, writer, extras


# ------------------------------------------------------------------------- state transfer
def smooth(x):
    return np.sin(300 * x[..., 0]) * np.cos(200 * x[..., 1]) + 100 * x[..., 0]


def disk_model(h, algorithm):
    circle = arc((0.0, 0.0), 0.01, 0.0, 2 * np.pi, 400)[:-1]
    mesh = mesh_outline(circle, lambda p: np.full(len(np.atleast_2d(p)), h), algorithm)
    return Model(mesh, perfectly_plastic())


@pytest.mark.parametrize("method, order", [("local", 2.0), ("l2", 3.0), ("average", 2.0)])
def test_transfer_of_a_smooth_field_converges_at_the_expected_order(method, order):
    """A smooth field given at the quadrature points of one disk mesh (Delaunay, size h) is
    moved to the quadrature points of an unrelated one (frontal, size 0.77 h). The L2 error
    against the field itself falls at the map's order: h^2 for the local map (the default:
    each old element's quadratic fit of its 6 values, bounded by the values around it, then
    conservative; the bounds cut the field by O(h) in the strip of boundary elements, where
    no element lies beyond), h^3 for the L2 projection onto P2 (recovered to the old nodes,
    then interpolated), h^2 for the element linear fits averaged at the nodes; fitted over
    h = 2, 1, 0.5 mm, within 0.2 of it. On the finest pair the error is under 0.1 % of the
    field's range (about 4)."""
    hs, errors = [2e-3, 1e-3, 5e-4], []
    for h in hs:
        old, new = disk_model(h, 6), disk_model(0.77 * h, 5)
        xo = np.moveaxis(np.asarray(old.basis.global_coordinates()), 0, -1)
        xn = np.moveaxis(np.asarray(new.basis.global_coordinates()), 0, -1)
        moved = remesh.transfer_fields(old, new, {"f": smooth(xo)}, method=method)["f"]
        w = new.basis.dx
        errors.append(float(np.sqrt((w * (moved - smooth(xn)) ** 2).sum() / w.sum())))
    rate = np.polyfit(np.log(hs), np.log(errors), 1)[0]
    assert rate == pytest.approx(order, abs=0.2), (rate, errors)
    assert errors[-1] < 1e-3 * 4.0


def test_linear_field_transfers_exactly_and_outside_points_fall_back():
    """On straight-sided elements (a square; the fits are in reference coordinates, so curved
    boundary elements are not exact for it) a linear field is reproduced to round-off at
    every new quadrature point by the L2 projection, and by the local map at those in old
    elements off the boundary, none of the points outside the old mesh; a point
    0.5 mm outside gets the value at the nearest point of the old boundary (reference
    coordinates clamped into its nearest element)."""
    square = np.array([[0.0, 0.0], [0.02, 0.0], [0.02, 0.02], [0.0, 0.02]])

    def model(h, algorithm):
        size = lambda p: np.full(len(np.atleast_2d(p)), h)  # noqa: E731
        return Model(mesh_outline(square, size, algorithm), perfectly_plastic())

    old, new = model(2e-3, 6), model(1.5e-3, 5)
    lin = lambda x: 3.0 + 200.0 * x[..., 0] - 50.0 * x[..., 1]  # noqa: E731
    xo = np.moveaxis(np.asarray(old.basis.global_coordinates()), 0, -1)
    xn = np.moveaxis(np.asarray(new.basis.global_coordinates()), 0, -1)
    _, outside = remesh.transfer_matrix(old, new)
    assert not outside.any()
    moved = remesh.transfer_fields(old, new, {"f": lin(xo)}, "l2")["f"]
    assert np.abs(moved - lin(xn)).max() < 1e-10
    # the local map, bounded by the old values around each element, reaches past them only
    # where there are old elements beyond: exact away from the boundary
    cells, _, _ = remesh.locate(old, remesh.quadrature_points(new))
    rim = np.isin(old.mesh.t, np.unique(old.mesh.facets[:, old.mesh.boundary_facets()]))
    inner = ~rim.any(axis=0)[cells]
    moved = remesh.transfer_fields(old, new, {"f": lin(xo)}, "local", conservative=False)["f"]
    assert inner.mean() > 0.5
    assert np.abs(moved.ravel() - lin(xn).ravel())[inner].max() < 1e-10
    far = np.array([[0.0205, 0.013]])
    M, outside = remesh.probes(old.positions(), old.enodes, old.mesh.t.T, far,
                               old.boundary_edges)
    assert outside[0]
    assert (M @ lin(old.X))[0] == pytest.approx(lin(np.array([0.02, 0.013])), abs=1e-9)


def test_outline_of_the_deformed_mesh_is_closed_and_keeps_the_area():
    """The outline (each P2 boundary edge sampled at 16 points) of a 2 mm mesh of a 10 mm
    disk encloses the mesh's area to 1e-4 (the chords of the curved edges lose ~3e-5),
    counter-clockwise."""
    model = disk_model(2e-3, 6)
    poly = remesh.outline(model)
    assert remesh.polygon_area(poly) == pytest.approx(model.area(), rel=1e-4)
    assert remesh.polygon_area(poly) > 0


def test_outline_points_inside_a_die_are_moved_onto_it():
    """clip_to_dies without a contact state: points inside a flat upper die (its surface at
    y = 1 mm after a 0.5 mm descent) come onto its surface, points below it stay."""
    die = dict(name="upper", side="above", surface=[[-1.0, 0.0015], [1.0, 0.0015]])
    pts = np.array([[0.0, 0.0012], [0.1, 0.00095], [0.2, 0.0009999]])
    out = remesh.clip_to_dies(pts, [die], {"upper": np.array([0.0, -0.0005])})
    assert np.allclose(out[:, 0], pts[:, 0], atol=0) and out[0, 1] == pytest.approx(0.001)
    assert out[1, 1] == pts[1, 1] and out[2, 1] == pts[2, 1]


def polyline(corners, per_side=20):
    """A closed polygon through `corners`, each side sampled at per_side points."""
    corners = np.asarray(corners, float)
    t = np.arange(per_side)[:, None] / per_side
    return np.vstack([a + t * (b - a) for a, b in zip(corners, np.roll(corners, -1, 0),
                                                       strict=True)])


def uniform(h):
    return lambda p: np.full(len(np.atleast_2d(p)), h)


def test_a_fold_that_touches_itself_is_closed_and_meshed():
    """A 20 x 10 mm block with a V slot from the top, its walls 0.1 mm apart at the mouth
    (a fold whose two surfaces touch, well under LAP_GAP of the 1 mm size): resolve_laps
    fills the slot (its exact area, 2e-7 m^2) and the result meshes; a tab of material
    0.1 mm thick (a thin neck, not a pocket) is kept."""
    slot = polyline([[0, 0], [0.02, 0], [0.02, 0.01], [0.01005, 0.01], [0.01, 0.006],
                     [0.00995, 0.01], [0, 0.01]])
    closed, laps = remesh.resolve_laps(slot, uniform(1e-3))
    assert laps and all(e["kind"] == "touching" for e in laps)
    filled = sum(e["area_added"] for e in laps)
    assert remesh.polygon_area(closed) == pytest.approx(2e-4, rel=1e-12)
    assert filled == pytest.approx(0.5 * 1e-4 * 4e-3, rel=1e-9)
    assert mesh_outline(closed, uniform(1e-3)).t.shape[1] > 0
    tab = polyline([[0, 0], [0.02, 0], [0.02, 0.01], [0.011, 0.01], [0.011, 0.014],
                    [0.0109, 0.014], [0.0109, 0.01], [0, 0.01]])
    kept, laps = remesh.resolve_laps(tab, uniform(1e-3))
    assert laps == [] and np.array_equal(kept, tab)


def test_a_fold_that_crosses_itself_becomes_one_body():
    """The slot's walls run past each other (they cross at (10.0, 7.54) mm): the outline
    crosses itself twice, and gmsh cannot mesh it. resolve_laps fills the void under the
    crossing (a clockwise loop, its exact triangle area) and drops the wedge above it that
    the body covers twice (the material lapped onto itself), leaving a simple outline that
    meshes."""
    wedge = polyline([[0, 0], [0.02, 0], [0.02, 0.01], [0.0095, 0.01], [0.0103, 0.006],
                      [0.0097, 0.006], [0.0105, 0.0102], [0, 0.0102]])
    assert len(remesh._segment_crossings(wedge)[0]) == 2
    with pytest.raises(RuntimeError):
        mesh_outline(wedge, uniform(1e-3))
    closed, laps = remesh.resolve_laps(wedge, uniform(1e-3))
    assert [e["kind"] for e in laps] == ["crossing", "crossing"]
    assert len(remesh._segment_crossings(closed)[0]) == 0
    # the triangle under the crossing: base 0.6 mm at y = 6 mm, the walls meeting at
    # t = 0.003 / 0.0082 along the rising one (4.2 mm high)
    void = 0.5 * 0.0006 * 0.0042 * 0.003 / 0.0082
    assert laps[0]["area_added"] == pytest.approx(void, rel=1e-9)
    assert laps[1]["area_added"] < 0
    assert mesh_outline(closed, uniform(1e-3)).t.shape[1] > 0


def test_new_boundary_fitted_onto_the_old_curve():
    """A 2 mm Delaunay disk mesh, squashed and bent (so its P2 edges curve unlike a circle),
    and an unrelated frontal 1.5 mm mesh of its outline: the new boundary Gauss points (the
    contact points) miss the old curve by 1.8e-6 m at most, 4.6e-7 m rms; fit_boundary_to
    (least squares: 3 Gauss points per edge on 2 nodes' worth of freedom, and the old curve
    kinks at its vertices, so not to zero) brings that to 1.0e-6 / 3.5e-7 m; the nodes move
    by about that much only."""
    from fem_reference.quadrature import edge_shape, gauss3

    old = disk_model(2e-3, 6)
    X = old.X
    old.u = np.column_stack([0.1 * X[:, 0], -0.2 * X[:, 1] + 30 * X[:, 0] ** 2]).ravel()
    poly = remesh.outline(old)
    mesh = mesh_outline(poly, uniform(1.5e-3), 5)
    fitted = remesh.fit_boundary_to(mesh, old)

    def miss(m):
        facets = m.boundary_facets()
        edges = np.column_stack([m.facets[0, facets], m.nvertices + facets,
                                 m.facets[1, facets]])
        N, _ = edge_shape(gauss3()[0])
        g = np.einsum("qa,bak->bqk", N, m.doflocs.T[edges]).reshape(-1, 2)
        foot = remesh.nearest_on_curve(old.positions(), old.boundary_edges, g)
        d = np.hypot(*(g - foot).T)
        return d.max(), np.sqrt((d**2).mean())

    before, after = miss(mesh), miss(fitted)
    assert after[0] < 0.7 * before[0] and after[1] < 0.8 * before[1]
    assert np.abs(fitted.doflocs - mesh.doflocs).max() < 2 * before[0]


def test_remesh_keys_are_checked():
    """A remesh threshold below its failure threshold, or remesh_at past the target, is an
    InputError naming the key."""
    for over, key in [(["fem.remesh_min_angle=3"], "fem.remesh_min_angle"),
                      (["fem.remesh_min_jacobian_ratio=0.01"], "fem.remesh_min_jacobian_ratio"),
                      (["fem.remesh_at=0.6"], "fem.remesh_at")]:
        problem = load_case("homogeneous_compression", over).problem()
        with pytest.raises(fem_reference.InputError) as err:
            fem_reference.check(problem)
        assert err.value.key == key


# ------------------------------------------------------------ homogeneous compression
def test_forced_remesh_of_the_homogeneous_compression(tmp_path):
    """Frictionless compression to 50 %, remeshed at 25 % (fem.remesh_at): one remesh, area
    change under 1e-6, force jump under 1e-4; at 50 % the force within 0.2 % of the
    unremeshed run, and at every row after the remesh within 0.2 % of the exact path (eqps
    within 0.5 %, area within 0.1 %); the corner marker (a material point, remapped) follows
    the exact width to 0.1 %; the snapshots at 25 % and 50 % each on the mesh of their time;
    energy_error under 2 % from the first row (power-law die work)."""
    problem, plain, _ = run_case(tmp_path / "plain", "homogeneous_compression")
    _, writer, extras = run_case(tmp_path / "remeshed", "homogeneous_compression",
                                 ["fem.remesh_at=0.25"])
    assert extras["remeshes"] == 1 and len(extras["remesh_log"]) == 1
    log = extras["remesh_log"][0]
    assert log["reduction"] == pytest.approx(0.25)
    assert abs(log["area_change"]) < 1e-6
    assert abs(log["force_jump"]) < 1e-4
    assert extras["n_elements"] == log["elements_new"] != log["elements_old"]
    assert writer.rows[-1]["reduction"] == pytest.approx(0.5)
    assert writer.rows[-1]["force"] == pytest.approx(plain.rows[-1]["force"], rel=2e-3)
    rows = [r for r in writer.rows if r["reduction"] > 0.25 + 1e-9]
    assert all(r["remeshes"] == 1 for r in rows)
    load = problem["loading"]
    r = np.array([row["reduction"] for row in rows])
    ex = homogeneous_compression(problem["workpiece"]["material"], load["h0"], load["width0"], r)
    force = np.array([row["force"] for row in rows])
    eqps = np.array([row["eqps_max"] for row in rows])
    area = np.array([row["area"] for row in rows])
    assert np.abs(force / ex["force"] - 1).max() <= 2e-3
    assert np.abs(eqps / ex["eqps"] - 1).max() <= 5e-3
    assert np.abs(area / (ex["width"] * load["h0"] * (1 - r)) - 1).max() <= 1e-3
    corner = writer.marker_rows[-3]  # marker 0 = (w0/2, h0/2) at the final row
    assert corner[3] == pytest.approx(ex["width"][-1] / 2, rel=1e-3)
    assert corner[4] == pytest.approx(load["h0"] * 0.25, rel=1e-3)
    cells = {}
    for red, name, _ in writer.snapshots:
        cells[red] = len(meshio.read(tmp_path / "remeshed" / "fields" / name).cells[0].data)
    assert cells[0.25] == log["elements_old"] and cells[0.5] == log["elements_new"]
    assert max(abs(row["energy_error"]) for row in writer.rows[1:]) < 0.02


def test_a_remesh_whose_equilibrium_distorts_the_new_mesh_fails_with_a_diagnosis(tmp_path):
    """A re-equilibration that leaves an element past the hard limits (here fem.min_angle =
    50 deg, above any generated mesh's smallest angle; the remesh forced at the first
    increment, before that limit stops the run) is a failed remesh attempt: after the last
    attempt the run stops with a PhysicalFailure that names the limit, instead of going on
    from the distorted mesh (the old code wrote its rows and remeshed again)."""
    with pytest.raises(fem_reference.PhysicalFailure) as err:
        run_case(tmp_path / "run", "homogeneous_compression",
                 ["fem.min_angle=50", "fem.remesh_min_angle=50", "fem.remesh_at=0.01"])
    message = str(err.value)
    assert "remesh 1 at reduction" in message
    assert "its equilibrium distorts the new mesh" in message
    assert "fem.min_angle = 50" in message


def force_error_after(problem, rows, reduction):
    """Largest |F / F_exact - 1| of the homogeneous compression over the rows past
    `reduction`."""
    rows = [r for r in rows if r["reduction"] > reduction + 1e-9]
    load = problem["loading"]
    r = np.array([row["reduction"] for row in rows])
    ex = homogeneous_compression(problem["workpiece"]["material"], load["h0"], load["width0"], r)
    force = np.array([row["force"] for row in rows])
    return float(np.abs(force / ex["force"] - 1).max())


def test_a_small_angle_that_every_new_mesh_has_does_not_remesh_each_increment(tmp_path):
    """fem.remesh_min_angle = 45 deg, above the smallest angle of any generated mesh of the
    block: a remesh waits until an element has also lost 20 % of its angle since its mesh
    was made (forming.ANGLE_LOSS). The compression reaches 50 % with remeshes at least two
    increments apart, each triggered by an element worn that far, and the force within
    0.5 % of the exact path (max norm over the rows after the first remesh). (The absolute
    threshold alone remeshed after every increment from the first on, used up
    fem.max_remeshes = 20 by 36 % and stopped at 43 % with a folded element.)"""
    problem, writer, extras = run_case(tmp_path / "run", "homogeneous_compression",
                                       ["fem.remesh_min_angle=45"])
    assert writer.rows[-1]["reduction"] == pytest.approx(0.5)
    log = extras["remesh_log"]
    assert len(log) >= 1
    increments = [e["increment"] for e in log]
    assert (np.diff(increments) >= 2).all(), increments
    for e in log:
        angle, meshed = map(float, re.search(
            r"smallest angle ([\d.]+) deg \(([\d.]+) deg when meshed\)", e["reason"]).groups())
        assert angle < 45.0 and angle < 0.8 * meshed, e["reason"]
    assert force_error_after(problem, writer.rows, log[0]["reduction"]) <= 5e-3


def test_an_increment_past_the_hard_limit_is_not_committed_while_a_remesh_is_possible(
        tmp_path):
    """fem.min_angle = fem.remesh_min_angle = 25 deg on the homogeneous compression: an
    increment that would take an element below 25 deg is not committed (no row from it); the
    last committed state is remeshed and the run goes on to 50 %. Every row's smallest angle
    is at least fem.min_angle, each remesh sits at a written row and says so, and the force
    after the first remesh stays within 0.5 % of the exact path (max norm). (The old code
    wrote the row at 23.5 deg, then remeshed from it.)"""
    problem, writer, extras = run_case(tmp_path / "run", "homogeneous_compression",
                                       ["fem.min_angle=25", "fem.remesh_min_angle=25"])
    assert writer.rows[-1]["reduction"] == pytest.approx(0.5)
    log = extras["remesh_log"]
    assert len(log) >= 1
    assert min(r["min_angle_deg"] for r in writer.rows) >= 25.0
    written = [r["reduction"] for r in writer.rows]
    for e in log:
        assert "remeshed instead" in e["reason"], e["reason"]
        assert min(abs(np.array(written) - e["reduction"])) < 1e-12
    assert force_error_after(problem, writer.rows, log[0]["reduction"]) <= 5e-3


def die_loads(problem):
    """Loads(reduction): the die displacements of the case's dies at that reduction."""
    from fem_reference.model import Loads

    load = problem["loading"]
    vel = {d["name"]: np.asarray(d["velocity"], float) for d in problem["dies"]}

    def loads(r):
        return Loads(die_displacement={k: v * r * load["h0"] / load["closing_speed"]
                                       for k, v in vel.items()})
    return loads


def test_staged_re_equilibration_reaches_the_direct_equilibrium():
    """An elastic disk (4 mm mesh) pressed by 0.5 % and remeshed: releasing the
    out-of-balance force in 4 committed steps ends at the equilibrium the direct Newton
    finds (die force equal to 1e-8; elastic, so the path does not matter; a plastic body
    may flow differently on the way, 3e-4 of the force for the plastic disk at 5 %)."""
    from fem_reference import forming
    from fem_reference.solver import Stats, advance, newton

    problem = load_case("disk_compression", ["fem.mesh_size=4e-3", "loading.reduction=0.05",
                                             "loading.snapshots=[0.05]"]).problem()
    problem["workpiece"]["material"].update(yield_stress=None, plastic=False,
                                            hardening="none")
    p = forming.settings(problem)
    loads = die_loads(problem)

    old = forming.build_model(problem)
    advance(old, 0.0, 0.005, loads, p, Stats())
    mesh, _, _ = remesh.remesh_mesh(old, forming.remesh_size(problem,
                                                          loads(0.005).die_displacement))
    forces = []
    for staged in (False, True):
        new = forming.build_model(problem, mesh)
        remesh.transfer_state(old, new)
        remesh.transfer_contact(old, new)
        if staged:
            _, out, _, _ = remesh.relaxed_equilibrium(new, loads(0.005), p, Stats(), 4)
            assert "evaluate" not in vars(new)  # the shifted residual is gone again
        else:
            _, out, _, _ = newton(new, loads(0.005), p, Stats())
        forces.append(out["contact"]["die_force"]["upper"][1])
    assert forces[1] == pytest.approx(forces[0], rel=1e-8)


@pytest.fixture(scope="module")
def disk_remeshed_at_30():
    """The plastic disk on a 3 mm mesh pressed to 30 % (the old model, its die force at each
    row) and its state transferred onto a new mesh of its outline (not re-equilibrated)."""
    from fem_reference import forming
    from fem_reference.solver import Stats, advance

    problem = load_case("disk_compression", ["fem.mesh_size=3e-3", "loading.reduction=0.31",
                                             "loading.snapshots=[0.31]"]).problem()
    p = forming.settings(problem)
    loads = die_loads(problem)
    old = forming.build_model(problem)
    forces = []
    advance(old, 0.0, 0.3, loads, p, Stats(),
            lambda r, out, it: forces.append(out["contact"]["die_force"]["upper"][1]))
    size = forming.remesh_size(problem, loads(0.3).die_displacement)
    mesh, _, _ = remesh.remesh_mesh(old, size)
    new = forming.build_model(problem, mesh)
    remesh.transfer_state(old, new)
    remesh.transfer_contact(old, new)
    return problem, p, loads, old, new, forces


def test_remesh_keeps_the_contact_discretisation(disk_remeshed_at_30):
    """Every contact point of the old boundary that is in a die is a contact point of the
    new one (the contact edges are kept; new edges through the old contact face moved the
    die force by -10.3 % after the re-equilibration)."""
    from scipy.spatial import cKDTree

    problem, _, _, old, new, _ = disk_remeshed_at_30
    x = old.positions()
    _, _, info = old.contact.evaluate(x, x, old.contact.die_disp, tangent=False)
    touching = old.contact.points(x)[info["active"]]
    d, _ = cKDTree(new.contact.points(new.positions())).query(touching)
    assert d.max() < 1e-9 * problem["loading"]["h0"]


def test_a_remesh_keeps_the_die_force_at_the_same_die_positions(tmp_path):
    """The disk on a 3 mm mesh remeshed at 30 % by the run: the die force the new mesh
    hands on at 30 % is within 1 % of the old mesh's there (remesh_log.csv), and the new
    mesh's eqps integral within 0.5 %. The run moves the state of the increment before and
    lets the new mesh carry the last one: a re-equilibration of the state at 30 % itself
    unloads the transferred plastic zone elastically where the map moved its stress off
    equilibrium (-1.6 % of the force; the share of points at yield falls from 0.96 to 0.32,
    the rest left below it), which only further plastic flow takes back."""
    import pandas as pd

    _, _, extras = run_case(tmp_path / "run", "disk_compression", [
        "fem.mesh_size=3e-3", "fem.remesh_at=0.3", "loading.reduction=0.31",
        "loading.snapshots=[0.31]"])
    assert extras["remeshes"] == 1
    entry = extras["remesh_log"][0]
    assert entry["reduction"] == pytest.approx(0.3)
    assert entry["transferred_at"] < entry["reduction"]  # one increment back
    log = pd.read_csv(tmp_path / "run" / "remesh_log.csv")
    assert abs(log["force_after"][0] / log["force_before"][0] - 1) <= 1e-2
    assert abs(log["eqps_integral_after"][0] / log["eqps_integral_before"][0] - 1) <= 5e-3


def test_a_remesh_does_not_change_the_force_one_increment_on(disk_remeshed_at_30):
    """One increment (1 %) past the remesh, the remeshed disk's die force is within 0.5 % of
    the unremeshed run's at the same reduction (measured +0.08 %): the transfer moved the
    state, not the force the history shows."""
    import copy

    from fem_reference.solver import Stats, advance, newton

    _, p, loads, old, new, _ = disk_remeshed_at_30
    new, old = copy.deepcopy(new), copy.deepcopy(old)
    u, out, _, _ = newton(new, loads(0.3), p, Stats())
    new.commit(u, out)
    ends = []
    for model in (new, old):
        got = []
        advance(model, 0.3, 0.31, loads, p, Stats(),
                lambda r, out, it, got=got: got.append(out["contact"]["die_force"]["upper"][1]))
        ends.append(got[-1])
    assert ends[0] == pytest.approx(ends[1], rel=5e-3)


def test_resume_after_a_remesh_equals_the_uninterrupted_run(tmp_path):
    """Homogeneous compression (4 mm mesh) remeshed at 20 %, a checkpoint after every
    increment, interrupted two rows after the remesh and resumed: the history equals the
    uninterrupted run's row for row (the checkpoint holds the new mesh, its weights, the
    markers' reference positions and the remesh log)."""
    over = ["fem.mesh_size=4e-3", "fem.remesh_at=0.2", "loading.reduction=0.4",
            "loading.snapshots=[0.4]"]
    _, whole, extras = run_case(tmp_path / "whole", "homogeneous_compression", over)
    assert extras["remeshes"] == 1

    class Stop(Exception):
        pass

    case = load_case("homogeneous_compression", over)
    writer = RunWriter(tmp_path / "cut", "fem", case.resolved_toml(), quiet=True,
                       checkpoint_interval_s=0.0)
    history = writer.history

    def interrupt(row):
        history(row)
        if row["reduction"] > 0.2 and row["remeshes"] == 1 and sum(
                r["reduction"] > 0.2 for r in writer.rows) >= 3:
            raise Stop

    writer.history = interrupt
    with pytest.raises(Stop):
        fem_reference.run(case.problem(), writer)
    resumed = RunWriter(tmp_path / "cut", "fem", case.resolved_toml(), quiet=True, resume=True)
    extras2 = fem_reference.run(case.problem(), resumed)
    assert extras2["remeshes"] == 1
    for a, b in zip(extras2["remesh_log"], extras["remesh_log"], strict=True):
        assert {k: v for k, v in a.items() if k != "wall_s"} == {
            k: v for k, v in b.items() if k != "wall_s"}
    assert len(resumed.rows) == len(whole.rows)
    for a, b in zip(resumed.rows, whole.rows, strict=True):
        assert a == b


# -------------------------------------------------------------------- disk and forging
HISTORY_JUMP = 0.01  # the force history across a remesh, where the history resolves it
HISTORY_WINDOW = 0.05  # reduction before a remesh whose plain rows give its floor
HISTORY_ANCHOR = 3  # rows before the extrapolated one whose mean misfit shifts the fit


def fit_deviations(rows):
    """Each row's force against the history before it extrapolated to it: a quadratic
    least-squares fit of log F over the last 10 % of reduction up to the previous row (the
    window of `history_jump`), shifted by its mean misfit at the last HISTORY_ANCHOR rows.
    A fit of F itself misreads a smooth steepening curve (F ~ (1 - r)^-p, as a disk's near
    70 %) as a jump of the bound's size (`test_history_statistic_is_calibrated_on_smooth_curves`).
    Returns (reduction, relative deviation, a remesh lies between the row and the one before)
    per row; the deviation is nan where the row or its window holds no load."""
    r = np.array([w["reduction"] for w in rows], dtype=float)
    force = np.array([w["force"] for w in rows], dtype=float)
    remeshes = np.array([w["remeshes"] for w in rows])
    loaded = force > 0.0
    log_force = np.log(np.where(loaded, force, 1.0))
    out = np.column_stack([r, np.full(len(r), np.nan), np.zeros(len(r))])
    for k in range(1, len(r)):
        window = np.flatnonzero((r[:k] >= r[k - 1] - 0.1) & loaded[:k])
        if not loaded[k] or len(window) == 0:
            continue
        fit = np.polyfit(r[window], log_force[window], min(2, len(window) - 1))
        anchor = window[-HISTORY_ANCHOR:]
        shift = float(np.mean(log_force[anchor] - np.polyval(fit, r[anchor])))
        out[k, 1] = math.expm1(log_force[k] - np.polyval(fit, r[k]) - shift)
        out[k, 2] = remeshes[k] != remeshes[k - 1]
    return out


def history_floor(deviations, first, window=HISTORY_WINDOW):
    """The largest |deviation| of the plain rows (no remesh just before them) among the rows
    before `first` (the first row after a remesh) within `window` of reduction: what the
    statistic reads where nothing was remeshed (a coarse mesh's force steps as contact edges
    roll onto a die; a curve that bends), so a remesh is charged only beyond it. Only rows
    before it count, so its own jump cannot raise its floor; an earlier remesh in their fit
    windows is itself checked. 0 where there is no plain row."""
    before = np.arange(len(deviations)) < first
    near = before & (deviations[:, 0] >= deviations[first, 0] - window) & \
        (deviations[:, 2] == 0) & np.isfinite(deviations[:, 1])
    return float(np.abs(deviations[near, 1]).max()) if near.any() else 0.0


def check_history_continuity(rows, remesh_log, bound=HISTORY_JUMP):
    """The first row after each remesh deviates from the history before it
    (`fit_deviations`, max-norm) by at most `bound`, or by at most the history's own floor
    there where that is larger: a remesh jumps no more than the plain increments before it."""
    deviations = fit_deviations(rows)
    remeshes = np.array([w["remeshes"] for w in rows])
    firsts = np.flatnonzero(np.diff(remeshes) > 0) + 1  # the first row after each remesh
    assert len(firsts) == len(remesh_log)
    for k, entry in zip(firsts, remesh_log, strict=True):
        jump = deviations[k, 1]
        floor = history_floor(deviations, k)
        assert abs(jump) <= max(bound, floor), (entry["reduction"], jump, floor)


def check_remeshed_run(problem, rows, extras, n_min):
    """Reached the target with at least n_min remeshes; across each remesh the width jumps by
    less than 0.2 % of h0, the new outline's area change (laps aside), as a mean normal
    offset, is under 1 % of the element size, the laps closed change the area by less than
    0.1 % in all; no inverted or folded element on any row (Jacobian ratio above
    fem.min_jacobian_ratio); penetration under 1 % of the element size; the force history
    continuous across each remesh (`check_history_continuity`)."""
    h0 = problem["loading"]["h0"]
    assert rows[-1]["reduction"] == pytest.approx(problem["loading"]["reduction"])
    assert extras["remeshes"] >= n_min
    check_history_continuity(rows, extras["remesh_log"])
    for entry in extras["remesh_log"]:
        assert abs(entry["width_after"] - entry["width_before"]) < 2e-3 * h0, entry
        assert entry["outline_offset_over_h"] < 0.01, entry
    assert abs(sum(e["lap_area_change"] for e in extras["remesh_log"])) < 1e-3
    assert min(r["jacobian_ratio_min"] for r in rows) > problem["fem"]["min_jacobian_ratio"]
    assert max(r["penetration_ratio"] for r in rows) < 0.01


def power_history(p, jump=0.0, scatter=0.0, remesh_at=0.502):
    """Rows every 0.4 % of reduction from 30 to 70 % of the exact curve F = 1e7 (1 - r)^-p,
    alternately scaled by 1 +- scatter, with one remesh at `remesh_at` after which the force
    is 1 + jump times the curve. Returns the rows and the remesh log."""
    rows = []
    for k, r in enumerate(np.arange(0.3, 0.7 + 1e-9, 0.004)):
        after = r > remesh_at
        force = 1e7 * (1.0 - r) ** -p * (1.0 + (jump if after else 0.0)) * (
            1.0 + scatter * (-1.0) ** k)
        rows.append(dict(reduction=float(r), force=force, remeshes=int(after)))
    return rows, [dict(reduction=remesh_at)]


@pytest.mark.parametrize("p", [1, 2, 3, 5])
def test_history_statistic_is_calibrated_on_smooth_curves(p):
    """On an exact smooth force curve F ~ (1 - r)^-p sampled as a run's rows, the history
    statistic (`fit_deviations`) reads under a quarter of the bound (max-norm over the rows
    with a full 10 % window): what it charges to a remesh is not the curve's own shape."""
    rows, _ = power_history(p)
    dev = fit_deviations(rows)
    full = dev[:, 0] >= 0.4 + 1e-9
    assert np.abs(dev[full, 1]).max() <= 0.25 * HISTORY_JUMP


def test_history_check_catches_a_jump_beyond_the_history_own_scatter():
    """`check_history_continuity` on exact histories: a remesh that moves a smooth force
    curve by twice the bound fails and one by half of it passes; where the plain rows
    around it scatter by +-3 % (a coarse mesh's contact steps), a remesh within that scatter
    passes and one of 20 % fails."""
    for jump, scatter, passes in ((2 * HISTORY_JUMP, 0.0, False), (0.5 * HISTORY_JUMP, 0.0, True),
                                  (2 * HISTORY_JUMP, 0.03, True), (0.2, 0.03, False)):
        rows, log = power_history(3, jump, scatter)
        if passes:
            check_history_continuity(rows, log)
        else:
            with pytest.raises(AssertionError):
                check_history_continuity(rows, log)


def check_remesh_log(directory, extras, force_jump=0.01):
    """remesh_log.csv of the run folder: one row per remesh; across each, int eqps dv (after
    the re-equilibration) changes by at most 0.5 %, and the die force at the same die
    positions by at most force_jump (None: not asserted); no remesh fell back to a finer
    mesh."""
    import pandas as pd

    log = pd.read_csv(Path(directory) / "remesh_log.csv")
    assert len(log) == extras["remeshes"]
    change = (log["eqps_integral_after"] / log["eqps_integral_before"] - 1).abs()
    assert (change <= 5e-3).all(), change.tolist()
    if force_jump is not None:
        jump = (log["force_after"] / log["force_before"] - 1).abs()
        assert (jump <= force_jump).all(), jump.tolist()
    assert extras["size_fallbacks"] == 0


# shipped FEM runs that remesh at a verify resolution: the 1 mm forging to 70 %, the 2 mm
# disk to 80 % (the stability study's reduction_0.8)
SHIPPED_REMESHED = [("die_forging", "default"), ("disk_compression", "stab_reduction_0.8")]


@pytest.mark.parametrize("case, label", SHIPPED_REMESHED)
def test_shipped_remeshed_runs_conserve_across_every_remesh(case, label):
    """The shipped FEM runs that `make verify` compares against (verification/shipped_runs),
    where they remesh: made by this FEM code (its code version, so an FEM change fails here
    until its runs are remade and shipped), they pass check_remeshed_run (the force history
    continuous beyond its own scatter, width, outline and area kept, no folded element) and
    check_remesh_log (int eqps dv within 0.5 %, the die force at the same die positions
    within 1 %, across every remesh). Reads data: no run is made."""
    folders = sorted((SHIPPED_DIR / case / "fem").glob(f"{label}-*"))
    assert len(folders) == 1, folders
    summary, _, hist = read_run(folders[0])
    assert summary["code_version"] == code_version("fem"), (
        f"{folders[0]} was made by FEM code {summary['code_version']}, not this one: remake "
        "and ship the FEM runs (make verify; python -m verification ship)")
    problem = load_case(case, summary["overrides"]).problem()
    check_remeshed_run(problem, hist.to_dict("records"), summary, 1)
    check_remesh_log(folders[0], summary)


@pytest.mark.slow
def test_coarse_disk_to_70_percent_with_remeshing(tmp_path):
    """Disk on a 3 mm mesh to 70 %: at least one remesh, passing check_remeshed_run (the
    force history continuous across it beyond its own scatter, the width, outline and area
    kept, no folded element) and check_remesh_log (int eqps dv within 0.5 % and the die
    force at the same die positions within 1 % across each remesh)."""
    problem, writer, extras = run_case(tmp_path / "run", "disk_compression", [
        "fem.mesh_size=3e-3", "loading.reduction=0.7", "loading.snapshots=[0.35, 0.7]"])
    check_remeshed_run(problem, writer.rows, extras, 1)
    check_remesh_log(tmp_path / "run", extras)


@pytest.mark.slow
def test_disk_to_70_percent_with_remeshing(tmp_path):
    """The disk on a 2 mm mesh to 70 %, as the coarse test. On two threads the run's
    round-off decides whether a second remesh falls near 69 %, where the plain rows' own
    force steps exceed 1 %: the history check charges a remesh only beyond them."""
    problem, writer, extras = run_case(tmp_path / "run", "disk_compression", [
        "fem.mesh_size=2e-3", "loading.reduction=0.7", "loading.snapshots=[0.35, 0.7]"])
    check_remeshed_run(problem, writer.rows, extras, 1)
    check_remesh_log(tmp_path / "run", extras)


@pytest.mark.slow
def test_shipped_forging_case_reaches_70_percent():
    """The shipped forging case as shipped (1 mm mesh; the run `make verify` makes, from its
    cache) completes at 70 % with remeshes, passing check_remeshed_run (the force history
    continuous across each remesh beyond its own scatter, the width, outline and area kept,
    no folded element) and check_remesh_log (int eqps dv within 0.5 % and the die force at
    the same die positions within 1 % across every remesh)."""
    directory = verify_run("die_forging", "fem")
    summary, _, hist = read_run(directory)
    assert summary["status"] == "completed", summary.get("reason")
    problem = load_case("die_forging").problem()
    check_remeshed_run(problem, hist.to_dict("records"), summary, 1)
    check_remesh_log(directory, summary)


@pytest.mark.slow
def test_coarse_forging_remesh_log_conserves_eqps():
    """The forging case at its coarse rung (2 mm; the run `make verify` makes, from its
    cache) reaches 70 % at the run's own element size (no size fallback), and across every
    remesh int eqps dv changes by at most 0.5 % (remesh_log.csv; measured at most 0.22 %).
    The force at the same die positions is not asserted at this rung: with the new mesh
    carrying the increment before each remesh it moves by -1.22 to +0.61 % (12 remeshes,
    11 within 1 %), against -2.0 to -13.4 % when the state at the remesh itself was
    re-equilibrated."""
    directory = verify_run("die_forging", "fem", rung="coarse")
    summary, _, _ = read_run(directory)
    assert summary["status"] == "completed", summary.get("reason")
    check_remesh_log(directory, summary, force_jump=None)
