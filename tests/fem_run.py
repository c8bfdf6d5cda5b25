"""A FEM forming run of a case in a test's run folder, for tests that inspect the run's
model and rows afterwards (the runner keeps neither)."""

from __future__ import annotations

from fem_reference.forming import FormingRun
from verification.rundir import RunWriter


def run_forming(tmp_path, case):
    """(forming run, writer, summary extras) of `case` run in tmp_path / "run"."""
    writer = RunWriter(tmp_path / "run", "fem", case.resolved_toml(), quiet=True)
    forming = FormingRun(case.problem(), writer)
    extras = forming.run()
    writer.finish("completed", extra=extras)
    return forming, writer, extras
