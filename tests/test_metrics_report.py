"""The calibrated metrics as the report shows them, on synthetic run directories."""

from __future__ import annotations

import math

import pandas as pd
from test_report import synthetic_pair

from verification import report


def test_the_check_table_carries_the_sampling_floors(tmp_path):
    """Homogeneous compression written exactly (SPH a scaled lattice, FEM a P2 rectangle,
    one uniform eqps): the eqps check reads 0 at its floor 0 (rel_l2 at particles, 1e-9);
    the outline check's floor is the same lattice's outline, so it equals the measured
    Hausdorff (1e-9 spacings) and the check is not attributed to SPH. The page prints the
    floors; the tables hold the mean and p95 distances, the grid norm, the force norms."""
    root = tmp_path / "runs"
    synthetic_pair(root, (1.0, 1.0))
    checks = {c.name: c for c in report.build(root, tmp_path / "reports")}
    eqps = checks["[default] eqps field SPH vs FEM, worst snapshot"]
    assert eqps.measured < 1e-9 and eqps.sampling_floor < 1e-9
    outline = checks["[default] outline, final snapshot"]
    assert math.isfinite(outline.sampling_floor)
    assert abs(outline.measured - outline.sampling_floor) < 1e-9
    assert outline.attribution == "not distinguishable from the reference's own error"
    assert "sampling floor" in outline.note and "p95" in outline.note
    # the bulge check's floor is the markers' one: the FEM displacement through the SPH
    # marker fit against the exact value (max over the snapshots, / h0)
    bulge = checks["[default] bulge SPH - FEM"]
    markers = pd.read_csv(tmp_path / "reports" / "homogeneous_compression" / "markers.csv")
    assert bulge.sampling_floor == markers["marker_floor_max_abs_h0"].max()
    out = tmp_path / "reports" / "homogeneous_compression"
    assert "<th>sampling floor</th>" in (out / "index.html").read_text()
    fields = pd.read_csv(out / "fields.csv")
    for column in ("eqps_floor", "eqps_grid_rel_l2", "eqps_grid_floor", "p95_distance_spacings",
                   "hausdorff_floor_spacings"):
        assert fields[column].notna().all(), column
    force = pd.read_csv(out / "force.csv")
    assert {"impulse_max_abs", "impulse_rel_l2", "sampled_rel_l2"} <= set(force.columns)
