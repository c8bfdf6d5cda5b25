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
