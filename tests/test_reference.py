"""The shipped finer FEM reference (verification/reference.py) on synthetic run folders: what
a package holds, that it reads back as a run, and when the report may use it."""

from __future__ import annotations

import json
from pathlib import Path

import meshio
import numpy as np
import pandas as pd
import pytest
from test_uncertainty import CASE, ladder_run, write_ladder

from verification import cli, reference, report
from verification.case import load_case
from verification.rundir import RunWriter
from verification.runner import code_version

FINE = 0.5e-3


def fine_fem_run(directory, scale=1.0):
    case = load_case(CASE, [f"fem.mesh_size={FINE!r}"])
    ladder_run(directory, "fem", case, scale, FINE)
    return directory


def test_package_holds_the_run_and_reads_back_as_one(tmp_path):
    run_dir = fine_fem_run(tmp_path / "run")
    dest = reference.package(run_dir, CASE, root=tmp_path / "ref")
    assert dest == tmp_path / "ref" / CASE
    for name in ("history.csv", "markers.csv", "resolved_case.toml", "summary.json"):
        assert (dest / name).stat().st_size > 0
    summary = json.loads((dest / "summary.json").read_text())
    assert summary["code_version"] == code_version("fem")
    assert summary["mesh_size"] == FINE and summary["status"] == "completed"
    assert "--set fem.mesh_size=0.0005" in summary["command"]
    assert summary["wall_time_s"] == 1.0 and "pid" not in summary
    # the initial mesh is left out: the comparisons start after it
    assert [s["reduction"] for s in summary["snapshots"]] == [0.24, 0.5]
    shipped = reference.ReferenceRun(dest)
    original = json.loads((run_dir / "summary.json").read_text())["snapshots"][-1]
    mesh = meshio.read(run_dir / original["file"])
    r, back = shipped.snapshot(0.5)
    assert r == 0.5
    # single precision: relative round-off 6e-8 of each value (max norm)
    np.testing.assert_allclose(back.points[:, :2], mesh.points[:, :2], rtol=1e-7, atol=1e-12)
    np.testing.assert_array_equal(back.cells_dict["triangle6"], mesh.cells_dict["triangle6"])
    np.testing.assert_allclose(back.point_data["eqps"], mesh.point_data["eqps"], rtol=1e-7)
    # three components, as a run's own VTU snapshot has them (the third is zero)
    np.testing.assert_allclose(back.point_data["displacement"],
                               mesh.point_data["displacement"], rtol=1e-7, atol=1e-12)
    assert "stress_xx" not in back.point_data  # left in the run folder: a third of the size
    pd.testing.assert_frame_equal(shipped.history, pd.read_csv(run_dir / "history.csv"))
    assert shipped.spacing == FINE and shipped.solver == "fem" and shipped.completed


def test_a_failed_run_is_refused_with_its_folder_named(tmp_path):
    case = load_case(CASE, [f"fem.mesh_size={FINE!r}"])
    writer = RunWriter(tmp_path / "run", "fem", case.resolved_toml(), quiet=True)
    writer.finish("failed", "fem: remesh 3: no mesh could go on",
                  dict(code_version=code_version("fem")))
    with pytest.raises(reference.ReferenceError, match=r"run.*'failed'.*remesh 3"):
        reference.package(tmp_path / "run", CASE, root=tmp_path / "ref")
    assert not (tmp_path / "ref" / CASE).exists()


def test_cli_packages_a_run_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(reference, "REFERENCE_DIR", tmp_path / "ref")
    run_dir = fine_fem_run(tmp_path / "run")
    assert cli.main(["reference", CASE, "--from", str(run_dir)]) == 0
    assert (tmp_path / "ref" / CASE / "summary.json").exists()
    assert cli.main(["reference", CASE, "--from", str(tmp_path / "nothing")]) == 2
    assert "no readable summary.json" in capsys.readouterr().err


def test_shipped_for_says_when_the_reference_is_not_used(tmp_path):
    root = tmp_path / "ref"
    dest = reference.package(fine_fem_run(tmp_path / "run"), CASE, root=root)
    used, note = reference.shipped_for(CASE, root=root)
    assert used is not None and "finest rung" in note
    other = load_case(CASE, ["contact.friction=0.2"])
    other_dir = tmp_path / "other"
    ladder_run(other_dir, "fem", other, 1.0, 1e-3)
    from verification.metrics import Run

    unused, note = reference.shipped_for(CASE, Run(other_dir), root=root)
    assert unused is None and "contact.friction" in note and "NOT used" in note
    summary = json.loads((dest / "summary.json").read_text())
    (dest / "summary.json").write_text(json.dumps(dict(summary, code_version="0123")))
    unused, note = reference.shipped_for(CASE, root=root)
    assert unused is None and "code version 0123" in note and "NOT used" in note
    assert reference.shipped_for("no_such_case", root=root)[0] is None


def test_report_takes_the_shipped_reference_as_the_finest_fem_rung(tmp_path, monkeypatch):
    """With a shipped 0.5 mm FEM run the FEM ladder has five rungs, the default rung's force
    band is its distance from the reference plus the reference's own GCI, and the page says
    the reference is used; made by another code version, it is left out and the page says so."""
    c, p = 30.0, 1.4
    monkeypatch.setattr(reference, "REFERENCE_DIR", tmp_path / "ref")
    reference.package(fine_fem_run(tmp_path / "fine", 1 + c * FINE**p), CASE)
    write_ladder(tmp_path / "runs", c, p, lambda h: 1.10 + 2.0 * h)
    checks = {ch.name: ch for ch in report.build(tmp_path / "runs", tmp_path / "reports")}
    out = tmp_path / "reports" / CASE
    ladder = pd.read_csv(out / "ladder.csv")
    assert "shipped reference" in set(ladder["rung"])
    assert "is the FEM ladder" in (out / "index.html").read_text()
    e_fine, e_default = c * FINE**p, c * 1e-3**p
    band = (e_default - e_fine) + 1.25 * e_fine  # F = 1 at the limit, relative to the default
    check = checks["[default] force SPH vs FEM beyond 0.1"]
    assert check.reference_band == pytest.approx(band / (1 + e_default), rel=1e-6)
    summary_path = tmp_path / "ref" / CASE / "summary.json"
    summary = json.loads(summary_path.read_text())
    summary_path.write_text(json.dumps(dict(summary, code_version="0123")))
    report.build(tmp_path / "runs", tmp_path / "reports")
    page = (out / "index.html").read_text()
    assert "NOT used" in page and "0123" in page
    assert "shipped reference" not in set(pd.read_csv(out / "ladder.csv")["rung"])


def test_generate_runs_the_fine_rung_and_packages_it(tmp_path):
    """The `make reference` path end to end on a coarse homogeneous compression (seconds):
    the FEM run at the given mesh size, packaged, its temporary run folder removed."""
    dest = reference.generate("homogeneous_compression", 5e-3, root=tmp_path / "ref")
    summary = json.loads((dest / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["mesh_size"] == 5e-3
    assert summary["code_version"] == code_version("fem")
    assert "--set fem.mesh_size=0.005" in summary["command"]
    shipped = reference.ReferenceRun(dest)
    assert shipped.history["reduction"].max() == pytest.approx(0.5, abs=1e-9)
    assert shipped.snapshot(0.5)[1].point_data["eqps"].max() > 0
    assert not Path(summary["packaged_from"]).exists()


@pytest.mark.parametrize("case", sorted(p.name for p in reference.REFERENCE_DIR.iterdir()
                                        if (p / "summary.json").exists()))
def test_each_shipped_reference_reached_its_target_and_kept_its_remeshes_clean(case):
    """A shipped reference is a completed FEM run of its case that reached the case's target
    reduction (1e-9) with every snapshot on disk; where it remeshed, its recorded largest
    force change across a remesh (at the same die positions) is within 1 % and its largest
    change of int eqps dV within 0.5 % (relative, the remesh log's max-norm)."""
    from verification.case import load_case

    shipped = reference.ReferenceRun(reference.REFERENCE_DIR / case)
    summary = shipped.summary
    assert summary["status"] == "completed" and summary["solver"] == "fem"
    target = load_case(case).resolved["loading"]["reduction"]
    assert shipped.history["reduction"].max() == pytest.approx(target, abs=1e-9)
    for snap in summary["snapshots"]:
        assert (shipped.directory / snap["file"]).exists(), snap
    if summary.get("remeshes", 0) > 0:
        assert summary["remesh_force_jump_max"] <= 0.01
        assert summary["remesh_eqps_integral_change_max"] <= 0.005
