"""The snapshot field names of both solvers against the one table in docs/contracts.md."""

from __future__ import annotations

from pathlib import Path

import meshio
import pytest

from verification.case import load_case
from verification.harness import run_case

ROOT = Path(__file__).resolve().parent.parent
CONTRACTS = ROOT / "docs" / "contracts.md"
SOLVERS = ("sph", "fem")

# the coarsest homogeneous runs that still write a snapshot after the start: seconds each
TINY = {
    "sph": ["sph.spacing=4e-3", "loading.reduction=0.02", "loading.snapshots=[0.02]"],
    "fem": ["fem.mesh_size=5e-3", "loading.reduction=0.02", "loading.snapshots=[0.02]"],
}


def point_data_table(text: str) -> dict[str, tuple[int, str]]:
    """The rows of the "Snapshot point data" table: field -> (components, written by)."""
    lines = text.splitlines()
    start = lines.index("### Snapshot point data")
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif rows:
            break
    header, body = rows[0], rows[2:]  # rows[1] is the |---| separator
    col = {name: k for k, name in enumerate(header)}
    return {r[col["field"]].strip("`"): (int(r[col["components"]]), r[col["written by"]])
            for r in body}


def fields_of(table: dict, solver: str) -> dict[str, int]:
    return {name: comp for name, (comp, who) in table.items() if who in ("both", solver)}


def test_table_parses_and_names_the_required_fields():
    """Every row names a writer the test knows, and the harness's required point data are
    written by both solvers."""
    from verification.rundir import REQUIRED_POINT_DATA

    table = point_data_table(CONTRACTS.read_text())
    assert {who for _, who in table.values()} <= {"both", *SOLVERS}
    assert set(REQUIRED_POINT_DATA) <= {k for k, (_, who) in table.items() if who == "both"}


@pytest.mark.parametrize("solver", SOLVERS)
def test_snapshot_point_data_match_the_contract_table(solver, tmp_path, monkeypatch):
    """A tiny homogeneous run of each solver: every snapshot VTU holds exactly the table's
    fields for that solver (names and number of components)."""
    monkeypatch.setenv("SPH_NUM_THREADS", "1")
    expected = fields_of(point_data_table(CONTRACTS.read_text()), solver)
    code, summary = run_case(load_case("homogeneous_compression", TINY[solver]), solver,
                             tmp_path / solver, quiet=True)
    assert code == 0, summary.get("reason")
    snapshots = sorted((tmp_path / solver / "fields").glob("snapshot_*.vtu"))
    assert len(snapshots) >= 2  # reduction 0 and the end
    for path in snapshots:
        data = meshio.read(path).point_data
        got = {name: (1 if v.ndim == 1 else v.shape[1]) for name, v in data.items()}
        assert got == expected, f"{path.name}: {sorted(got)} against {sorted(expected)}"
