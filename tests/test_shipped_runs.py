"""Shipped FEM runs (verification/shipped.py): a sweep copies a shipped run only where its key
(code, packages, threads, case) names it, and the copy reads back as the run it came from."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from verification import metrics, runner, shipped
from verification.runner import RunSpec, code_version

SPEC = RunSpec("homogeneous_compression", "fem", ("fem.mesh_size=0.004",), "coarse", "coarse")


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """One small FEM run made by a sweep, and its shipped copy."""
    root = tmp_path_factory.mktemp("made")
    result = runner.run_all([SPEC], root, progress=False)[SPEC]
    ship_root = tmp_path_factory.mktemp("shipped")
    run_dir = Path(result["directory"])
    shipped.pack(run_dir, shipped.shipped_folder(run_dir, ship_root))
    return run_dir, ship_root


def test_a_sweep_copies_the_shipped_run_of_its_key_and_reads_it_back(made, tmp_path):
    """The second sweep makes nothing: its folder is the shipped copy (seeded_from set), with
    the same history and the same eqps field to single precision (relative 1e-6, max-norm)."""
    run_dir, ship_root = made
    result = runner.run_all([SPEC], tmp_path, progress=False, shipped=ship_root)[SPEC]
    copy = Path(result["directory"])
    assert copy.name == run_dir.name and copy.parent.parent.parent == tmp_path
    summary = json.loads((copy / "summary.json").read_text())
    assert summary["status"] == "completed" and shipped.SEEDED_KEY in summary
    assert not (copy / "log.txt").exists()  # no run process wrote into it
    a, b = metrics.Run(run_dir), metrics.Run(copy)
    assert a.history.equals(b.history)
    for snap in a.summary["snapshots"]:
        ra, ma = a.snapshot(snap["reduction"])
        rb, mb = b.snapshot(snap["reduction"])
        assert ra == rb and mb.points.shape == ma.points.shape
        ea, eb = ma.point_data["eqps"], mb.point_data["eqps"]
        assert np.abs(eb - ea).max() <= 1e-6 * max(np.abs(ea).max(), 1e-30)
        assert mb.point_data["displacement"].shape == ma.point_data["displacement"].shape


def test_another_key_is_made_here(made, tmp_path):
    """A case edited by one override (a coarser mesh) has another key: no shipped run names
    it, so the sweep makes it (its own log), and --fresh-fem (shipped=None) makes even the
    shipped key."""
    _, ship_root = made
    other = RunSpec(SPEC.case, "fem", SPEC.sets + ("fem.mesh_size=0.005",), "coarse",
                    "coarse")
    result = runner.run_all([other], tmp_path / "a", progress=False, shipped=ship_root)[other]
    assert shipped.SEEDED_KEY not in json.loads(
        (Path(result["directory"]) / "summary.json").read_text())
    fresh = runner.run_all([SPEC], tmp_path / "b", progress=False, shipped=None)[SPEC]
    assert (Path(fresh["directory"]) / "log.txt").exists()


def test_seed_never_replaces_a_run_made_here(made, tmp_path):
    """A folder with a summary, or with any file a run began to write, is left as it is; an
    empty one is seeded."""
    run_dir, ship_root = made
    here = tmp_path / run_dir.parent.parent.name / "fem" / run_dir.name
    here.mkdir(parents=True)
    (here / "summary.json").write_text(json.dumps(dict(status="failed", reason="mine")))
    assert not shipped.seed(here, ship_root)
    assert json.loads((here / "summary.json").read_text())["reason"] == "mine"
    begun = tmp_path / "b" / run_dir.parent.parent.name / "fem" / run_dir.name
    begun.mkdir(parents=True)
    (begun / "log.txt").write_text("started\n")
    assert not shipped.seed(begun, ship_root) and not (begun / "summary.json").exists()
    empty = tmp_path / "c" / run_dir.parent.parent.name / "fem" / run_dir.name
    empty.mkdir(parents=True)
    assert shipped.seed(empty, ship_root) and (empty / "summary.json").exists()


def test_only_completed_fem_runs_are_shipped(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "summary.json").write_text(json.dumps(dict(solver="fem",
                                                                  status="failed")))
    with pytest.raises(ValueError, match="only a completed FEM run"):
        shipped.pack(tmp_path / "run", tmp_path / "out")


def test_the_shipped_runs_are_complete_and_of_one_fem_code_version():
    """Every shipped run is a completed FEM run whose snapshot files are all there, and all
    were made by one FEM code version. Where that is not the current one, no sweep can match
    them (its key hashes the code): verify makes the FEM runs and `python -m verification
    ship` after it replaces them."""
    folders = sorted(shipped.SHIPPED_DIR.glob("*/fem/*"))
    assert folders, "no shipped FEM runs"
    versions = set()
    for folder in folders:
        summary = json.loads((folder / "summary.json").read_text())
        assert summary["solver"] == "fem" and summary["status"] == "completed", folder
        assert all((folder / s["file"]).is_file() for s in summary["snapshots"]), folder
        versions.add(summary["code_version"])
    assert len(versions) == 1
    if versions != {code_version("fem")}:
        pytest.xfail(f"shipped runs are of FEM code {versions}, the current one is "
                     f"{code_version('fem')}: verify makes the FEM runs until they are shipped "
                     "again")
