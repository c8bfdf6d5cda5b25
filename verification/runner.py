"""Run many (case, solver, overrides) combinations, cached, through dask.distributed.

A run is cached under a hash of its resolved case, its solver and the code version (the
source of that solver and of the harness that feeds it), so a second `verify` skips finished
runs and an interrupted one starts again only what had not finished.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HARNESS_FILES = ["case.py", "geometry.py", "schema.py", "rundir.py", "harness.py"]
SOLVER_DIRS = {"sph": "sph", "fem": "fem_reference"}
FINISHED = ("completed", "failed", "refused")


def code_version(solver: str) -> str:
    """Content hash of the solver package and the harness files a run depends on."""
    digest = hashlib.sha256()
    files = sorted((ROOT / SOLVER_DIRS[solver]).rglob("*.py"))
    files += [ROOT / "verification" / name for name in HARNESS_FILES]
    for path in files:
        digest.update(str(path.relative_to(ROOT)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class RunSpec:
    """One run: a case, a solver, overrides, and a label saying what it is for."""

    case: str
    solver: str
    sets: tuple = ()
    label: str = "default"
    study: str = "default"  # "default" | "coarse" | "ladder" | "stability"
    meta: tuple = field(default=(), compare=False)

    def key(self, root: Path) -> str:
        from .case import load_case

        resolved = load_case(self.case, list(self.sets)).resolved_toml()
        digest = hashlib.sha256(
            f"{self.solver}\n{code_version(self.solver)}\n{resolved}".encode())
        return digest.hexdigest()[:12]

    def directory(self, root: Path) -> Path:
        return Path(root) / self.case / self.solver / f"{self.label}-{self.key(root)}"


def read_summary(directory: Path) -> dict | None:
    try:
        return json.loads((Path(directory) / "summary.json").read_text())
    except (OSError, ValueError):
        return None


def execute(spec: RunSpec, directory: str, fem_threads: int | None = None) -> dict:
    """Run one spec into `directory` (from a dask worker); returns its summary.

    Each run is its own process (`python -m verification run`): a solver that crashes, leaks
    or installs signal handlers (gmsh does) cannot take the worker down with it. Input the
    harness refuses (e.g. a time step above the stability bound) is a result too: the summary
    says "refused" with the message, and no solver output is written.

    fem_threads: FEM_NUM_THREADS for the run's process, unless the environment sets it (the
    FEM's numbers do not depend on it; its threads would only contend with the other runs').
    """
    import subprocess

    from .rundir import atomic_write

    directory = Path(directory)
    command = [sys.executable, "-m", "verification", "run", spec.case, "--solver",
               spec.solver, "--out", str(directory), "--quiet"]
    for item in spec.sets:
        command += ["--set", item]
    interrupted = read_summary(directory) or {}
    if interrupted.get("status") == "running" and (directory / "checkpoint.npz").exists():
        command.append("--resume")  # an interrupted sweep picks up where this run stopped
    env = dict(os.environ)
    if fem_threads and "FEM_NUM_THREADS" not in env:
        env["FEM_NUM_THREADS"] = str(fem_threads)
    done = subprocess.run(command, capture_output=True, text=True, cwd=os.getcwd(), env=env)
    summary = read_summary(directory)
    if done.returncode == 2:
        directory.mkdir(parents=True, exist_ok=True)
        summary = dict(status="refused", reason=done.stderr.strip().removeprefix("error: "),
                       solver=spec.solver, code_version=code_version(spec.solver))
        atomic_write(directory / "summary.json", json.dumps(summary, indent=2) + "\n")
    elif summary is None or done.returncode not in (0, 3):
        tail = done.stderr.strip().splitlines()[-3:]
        summary = dict(summary or {}, status="error", solver=spec.solver,
                       reason=f"exit {done.returncode}: " + " | ".join(tail))
    return summary


def run_all(specs: list[RunSpec], root: Path, scheduler: str | None = None,
            workers: int | None = None, progress: bool = True) -> dict[RunSpec, dict]:
    """Run every spec not already finished under `root`; returns spec -> summary (with its
    run `directory`)."""
    root = Path(root)
    results, todo = {}, []
    directories, first_of, shared = {}, {}, {}
    for spec in dict.fromkeys(specs):
        # Computed once: the key hashes the code, which must not move under a running sweep.
        # Specs that resolve to the same case (the coarse rung and the ladder rung at the
        # coarse factor) share the directory of the first one: one run serves both.
        key = (spec.case, spec.solver, spec.key(root))
        first = shared[spec] = first_of.setdefault(key, spec)
        directories[spec] = directories.get(first) or first.directory(root)
        if first is not spec:
            continue
        summary = read_summary(directories[spec])
        if summary and summary.get("status") in FINISHED:
            results[spec] = summary
        else:
            todo.append((spec, directories[spec]))
    if progress:
        print(f"verify: {len(results)} runs cached, {len(todo)} to run", file=sys.stderr)
    if todo:
        # longest first, so the last worker does not start the biggest job at the end
        todo.sort(key=lambda item: -expected_cost(item[0], root))
        run_pending(todo, results, scheduler, workers, progress)
    for spec, first in shared.items():
        results[spec] = dict(results[first], directory=str(directories[spec]))
    return results


def run_pending(todo, results, scheduler, workers, progress) -> None:
    """Run `todo` ((spec, directory) pairs) in the order given, into `results`."""
    from dask.distributed import Client, LocalCluster, as_completed
    from tqdm import tqdm

    fem_threads = None
    if scheduler:
        client = Client(scheduler)
        cluster = None
    else:
        n = workers or min(len(todo), os.cpu_count() or 1)
        # the runs share this machine's cores: an FEM run's compiled passes take its share
        fem_threads = max(1, (os.cpu_count() or 1) // n)
        # Workers only wait on run subprocesses (see execute), so threads are enough.
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=False,
                               dashboard_address=None, silence_logs=40)
        client = Client(cluster)
    try:
        futures = {}
        # dask's priorities keep the given order (highest first)
        for rank, (spec, directory) in enumerate(todo):
            future = client.submit(execute, spec, str(directory), fem_threads,
                                   key=f"run-{directory.name}", pure=False,
                                   priority=len(todo) - rank)
            futures[future] = spec
        started = time.time()
        bar = tqdm(total=len(futures), desc="runs", unit="run", file=sys.stderr,
                   disable=not progress, dynamic_ncols=True)
        for future in as_completed(futures):
            spec = futures[future]
            try:
                results[spec] = future.result()
            except Exception as exc:  # a solver crash is reported, the sweep goes on
                results[spec] = dict(status="error", reason=f"{type(exc).__name__}: {exc}")
            bar.set_postfix_str(f"{spec.case}/{spec.solver}/{spec.label}: "
                                f"{results[spec].get('status')}", refresh=False)
            bar.update(1)
        bar.close()
        if progress:
            print(f"verify: ran {len(futures)} in {time.time() - started:.0f} s",
                  file=sys.stderr)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# Wall time (s) of each shipped case's default run, one thread beside another run on the
# 2-core machine (make verify from empty caches at da220ce): what orders a sweep before any
# run of it has been timed here. With the guess by resolution alone (at 5bfcf27) the forging's
# 930 s FEM run started 422 s into the sweep and finished alone, 1353 s in, where the runs'
# total was 2527 s; at da220ce, ordered by this table, the sweep took 938 s for 1834 s of runs.
DEFAULT_RUN_WALL_S = {
    ("die_forging", "fem"): 614.0, ("die_forging", "sph"): 163.0,
    ("disk_compression", "fem"): 103.0, ("disk_compression", "sph"): 85.0,
    ("homogeneous_compression", "fem"): 1.3, ("homogeneous_compression", "sph"): 12.9,
}
UNKNOWN_CASE_WALL_S = 100.0


def expected_cost(spec: RunSpec, root: Path | None = None) -> float:
    """Expected wall time (s) of a run, for scheduling only: the longest a finished run of the
    same case, solver and label took under `root` (any code version), else the case's default
    run time (DEFAULT_RUN_WALL_S) scaled by resolution: a spacing or mesh size `scale` times
    the default's costs scale^-3 (SPH: particles x steps) or scale^-2.5 (FEM, measured on the
    ladders)."""
    if root is not None:
        timed = [s.get("wall_time_s") or 0.0
                 for s in map(read_summary, Path(root, spec.case, spec.solver).glob(
                     f"{spec.label}-*")) if s]
        if any(timed):
            return float(max(timed))
    scale = dict(spec.meta).get("scale", 1.0)
    base = DEFAULT_RUN_WALL_S.get((spec.case, spec.solver), UNKNOWN_CASE_WALL_S)
    return base * (1.0 / scale) ** (3 if spec.solver == "sph" else 2.5)
