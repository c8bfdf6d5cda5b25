"""The sweep's run-time table: each run folder once, its totals and the least sweep time."""

from __future__ import annotations

import json
import math

import pytest

from verification.runtimes import by_case_and_solver, run_time_html, run_time_table, sweep_bound


def entry(tmp_path, case, solver, label, study, seconds=None, folder=None):
    """An index entry whose folder holds a summary.json with `seconds` of wall time (no
    folder at all when seconds is None)."""
    directory = tmp_path / (folder or f"{case}-{solver}-{label}")
    if seconds is not None:
        directory.mkdir(exist_ok=True)
        (directory / "summary.json").write_text(json.dumps(
            dict(status="completed", wall_time_s=seconds, compile_s=1.5, threads=1)))
    return dict(case=case, solver=solver, label=label, study=study, directory=str(directory),
                status="completed")


@pytest.fixture
def entries(tmp_path):
    return [entry(tmp_path, "disk", "fem", "coarse", "coarse", 100.0, "disk-fem-c"),
            entry(tmp_path, "disk", "fem", "ladder2", "ladder", 100.0, "disk-fem-c"),
            entry(tmp_path, "disk", "sph", "coarse", "coarse", 40.0),
            entry(tmp_path, "forging", "fem", "default", "default", 900.0),
            entry(tmp_path, "forging", "sph", "default", "default", 300.0),
            entry(tmp_path, "forging", "sph", "ladder3", "ladder")]  # its folder is gone


def test_a_shared_folder_is_one_run_and_a_lost_one_has_no_time(entries):
    """The coarse rung that is also the ladder's 2x rung is one row (both labels and
    studies named), and a folder without a summary is a row with status "missing" and no
    time (NaN), not a run that cost nothing."""
    table = run_time_table(entries)
    assert len(table) == 5
    shared = table[table.labels == "coarse ladder2"]
    assert len(shared) == 1 and shared.studies.iloc[0] == "coarse ladder"
    assert shared.wall_time_s.iloc[0] == 100.0 and shared.compile_s.iloc[0] == 1.5
    lost = table[table.labels == "ladder3"]
    assert lost.status.iloc[0] == "missing" and math.isnan(lost.wall_time_s.iloc[0])


@pytest.mark.parametrize("workers, bound", [(1, 1340.0), (2, 900.0), (4, 900.0)])
def test_sweep_bound_is_the_longest_run_or_the_total_over_the_workers(entries, workers,
                                                                       bound):
    """Total 1340 s (the shared run once, the lost one left out and counted as untimed):
    on one worker the sweep takes the total, on two or more the 900 s run bounds it."""
    b = sweep_bound(run_time_table(entries), workers)
    assert b["total_s"] == 1340.0 and b["longest_s"] == 900.0
    assert b["longest"] == "forging/fem/default" and b["untimed"] == 1
    assert b["bound_s"] == bound


def test_per_case_table_and_page(entries):
    """The costliest case and solver first, with its run count; the page states the total,
    the bound on the workers, and that a run without a time was left out."""
    table = run_time_table(entries)
    grouped = by_case_and_solver(table)
    assert grouped.iloc[0].tolist()[:4] == ["forging", "fem", 1, 900.0]
    assert grouped.set_index(["case", "solver"]).loc[("disk", "fem"), "runs"] == 1
    page = run_time_html(table, 2)
    assert "5 run folders, 22.3 min of run time" in page
    assert "at least 15.0 min" in page and "1 run(s) without a recorded time" in page
