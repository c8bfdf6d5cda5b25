"""Bitwise regression of the FEM reference: the 2 mm disk to 50 % and the coarse (2 mm) die
forging to 70 %, rerun on one thread, give the stored history, markers and summary to the
last bit, and the same run log (time stamps aside).

This is not an accuracy test (test_fem_disk, test_fem_remesh and the verify tests judge the
physics): it guards refactors that must not change a number. The stored data under
tests/regression/ are tied to the pinned environment (the venv's numpy, scipy, numba,
scikit-fem, gmsh and MKL builds, and an x86-64 CPU): a library update may move the last bits
without any change of the code. A run is repeatable only on one thread (PARDISO's round-off
depends on its thread count), so each run is made in a subprocess with FEM_NUM_THREADS=1.

After a change that is meant to change the numbers (or a new pinned environment), check the
difference, then regenerate the data from the repository root with

    PYTHONPATH=$PWD python tests/test_fem_regression.py [disk] [forging]
"""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "regression"

# name -> (case, fem.mesh_size, stored data): the disk at 2 mm, the forging at its coarse rung
# ([compare] coarse_factor 2 x its 1 mm mesh_size, as verification.studies sets it)
RUNS = {"disk": ("disk_compression", "2e-3", "fem_disk_2mm"),
        "forging": ("die_forging", "0.002", "fem_forging_2mm")}

# summary keys that are wall time, host, code identity or the harness's, not results (a
# check compares the keys the stored summary has)
VOLATILE = {"wall_time_s", "git_commit", "pid", "host", "heartbeat", "code_version",
            "physics_steps", "versions", "snapshots", "compile_s", "overrides"}


def run_case(name: str, out: Path) -> Path:
    """Run `name` (RUNS) with the FEM on one thread into `out`; returns the run directory."""
    case, size, _ = RUNS[name]
    env = dict(os.environ, FEM_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "verification", "run", case, "--solver", "fem",
           "--set", f"fem.mesh_size={size}", "--out", str(out), "--quiet"]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    assert done.returncode == 0, f"{' '.join(cmd)} failed:\n{done.stdout}\n{done.stderr}"
    return out


def stable_summary(directory: Path) -> dict:
    """The summary's results: no timings, host or commit (the remesh log's wall_s dropped)."""
    summary = json.loads((directory / "summary.json").read_text())
    kept = {k: v for k, v in summary.items() if k not in VOLATILE}
    for entry in kept.get("remesh_log", []):
        entry.pop("wall_s", None)
    return kept


def stable_log(directory: Path) -> list:
    """The solver's lines of the run log ("fem: ..."), without their time stamps and the
    closing wall time (the harness's own lines, e.g. about compilation, are left out)."""
    lines = (directory / "log.txt").read_text().splitlines()
    lines = [re.sub(r"^\[ *[0-9.]+ s\] ", "", line) for line in lines]
    return [re.sub(r"(remeshes), [0-9.]+ s$", r"\1", line) for line in lines
            if line.startswith("fem: ")]


def read_columns(path: Path) -> dict:
    """A CSV file as {column: float array} (written with repr precision, so read exactly)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    return {name: np.array([float(r[i]) for r in body]) for i, name in enumerate(header)}


def relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    scale = np.maximum(np.maximum(np.abs(a), np.abs(b)), 1e-300)
    return float((np.abs(a - b) / scale).max())


def assert_bitwise(new: Path, stored: Path):
    failures = []
    for name in ("history.csv", "markers.csv"):
        a, b = read_columns(new / name), read_columns(stored / name)
        assert list(a) == list(b), f"{name}: columns {list(a)} != stored {list(b)}"
        for column in b:
            if len(a[column]) != len(b[column]):
                failures.append(f"{name}:{column}: {len(a[column])} rows, stored "
                                f"{len(b[column])}")
            elif not np.array_equal(a[column], b[column]):
                failures.append(f"{name}:{column}: max relative difference "
                                f"{relative_difference(a[column], b[column]):.3g}")
    summary = stable_summary(new)
    expected = json.loads((stored / "summary.json").read_text())
    for key in sorted(expected):
        if summary.get(key) != expected.get(key):
            failures.append(f"summary.json:{key}: {summary.get(key)!r:.200} != stored "
                            f"{expected.get(key)!r:.200}")
    log, expected_log = stable_log(new), (stored / "log.txt").read_text().splitlines()
    if log != expected_log:
        pairs = zip(log, expected_log, strict=False)  # the shorter one's length
        at = next((i for i, (a, b) in enumerate(pairs) if a != b),
                  min(len(log), len(expected_log)))
        failures.append(f"log.txt: first difference at line {at + 1} of {len(expected_log)}")
    assert not failures, "not the stored run to the bit:\n" + "\n".join(failures)


def test_disk_2mm_is_bitwise_the_stored_run(tmp_path):
    """The 2 mm disk to 50 % (56 increments, no remesh, about 20 s)."""
    assert_bitwise(run_case("disk", tmp_path / "disk"), DATA / RUNS["disk"][2])


@pytest.mark.slow
def test_coarse_forging_is_bitwise_the_stored_run(tmp_path):
    """The die forging at its coarse rung (2 mm) to 70 %, through its remeshes (minutes)."""
    assert_bitwise(run_case("forging", tmp_path / "forging"), DATA / RUNS["forging"][2])


def regenerate(names):
    import shutil
    import tempfile

    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            run = run_case(name, Path(tmp) / name)
            target = DATA / RUNS[name][2]
            target.mkdir(parents=True, exist_ok=True)
            for f in ("history.csv", "markers.csv"):
                shutil.copyfile(run / f, target / f)
            (target / "summary.json").write_text(
                json.dumps(stable_summary(run), indent=1, sort_keys=True) + "\n")
            (target / "log.txt").write_text("\n".join(stable_log(run)) + "\n")
            print(f"wrote {target}")


if __name__ == "__main__":
    regenerate(sys.argv[1:] or list(RUNS))
