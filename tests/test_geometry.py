"""Geometry: closed-form areas and lengths, tangent-continuous fillets, paper particle counts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from verification import geometry
from verification.case import load_case

REL = 1e-9  # relative tolerance on closed forms (exact arcs)


def test_disk_exact_area_and_perimeter_and_sampling_converges():
    outline = geometry.disk_outline([0.01, -0.02], 0.04, tolerance=4e-7)
    r = 0.02
    assert outline.exact_area == pytest.approx(math.pi * r * r, rel=REL)
    assert outline.exact_perimeter == pytest.approx(2 * math.pi * r, rel=REL)
    # The sampled polygon is a regular n-gon: its own closed forms hold to 1e-9.
    n = len(outline.polygon)
    assert geometry.signed_area(outline.polygon) == pytest.approx(
        0.5 * n * r * r * math.sin(2 * math.pi / n), rel=REL)
    assert geometry.perimeter(outline.polygon) == pytest.approx(
        2 * n * r * math.sin(math.pi / n), rel=REL)
    # Sagitta bound respected; area defect shrinks as tolerance^1 (n^-2).
    sagitta = r * (1 - math.cos(math.pi / n))
    assert sagitta <= 4e-7
    errors = []
    for tol in (1e-6, 1e-7, 1e-8):
        o = geometry.disk_outline([0, 0], 0.04, tolerance=tol)
        errors.append(1 - geometry.signed_area(o.polygon) / o.exact_area)
    rates = np.diff(np.log(errors)) / np.diff(np.log([1e-6, 1e-7, 1e-8]))
    assert np.all(np.abs(rates - 1.0) < 0.1), rates


def test_rectangle_and_polygon_closed_forms():
    rect = geometry.rectangle_outline([0.1, 0.2], 0.05586, 0.03534)
    assert geometry.signed_area(rect.polygon) == pytest.approx(0.05586 * 0.03534, rel=REL)
    assert geometry.perimeter(rect.polygon) == pytest.approx(2 * (0.05586 + 0.03534), rel=REL)
    # An L-shape: area 3 unit squares, perimeter 8.
    ell = geometry.polygon_outline([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]])
    assert ell.exact_area == pytest.approx(3.0, rel=REL)
    assert ell.exact_perimeter == pytest.approx(8.0, rel=REL)


def boss_profile(radius):
    pts = [[-3.0, 1.0], [-1.0, 1.0], [-1.0, 0.0], [1.0, 0.0], [1.0, 1.0], [3.0, 1.0]]
    return geometry.fillet_profile(pts, radius, tolerance=1e-7)


def test_fillet_length_closed_form():
    # Four right-angle corners, each trading 2r of straight edge for a quarter arc.
    r = 0.2
    profile = boss_profile(r)
    straight = 2 + 1 + 2 + 1 + 2
    assert profile.exact_length == pytest.approx(straight - 4 * (2 * r - math.pi * r / 2),
                                                 rel=REL)
    # The sampled polyline converges to it from below.
    assert geometry.polyline_length(profile.points) < profile.exact_length
    assert geometry.polyline_length(profile.points) == pytest.approx(profile.exact_length,
                                                                     rel=1e-6)
    # Area between the profile and y = 1 (the pocket under the boss): the two top fillets add
    # (1 - pi/4) r^2 each and the two bottom ones remove as much, so it stays 2 x 1.
    pocket = abs(geometry.signed_area(profile.points))
    assert pocket == pytest.approx(2.0, rel=1e-6)


def test_fillet_arcs_are_tangent_continuous():
    profile = boss_profile(0.3)
    pts = np.array([[-3.0, 1.0], [-1.0, 1.0], [-1.0, 0.0], [1.0, 0.0], [1.0, 1.0], [3.0, 1.0]])
    edges = np.diff(pts, axis=0)
    units = edges / np.linalg.norm(edges, axis=1)[:, None]
    assert len(profile.arcs) == 4
    for k, arc in enumerate(profile.arcs):
        # Arc tangent at its ends equals the directions of the edges it joins.
        assert np.allclose(arc.tangent(0.0), units[k], atol=1e-12)
        assert np.allclose(arc.tangent(1.0), units[k + 1], atol=1e-12)
        # Its ends lie on those edges.
        for end, (a, u) in ((arc.point(0.0), (pts[k], units[k])),
                            (arc.point(1.0), (pts[k + 1], units[k + 1]))):
            d = end - a
            assert abs(d[0] * u[1] - d[1] * u[0]) < 1e-12
    # Sampled polyline: no kink larger than one chord's turning angle.
    seg = np.diff(profile.points, axis=0)
    ang = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.abs(np.diff(ang))
    n = geometry.arc_segments(0.3, math.pi / 2, 1e-7)
    assert turn.max() <= math.pi / 2 / n * 1.0001
    assert np.all(np.diff(profile.points[:, 0]) >= -1e-15)  # still x non-decreasing


def test_fillet_that_does_not_fit_is_refused():
    with pytest.raises(geometry.GeometryError, match="does not fit at point 1"):
        boss_profile(0.6)


def test_die_body_is_ccw_with_the_profile_area():
    profile = boss_profile(0.0).points
    above = geometry.die_body(profile, "above", 2.0)
    below = geometry.die_body(profile, "below", 2.0)
    assert geometry.signed_area(above) == pytest.approx(6 * 2.0, rel=REL)
    assert geometry.signed_area(below) == pytest.approx(6 * 2.0, rel=REL)


def lattice_count(polygon, spacing):
    """The particle lattice rule of docs/contracts.md, restated independently."""
    lo, hi = polygon.min(axis=0), polygon.max(axis=0)
    axes = []
    for k in range(2):
        m = math.ceil((hi[k] - lo[k]) / spacing - 1e-9)
        axes.append(0.5 * (lo[k] + hi[k]) + (np.arange(m) - (m - 1) / 2) * spacing)
    x, y = np.meshgrid(*axes)
    pts = np.column_stack([x.ravel(), y.ravel()])
    return int(geometry.contains(polygon, pts).sum())


@pytest.mark.parametrize("case, body, paper", [
    ("disk_compression", "workpiece", 955),
    ("die_forging", "workpiece", 1519),
    ("disk_compression", "upper", 324),
    ("disk_compression", "lower", 324),
])
def test_paper_particle_counts_within_two_percent(case, body, paper):
    c = load_case(case, [f"dies.{d}.model=elastic" for d in ("upper", "lower")])
    problem = c.problem()
    spacing = problem["sph"]["spacing"]
    if body == "workpiece":
        polygon = problem["workpiece"]["boundary"]
    else:
        polygon = next(d for d in problem["dies"] if d["name"] == body)["body"]
    count = lattice_count(polygon, spacing)
    assert abs(count - paper) <= 0.02 * paper, count
