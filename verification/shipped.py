"""FEM runs of the shipped cases' sweep, shipped as data so that `make verify` does not spend
its time re-making them.

A sweep's run folder is named by the hash of its solver, code version, package versions,
thread settings and resolved case (`runner.RunSpec.key`). `verification/shipped_runs/` holds
finished FEM run folders under the same names, in the compact form of the shipped reference
(history, markers, resolved case, summary, remesh log, snapshots as single-precision npz).
Before a sweep starts a FEM run, it copies the shipped folder of the same name into the run
cache instead (`seed`): the same code, packages, threads and case made it, so it is the run
the sweep would make. Any other key (an edited case, other code or another machine's thread
count) finds no shipped folder and runs the FEM; `verify --fresh-fem` always does.

    python -m verification ship        # replace the shipped runs by the FEM runs of the last
                                       # full verify (runs/verify/index.json)
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from . import metrics, reference

SHIPPED_DIR = Path(__file__).with_name("shipped_runs")
# The small files of a run folder that the report reads (log.txt stays in the run folder).
FILES = ("history.csv", "markers.csv", "resolved_case.toml", "remesh_log.csv")
# The label of a seeded run's origin in its summary.json.
SEEDED_KEY = "seeded_from"


def shipped_folder(run_dir: Path, root: Path | None = None) -> Path:
    """Where the shipped copy of the sweep run folder `run_dir` (root/case/solver/name) is."""
    run_dir = Path(run_dir)
    return Path(root or SHIPPED_DIR) / run_dir.parent.parent.name / run_dir.parent.name / \
        run_dir.name


def pack(run_dir: Path, dest: Path) -> Path:
    """Write the completed FEM run folder `run_dir` in compact form to `dest` (replaced
    whole): its small files, every snapshot as npz, the summary without process keys."""
    run = metrics.Run(Path(run_dir))
    summary = run.summary
    if summary.get("solver") != "fem" or summary.get("status") != "completed":
        raise ValueError(f"{run_dir}: only a completed FEM run is shipped (this one: "
                         f"{summary.get('solver')}, {summary.get('status')!r})")
    return reference.write_compact(run, Path(dest), FILES, lambda snap: True, {})


def seed(run_dir: Path, root: Path | None = None) -> bool:
    """Copy the shipped run of the same name into the sweep folder `run_dir` when that is
    missing or empty; True when it did. A folder holding anything (a run made or begun here)
    is left alone."""
    run_dir = Path(run_dir)
    source = shipped_folder(run_dir, root)
    if run_dir.exists() and any(run_dir.iterdir()):
        return False
    if not (source / "summary.json").exists():
        return False
    tmp = run_dir.with_name(f".{run_dir.name}.seed")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(source, tmp)
    summary = json.loads((tmp / "summary.json").read_text())
    summary[SEEDED_KEY] = str(source)
    (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if run_dir.exists():  # an empty folder: a run that never wrote anything
        run_dir.rmdir()
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    os.replace(tmp, run_dir)
    return True


def ship(index: Path, root: Path | None = None) -> list[Path]:
    """Replace the shipped runs by the completed FEM runs of the sweep index `index`; returns
    the shipped folders. The index must be a full sweep's: a shipped run it does not name is
    removed (it can no longer be any sweep's run)."""
    root = Path(root or SHIPPED_DIR)
    entries = json.loads(Path(index).read_text())
    runs = {Path(e["directory"]) for e in entries if e["solver"] == "fem"
            and e.get("status") == "completed"}
    if not runs:
        raise ValueError(f"{index}: no completed FEM run to ship")
    out = [pack(d, shipped_folder(d, root)) for d in sorted(runs)]
    keep = set(out)
    for old in root.glob("*/fem/*"):
        if old not in keep and (old / "summary.json").exists():
            shutil.rmtree(old)
    return out
