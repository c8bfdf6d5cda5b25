"""The report builder on synthetic run directories with known differences (no solver runs)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from test_metrics import lattice, p2_rectangle

from verification import report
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
