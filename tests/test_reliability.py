"""Reliability: reproducible numbers, interrupted runs resumed exactly, instabilities stopped
with a diagnosis and no row after the failure."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import meshio
import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parent.parent
COARSE = {"sph": ["sph.spacing=2e-3"], "fem": ["fem.mesh_size=4e-3"]}


def cli(*args, env=None, **kw):
    return subprocess.run([sys.executable, "-m", "verification", *args], cwd=ROOT,
                          capture_output=True, text=True, env=env, **kw)


def sets(solver, extra=()):
    return [a for s in COARSE[solver] + list(extra) for a in ("--set", s)]


def fields(directory):
    out = {}
    for vtu in sorted((directory / "fields").glob("*.vtu")):
        mesh = meshio.read(vtu)
        out[vtu.name] = (mesh.points, {k: v for k, v in mesh.point_data.items()})
    return out


def assert_same_outputs(a: Path, b: Path):
    ha, hb = (a / "history.csv").read_text(), (b / "history.csv").read_text()
    assert ha == hb, "history differs"
    fa, fb = fields(a), fields(b)
    assert fa.keys() == fb.keys()
    for name in fa:
        assert np.array_equal(fa[name][0], fb[name][0]), name
        for key in fa[name][1]:
            assert np.array_equal(fa[name][1][key], fb[name][1][key]), (name, key)


@pytest.mark.parametrize("solver", ["sph", "fem"])
def test_same_case_same_numbers(solver, tmp_path):
    """Same case, code and thread count: bit-for-bit the same history and fields."""
    for name in ("a", "b"):
        done = cli("run", "homogeneous_compression", "--solver", solver, "--quiet",
                   "--out", str(tmp_path / name), *sets(solver))
        assert done.returncode == 0, done.stderr
    assert_same_outputs(tmp_path / "a", tmp_path / "b")
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    for key in ("versions", "git_commit", "threads", "code_version"):
        assert key in summary
    assert (tmp_path / "a" / "resolved_case.toml").exists()


# The FEM's homogeneous run is too short to be killed part way: its SIGKILL test uses a longer
# disk run (test_fem_sigkill_then_resume_equals_uninterrupted below).
@pytest.mark.parametrize("solver", ["sph"])
def test_sigkill_then_resume_equals_uninterrupted(solver, tmp_path):
    """Killed part way with SIGKILL, then --resume: the same history and fields, bit for bit
    (same thread count)."""
    case = ["homogeneous_compression", "--solver", solver, "--quiet"]
    whole = cli("run", *case, "--out", str(tmp_path / "whole"), *sets(solver))
    assert whole.returncode == 0, whole.stderr
    env = dict(os.environ, WORKBENCH_CHECKPOINT_S="0")
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "verification", "run", *case, "--out",
                             str(out), *sets(solver, ["loading.reduction=0.5"])], cwd=ROOT,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline:
        if (out / "checkpoint.npz").exists() and (out / "history.csv").exists():
            rows = len(pd.read_csv(out / "history.csv"))
            if rows >= 5:
                break
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed: make it longer"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert json.loads((out / "summary.json").read_text())["status"] == "running"
    resumed = cli("run", *case, "--out", str(out), "--resume", *sets(solver))
    assert resumed.returncode == 0, resumed.stderr
    assert_same_outputs(tmp_path / "whole", out)


# ---------------------------------------------------------------- FEM
def test_fem_sigkill_then_resume_equals_uninterrupted(tmp_path):
    """FEM disk (4 mm mesh, to 20 %, checkpoint after every increment) killed with SIGKILL
    after 5 history rows, then --resume: history.csv equal as text and every VTU field equal
    element for element (bit for bit: single-threaded numpy and SuperLU, same order)."""
    case = ["disk_compression", "--solver", "fem", "--quiet"]
    extra = sets("fem", ["loading.reduction=0.2", "loading.snapshots=[0.1, 0.2]"])
    whole = cli("run", *case, "--out", str(tmp_path / "whole"), *extra)
    assert whole.returncode == 0, whole.stderr
    env = dict(os.environ, WORKBENCH_CHECKPOINT_S="0")
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "verification", "run", *case, "--out",
                             str(out), *extra], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline:
        if (out / "checkpoint.npz").exists() and (out / "history.csv").exists():
            if len(pd.read_csv(out / "history.csv")) >= 5:
                break
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed: make it longer"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    resumed = cli("run", *case, "--out", str(out), "--resume", *extra)
    assert resumed.returncode == 0, resumed.stderr
    assert "fem: resumed at reduction" in (out / "log.txt").read_text()
    assert_same_outputs(tmp_path / "whole", out)


def test_fem_newton_failure_through_the_command_line(tmp_path):
    """Newton failure after the last cutback: exit 3, the diagnosis printed and in
    summary.json (status "failed", increment and reduction named), no history row after the
    last converged one."""
    out = tmp_path / "run"
    done = cli("run", "homogeneous_compression", "--solver", "fem", "--quiet", "--out", str(out),
               *sets("fem", ["fem.increment=0.1", "fem.max_increment=0.1",
                             "fem.max_cutbacks=0", "fem.newton_max_iter=2"]))
    assert done.returncode == 3, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed"
    assert "increment 1" in summary["reason"] and "reduction" in summary["reason"]
    assert summary["reason"] in done.stderr
    history = pd.read_csv(out / "history.csv")
    assert history["reduction"].tolist() == [0.0]
