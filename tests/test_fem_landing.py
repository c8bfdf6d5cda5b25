"""FEM reference with dies that start apart: the gap closes without load, then the homogeneous
block follows the exact path for the net stroke (stroke minus both gaps)."""

import sys
from pathlib import Path

import numpy as np
import pytest

import fem_reference
from fem_reference.landing import Outline, landing
from verification.case import load_case

sys.path.insert(0, str(Path(__file__).parent))
from exact import homogeneous_compression  # noqa: E402
from fem_run import run_forming  # noqa: E402

H0 = 0.02  # the shipped block's height and width (m)


def gapped(upper: float, lower: float, reduction: float, mesh_size=4e-3):
    """The shipped homogeneous block with its dies moved out by `upper` and `lower` (m), on a
    coarse mesh, to `reduction` (stroke / h0, the gaps included)."""
    top, bottom = 0.5 * H0 + upper, -0.5 * H0 - lower
    return load_case("homogeneous_compression", [
        f"dies.upper.profile=[[-0.04, {top!r}], [0.04, {top!r}]]",
        f"dies.lower.profile=[[-0.04, {bottom!r}], [0.04, {bottom!r}]]",
        f"fem.mesh_size={mesh_size!r}", f"loading.reduction={reduction!r}",
        f"loading.snapshots=[{reduction!r}]"])


def test_gap_closes_without_load_then_the_exact_path(tmp_path):
    """Dies 0.5 mm away each: the rows before the landing carry exactly zero force and strain
    (height unchanged); the landing at stroke = both gaps (to round-off, 1e-12 relative);
    after it force and eqps_max within 0.5 %, area within 0.1 % of the exact path at the net
    reduction (relative, max over rows), as the shipped test asks of dies in contact on the
    shipped mesh."""
    gap = 0.5e-3
    case = gapped(gap, gap, 0.2, mesh_size=2e-3)
    forming, writer, extras = run_forming(tmp_path, case)
    load = case.problem()["loading"]
    assert extras["landing_reduction"] == pytest.approx(2 * gap / H0, rel=1e-12)
    r = np.array([row["reduction"] for row in writer.rows])
    before = r <= extras["landing_reduction"] + 1e-12
    assert before.sum() >= 3 and r[-1] == pytest.approx(0.2, abs=1e-12)
    for row in np.array(writer.rows)[before]:
        assert row["force"] == 0.0 and row["external_work"] == 0.0
        assert row["height"] == pytest.approx(H0, rel=1e-12)
        assert row["eqps_max"] == 0.0
    rows = np.array(writer.rows)[~before]
    net = r[~before] - 2 * gap / H0
    ex = homogeneous_compression(load_material(case), H0, load["width0"], net)
    force = np.array([row["force"] for row in rows])
    eqps = np.array([row["eqps_max"] for row in rows])
    area = np.array([row["area"] for row in rows])
    assert np.abs(force / ex["force"] - 1).max() <= 5e-3
    assert np.abs(eqps / ex["eqps"] - 1).max() <= 5e-3
    assert np.abs(area / (ex["width"] * H0 * (1 - net)) - 1).max() <= 1e-3
    assert extras["cutbacks"] == 0


def load_material(case):
    return case.problem()["workpiece"]["material"]


def test_one_sided_gap_shifts_the_body_rigidly(tmp_path):
    """Upper die in contact, lower 0.6 mm away: both dies close at 5 m/s, so the body is carried
    down by half the gap (0.3 mm) while the dies close it (shift to 1e-9 relative); the marker
    on the block's top face moves with it (to 1e-9 m) and no force is carried up to there."""
    case = gapped(0.0, 0.6e-3, 0.05)
    forming, writer, extras = run_forming(tmp_path, case)
    assert extras["landing_reduction"] == pytest.approx(0.6e-3 / H0, rel=1e-9)
    assert extras["landing_shift"] == pytest.approx(-0.3e-3, rel=1e-9)
    r = np.array([row["reduction"] for row in writer.rows])
    k = int(np.flatnonzero(r <= extras["landing_reduction"] + 1e-12)[-1])
    assert writer.rows[k]["force"] == 0.0 and writer.rows[k + 1]["force"] > 0.0
    top = writer.marker_rows[3 * k + 2]  # marker 2 = (0, h0 / 2) at row k
    assert top[4] == pytest.approx(0.5 * H0 - 0.3e-3, abs=1e-9)


@pytest.mark.parametrize("spacings", [0.1, 0.4, 0.8])
def test_landed_block_is_uniform_and_exact(tmp_path, spacings):
    """The landing test of the SPH, for the FEM: dies 0.1, 0.4 and 0.8 SPH spacings away, the
    block pressed to 10 % net reduction. After both dies touch: eqps uniform (std / mean of the
    volume-weighted quadrature values <= 1 %), its mean within 1 % of the exact material-point
    value for the net compression, and the force within 2 % of the exact path at every row
    (relative, max over rows)."""
    dx = load_case("homogeneous_compression").problem()["sph"]["spacing"]
    gap = spacings * dx
    net_target = 0.1
    case = gapped(gap, gap, net_target + 2 * gap / H0)
    forming, writer, extras = run_forming(tmp_path, case)
    model = forming.s.model
    w, e = model.w, model.state.eqps
    mean = float((w * e).sum() / w.sum())
    std = float(np.sqrt((w * (e - mean) ** 2).sum() / w.sum()))
    exact = homogeneous_compression(load_material(case), H0, H0, [net_target])
    assert std / mean <= 0.01
    assert mean == pytest.approx(exact["eqps"][-1], rel=0.01)
    r = np.array([row["reduction"] for row in writer.rows])
    after = r > extras["landing_reduction"] + 1e-12
    net = r[after] - 2 * gap / H0
    ex = homogeneous_compression(load_material(case), H0, H0, net)
    force = np.array([row["force"] for row in np.array(writer.rows)[after]])
    assert np.abs(force / ex["force"] - 1).max() <= 0.02


def test_landing_geometry_and_refusal():
    """The landing of a flat die over a disk's polygon is its top gap (to round-off); dies that
    cannot both reach the body by the target reduction are refused naming
    loading.reduction."""
    theta = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    disk = np.column_stack([np.cos(theta), np.sin(theta)]) * 0.01
    dies = [dict(name="up", side="above", surface=[[-0.02, 0.0102], [0.02, 0.0102]],
                 velocity=[0.0, -1.0]),
            dict(name="down", side="below", surface=[[-0.02, -0.0101], [0.02, -0.0101]],
                 velocity=[0.0, 1.0])]
    found = landing(Outline.polygon(disk), dies, 0.02, 2.0, 0.5)
    assert found.reduction * 0.02 == pytest.approx(0.3e-3, rel=1e-9)
    assert found.shift == pytest.approx(0.05e-3, rel=1e-6)
    assert landing(Outline.polygon(disk), dies, 0.02, 2.0, 0.01) is None
    problem = gapped(0.5e-3, 0.5e-3, 0.2).problem()
    problem["loading"]["reduction"] = 0.04
    with pytest.raises(fem_reference.InputError) as err:
        fem_reference.check(problem)
    assert err.value.key == "loading.reduction"
