"""Compilation is announced and reported apart from the run's wall time; every entry point
shares the project's numba cache."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from numba import njit
from numba.core import event

from verification.case import load_case
from verification.harness import COMPILING, CompileListener
from verification.rundir import RunWriter

ROOT = Path(__file__).resolve().parent.parent


def test_compile_listener_times_outermost_spans_and_announces_once(tmp_path, capsys):
    """A fresh kernel that calls another compiles both, nested: one span timed, one
    announcement, and the summary's wall_time_s + compile_s is the writer's whole time."""
    case = load_case("homogeneous_compression")
    writer = RunWriter(tmp_path / "run", "fem", case.resolved_toml(), quiet=False)
    started = writer.started

    @njit
    def inner(x):
        return 2.0 * x

    @njit
    def outer(x):
        return inner(x) + 1.0

    listener = CompileListener(writer)
    with event.install_recorder("numba:compile") as recorded, listener.installed():
        before = time.perf_counter()
        assert outer(1.0) == 3.0
        spent = time.perf_counter() - before
        outer(2.0)  # compiled already: no event
    starts = [e for e in recorded.buffer if e[1].is_start]
    assert len(starts) == 2, "the test needs a nested compilation"
    assert listener.spans == 1
    assert 0.0 < listener.seconds <= spent
    assert writer.compile_s == listener.seconds
    assert capsys.readouterr().err.count(COMPILING) == 1
    assert (tmp_path / "run" / "log.txt").read_text().count(COMPILING) == 1
    time.sleep(0.05)
    at_least = time.time() - started
    summary = writer.finish("completed")
    at_most = time.time() - started
    assert summary["compile_s"] == listener.seconds
    assert at_least <= summary["wall_time_s"] + summary["compile_s"] <= at_most
    assert summary["wall_time_s"] > 0.04
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert saved["compile_s"] == summary["compile_s"]


def test_compile_time_survives_a_resume(tmp_path):
    case = load_case("homogeneous_compression")
    out = tmp_path / "run"
    writer = RunWriter(out, "fem", case.resolved_toml(), quiet=True, checkpoint_interval_s=0)
    writer.compile_s = 3.0
    writer.save_checkpoint(dict(step=1))
    resumed = RunWriter(out, "fem", case.resolved_toml(), quiet=True, resume=True)
    resumed.compile_s = 0.5
    summary = resumed.finish("completed")
    assert summary["compile_s"] == pytest.approx(3.5)


def test_numba_cache_is_the_projects_unless_set(tmp_path):
    """`python -m verification` and pytest use $XDG_CACHE_HOME/sph-fem-workbench/numba; a
    NUMBA_CACHE_DIR given is kept."""
    probe = "import verification, numba; print(numba.config.CACHE_DIR)"
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(XDG_CACHE_HOME=str(tmp_path / "cache"), PYTHONPATH=str(ROOT))
    default = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                             text=True, check=True)
    assert default.stdout.strip() == str(tmp_path / "cache" / "sph-fem-workbench" / "numba")
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "mine")
    given = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                           text=True, check=True)
    assert given.stdout.strip() == str(tmp_path / "mine")
