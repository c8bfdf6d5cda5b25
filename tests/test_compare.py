"""SPH against FEM (and both against exact answers) through the harness, with the tolerances
each case's [compare] section states: the coarse rung here, the default resolution under
`slow` (run by `make verify`, or `pytest -m slow`)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from verification import report
from verification.runner import run_all
from verification.studies import coarse_specs, default_specs
from verification.verify import RUN_ROOT, index_entries, write_reports

COARSE_CASES = ("homogeneous_compression", "disk_compression")


def run_and_check(specs, tmp_path, root=None):
    root = root or tmp_path / "runs"
    results = run_all(specs, root, workers=2, progress=False)
    entries = index_entries(specs, root, results)
    checks = report.build(root, tmp_path / "reports", entries=entries)
    return root, results, checks


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("coarse")
    specs = [s for name in COARSE_CASES for s in coarse_specs(name)]
    return (tmp, specs) + run_and_check(specs, tmp)


def test_coarse_runs_complete(coarse):
    _, specs, _, results, _ = coarse
    for spec in specs:
        assert results[spec]["status"] == "completed", (spec, results[spec].get("reason"))


# Checks that fail today (verification/shortfalls.toml, shown in the report): strict, so
# once one passes, test_known_shortfalls fails and the entry gets removed.
KNOWN_SHORTFALLS = {key: reason for key, reason in report.known_shortfalls().items()
                    if key[0] in COARSE_CASES and key[1].startswith("[coarse]")}


@pytest.mark.parametrize("case", COARSE_CASES)
def test_coarse_rung_meets_its_tolerances(coarse, case):
    checks = [c for c in coarse[4] if c.case == case]
    assert len(checks) >= 6, "too few checks were made"
    failed = [f"{c.name}: {c.measured:.4g} > {c.tolerance:.4g} ({c.norm})" for c in checks
              if not c.passed and (c.case, c.name) not in KNOWN_SHORTFALLS]
    assert not failed, failed


@pytest.mark.parametrize("key", sorted(KNOWN_SHORTFALLS))
@pytest.mark.xfail(strict=True, reason="known shortfall, see KNOWN_SHORTFALLS")
def test_known_shortfalls(coarse, key):
    check = next(c for c in coarse[4] if (c.case, c.name) == key)
    assert check.passed, f"{check.measured:.4g} > {check.tolerance:.4g}: {KNOWN_SHORTFALLS[key]}"


def test_second_verify_recomputes_nothing(coarse, capsys):
    tmp, specs, root, results, _ = coarse
    again = run_all(specs, root, workers=2, progress=True)
    assert "0 to run" in capsys.readouterr().err
    assert {s: again[s]["status"] for s in specs} == {s: results[s]["status"] for s in specs}
    report.write_index(root, index_entries(specs, root, again))
    expected = 0 if all(c.passed for c in coarse[4]) else 1  # exit 1 says a check failed
    assert write_reports(root, tmp / "reports2") == expected
    assert (tmp / "reports2" / "index.html").exists()


@pytest.mark.slow
@pytest.mark.parametrize("case", ("homogeneous_compression", "disk_compression",
                                  "die_forging"))
def test_default_resolution_meets_its_tolerances(case, tmp_path):
    # The runs `make verify` made are reused from its cache (same resolved case, same code).
    root = Path(os.environ.get("WORKBENCH_RUN_ROOT", RUN_ROOT))
    _, results, checks = run_and_check(default_specs(case), tmp_path, root=root)
    failed = [f"{c.name}: {c.measured:.4g} > {c.tolerance:.4g} ({c.norm})" for c in checks
              if not c.passed]
    assert not failed, failed
