"""The comparison metrics on synthetic particle sets and meshes whose answers are known."""

from __future__ import annotations

import math

import meshio
import numpy as np
import pandas as pd
import pytest

from verification import metrics


def lattice(width, height, dx):
    nx, ny = round(width / dx), round(height / dx)
    x = (np.arange(nx) - (nx - 1) / 2) * dx
    y = (np.arange(ny) - (ny - 1) / 2) * dx
    gx, gy = np.meshgrid(x, y)
    return np.column_stack([gx.ravel(), gy.ravel()])


def p2_rectangle(width, height, n, m):
    """Structured triangle6 mesh of [-w/2, w/2] x [-h/2, h/2]."""
    xs = np.linspace(-width / 2, width / 2, 2 * n + 1)
    ys = np.linspace(-height / 2, height / 2, 2 * m + 1)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.column_stack([gx.ravel(), gy.ravel()])

    def node(i, j):
        return j * (2 * n + 1) + i

    cells = []
    for j in range(0, 2 * m, 2):
        for i in range(0, 2 * n, 2):
            a, b, c, d = node(i, j), node(i + 2, j), node(i + 2, j + 2), node(i, j + 2)
            cells.append([a, b, c, node(i + 1, j), node(i + 2, j + 1), node(i + 1, j + 1)])
            cells.append([a, c, d, node(i + 1, j + 1), node(i + 1, j + 2), node(i, j + 1)])
    return pts, np.array(cells)


def field(p):
    return 0.1 + 3.0 * p[:, 0] - 2.0 * p[:, 1]


@pytest.fixture
def pair():
    dx = 1e-3
    particles = lattice(0.02, 0.01, dx)
    pts, cells = p2_rectangle(0.02, 0.01, 10, 5)
    sph = metrics.FieldSampler(particles, {"eqps": field(particles)}, None, dx)
    fem = metrics.FieldSampler.from_mesh(
        meshio.Mesh(np.column_stack([pts, 0 * pts[:, 0]]), [("triangle6", cells)],
                    point_data={"eqps": field(pts)}), 2e-3)
    return sph, fem, dx


def test_particle_outline_sits_half_a_spacing_beyond_the_centres(pair):
    sph, fem, dx = pair
    outline = sph.outline()
    # The body of 20 x 10 particles spans exactly the 0.02 x 0.01 rectangle.
    assert outline[:, 0].max() == pytest.approx(0.01, abs=0.1 * dx)
    assert outline[:, 1].min() == pytest.approx(-0.005, abs=0.1 * dx)
    d = metrics.outline_distance(outline, fem.outline())
    # corners are rounded by the kernel: Hausdorff below one spacing, mean well below
    assert d["hausdorff"] < 1.0 * dx
    assert d["mean"] < 0.1 * dx


def test_mesh_boundary_loop_is_the_rectangle(pair):
    _, fem, _ = pair
    loop = fem.outline()
    assert len(loop) == 2 * (2 * 10 + 2 * 5)  # every boundary node, mid-side ones included
    from verification.geometry import signed_area

    assert abs(signed_area(loop)) == pytest.approx(0.02 * 0.01, rel=1e-12)


def test_identical_linear_fields_agree(pair):
    sph, fem, dx = pair
    diff = metrics.field_difference(sph, fem, "eqps")
    # Shepard interpolation of a linear field errs only near the boundary, by O(h) there.
    assert diff["rel_l2"] < 0.02
    assert diff["points"] > 500
    shifted = metrics.FieldSampler(sph.points, {"eqps": field(sph.points) * 1.1}, None, dx)
    diff = metrics.field_difference(shifted, fem, "eqps")
    assert diff["rel_l2"] == pytest.approx(0.1, abs=0.02)


def test_outline_distance_of_offset_squares():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    d = metrics.outline_distance(square, square + [0.1, 0.0])
    assert d["hausdorff"] == pytest.approx(0.1, rel=1e-12)


def test_curve_difference_norms():
    r = np.linspace(0, 0.5, 51)
    ref = pd.DataFrame(dict(reduction=r, force=1 + r))
    test = pd.DataFrame(dict(reduction=r, force=1.05 * (1 + r)))
    d = metrics.curve_difference(test, ref, "force", start=0.1, relative=True)
    assert d["max_abs"] == pytest.approx(0.05, rel=1e-9)
    assert d["rel_l2"] == pytest.approx(0.05, rel=1e-9)
    assert d["reduction"].min() == pytest.approx(0.1)


def test_kernel_is_normalised():
    h = 1.0
    q = np.linspace(0, 2, 20001)
    w = metrics.cubic_spline_2d(q, h)
    integral = np.trapezoid(w * 2 * math.pi * q, q)
    assert integral == pytest.approx(1.0, rel=1e-6)


def test_linear_sampling_on_overlapping_triangles():
    """A linear field is reproduced exactly (1e-12) by linear_on_triangles on a mesh with an
    extra triangle overlapping two others (matplotlib's finder refuses such a triangulation:
    the FEM forging mesh at 70 % between remeshes), and equals matplotlib's interpolation on
    the valid mesh; points outside every triangle get NaN."""
    import matplotlib.tri as mtri

    from verification.metrics import linear_on_triangles

    xs, ys = np.meshgrid(np.linspace(0, 1, 6), np.linspace(0, 1, 5))
    points = np.column_stack([xs.ravel(), ys.ravel()])
    valid = mtri.Triangulation(points[:, 0], points[:, 1]).triangles
    overlapping = np.vstack([valid, [[0, 7, 13]]])
    value = 2.0 + 3.0 * points[:, 0] - 1.5 * points[:, 1]
    rng = np.random.default_rng(3)
    where = rng.uniform(0.0, 1.0, (400, 2))
    exact = 2.0 + 3.0 * where[:, 0] - 1.5 * where[:, 1]
    got = linear_on_triangles(points, overlapping, value, where)
    np.testing.assert_allclose(got, exact, atol=1e-12)
    mpl = mtri.LinearTriInterpolator(mtri.Triangulation(points[:, 0], points[:, 1], valid),
                                     value)(where[:, 0], where[:, 1])
    np.testing.assert_allclose(linear_on_triangles(points, valid, value, where),
                               np.ma.filled(mpl, np.nan), atol=1e-12)
    assert np.isnan(linear_on_triangles(points, valid, value, np.array([[1.5, 0.5]]))).all()


def test_distance_to_polygon_is_the_distance_to_the_nearest_edge():
    """verification.eqps_band.distance_to_polygon on the unit square: points inside, on an
    edge and outside a corner, against the exact distances (to 1e-15)."""
    import numpy as np

    from verification.eqps_band import distance_to_polygon

    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    points = np.array([[0.5, 0.5], [0.2, 0.7], [1.0, 0.3], [1.3, 1.4], [-0.5, 0.5]])
    exact = np.array([0.5, 0.2, 0.0, 0.5, 0.5])
    assert np.abs(distance_to_polygon(points, square) - exact).max() <= 1e-15


# --------------------------------------------------------------------------- calibrated metrics


class Stub:
    """A run stand-in for the floors: a summary, a case and snapshots in memory."""

    def __init__(self, summary=None, case=None, snapshots=None):
        self.summary = summary or {}
        self.case = case or {}
        self.snapshots = snapshots or {}
        self.summary.setdefault("snapshots", [dict(reduction=r) for r in self.snapshots])

    def snapshot(self, reduction):
        return reduction, self.snapshots[reduction]


def fem_mesh(pts, cells, eqps, displacement=None):
    data = dict(eqps=eqps, displacement=np.zeros((len(pts), 2)) if displacement is None
                else displacement)
    return meshio.Mesh(np.column_stack([pts, 0 * pts[:, 0]]), [("triangle6", cells)],
                       point_data=data)


def particle_mesh(where, eqps, displacement=None):
    data = dict(eqps=eqps, displacement=np.zeros((len(where), 2)) if displacement is None
                else displacement)
    return meshio.Mesh(np.column_stack([where, 0 * where[:, 0]]), [], point_data=data)


def floor_of(particles, fem, dx, name="eqps"):
    from verification import floors

    ref = metrics.FieldSampler.from_mesh(fem, dx)
    volumes = np.full(len(particles.points), dx * dx)
    return floors.sampling_floor(particles, fem, Stub(), 0.3, volumes, dx, ref, name)


def test_p2_interpolation_is_the_fem_field():
    """Quadratic nodal data on a straight P2 mesh are reproduced to 1e-12 (max_abs); on a
    curved (isoparametric) mesh, interpolating the reference coordinates at mapped points
    gives the points back to 1e-12 m; outside the mesh, NaN."""
    pts, cells = p2_rectangle(0.02, 0.01, 7, 3)
    rng = np.random.default_rng(1)
    where = rng.uniform([-0.01, -0.005], [0.01, 0.005], (500, 2))

    def f(p):
        return 1 + 3 * p[:, 0] ** 2 - 2 * p[:, 0] * p[:, 1] + p[:, 1]

    got = metrics.p2_interpolate(pts, cells, f(pts), where)
    assert np.abs(got - f(where)).max() <= 1e-12
    curved = pts + 1e-3 * np.column_stack([np.sin(300 * pts[:, 1]), np.cos(200 * pts[:, 0])])
    mapped = metrics.p2_interpolate(pts, cells, curved, where)
    assert np.abs(metrics.p2_interpolate(curved, cells, pts, mapped) - where).max() <= 1e-12
    assert np.isnan(metrics.p2_interpolate(pts, cells, f(pts), np.array([[0.011, 0.0]]))).all()


def test_particle_eqps_norm_holds_a_linear_field_and_finds_a_regional_ten_percent():
    """A linear eqps both representations hold exactly: the particle-position rel_l2 lies
    within its floor (both 1e-12). A uniform field raised by 10 % on the half x > 0 reads
    0.1 sqrt(1/2) (rel_l2, to 1e-12); the common grid, which smooths it over the kernel,
    reads it within 0.02 of that."""
    dx = 1e-3
    where = lattice(0.02, 0.01, dx)
    pts, cells = p2_rectangle(0.02, 0.01, 7, 3)  # nodes off the particles
    fem = fem_mesh(pts, cells, field(pts))
    volumes = np.full(len(where), dx * dx)
    floor = floor_of(particle_mesh(where, field(where)), fem, dx)
    exact = metrics.particle_field_difference(where, volumes, field(where), fem)
    assert exact["outside_share"] == 0.0 and exact["points"] == len(where)
    assert exact["rel_l2"] <= floor["eqps_particles"] + 1e-12 and floor["eqps_particles"] < 1e-12
    uniform = fem_mesh(pts, cells, np.full(len(pts), 0.2))
    raised = np.where(where[:, 0] > 0, 0.22, 0.2)
    found = metrics.particle_field_difference(where, volumes, raised, uniform)
    assert found["rel_l2"] == pytest.approx(0.1 * math.sqrt(0.5), abs=1e-12)
    grid = metrics.field_difference(
        metrics.FieldSampler(where, {"eqps": raised}, None, dx),
        metrics.FieldSampler.from_mesh(uniform, dx))
    assert grid["rel_l2"] == pytest.approx(0.1 * math.sqrt(0.5), abs=0.02)


@pytest.mark.parametrize("depth", [0.5, 1.0, 2.0])
def test_grid_floor_of_a_surface_concentrated_field_is_what_the_sampler_produces(depth):
    """eqps decaying from the top and bottom faces over `depth` spacings: the floor of the
    common-grid norm equals (to 2 %, rel) the norm of particles given the analytic field
    directly (the harness's own sampling error), and is of the size the old path charged
    to SPH (0.05-0.3, rel_l2); the particle-position norm's floor is zero (1e-12) and the
    analytic particles read only the FEM's P2 interpolation error there (under a fifth of
    the grid floor)."""
    dx, height = 1e-3, 0.01
    where = lattice(0.02, height, dx)

    def f(p):
        return 0.05 + 0.5 * np.exp(-(height / 2 - np.abs(p[:, 1])) / (depth * dx))

    pts, cells = p2_rectangle(0.02, height, 30, 15)
    fem = fem_mesh(pts, cells, f(pts))
    floor = floor_of(particle_mesh(where, f(where)), fem, dx)
    ref = metrics.FieldSampler.from_mesh(fem, dx)
    analytic = metrics.FieldSampler(where, {"eqps": f(where)}, None, dx)
    direct = metrics.field_difference(analytic, ref)["rel_l2"]
    assert floor["eqps_grid"] == pytest.approx(direct, rel=0.02)
    assert 0.05 < floor["eqps_grid"] < 0.3
    assert floor["eqps_particles"] <= 1e-12
    at = metrics.particle_field_difference(where, np.full(len(where), dx * dx), f(where), fem)
    assert at["rel_l2"] < 0.2 * floor["eqps_grid"]


def test_outline_distances_of_an_offset_curve():
    """A 4-vertex rectangle against its outward offset by d (rounded corners, straight parts
    sampled at 37 points, off the rectangle's own densified points): Hausdorff, mean and
    p95 all read d (to 1e-4 d, the arcs' chords): distances run to the other outline's
    edges, not to its sample points."""
    d = 0.05
    rect = np.array([[0, 0], [1, 0], [1, 0.5], [0, 0.5]], float)
    arc = np.linspace(0, math.pi / 2, 60)
    quarter = np.column_stack([np.cos(arc), np.sin(arc)]) * d
    t = np.linspace(0, 1, 37)[1:-1, None]
    pieces = []
    for corner, rot, nxt in (([1, 0.5], np.eye(2), [0, 0.5]),
                             ([0, 0.5], np.array([[0, -1], [1, 0]]), [0, 0]),
                             ([0, 0], -np.eye(2), [1, 0]),
                             ([1, 0], np.array([[0, 1], [-1, 0]]), [1, 0.5])):
        bend = np.asarray(corner) + quarter @ rot.T
        pieces += [bend, bend[-1] + t * (np.asarray(nxt) - corner)]
    got = metrics.outline_distance(np.vstack(pieces), rect)
    for key in ("hausdorff", "mean", "p95"):
        assert got[key] == pytest.approx(d, rel=1e-4), key


def test_body_fill_is_an_exact_particle_fill_of_a_curved_body():
    """The fill used where the FEM has remeshed: on a disk of radius 10 spacings, as many
    particles as the area holds (1 %, count) and an outline within 0.05 spacing of the disk
    (mean) and 0.1 (Hausdorff): a floor that charges a curved body no lattice steps."""
    from verification import floors

    dx = 2e-3
    angle = np.linspace(0, 2 * math.pi, 200, endpoint=False)
    disk = 10 * dx * np.column_stack([np.cos(angle), np.sin(angle)])
    fill = floors.body_fill(disk, dx)
    assert len(fill) == pytest.approx(math.pi * 100, rel=0.01)
    got = metrics.outline_distance(metrics.FieldSampler(fill, {}, None, dx).outline(), disk)
    assert got["mean"] < 0.05 * dx and got["hausdorff"] < 0.1 * dx


def test_particle_outline_moved_half_a_spacing_is_found_beyond_its_floor():
    """Particles filling the body grown by half a spacing on every side: the outline's mean
    and p95 distance read 0.5 dx within the floor of the exactly filled body (its own mean
    and p95, plus 0.02 dx); Hausdorff at least the 0.5 dx of the faces (the corners' rounding
    makes the floor's Hausdorff 0.55 dx, so it cannot tell this shift)."""
    dx = 1e-3
    pts, cells = p2_rectangle(0.02, 0.01, 10, 5)
    fem = fem_mesh(pts, cells, field(pts))
    exact = lattice(0.02, 0.01, dx)
    floor = floor_of(particle_mesh(exact, field(exact)), fem, dx)
    grown = lattice(0.021, 0.011, dx)
    outline = metrics.FieldSampler(grown, {}, None, dx).outline()
    got = metrics.outline_distance(outline, metrics.FieldSampler.from_mesh(fem, dx).outline())
    for key in ("mean", "p95"):
        assert abs(got[key] - 0.5 * dx) <= floor[f"outline_{key}"] + 0.02 * dx, key
    assert got["hausdorff"] >= 0.48 * dx


def force_history(scale=1.0, spikes=()):
    """Force F = F0 (1 + 4 s / s_max)^2 (N/m) with its exact external work; `spikes` are rows
    whose single-step sample reads 20 % high (no impulse behind it)."""
    stroke = np.linspace(0.0, 0.01, 51)
    force = 1e6 * (1 + 400 * stroke) ** 2
    work = 1e6 * ((1 + 400 * stroke) ** 3 - 1) / 1200
    sampled = force.copy()
    sampled[list(spikes)] *= 1.2
    return pd.DataFrame(dict(reduction=stroke / 0.02, stroke=stroke, force=scale * sampled,
                             external_work=scale * work))


def test_impulse_averaged_force_ignores_single_step_samples_and_finds_a_scale():
    """Three single-step samples 20 % high read 0.2 in the sampled max_abs; the
    impulse-averaged force reads under 1e-3 (the midpoint rule's own error). A force curve
    scaled by 1.03 reads 0.03 in every norm (max_abs and rel_l2, to 1e-3)."""
    fem = force_history()
    spiky = metrics.force_norms(force_history(spikes=(10, 20, 30)), fem, 0.1)
    assert spiky["sampled_max_abs"] == pytest.approx(0.2, rel=1e-6)
    assert spiky["impulse_max_abs"] < 1e-3
    scaled = metrics.force_norms(force_history(scale=1.03), fem, 0.1)
    for key, value in scaled.items():
        assert value == pytest.approx(0.03, abs=1e-3), key


def marker_pair(displacement, dx=1e-3):
    """An SPH start lattice and an FEM mesh of the same body whose nodes moved by
    `displacement`; markers on the top face, the side and inside."""
    start = lattice(0.02, 0.01, dx)
    pts, cells = p2_rectangle(0.02, 0.01, 10, 5)
    u = displacement(pts)
    fem = Stub(summary=dict(remeshes=0), snapshots={0.5: fem_mesh(pts + u, cells, 0 * pts[:, 0],
                                                                   u)})
    markers = [[0.01, 0.0], [0.0, 0.005], [0.003, 0.002]]
    sph = Stub(case=dict(sph=dict(smoothing_ratio=1.5, spacing=dx, kernel="cubic_spline"),
                         loading=dict(markers=markers)),
               snapshots={0.0: particle_mesh(start, 0 * start[:, 0])})
    return sph, fem, start, np.array(markers)


def test_marker_fit_floor_zero_for_linear_motion_and_the_fit_error_for_quadratic():
    """The FEM displacement through the SPH marker fit: a linear motion comes back exactly
    (1e-12 h0); u_x = c x^2 comes back with the linear fit's error c sum_j c_j (x_j - x_m)^2
    (max_abs over the markers, / h0, to 1e-9 rel)."""
    from sph.kernels import KERNEL_CODES
    from sph.runner import marker_weights
    from verification import floors

    h0 = 0.01
    sph, fem, _, _ = marker_pair(lambda p: p @ np.array([[0.1, 0.02], [-0.03, -0.2]]))
    rows = floors.marker_floor(sph, fem, h0)
    assert [r["reduction"] for r in rows] == [0.5]
    assert rows[0]["marker_floor_max_abs_h0"] <= 1e-12
    c = 20.0
    sph, fem, start, markers = marker_pair(lambda p: np.column_stack([c * p[:, 0] ** 2,
                                                                      0 * p[:, 0]]))
    weights = marker_weights(start, markers, 1.5e-3, KERNEL_CODES["cubic_spline"])
    expected = max(abs(c * w @ ((start[i, 0] - m[0]) ** 2)) for (i, w), m in
                   zip(weights, markers, strict=True))
    got = floors.marker_floor(sph, fem, h0)[0]["marker_floor_max_abs_h0"]
    assert expected > 1e-6 and got == pytest.approx(expected / h0, rel=1e-9)


def test_force_floor_is_the_window_mean_of_an_exact_curve():
    """The force check's floor on exact data: a linear force curve written as SPH writes its
    rows (means over windows centred on each row) reads zero beyond the first window; a
    quadratic F = r^2 on rows dr apart reads the window mean's dr^2/12 plus the row
    interpolation's dr^2/4 at the first mid-row point past the start, relative to F there
    (max_abs relative, to 2 % of itself: the check samples 200 common reductions)."""
    import pandas as pd

    from verification import floors

    fem_r = np.linspace(0.0, 0.5, 2001)
    rows = np.linspace(0.0, 0.5, 51)
    dr = rows[1] - rows[0]
    linear = pd.DataFrame(dict(reduction=fem_r, force=3.0 + 7.0 * fem_r))
    sph = pd.DataFrame(dict(reduction=rows))
    assert floors.force_floor(sph, linear, start=0.05) < 1e-12
    quadratic = pd.DataFrame(dict(reduction=fem_r, force=fem_r**2))
    start = 0.2
    mid = rows[rows > start][0] - 0.5 * dr
    mid = mid if mid >= start else mid + dr
    expected = (dr**2 / 3.0) / mid**2
    got = floors.force_floor(sph, quadratic, start=start)
    assert got == pytest.approx(expected, rel=2e-2)
    # interior windows: the mean of r^2 over [r - dr/2, r + dr/2], plus the FEM rows' own
    # piecewise-linear excess (their spacing squared / 6)
    means = floors.window_means(rows, quadratic)
    excess = (fem_r[1] - fem_r[0]) ** 2 / 6.0
    error = means[1:-1] - (rows[1:-1] ** 2 + dr**2 / 12.0 + excess)
    assert np.abs(error).max() < 1e-3 * excess
