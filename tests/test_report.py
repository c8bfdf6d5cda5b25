"""The report builder on synthetic run directories with known differences (no solver runs)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from test_metrics import lattice, p2_rectangle

from verification import metrics, report
from verification.case import load_case
from verification.exact import homogeneous_compression
from verification.rundir import HISTORY_COLUMNS, RunWriter
from verification.runner import code_version


def synthetic_run(directory, solver, case, force_scale, spacing):
    """Homogeneous compression written as if by a solver: exact curves times force_scale."""
    writer = RunWriter(directory, solver, case.resolved_toml(), quiet=True)
    material = case.problem()["workpiece"]["material"]
    r = np.linspace(0.0, 0.5, 26)
    exact = homogeneous_compression(material, 0.02, 0.02, r)
    for k, red in enumerate(r):
        row = {c: 0.0 for c in HISTORY_COLUMNS}
        h = 0.02 * (1 - red)
        row.update(time=k * 1e-4, stroke=0.02 * red, reduction=red,
                   force=exact["force"][k] * force_scale, width=exact["width"][k], height=h,
                   area=0.02 * 0.02, eqps_max=exact["eqps"][k])
        writer.history(row)
        xy = np.array([[exact["width"][k] / 2, h / 2], [exact["width"][k] / 2, 0.0],
                       [0.0, h / 2]])
        writer.markers(row["time"], red, xy)
        if red in (0.0, 0.24, 0.5) or abs(red - 0.24) < 1e-9:
            sx, sy = exact["width"][k] / 0.02, h / 0.02
            if solver == "sph":
                pts = lattice(0.02, 0.02, spacing) * [sx, sy]
                cells = None
            else:
                pts, conn = p2_rectangle(0.02, 0.02, 5, 5)
                pts = pts * [sx, sy]
                cells = ("triangle6", conn)
            n = len(pts)
            data = dict(eqps=np.full(n, exact["eqps"][k]), stress_xx=np.zeros(n),
                        stress_yy=np.zeros(n), stress_xy=np.zeros(n), stress_zz=np.zeros(n),
                        displacement=np.zeros((n, 2)))
            writer.snapshot(red, row["time"], pts, data, cells)
    extra = dict(code_version=code_version(solver), wall_time_s=1.0)
    extra["n_particles" if solver == "sph" else "n_nodes"] = 400
    writer.finish("completed", "", extra)


def test_report_from_synthetic_runs(tmp_path):
    case = load_case("homogeneous_compression")
    root = tmp_path / "runs"
    entries = []
    for solver, scale in (("sph", 1.02), ("fem", 1.001)):
        directory = root / "homogeneous_compression" / solver / "default-x"
        synthetic_run(directory, solver, case, scale, 1e-3)
        entries.append(dict(case="homogeneous_compression", solver=solver, label="default",
                            study="default", sets=[], meta=[["scale", 1.0]],
                            directory=str(directory), status="completed"))
    report.write_index(root, entries)
    checks = report.build(root, tmp_path / "reports")
    by_name = {c.name: c for c in checks}
    sph_exact = by_name["[default] sph force vs exact"]
    assert sph_exact.measured == pytest.approx(0.02, rel=1e-6) and sph_exact.passed
    fem_exact = by_name["[default] fem force vs exact"]
    assert fem_exact.measured == pytest.approx(0.001, rel=1e-6) and fem_exact.passed
    force = by_name["[default] force SPH vs FEM beyond 0.1"]
    assert force.measured == pytest.approx(1.02 / 1.001 - 1, rel=1e-3)
    assert by_name["[default] bulge SPH - FEM"].measured == pytest.approx(0.0, abs=1e-12)
    eqps = by_name["[default] eqps field SPH vs FEM, worst snapshot"]
    assert eqps.measured < 1e-9  # same uniform field
    out = tmp_path / "reports"
    page = (out / "homogeneous_compression" / "index.html").read_text()
    assert "curves.png" in page and "fields_0.50.png" in page
    for name in ("curves.png", "fields_0.50.png", "runs.csv", "fields.csv"):
        assert (out / "homogeneous_compression" / name).stat().st_size > 0
    assert "checks pass" in (out / "index.html").read_text()
    summary = pd.read_csv(out / "summary.csv")
    assert summary["passed"].all()


def test_stale_runs_are_refused(tmp_path):
    case = load_case("homogeneous_compression")
    root = tmp_path / "runs"
    directory = root / "h" / "sph" / "default-x"
    synthetic_run(directory, "sph", case, 1.0, 1e-3)
    summary = json.loads((directory / "summary.json").read_text())
    summary["code_version"] = "0" * 16
    (directory / "summary.json").write_text(json.dumps(summary))
    report.write_index(root, [dict(case="homogeneous_compression", solver="sph",
                                   label="default", study="default", sets=[], meta=[],
                                   directory=str(directory), status="completed")])
    with pytest.raises(report.StaleRunError, match="another code version"):
        report.build(root, tmp_path / "reports")
    report.build(root, tmp_path / "reports", allow_stale=True)


def test_a_ladder_rung_that_did_not_complete_is_named_with_its_reason(tmp_path):
    """A failed FEM rung is left out of the ladder table and its fit, and the case page says
    which rung, its status and its reason."""
    root = tmp_path / "runs"
    entries = []
    rungs = (("sph", "default", "default", "sph.spacing=0.001"),
             ("sph", "ladder2", "ladder", "sph.spacing=0.002"),
             ("fem", "default", "default", "fem.mesh_size=0.001"),
             ("fem", "ladder2", "ladder", "fem.mesh_size=0.002"))
    for solver, label, study, setting in rungs:
        case = load_case("homogeneous_compression", [setting])
        directory = root / "homogeneous_compression" / solver / f"{label}-x"
        if (solver, label) == ("fem", "ladder2"):
            writer = RunWriter(directory, solver, case.resolved_toml(), quiet=True)
            writer.finish("failed", "fem: remesh 3 at reduction 0.41: no mesh could go on",
                          dict(code_version=code_version(solver), wall_time_s=1.0))
        else:
            synthetic_run(directory, solver, case, 1.0, 1e-3)
        entries.append(dict(case="homogeneous_compression", solver=solver, label=label,
                            study=study, sets=[setting], meta=[], directory=str(directory),
                            status="completed"))
    report.write_index(root, entries)
    report.build(root, tmp_path / "reports")
    page = (tmp_path / "reports" / "homogeneous_compression" / "index.html").read_text()
    assert "Rungs left out" in page
    assert "FEM ladder2 (0.002 m): failed: fem: remesh 3 at reduction 0.41" in page
    ladder = pd.read_csv(tmp_path / "reports" / "homogeneous_compression" / "ladder.csv")
    assert len(ladder) == 3 and not ((ladder["solver"] == "fem")
                                     & (ladder["resolution"] == 0.002)).any()


def test_a_killed_run_is_shown_as_interrupted(tmp_path):
    """A run whose process is gone while its summary says "running" reads "interrupted" on the
    case page, in the runs table and in the failed "completes" check."""
    import subprocess
    import sys

    case = load_case("homogeneous_compression")
    root = tmp_path / "runs"
    entries = []
    for solver in ("sph", "fem"):
        directory = root / "homogeneous_compression" / solver / "default-x"
        synthetic_run(directory, solver, case, 1.0, 1e-3)
        entries.append(dict(case="homogeneous_compression", solver=solver, label="default",
                            study="default", sets=[], meta=[], directory=str(directory),
                            status="completed"))
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True)
    path = root / "homogeneous_compression" / "fem" / "default-x" / "summary.json"
    summary = json.loads(path.read_text())
    summary.update(status="running", reason="", pid=int(gone.stdout))
    path.write_text(json.dumps(summary))
    report.write_index(root, entries)
    checks = {c.name: c for c in report.build(root, tmp_path / "reports")}
    assert not checks["[default] fem completes"].passed
    assert checks["[default] fem completes"].note.endswith("interrupted")
    runs = pd.read_csv(tmp_path / "reports" / "homogeneous_compression" / "runs.csv")
    assert runs.set_index("solver")["status"].to_dict() == dict(sph="completed",
                                                                 fem="interrupted")


def test_the_case_page_shows_what_the_runs_used(tmp_path):
    """Runs made with `--set contact.friction=0.2`: "Assumptions of this case" shows their
    resolved case (friction = 0.2, not the file's 0.0) and the override; the footer lists the
    runs' package versions and thread counts."""
    from verification.harness import run_case

    root = tmp_path / "runs"
    override = "contact.friction=0.2"
    fast = {"sph": "sph.spacing=4e-3", "fem": "fem.mesh_size=4e-3"}
    entries = []
    for solver in ("sph", "fem"):
        sets = [override, fast[solver], "loading.reduction=0.2", "loading.snapshots=[0.2]"]
        directory = root / "homogeneous_compression" / solver / "default-x"
        code, summary = run_case(load_case("homogeneous_compression", sets), solver, directory,
                                 quiet=True)
        assert code == 0 and summary["overrides"] == sets
        entries.append(dict(case="homogeneous_compression", solver=solver, label="default",
                            study="default", sets=sets, meta=[], directory=str(directory),
                            status="completed"))
    report.write_index(root, entries)
    report.build(root, tmp_path / "reports")
    page = (tmp_path / "reports" / "homogeneous_compression" / "index.html").read_text()
    assumptions = page.split("<h2>Assumptions of this case</h2>")[1]
    assert "friction = 0.2\n" in assumptions and "friction = 0.0" not in assumptions
    assert override in assumptions and "sph.spacing=4e-3" in assumptions
    assert "Resolved case of the SPH default, FEM default run(s)" not in assumptions  # differ
    assert assumptions.count("<h3>Resolved case of the") == 2
    versions = json.loads((root / "homogeneous_compression" / "sph" / "default-x" /
                           "summary.json").read_text())["versions"]
    footer = page.split("<footer>")[1]
    assert f"numpy {versions['numpy']}" in footer and "Threads per run: FEM " in footer
    assert "<footer>" in (tmp_path / "reports" / "index.html").read_text()


@pytest.fixture
def no_figures(monkeypatch):
    """The checks without their pictures: drawing is most of a synthetic report's time."""
    for name in ("figure_curves", "figure_fields"):
        monkeypatch.setattr(report, name, lambda *args, **kwargs: None)


def synthetic_pair(root, scales=(1.02, 1.001)):
    """The SPH and FEM homogeneous compressions of test_report_from_synthetic_runs, indexed."""
    case = load_case("homogeneous_compression")
    entries = []
    for solver, scale in zip(("sph", "fem"), scales, strict=True):
        directory = root / "homogeneous_compression" / solver / "default-x"
        synthetic_run(directory, solver, case, scale, 1e-3)
        entries.append(dict(case="homogeneous_compression", solver=solver, label="default",
                            study="default", sets=[], meta=[], directory=str(directory),
                            status="completed"))
    report.write_index(root, entries)
    return entries


def test_every_expected_check_is_made_on_a_complete_pair(tmp_path, no_figures):
    """The expected checks derive from the case's [compare] keys alone, and a complete pair
    makes each of them: the count check passes with nothing missing."""
    synthetic_pair(tmp_path / "runs")
    checks = {c.name: c for c in report.build(tmp_path / "runs", tmp_path / "reports")}
    expected = report.expected_check_names(json.loads(
        (tmp_path / "runs" / report.INDEX).read_text()), "homogeneous_compression")
    assert list(expected) == ["default"] and len(expected["default"]) == 8
    assert set(expected["default"]) <= set(checks)
    count = checks["[default] every expected check made"]
    assert count.passed and count.measured == 0
    assert checks["[default] snapshots on disk"].passed


def test_an_index_of_missing_run_folders_fails(tmp_path, capsys):
    """Run folders gone from disk are failing checks, each naming its folder, and the
    expected checks of the pair are counted as not made: write_reports exits 1."""
    from verification.verify import write_reports

    root = tmp_path / "runs"
    entries = [dict(case="homogeneous_compression", solver=s, label="default", study="default",
                    sets=[], meta=[], directory=str(root / "gone" / s), status="completed")
               for s in ("sph", "fem")]
    report.write_index(root, entries)
    assert write_reports(root, tmp_path / "reports") == 1
    checks = {c.name: c for c in report.build(root, tmp_path / "reports")}
    for s in ("sph", "fem"):
        missing = checks[f"[default] {s} default run on disk"]
        assert not missing.passed and str(root / "gone" / s) in missing.note
    count = checks["[default] every expected check made"]
    assert not count.passed and count.measured == 8 and "bulge SPH - FEM" in count.note
    assert "0 of 0" not in capsys.readouterr().out


def test_an_empty_index_fails(tmp_path, capsys):
    from verification.verify import write_reports

    report.write_index(tmp_path / "runs", [])
    assert write_reports(tmp_path / "runs", tmp_path / "reports") == 1
    assert "no check was made" in capsys.readouterr().err


def test_a_malformed_index_names_the_entry_and_key(tmp_path):
    from verification.verify import write_reports

    report.write_index(tmp_path, [dict(case="homogeneous_compression", solver="sph",
                                       label="default", study="default")])
    with pytest.raises(report.ReportInputError, match=r"index.json: entry 1: directory"):
        report.build(tmp_path, tmp_path / "reports")
    assert write_reports(tmp_path, tmp_path / "reports") == 2


def test_a_missing_snapshot_fails_with_its_reason(tmp_path, no_figures):
    """A snapshot file deleted from one run and a snapshot the other's summary no longer
    lists are failing checks naming the run and the reduction; the rest is still compared."""
    root = tmp_path / "runs"
    synthetic_pair(root, (1.0, 1.0))
    fem = root / "homogeneous_compression" / "fem" / "default-x"
    summary = json.loads((fem / "summary.json").read_text())
    final = next(s for s in summary["snapshots"] if s["reduction"] == 0.5)
    (fem / final["file"]).unlink()
    sph = root / "homogeneous_compression" / "sph" / "default-x"
    summary = json.loads((sph / "summary.json").read_text())
    summary["snapshots"] = [s for s in summary["snapshots"] if abs(s["reduction"] - 0.24) > 0.01]
    (sph / "summary.json").write_text(json.dumps(summary))
    checks = {c.name: c for c in report.build(root, tmp_path / "reports")}
    on_disk = checks["[default] snapshots on disk"]
    assert not on_disk.passed and on_disk.measured == 2
    assert "sph 0.25: not in summary.json" in on_disk.note
    assert f"fem 0.5: {final['file']} missing" in on_disk.note
    raised = checks["[default] fields at reduction 0.50"]
    assert not raised.passed and "snapshot" in raised.note
    assert checks["[default] bulge SPH - FEM"].passed
    assert "NOT a known shortfall" in raised.note


def test_a_check_that_raises_is_a_failure_with_its_reason(tmp_path, no_figures, monkeypatch):
    """An exception inside a comparison becomes a failing check naming it, and the checks it
    kept from being made are counted as not made."""
    from verification import metrics

    synthetic_pair(tmp_path / "runs")

    def broken(*args, **kwargs):
        raise RuntimeError("marker file unreadable")

    monkeypatch.setattr(metrics, "bulge_difference", broken)
    checks = {c.name: c for c in report.build(tmp_path / "runs", tmp_path / "reports")}
    raised = checks["[default] comparison raised"]
    assert not raised.passed and "RuntimeError: marker file unreadable" in raised.note
    count = checks["[default] every expected check made"]
    assert not count.passed and count.measured == 6  # all but the two "reaches" checks


def test_a_full_index_expects_both_pairs_and_the_stability_matrix():
    """An index with a ladder rung is a full set: the coarse pair and, for a case whose
    [compare] stability is true, every stability cell are expected, whatever ran."""
    from verification.studies import stability_variants

    entries = [dict(case="disk_compression", solver="sph", label="ladder1.5", study="ladder",
                    sets=[], meta=[], directory="/nonexistent")]
    expected = report.expected_check_names(entries, "disk_compression")
    assert set(expected) == {"default", "coarse", "stability"}
    cells = sum(len(v.solvers) for v, _ in stability_variants(load_case("disk_compression")))
    assert len(expected["stability"]) == cells > 0
    assert "[coarse] eqps field SPH vs FEM, worst snapshot" in expected["coarse"]


def stability_variant(expect="complete", name="nu_0.49"):
    from verification.studies import Variant

    return Variant(name, "", "completes; |energy error| <= 5 %", ("sph", "fem"), expect)


@pytest.mark.parametrize("energy", [float("nan"), float("inf"), -float("inf")])
def test_a_nan_or_infinite_energy_error_fails_its_stability_verdict(energy):
    completed = dict(status="completed", quasi_static=False)
    for variant in (stability_variant(), stability_variant(name="very_coarse"),
                    stability_variant("flagged", "fast_die_50")):
        assert not report.stability_verdict(variant, completed, energy), variant.name
        check = report.stability_check("disk", variant, "sph", completed, energy)
        assert not check.passed, variant.name
    assert report.stability_verdict(stability_variant(), completed, 0.01)
    assert not report.stability_verdict(stability_variant(), completed, 0.051)


def test_an_energy_judged_stability_check_measures_the_energy_error():
    """Its shortfall band is then in the energy error's units: a completed run's max
    |energy error|, infinite where the run did not complete."""
    variant = stability_variant()
    check = report.stability_check("disk", variant, "fem", dict(status="completed"), 0.065)
    assert check.measured == 0.065 and check.tolerance == 0.05 and not check.passed
    failed = report.stability_check("disk", variant, "fem",
                                    dict(status="failed", reason="no mesh"), 0.01)
    assert failed.measured == float("inf") and "no mesh" in failed.note
    refused = stability_variant("refused", "dt_above_bound")
    ok = report.stability_check("disk", refused, "sph",
                                dict(status="refused", reason="above the bound"), float("nan"))
    assert ok.passed and ok.measured == 0.0


@pytest.mark.parametrize("shape, factor", [("die_forging", 1.0), ("die_forging", 2.0),
                                           ("disk_compression", 1.0)])
def test_initial_area_error_is_the_bodys_material_against_the_exact_outline(tmp_path, shape,
                                                                            factor):
    """The ladder's initial_area_error reads the first history row's area against the exact
    area of the outline in the resolved case: an area scaled by (1 + e) reads e (1e-12)."""
    case = load_case(shape)
    spacing = case.resolved["sph"]["spacing"] * factor
    case = load_case(shape, [f"sph.spacing={spacing!r}"])
    (tmp_path / "resolved_case.toml").write_text(case.resolved_toml())
    exact = case.problem()["workpiece"]["area"]
    for e in (0.0, 0.0533, -0.0072):
        pd.DataFrame({"reduction": [0.0, 0.1], "area": [exact * (1 + e), exact]}).to_csv(
            tmp_path / "history.csv", index=False)
        run = metrics.Run(tmp_path)  # a new one each time: Run caches its history
        assert report.initial_area_error(run) == pytest.approx(e, abs=1e-12)
