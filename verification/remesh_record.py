"""What a FEM run's remeshes did to it, read from its own folder: the force and the eqps
integral across each remesh (`remesh_log.csv`) and the folds that the remesh's fallback
closed instead of self-contact (`summary.json`). A reference that remeshes is only as good
as each remesh, so the report shows these beside the comparison."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

# Relative change across one remesh, at the same die positions, that a remesh may cost the
# reference: the die force and the integral of eqps over the body.
FORCE_ACROSS_REMESH = 0.01
EQPS_INTEGRAL_ACROSS_REMESH = 0.005
LOG_FILE = "remesh_log.csv"


def relative_change(before: pd.Series, after: pd.Series) -> np.ndarray:
    """|after / before - 1| per remesh; nan where `before` is 0 (nothing to lose yet)."""
    b = before.to_numpy(float)
    a = after.to_numpy(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(b != 0.0, np.abs(a / b - 1.0), np.nan)


def largest(values: np.ndarray) -> float:
    """The largest finite value; 0 for none (no remesh changed anything measurable)."""
    finite = values[np.isfinite(values)]
    return float(finite.max()) if len(finite) else 0.0


def read_log(directory: Path) -> pd.DataFrame | None:
    path = Path(directory) / LOG_FILE
    return pd.read_csv(path) if path.is_file() else None


def jumps(log: pd.DataFrame | None) -> tuple[float, float]:
    """The largest relative force and eqps-integral change across a remesh in `log`; inf
    for both where the log is missing, so a remeshed run without one cannot pass."""
    if log is None:
        return math.inf, math.inf
    return (largest(relative_change(log["force_before"], log["force_after"])),
            largest(relative_change(log["eqps_integral_before"], log["eqps_integral_after"])))


def laps(summary: dict) -> tuple[int, float]:
    """How many folds the remeshes closed and the area they dropped or filled (m^2)."""
    events = [e for entry in summary.get("remesh_log") or [] for e in entry.get("lap_events", [])]
    count = int(summary.get("laps_closed", len(events)))
    return count, float(sum(abs(e.get("area_added", 0.0)) for e in events))


def record_row(label: str, summary: dict, directory: Path) -> dict:
    """One FEM run's remesh record: a row of the report's table."""
    force, eqps = jumps(read_log(directory))
    count, area = laps(summary)
    contact = summary.get("self_contact") or {}
    return dict(run=label, remeshes=int(summary.get("remeshes", 0)),
                at_fixed_dies=int(summary.get("remeshes_at_fixed_dies", 0)),
                force_change_max=force, eqps_integral_change_max=eqps, laps_closed=count,
                lap_area_m2=area, self_contact_increments=int(contact.get("increments", 0)),
                self_contact_on=bool(contact.get("on", False)))
