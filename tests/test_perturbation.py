"""The FEM's remesh-path perturbation (studies.perturbation_specs, uncertainty.Perturbation):
which runs it plans, its spread on synthetic run folders with exact answers, and how the
spread widens the FEM's band in uncertainty.csv (no solver runs)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from test_metrics import p2_rectangle
from test_uncertainty import CASE, H, write_ladder

from verification import reference, report, studies, uncertainty, verify
from verification.case import load_case
from verification.rundir import HISTORY_COLUMNS, RunWriter
from verification.runner import code_version, local_environment
from verification.schema import CaseError

FORCE = 1e5  # N: the synthetic runs' force at zero reduction
TARGET = 0.5  # the disk case's final reduction, where the synthetic runs end


@pytest.fixture(autouse=True)
def no_shipped_reference(tmp_path, monkeypatch):
    monkeypatch.setattr(reference, "REFERENCE_DIR", tmp_path / "no-reference")


# --------------------------------------------------------------------------- the runs planned


def test_the_forging_plans_three_coarse_fem_runs_one_shared_with_the_coarse_rung():
    """fem.remesh_min_jacobian_ratio 0.25, 0.3 (the default) and 0.35 at the coarse mesh size;
    the one at the case's own value resolves to the coarse rung's FEM run (same key), so
    `verify` makes two runs more."""
    env = local_environment(1)
    specs = studies.perturbation_specs("die_forging")
    case = load_case("die_forging")
    coarse = case.resolved["fem"]["mesh_size"] * case.resolved["compare"]["coarse_factor"]
    assert [s.solver for s in specs] == ["fem"] * 3
    assert {s.study for s in specs} == {"perturbation"}
    assert [s.sets for s in specs] == [(f"fem.mesh_size={coarse!r}",
                                        f"fem.remesh_min_jacobian_ratio={v!r}")
                                       for v in (0.25, 0.3, 0.35)]
    assert [dict(s.meta)["remesh_min_jacobian_ratio"] for s in specs] == [0.25, 0.3, 0.35]
    for s, v in zip(specs, (0.25, 0.3, 0.35), strict=True):
        assert load_case(s.case, list(s.sets)).resolved["fem"]["remesh_min_jacobian_ratio"] == v
    fem_coarse = next(s for s in studies.coarse_specs("die_forging") if s.solver == "fem")
    keys = [s.key(env) for s in specs]
    assert keys[1] == fem_coarse.key(env) and len(set(keys)) == 3
    full = studies.specs_for("die_forging", quick=False)
    others = {s.key(env) for s in full if s.study != "perturbation"}
    assert sum(s.study == "perturbation" for s in full) == 3
    assert len({s.key(env) for s in full if s.study == "perturbation"} - others) == 2


def test_only_a_case_with_the_key_and_only_the_full_set_plans_it():
    assert load_case("disk_compression").resolved["compare"]["fem_perturbation"] is False
    assert not [s for s in studies.specs_for("disk_compression", quick=False)
                if s.study == "perturbation"]
    assert not [s for s in studies.specs_for("die_forging", quick=True, named=True)
                if s.study == "perturbation"]
    on = ["compare.fem_perturbation=true"]
    assert len([s for s in studies.specs_for("disk_compression", quick=False, sets=on)
                if s.study == "perturbation"]) == 3


def test_the_values_follow_the_cases_own_trigger_and_stay_in_range():
    case = load_case("die_forging", ["fem.remesh_min_jacobian_ratio=0.5"])
    assert studies.perturbation_values(case) == (0.45, 0.5, 0.55)
    low = load_case("die_forging", ["fem.min_jacobian_ratio=0.3"])
    with pytest.raises(CaseError, match=r"fem\.remesh_min_jacobian_ratio.*\[0\.3, 1\]"):
        studies.perturbation_values(low)
    sets = studies.perturbation_specs("die_forging", ["fem.max_remeshes=50"])[0].sets
    assert studies.unperturbed_sets(sets) == ["fem.max_remeshes=50", "fem.mesh_size=0.002"]


# --------------------------------------------------------------------------- the spread


def perturbed_run(directory, case, force_scale, widening, eqps_scale):
    """A FEM run folder of a square compressed to 50 %: force FORCE (1 + r) force_scale, width
    0.02 / (1 - r) + widening r (the outline's and the markers' too), uniform eqps
    eqps_scale r, on a P2 mesh."""
    writer = RunWriter(directory, "fem", case.resolved_toml(), quiet=True)
    points, cells = p2_rectangle(0.02, 0.02, 5, 5)
    for k, red in enumerate(np.linspace(0.0, TARGET, 26)):
        w, h = 0.02 / (1 - red) + widening * red, 0.02 * (1 - red)
        row = {c: 0.0 for c in HISTORY_COLUMNS}
        row.update(time=k * 1e-4, stroke=0.02 * red, reduction=red, area=w * h, width=w,
                   height=h, force=FORCE * (1 + red) * force_scale, eqps_max=red)
        writer.history(row)
        writer.markers(row["time"], red, np.array([[w / 2, h / 2], [w / 2, 0.0], [0.0, h / 2]]))
        if k in (0, 12, 25):
            n = len(points)
            data = dict(eqps=np.full(n, eqps_scale * red), displacement=np.zeros((n, 2)),
                        **{f"stress_{c}": np.zeros(n) for c in ("xx", "yy", "xy", "zz")})
            writer.snapshot(red, row["time"], points * [w / 0.02, h / 0.02], data,
                            ("triangle6", cells))
    writer.finish("completed", "", dict(code_version=code_version("fem"), wall_time_s=1.0,
                                        n_nodes=len(points), remeshes=3))


# (force scale, widening in m, eqps scale) of three perturbed runs
PERTURBED = ((1.00, 0.0, 1.0), (1.02, 4e-4, 1.1), (0.99, -2e-4, 0.95))


def perturbed_rungs(root, params=PERTURBED, h=2 * H):
    from verification import metrics

    case = load_case(CASE, [f"fem.mesh_size={h!r}"])
    rungs = []
    for k, p in enumerate(params):
        perturbed_run(root / f"p{k}", case, *p)
        rungs.append(uncertainty.Rung(metrics.Run(root / f"p{k}"), f"p{k}"))
    return rungs


def test_spread_of_three_runs_is_max_minus_min_and_the_largest_pairwise_distance(tmp_path):
    got = uncertainty.perturbation_spread(perturbed_rungs(tmp_path), TARGET)
    assert got.runs == 3 and got.at(TARGET) and not got.at(0.24)
    # force: F (1 + r) (1.02 - 0.99)
    assert got.scalars["force"] == pytest.approx(FORCE * 1.5 * 0.03, rel=1e-12)
    # width change: (4e-4 + 2e-4) r; a marker on the side moves half of it; heights agree
    assert got.scalars["width_change"] == pytest.approx(6e-4 * TARGET, rel=1e-9)
    assert got.scalars["marker0_ux"] == pytest.approx(3e-4 * TARGET, rel=1e-9)
    assert got.scalars["height_change"] == pytest.approx(0.0, abs=1e-15)
    assert got.scalars["eqps_max"] == pytest.approx((1.1 - 0.95) * TARGET, rel=1e-12)
    assert got.bulge(0.02) == pytest.approx(6e-4 * TARGET / 0.02, rel=1e-9)
    # uniform fields: rel_l2 of a against b is |a - b| / b, largest 0.15 / 0.95 (each way)
    assert got.field == pytest.approx(0.15 / 0.95, rel=1e-9)
    # centred rectangles of one height: Hausdorff = half the width difference
    assert got.outline == pytest.approx(6e-4 * TARGET / 2, rel=1e-9)


def test_identical_runs_have_no_spread_and_one_run_has_none_measured(tmp_path):
    got = uncertainty.perturbation_spread(perturbed_rungs(tmp_path, [PERTURBED[1]] * 3),
                                          TARGET)
    assert all(v == pytest.approx(0.0, abs=1e-12) for v in got.scalars.values())
    assert got.field == pytest.approx(0.0, abs=1e-12)
    assert got.outline == pytest.approx(0.0, abs=1e-12)
    one = uncertainty.perturbation_spread(perturbed_rungs(tmp_path / "one", PERTURBED[:1]),
                                          TARGET)
    assert math.isnan(one.field) and not one.scalars


# --------------------------------------------------------------------------- the report


def add_perturbation(root, entries, drop=None):
    """The perturbation entries as verify writes them (coarse rung, 0.25 / 0.3 / 0.35), the
    run at `drop` (an index) planned but never written."""
    h = 2 * H
    for k, (v, p) in enumerate(zip((0.25, 0.3, 0.35), PERTURBED, strict=True)):
        sets = [f"fem.mesh_size={h!r}", f"fem.remesh_min_jacobian_ratio={v!r}"]
        directory = root / CASE / "fem" / f"perturb_jac{v:g}-x"
        if k != drop:
            perturbed_run(directory, load_case(CASE, sets), *p)
        entries.append(dict(case=CASE, solver="fem", label=f"perturb_jac{v:g}",
                            study="perturbation", sets=sets,
                            meta=[["scale", 2.0], ["remesh_min_jacobian_ratio", v]],
                            directory=str(directory), status="completed"))
    report.write_index(root, entries)


def ladder_report(tmp_path, name, perturbation=True, drop=None, ladder=True):
    root = tmp_path / name
    entries = write_ladder(root, 30.0, 1.4, lambda h: 1.10 + 2.0 * h) if ladder else []
    if perturbation:
        add_perturbation(root, entries, drop)
    checks = {c.name: c for c in report.build(root, tmp_path / f"{name}-reports")}
    return checks, tmp_path / f"{name}-reports" / CASE


def test_the_spread_widens_the_fem_band_at_the_final_reduction_only(tmp_path):
    """uncertainty.csv keeps its columns; at 0.5 each FEM band is the ladder's plus the
    spread in the row's unit (force over the compared FEM force, lengths over h0) and its
    method says so; at 0.24 nothing changes. The checks' bands take the widened ones."""
    plain_checks, plain = ladder_report(tmp_path, "plain", perturbation=False)
    checks, out = ladder_report(tmp_path, "perturbed")
    before, after = (pd.read_csv(d / "uncertainty.csv") for d in (plain, out))
    assert list(after.columns) == uncertainty.COLUMNS
    assert list(after["metric"]) == list(before["metric"])
    spread = pd.read_csv(out / "perturbation.csv").iloc[-1]
    h0 = load_case(CASE).h0
    final = np.isclose(after["snapshot"], TARGET)
    fem_force = FORCE * 1.5  # the default FEM rung's force at 0.5 relative to F (1 + r)
    fem_force *= 1 + 30.0 * H**1.4
    added = {"force / FEM force": FORCE * 1.5 * 0.03 / fem_force,
             "width change / h0": 6e-4 * TARGET / h0, "eqps max": (1.1 - 0.95) * TARGET,
             uncertainty.FIELD_METRIC: 0.15 / 0.95}
    for metric, extra in added.items():
        at = (after["metric"] == metric) & final
        assert at.sum() == 1, metric
        np.testing.assert_allclose(after.loc[at, "fem_uncertainty"],
                                   before.loc[at, "fem_uncertainty"] + extra, rtol=1e-6)
        assert after.loc[at, "method"].iloc[0].endswith("+perturbation")
    earlier = ~final & np.isfinite(after["snapshot"])
    assert earlier.any()
    pd.testing.assert_frame_equal(after[earlier], before[earlier])
    assert spread["force_N"] == pytest.approx(FORCE * 1.5 * 0.03, rel=1e-9)
    force = "[default] force SPH vs FEM beyond 0.1"
    assert checks[force].reference_band > plain_checks[force].reference_band
    assert checks["[perturbation] spread at 0.5 measured"].passed
    for v in (0.25, 0.3, 0.35):
        assert checks[f"[perturbation] fem remesh_min_jacobian_ratio={v:g} reaches 0.5"].passed
    assert checks["[perturbation] every expected check made"].passed
    page = (out / "index.html").read_text()
    assert ("FEM remesh-path perturbation (coarse rung, fem.remesh_min_jacobian_ratio = "
            "0.25/0.3/0.35)") in page
    differences = pd.read_csv(out / "fem_differences.csv")
    assert differences["rungs"].iloc[-1].startswith("remesh path")
    assert len(differences) == 3  # two rung pairs of the three-rung ladder, and the spread


def test_a_lost_perturbation_run_fails_by_name(tmp_path):
    checks, out = ladder_report(tmp_path, "lost", drop=2, ladder=False)
    lost = checks["[perturbation] fem remesh_min_jacobian_ratio=0.35 reaches 0.5"]
    assert not lost.passed and "perturb_jac0.35" in lost.note
    assert not checks["[perturbation] fem perturb_jac0.35 run on disk"].passed
    table = pd.read_csv(out / "perturbation.csv")
    assert list(table["status"][:3]) == ["completed", "completed", "missing"]
    assert table["status"].iloc[-1] == "2 of 3 runs"
    assert checks["[perturbation] every expected check made"].passed  # made, and failing
    assert verify.write_reports(tmp_path / "lost", tmp_path / "lost-reports") == 1
