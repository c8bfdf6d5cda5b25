"""FEM stop conditions (issue 8, item 3), each triggered by a case built for it and run through
the command line: exit 3, the diagnosis printed and in summary.json (status "failed"), naming
increment, reduction, element or node and the quantity, and no history row at or after the
failure. (Newton failure after the last cutback: tests/test_reliability.py.)"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

import fem_reference
from verification.case import load_case

ROOT = Path(__file__).resolve().parent.parent


def run_fem(case: str, out: Path, overrides: list[str]):
    args = [a for s in overrides for a in ("--set", s)]
    return subprocess.run([sys.executable, "-m", "verification", "run", case, "--solver", "fem",
                           "--quiet", "--out", str(out), *args], cwd=ROOT, capture_output=True,
                          text=True)


def failed_run(done, out: Path):
    """Exit 3, status "failed", the printed diagnosis = summary's reason; (reason, history)."""
    assert done.returncode == 3, done.stdout + done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed"
    reason = summary["reason"]
    assert reason and reason in done.stderr
    return reason, pd.read_csv(out / "history.csv")


def failure_reduction(reason: str) -> float:
    match = re.search(r"increment (\d+), reduction ([0-9.]+)", reason)
    assert match, reason
    return float(match.group(2))


def initial_min_angle(case: str, overrides: list[str]) -> float:
    """Smallest interior angle (deg) of the initial mesh's vertex triangles."""
    m = fem_reference.mesh(load_case(case, overrides).problem())
    p = m.p.T[m.t.T]  # (E, 3, 2)
    angles = []
    for i in range(3):
        a, b = p[:, (i + 1) % 3] - p[:, i], p[:, (i + 2) % 3] - p[:, i]
        cos = (a * b).sum(1) / (np.hypot(*a.T) * np.hypot(*b.T))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return float(np.min(angles))


def test_penetration_beyond_the_limit_stops_the_run(tmp_path):
    """A contact penalty of 1e-3 E/h lets the dies sink ~ sigma_y / (1e-3 E) ~ 0.5 h into the
    block: the run stops at the first increment whose penetration exceeds fem.max_penetration
    (5 % of the element size) and names the node and the penetration; every row written
    stays within the limit and precedes the failure."""
    out = tmp_path / "run"
    done = run_fem("homogeneous_compression", out, [
        "fem.mesh_size=4e-3", "fem.contact_penalty=1e-3", "loading.reduction=0.2",
        "loading.snapshots=[0.2]"])
    reason, history = failed_run(done, out)
    assert "penetrates a die" in reason and "max_penetration" in reason
    assert re.search(r"node \d+ ", reason) and "element sizes" in reason
    measured = float(re.search(r"= ([0-9.eE+-]+) element sizes", reason).group(1))
    assert measured > 0.05
    r_fail = failure_reduction(reason)
    assert (history["reduction"] < r_fail - 1e-12).all()
    assert (history["penetration_ratio"] <= 0.05).all()
    assert len(history) >= 1


def test_element_angle_below_the_threshold_stops_the_run(tmp_path):
    """fem.min_angle set 10 degrees below the initial mesh's smallest angle, remeshing off:
    the block
    squashes until an element's smallest angle crosses it; the run stops there, naming the
    element and its angle, after rows that all stayed above the threshold (so the deformation,
    not the initial mesh, tripped it)."""
    base = ["fem.mesh_size=4e-3"]
    threshold = initial_min_angle("homogeneous_compression", base) - 10.0
    out = tmp_path / "run"
    done = run_fem("homogeneous_compression", out, base + [
        f"fem.min_angle={threshold:.6g}", f"fem.remesh_min_angle={threshold:.6g}",
        "fem.max_remeshes=0"])
    reason, history = failed_run(done, out)
    match = re.search(r"element (\d+) has a smallest angle of ([0-9.]+) deg < fem.min_angle",
                      reason)
    assert match, reason
    assert float(match.group(2)) < threshold
    r_fail = failure_reduction(reason)
    assert 0.0 < r_fail < 0.5
    assert len(history) >= 3  # it got going before the mesh degraded
    assert (history["reduction"] < r_fail - 1e-12).all()
    assert (history["min_angle_deg"] >= threshold).all()


def test_element_folding_below_the_jacobian_ratio_stops_the_run(tmp_path):
    """The disk's contact elements distort (min/mean J over an element drops from 1 to ~0.9
    in the first percent): fem.min_jacobian_ratio = 0.95 stops the run at the increment that
    crosses it (remeshing off), naming the element, its position and the ratio; no row
    after."""
    out = tmp_path / "run"
    done = run_fem("disk_compression", out, [
        "fem.mesh_size=4e-3", "fem.min_jacobian_ratio=0.95",
        "fem.remesh_min_jacobian_ratio=0.95", "fem.max_remeshes=0", "loading.reduction=0.1",
        "loading.snapshots=[0.1]"])
    reason, history = failed_run(done, out)
    match = re.search(r"element (\d+) at \(.*\) m has a Jacobian ratio min/mean J = "
                      r"([0-9.eE+-]+) < fem.min_jacobian_ratio", reason)
    assert match, reason
    assert float(match.group(2)) < 0.95
    r_fail = failure_reduction(reason)
    assert (history["reduction"] < r_fail - 1e-12).all()
    assert (history["jacobian_ratio_min"] >= 0.95).all()
