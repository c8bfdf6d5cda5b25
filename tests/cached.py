"""The runs `make verify` makes, for the slow tests that assert on them.

A slow test of a shipped case at its default resolution reads the run from the verify run
cache (`WORKBENCH_RUN_ROOT`, default runs/verify/; `WORKBENCH_SCHEDULER`, the cluster that
made them, if any) when a finished run of the same resolved case, code and environment is
there, and makes (and caches) it otherwise: `make verify` then runs each such case once, not
once for its report and again for the test.
"""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import pandas as pd

from verification.runner import run_all
from verification.shipped import SHIPPED_DIR
from verification.studies import coarse_specs, default_specs
from verification.verify import RUN_ROOT


def verify_run(case: str, solver: str, rung: str = "default") -> Path:
    """Directory of the finished run of `case` with `solver` at verify's default (or coarse)
    rung."""
    root = Path(os.environ.get("WORKBENCH_RUN_ROOT", RUN_ROOT))
    specs = default_specs(case) if rung == "default" else coarse_specs(case)
    spec = next(s for s in specs if s.solver == solver)
    # verify's cluster and default worker count: the FEM's thread share is in the run's key
    results = run_all([spec], root, scheduler=os.environ.get("WORKBENCH_SCHEDULER") or None,
                      progress=False, shipped=SHIPPED_DIR)
    return Path(results[spec]["directory"])


def read_run(directory: Path) -> tuple[dict, dict, pd.DataFrame]:
    """(summary, resolved case, history) of a run directory."""
    directory = Path(directory)
    summary = json.loads((directory / "summary.json").read_text())
    resolved = tomllib.loads((directory / "resolved_case.toml").read_text())
    return summary, resolved, pd.read_csv(directory / "history.csv")
