"""Grid convergence (verification/uncertainty.py) on manufactured sequences, the textbook
example of Celik et al. 2008, and synthetic ladders written as run folders (no solver runs)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from test_metrics import lattice, p2_rectangle

from verification import reference, report, uncertainty
from verification.case import load_case
from verification.rundir import HISTORY_COLUMNS, RunWriter
from verification.runner import code_version

SPACINGS = (1.0e-3, 1.5e-3, 2.0e-3)  # r21 = 1.5, r32 = 4/3: the ladder's own ratios


def manufactured(f0, c, p, spacings=SPACINGS):
    return [f0 + c * h**p for h in spacings]


@pytest.mark.parametrize("p", [0.8, 1.0, 1.7, 2.0])
@pytest.mark.parametrize("error", [0.1, -0.02])
def test_manufactured_sequence_recovers_order_and_limit(p, error):
    """f(h) = f0 + C h^p on non-constant ratios: p and f0 to round-off, and the GCI bounds
    the finest rung's true error (by Fs = 1.25 exactly, for an exact power law). C is chosen
    so the finest rung is `error` from f0: differences well above f0's round-off."""
    f0 = 7.3
    values = manufactured(f0, error / SPACINGS[0] ** p, p)
    got = uncertainty.estimate(values, SPACINGS)
    assert got.method == "gci3" and got.convergence == "monotonic"
    assert got.order == pytest.approx(p, rel=1e-9)
    assert got.extrapolated == pytest.approx(f0, rel=1e-12, abs=1e-12)
    true_error = abs(values[0] - f0)
    assert got.band >= true_error
    assert got.band == pytest.approx(1.25 * true_error, rel=1e-8)


@pytest.mark.parametrize("p, limit", [(3.2, "ORDER_LIMIT"), (11.0, "ORDER_LIMIT"),
                                      (0.2, "ORDER_FLOOR")])
def test_an_order_outside_the_limits_gets_the_limited_order_and_safety_three(p, limit):
    """An exact power law of order outside [ORDER_FLOOR, ORDER_LIMIT]: the band uses the
    nearest limit with Fs = 3 (the two-grid GCI of that order); above the limit it still
    holds the true error."""
    f0 = 7.3
    values = manufactured(f0, 0.05 / SPACINGS[0] ** p, p)
    got = uncertainty.estimate(values, SPACINGS)
    q = getattr(uncertainty, limit)
    assert got.method == "gci3" and "limited" in got.convergence
    assert got.order == q
    r21 = SPACINGS[1] / SPACINGS[0]
    assert got.band == pytest.approx(3.0 * abs(values[1] - values[0]) / (r21**q - 1.0),
                                     rel=1e-12)
    if p > q:
        assert got.band >= abs(values[0] - f0)


def test_rungs_in_any_order_and_nan_rungs_dropped():
    values = manufactured(1.0, 10.0, 1.5, SPACINGS + (3e-3,))
    shuffled = [values[2], float("nan"), values[0], values[3], values[1]]
    spacings = [SPACINGS[2], 0.5e-3, SPACINGS[0], 3e-3, SPACINGS[1]]
    got = uncertainty.estimate(shuffled, spacings)
    assert got.spacing == SPACINGS[0] and got.rungs == 4
    assert got.order == pytest.approx(1.5, rel=1e-9)


def test_constant_ratio_order_is_the_closed_form():
    f = manufactured(2.0, 3.0, 1.3, (1.0, 2.0, 4.0))
    assert uncertainty.observed_order(*f, 2.0, 2.0) == pytest.approx(1.3, rel=1e-12)


# Celik et al. 2008, Table 1: 2D grids given by cell count, h = (1 / N)^(1/2). Columns 1 and 2
# converge monotonically; column 3 oscillates. Expected values as printed in the table.
CELIK = [
    # N1, N2, N3, phi1, phi2, phi3, p, phi_ext21, e_a21 [%], e_ext21 [%], GCI_fine21 [%]
    (18000, 8000, 4500, 6.063, 5.972, 5.863, 1.53, 6.1685, 1.5, 1.7, 2.2),
    (18000, 4500, 980, 10.7880, 10.7250, 10.6050, 0.75, 10.8801, 0.6, 0.8, 1.1),
    (18000, 4500, 980, 6.0042, 5.9624, 6.0909, 1.51, 6.0269, 0.7, 0.4, 0.5),
]


@pytest.mark.parametrize("row", CELIK)
def test_celik_2008_table_1(row):
    n1, n2, n3, f1, f2, f3, p, ext, ea, eext, gci = row
    h1, h2, h3 = (n ** -0.5 for n in (n1, n2, n3))
    order = uncertainty.observed_order(f1, f2, f3, h2 / h1, h3 / h2)
    assert round(order, 2) == p
    extrapolated = uncertainty.richardson(f1, f2, h2 / h1, order)
    assert round(extrapolated, 4) == ext
    assert round(100 * abs((f1 - f2) / f1), 1) == ea
    assert round(100 * abs((extrapolated - f1) / extrapolated), 1) == pytest.approx(eext,
                                                                                   abs=0.1)
    assert round(100 * uncertainty.gci(f1, f2, h2 / h1, order, 1.25) / abs(f1), 1) == gci


def test_celik_oscillatory_column_gets_the_spread():
    """The third column oscillates (e21 / e32 < 0): no GCI, the band is the rungs' spread."""
    *_, f1, f2, f3 = CELIK[2][:6]
    h = [n ** -0.5 for n in CELIK[2][:3]]
    got = uncertainty.estimate([f1, f2, f3], h)
    assert got.convergence == "oscillatory" and got.method == "spread"
    assert got.band == pytest.approx(max(f1, f2, f3) - min(f1, f2, f3), rel=1e-12)
    assert math.isnan(got.order) and math.isnan(got.extrapolated) and got.best == f1


def test_divergent_sequence_gets_the_spread():
    values = [1.0, 1.1, 1.15]  # differences grow towards the fine rung
    got = uncertainty.estimate(values, SPACINGS)
    assert got.convergence == "divergent" and got.method == "spread"
    assert got.band == pytest.approx(0.15, rel=1e-12)


def test_grid_independent_sequence_has_no_band():
    got = uncertainty.estimate([4.0, 4.0, 4.0], SPACINGS)
    assert got.convergence == "grid-independent" and got.band == 0.0


def test_two_rungs_assume_first_order_with_safety_three():
    """Two rungs of a first-order sequence: Richardson with the assumed order is exact, and
    the band is 3 |f1 - f2| / (r - 1), three times the true error."""
    values = manufactured(5.0, 800.0, 1.0, SPACINGS[:2])
    got = uncertainty.estimate(values, SPACINGS[:2])
    assert got.method == "gci2" and got.order == 1.0
    assert got.extrapolated == pytest.approx(5.0, rel=1e-12)
    assert got.band == pytest.approx(3 * abs(values[0] - values[1]) / 0.5, rel=1e-12)
    assert got.band == pytest.approx(3 * abs(values[0] - 5.0), rel=1e-9)


def test_one_rung_has_no_band():
    got = uncertainty.estimate([3.0], [1e-3])
    assert got.method == "none" and math.isnan(got.band) and got.best == 3.0


def test_band_of_a_coarser_rung_adds_its_distance_from_the_finest():
    values = manufactured(0.0, 1e3, 1.0, SPACINGS + (3e-3,))
    got = uncertainty.estimate(values, SPACINGS + (3e-3,))
    assert got.band_at(values[1]) == pytest.approx(abs(values[1] - values[0]) + got.band)
    # and it holds the converged value: |f2 - f0| <= band_at(f2)
    assert abs(values[1]) <= got.band_at(values[1])


def test_pointwise_reference_of_a_curve():
    r = np.linspace(0.1, 0.5, 7)
    curves = np.array([np.sin(r) * (1 + 40 * h**1.2) for h in SPACINGS])
    best, band, methods = uncertainty.pointwise(curves, SPACINGS)
    assert methods == ["gci3"] * 7
    np.testing.assert_allclose(best, np.sin(r), rtol=1e-10)
    assert np.all(band >= np.abs(curves[0] - np.sin(r)))


def test_sooner_answers_only_above_the_reference_band():
    table = pd.DataFrame(dict(solver=["sph", "sph", "fem", "fem"], err=[0.08, 0.03, 0.05, 0.01],
                              wall_time_s=[1.0, 4.0, 2.0, 9.0]))
    assert "SPH gets there sooner" in report.sooner(table, "err", band=0.01)
    inside = report.sooner(table, "err", band=0.04)
    assert "not answered" in inside and "sooner" not in inside


# --------------------------------------------------------------------------- synthetic ladders


FACTORS = (1.0, 1.5, 2.0)


@pytest.fixture(autouse=True)
def no_shipped_reference(tmp_path, monkeypatch):
    """The synthetic ladders stand alone: the repository's shipped reference of the disk (a
    real run) must not join them."""
    monkeypatch.setattr(reference, "REFERENCE_DIR", tmp_path / "no-reference")
H = 1e-3


CASE = "disk_compression"  # its [compare] has no exact answer: the ladder's own reference


def ladder_run(directory, solver, case, force_scale, spacing):
    """A run folder as a solver writes it: a square compressed at constant volume, force
    F(r) = 1e5 (1 + r) times `force_scale`, a uniform eqps field on both solvers' layouts."""
    writer = RunWriter(directory, solver, case.resolved_toml(), quiet=True)
    for k, red in enumerate(np.linspace(0.0, 0.5, 26)):
        w, h = 0.02 / (1 - red), 0.02 * (1 - red)
        row = {c: 0.0 for c in HISTORY_COLUMNS}
        row.update(time=k * 1e-4, stroke=0.02 * red, reduction=red, area=4e-4, width=w,
                   height=h, force=1e5 * (1 + red) * force_scale, eqps_max=red)
        writer.history(row)
        writer.markers(row["time"], red, np.array([[w / 2, h / 2], [w / 2, 0.0], [0.0, h / 2]]))
        if k in (0, 12, 25):
            pts = lattice(0.02, 0.02, spacing) if solver == "sph" else p2_rectangle(
                0.02, 0.02, 5, 5)[0]
            cells = None if solver == "sph" else ("triangle6", p2_rectangle(0.02, 0.02, 5, 5)[1])
            n = len(pts)
            data = dict(eqps=np.full(n, red), displacement=np.zeros((n, 2)),
                        **{f"stress_{c}": np.zeros(n) for c in ("xx", "yy", "xy", "zz")})
            writer.snapshot(red, row["time"], pts * [w / 0.02, h / 0.02], data, cells)
    extra = dict(code_version=code_version(solver), wall_time_s=1.0)
    extra["n_particles" if solver == "sph" else "n_nodes"] = 400
    writer.finish("completed", "", extra)


def write_ladder(root, fem_c, fem_p, sph_scale):
    """Ladders under the disk's case: FEM force = F (1 + C h^p) per rung, SPH force =
    F `sph_scale(h)`; the index entries as verify writes them."""
    entries = []
    for solver in ("sph", "fem"):
        key = "sph.spacing" if solver == "sph" else "fem.mesh_size"
        for f in FACTORS:
            h = H * f
            label, study = ("default", "default") if f == 1.0 else (f"ladder{f:g}", "ladder")
            case = load_case(CASE, [f"{key}={h!r}"])
            directory = root / CASE / solver / f"{label}-x"
            scale = 1 + fem_c * h**fem_p if solver == "fem" else sph_scale(h)
            ladder_run(directory, solver, case, scale, h)
            entries.append(dict(case=CASE, solver=solver, label=label,
                                study=study, sets=[f"{key}={h!r}"], meta=[],
                                directory=str(directory), status="completed"))
    report.write_index(root, entries)
    return entries


def test_uncertainty_table_check_bands_and_error_time_on_a_manufactured_ladder(tmp_path):
    """The FEM's force converges at order 1.4: the table recovers it, the force check's band is
    the GCI of the default rung (1.25 C h^p relative), an SPH force 10 % off is "SPH error",
    and every rung's error is measured against the FEM's Richardson curve (F itself, to
    round-off), so the finest FEM rung has its own error C h^p, not zero."""
    c, p = 30.0, 1.4
    write_ladder(tmp_path / "runs", c, p, lambda h: 1.10 + 2.0 * h)
    checks = report.build(tmp_path / "runs", tmp_path / "reports")
    out = tmp_path / "reports" / CASE
    table = pd.read_csv(out / "uncertainty.csv")
    assert list(table.columns) == uncertainty.COLUMNS
    force = table[table["metric"] == "force / FEM force"]
    assert len(force) == 2  # the snapshots at 0.24 and 0.5 (beyond force_from_reduction)
    assert (force["method"] == "gci3").all()
    np.testing.assert_allclose(force["observed_order_fem"], p, rtol=1e-6)
    fine = c * H**p
    np.testing.assert_allclose(force["fem_uncertainty"], 1.25 * fine / (1 + fine), rtol=1e-6)
    # the SPH's own ladder: force scale 1.1 + 2 h is first order in h
    np.testing.assert_allclose(force["observed_order_sph"], 1.0, rtol=1e-6)
    # identical widths on every rung: no band; identical uniform fields: distance bands ~0
    assert (table[table["metric"] == "width change / h0"]["fem_uncertainty"] == 0).all()
    fields = table[table["metric"] == uncertainty.FIELD_METRIC]
    assert len(fields) == 2 and (fields["fem_uncertainty"] < 1e-9).all()
    by_name = {ch.name: ch for ch in checks}
    check = by_name["[default] force SPH vs FEM beyond 0.1"]
    assert check.reference_band == pytest.approx(1.25 * fine / (1 + fine), rel=1e-6)
    assert not check.passed and check.attribution == "SPH error"
    page = (out / "index.html").read_text()
    assert "Reference uncertainty" in page and "Richardson (three rungs)" in page
    ladder = pd.read_csv(out / "ladder.csv")
    fem = ladder[ladder["solver"] == "fem"].sort_values("resolution")
    np.testing.assert_allclose(fem["force_error_vs_reference"], c * fem["resolution"] ** p,
                               rtol=1e-6)
    sph = ladder[ladder["solver"] == "sph"].sort_values("resolution")
    np.testing.assert_allclose(sph["force_error_vs_reference"], 0.10 + 2.0 * sph["resolution"],
                               rtol=1e-6)


def test_a_difference_inside_the_fem_band_is_not_attributed_to_sph(tmp_path):
    """A FEM still 8 % from its limit at the default rung: an SPH 6 % above the FEM default
    fails the 5 % force tolerance but lies inside the reference's own uncertainty."""
    c, p = 80.0 / 1e3**-1.0, 1.0  # C h = 0.08 at h = 1 mm
    fem_default = 1 + c * H**p
    write_ladder(tmp_path / "runs", c, p, lambda h: 1.06 * fem_default)
    checks = {ch.name: ch for ch in report.build(tmp_path / "runs", tmp_path / "reports")}
    check = checks["[default] force SPH vs FEM beyond 0.1"]
    assert not check.passed
    assert check.measured < check.reference_band
    assert check.attribution == "not distinguishable from the reference's own error"


@pytest.mark.parametrize("measured, floor, band, verdict", [
    (0.05, 0.01, 0.02, "SPH error"),
    (0.03, 0.01, 0.02, "not distinguishable from the reference's own error"),
    (0.005, 0.01, math.nan, "not distinguishable from the reference's own error"),
    (0.05, 0.01, math.nan, report.UNKNOWN_BAND),
    (0.05, math.nan, 0.02, "SPH error"),
    (0.05, math.nan, math.nan, "not attributed"),
    (math.nan, 0.01, 0.02, "not attributed")])
def test_a_difference_is_charged_to_sph_only_above_a_known_fem_band(measured, floor, band,
                                                                     verdict):
    """SPH error needs the FEM's own uncertainty: above the floor plus the band it is SPH's;
    within them it cannot be told from the reference's error; with the band unknown (no FEM
    ladder for the case) a difference above the floor is not attributed."""
    check = report.Check("c", "[coarse] force SPH vs FEM beyond 0.1", "max_abs relative", 0.0,
                         measured, sampling_floor=floor, reference_band=band)
    assert check.attribution == verdict
