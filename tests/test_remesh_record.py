"""The FEM remesh record of the report, calibrated on synthetic run folders whose remesh log
and summary hold known jumps and laps (no solver runs)."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest

from verification import remesh_record as rr
from verification import report

CASE = "die_forging"


def remeshed_folder(directory, forces, eqps, lap_areas, log=True):
    """A FEM run folder with one remesh per (before, after) pair of `forces` and `eqps`, and
    one closed lap per entry of `lap_areas` (m^2, signed as the remesh writes them)."""
    directory.mkdir(parents=True)
    entries = [dict(reduction=0.1 * (k + 1), lap_events=[]) for k in range(len(forces))]
    for k, area in enumerate(lap_areas):
        entries[k % len(entries)]["lap_events"].append(dict(kind="crossing", area_added=area))
    summary = dict(solver="fem", status="completed", remeshes=len(forces),
                   remeshes_at_fixed_dies=0, laps_closed=len(lap_areas), remesh_log=entries,
                   self_contact=dict(increments=3, on=True))
    (directory / "summary.json").write_text(json.dumps(summary))
    if log:
        pd.DataFrame(dict(remesh=range(1, len(forces) + 1),
                          force_before=[f[0] for f in forces], force_after=[f[1] for f in forces],
                          eqps_integral_before=[e[0] for e in eqps],
                          eqps_integral_after=[e[1] for e in eqps])).to_csv(
            directory / rr.LOG_FILE, index=False)
    return directory


def entry(directory, label):
    return dict(case=CASE, solver="fem", label=label, study=label, sets=[], meta=[],
                directory=str(directory), status="completed")


def checks_of(tmp_path, **folder):
    made = report.CaseReport(CASE)
    report.remesh_section(made, [entry(remeshed_folder(tmp_path / "default", **folder),
                                       "default")], CASE)
    return {c.name: c for c in made.checks}, made


def test_the_checks_read_the_largest_jump_and_every_lap(tmp_path):
    """Relative changes 0.2 % and -0.6 % of the force, +0.1 % and 0 of the eqps integral (the
    first remesh's integral before is 0: nothing to lose, no ratio): the checks read
    exactly 0.006 and 0.001, and two laps of 1e-8 and 3e-8 m^2 (dropped or filled)."""
    checks, made = checks_of(tmp_path, forces=[(100.0, 100.2), (200.0, 198.8), (300.0, 300.0)],
                             eqps=[(0.0, 1e-6), (2.0, 2.002), (3.0, 3.0)],
                             lap_areas=[-1e-8, 3e-8])
    force = checks["[default] fem force across each remesh"]
    eqps = checks["[default] fem eqps integral across each remesh"]
    laps = checks["[default] fem laps closed at remeshes"]
    assert force.measured == pytest.approx(0.006, rel=1e-12) and force.passed
    assert eqps.measured == pytest.approx(0.001, rel=1e-12) and eqps.passed
    assert laps.measured == 2.0 and not laps.passed
    assert "4e-08 m^2" in laps.note and "active in 3 increments" in laps.note
    row = made.tables["fem_remeshes"].iloc[0]
    assert row["lap_area_m2"] == pytest.approx(4e-8, rel=1e-12) and row["remeshes"] == 3


def test_a_jump_over_the_bound_fails_its_check(tmp_path):
    checks, _ = checks_of(tmp_path, forces=[(100.0, 98.9)], eqps=[(1.0, 1.006)], lap_areas=[])
    assert checks["[default] fem force across each remesh"].measured == pytest.approx(0.011)
    assert not checks["[default] fem force across each remesh"].passed
    assert not checks["[default] fem eqps integral across each remesh"].passed
    assert checks["[default] fem laps closed at remeshes"].passed


def test_a_remeshed_run_without_its_log_cannot_pass(tmp_path):
    checks, _ = checks_of(tmp_path, forces=[(100.0, 100.0)], eqps=[(1.0, 1.0)], lap_areas=[],
                          log=False)
    for name in ("[default] fem force across each remesh",
                 "[default] fem eqps integral across each remesh"):
        assert math.isinf(checks[name].measured) and not checks[name].passed


def test_runs_that_did_not_remesh_add_no_section(tmp_path):
    folder = tmp_path / "default"
    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps(dict(solver="fem", status="completed",
                                                         remeshes=0)))
    made = report.CaseReport(CASE)
    report.remesh_section(made, [entry(folder, "default")], CASE)
    assert not made.checks and "fem_remeshes" not in made.tables and not made.sections


def test_a_run_shared_by_several_studies_is_one_row(tmp_path):
    """The coarse rung is also a ladder rung and the perturbation's own run: one folder, so
    one row naming every label (three rows would count its laps three times)."""
    folder = remeshed_folder(tmp_path / "coarse", forces=[(1.0, 1.0)], eqps=[(1.0, 1.0)],
                             lap_areas=[1e-8])
    made = report.CaseReport(CASE)
    report.remesh_section(made, [entry(folder, label) for label in ("coarse", "ladder2")],
                          CASE)
    table = made.tables["fem_remeshes"]
    assert list(table["run"]) == ["coarse / ladder2"] and not made.checks
