"""Run many (case, solver, overrides) combinations, cached, through dask.distributed.

A run is cached under a hash of its resolved case, its solver, the code version (the source
of that solver and of the harness that feeds it), the versions of the packages its numbers
depend on and the thread counts it runs with, so a second `verify` skips finished runs and an
interrupted one starts again only what had not finished.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import rundir

ROOT = Path(__file__).resolve().parent.parent
HARNESS_FILES = ["case.py", "geometry.py", "schema.py", "rundir.py", "harness.py"]
SOLVER_DIRS = {"sph": "sph", "fem": "fem_reference"}
# The states a run folder is final in, under its key (code, environment and case): a failed
# or refused run is the case's result there, and a changed key makes a new folder to run.
FINISHED = ("completed", "failed", "refused")
# The reason harness.run_case records for a run stopped by Ctrl-C: stopped, not failed, so a
# sweep resumes it (or starts it again) like a run whose process died.
USER_INTERRUPT_REASON = "interrupted by the user"
# The packages whose round-off or meshing reaches a run's numbers (the FEM's remesh path
# depends on gmsh's and numpy's last bits).
KEY_PACKAGES = ("numpy", "numba", "scipy", "scikit-fem", "gmsh", "meshio", "pypardiso",
                "shapely")
# Key packages that only one solver's numbers depend on (left out of the other's key).
SOLVER_ONLY_PACKAGES = {"sph": ("shapely",)}
# The thread settings each solver's numbers depend on (parallel sums, PARDISO's factors).
THREAD_VARIABLES = {"sph": ("NUMBA_NUM_THREADS", "SPH_NUM_THREADS"),
                    "fem": ("NUMBA_NUM_THREADS", "FEM_NUM_THREADS", "MKL_NUM_THREADS")}
USER_THREAD_VARIABLES = ("FEM_NUM_THREADS", "SPH_NUM_THREADS", "MKL_NUM_THREADS")


def code_version(solver: str) -> str:
    """Content hash of the solver package and the harness files a run depends on."""
    digest = hashlib.sha256()
    files = sorted((ROOT / SOLVER_DIRS[solver]).rglob("*.py"))
    files += [ROOT / "verification" / name for name in HARNESS_FILES]
    for path in files:
        digest.update(str(path.relative_to(ROOT)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def package_versions() -> dict:
    """Python's and each KEY_PACKAGES version as installed here (None when missing)."""
    return rundir.package_versions(KEY_PACKAGES)


def usable_cores() -> int:
    """The cores this process may run on (a SLURM or container CPU set, not the machine's)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def probe() -> dict:
    """What a run started from this process would depend on besides its case: run on every
    dask worker (`client.run`) before a sweep, and here for a local one."""
    import numba

    return dict(host=socket.gethostname(), pid=os.getpid(), python=sys.executable,
                code={s: code_version(s) for s in SOLVER_DIRS}, versions=package_versions(),
                cores=usable_cores(), numba_threads=int(numba.config.NUMBA_NUM_THREADS),
                env={k: os.environ.get(k) for k in USER_THREAD_VARIABLES})


class ClusterError(RuntimeError):
    """The cluster cannot make this sweep's runs (no workers, or not the client's code)."""


class EnvironmentMismatch(ClusterError):
    """The workers of a cluster do not run the client's code, or disagree among themselves."""


@dataclass(frozen=True)
class RunEnvironment:
    """The code, package versions and thread settings every run of a sweep gets.

    All three are part of each run's cache key; `threads` is set in each run's process
    environment (execute), so the key says what the run actually used.
    """

    code: tuple  # (solver, code version) pairs
    versions: tuple  # (package, version or None) pairs
    threads: tuple  # (variable, value) pairs; a variable left out is unset in the run

    def key_text(self, solver: str) -> str:
        threads = {k: v for k, v in self.threads if k in THREAD_VARIABLES[solver]}
        others = {p for s, names in SOLVER_ONLY_PACKAGES.items() if s != solver for p in names}
        versions = {k: v for k, v in self.versions if k not in others}
        return json.dumps(dict(code=dict(self.code)[solver], versions=versions,
                               threads=threads), sort_keys=True)

    def run_env(self, base: dict) -> dict:
        """`base` (a process environment) with this sweep's thread settings."""
        env = {k: v for k, v in base.items() if k not in USER_THREAD_VARIABLES}
        env.update({k: str(v) for k, v in self.threads})
        return env

    def mismatch(self, here: dict, solver: str) -> str:
        """Why a run of `solver` must not start in the process `here` (a probe()); "" if it
        may."""
        code = dict(self.code)[solver]
        if here["code"][solver] != code:
            return (f"worker {here['host']} (pid {here['pid']}) has {solver} code version "
                    f"{here['code'][solver]}, the client {code}")
        versions = dict(self.versions)
        if here["versions"] != versions:
            differ = [f"{k} {here['versions'].get(k)} against {v}"
                      for k, v in versions.items() if here["versions"].get(k) != v]
            return (f"worker {here['host']} (pid {here['pid']}) has other packages than the "
                    f"sweep was planned with: {', '.join(differ)}")
        return ""


def plan_environment(probes: dict, threads_per_host: dict) -> RunEnvironment:
    """One environment for every run of a sweep, from the probes of the processes that will
    start them (name -> probe()) and the task threads on each host.

    The processes must agree on packages and on the thread variables a user set; numba's
    thread count is the smallest any of them has, and the FEM's, unless FEM_NUM_THREADS is
    set, each host's cores shared by its task threads (the runs on one host share its cores).
    """
    (first, reference), *others = probes.items()
    for name, other in others:
        for part in ("code", "versions", "env"):
            differ = {k: (v, other[part].get(k)) for k, v in reference[part].items()
                      if other[part].get(k) != v}
            if differ:
                raise EnvironmentMismatch(
                    f"workers {first} and {name} differ in {part}: " + ", ".join(
                        f"{k} {a} against {b}" for k, (a, b) in differ.items()))
    numba_threads = min(p["numba_threads"] for p in probes.values())
    env = reference["env"]
    if env.get("FEM_NUM_THREADS"):
        fem_threads = int(env["FEM_NUM_THREADS"])
    else:
        fem_threads = min(p["cores"] // threads_per_host[p["host"]] for p in probes.values())
    threads = dict(NUMBA_NUM_THREADS=numba_threads,
                   FEM_NUM_THREADS=max(1, min(numba_threads, fem_threads)))  # as the FEM caps
    threads.update({k: v for k, v in env.items() if v and k not in threads})
    return RunEnvironment(tuple(sorted(reference["code"].items())),
                          tuple(sorted(reference["versions"].items())),
                          tuple(sorted(threads.items())))


def local_environment(workers: int | None = None) -> RunEnvironment:
    """The environment of a sweep on this machine with `workers` runs at a time (default:
    one per core). It depends on the nominal worker count only, not on how many runs are
    left, so that a cached run keeps its key however many runs a later sweep has to make."""
    here = probe()
    return plan_environment({"local": here}, {here["host"]: workers or usable_cores()})


def remote_environment(client, timeout_s: float = 120.0) -> RunEnvironment:
    """The environment of a sweep on a cluster: every worker must run the client's code."""
    try:
        client.wait_for_workers(1, timeout=timeout_s)
    except TimeoutError:
        raise ClusterError(f"the scheduler at {client.scheduler.address} has had no worker "
                           f"for {timeout_s:.0f} s") from None
    probes = client.run(probe)
    nthreads = client.nthreads()
    client_code = {s: code_version(s) for s in SOLVER_DIRS}
    for address, found in probes.items():
        for solver, version in client_code.items():
            if found["code"][solver] != version:
                raise EnvironmentMismatch(
                    f"worker {address} ({found['host']}) runs {solver} code version "
                    f"{found['code'][solver]}, this client {version}: install the same "
                    f"code on the workers (from {found['python']})")
    per_host = {}
    for address, found in probes.items():
        per_host[found["host"]] = per_host.get(found["host"], 0) + nthreads[address]
    return plan_environment(probes, per_host)


def case_folder(case: str) -> str:
    """The run folder of a case under a run root: the file's stem for a case path (so
    `verify /abs/my_disk.toml` writes under the root), the name for a shipped case."""
    return Path(case).stem


@dataclass(frozen=True)
class RunSpec:
    """One run: a case, a solver, overrides, and a label saying what it is for."""

    case: str
    solver: str
    sets: tuple = ()
    label: str = "default"
    study: str = "default"  # "default" | "coarse" | "ladder" | "stability" | "perturbation"
    meta: tuple = field(default=(), compare=False)

    def key(self, environment: RunEnvironment | None = None) -> str:
        from .case import load_case

        environment = environment or local_environment()
        resolved = load_case(self.case, list(self.sets)).resolved_toml()
        digest = hashlib.sha256(
            f"{self.solver}\n{environment.key_text(self.solver)}\n{resolved}".encode())
        return digest.hexdigest()[:12]

    def directory(self, root: Path, environment: RunEnvironment | None = None) -> Path:
        return (Path(root) / case_folder(self.case) / self.solver
                / f"{self.label}-{self.key(environment)}")


def read_summary(directory: Path) -> dict | None:
    try:
        return json.loads((Path(directory) / "summary.json").read_text())
    except (OSError, ValueError):
        return None


def execute(spec: RunSpec, directory: str, environment: RunEnvironment | None = None,
            resume: bool = False) -> dict:
    """Run one spec into `directory` (an absolute path, from a dask worker); returns its
    summary.

    Each run is its own process (`python -m verification run`): a solver that crashes, leaks
    or installs signal handlers (gmsh does) cannot take the worker down with it. Input the
    harness refuses (e.g. a time step above the stability bound) is a result too: the summary
    says "refused" with the message, and no solver output is written.

    environment: the sweep's (run_all); a worker whose code or packages differ from it runs
    nothing. Its thread settings are the run process's. The process imports this worker's
    copy of the code and runs in the run folder's parent: the worker's own working directory
    never matters. resume: continue an interrupted run from its checkpoint.
    """
    import subprocess

    from .rundir import atomic_write, run_state

    environment = environment or local_environment()
    here = probe()
    refused = environment.mismatch(here, spec.solver)
    if refused:
        return dict(status="error", solver=spec.solver, reason=refused)
    directory = Path(directory)
    command = [sys.executable, "-m", "verification", "run", spec.case, "--solver",
               spec.solver, "--out", str(directory), "--quiet"]
    for item in spec.sets:
        command += ["--set", item]
    if resume:
        command.append("--resume")
    env = environment.run_env(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get(
        "PYTHONPATH", "").split(os.pathsep) if p])
    directory.parent.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(command, capture_output=True, text=True, cwd=directory.parent,
                          env=env)
    summary = read_summary(directory)
    if done.returncode == 2 and ": --out: " in done.stderr:
        # the folder was refused (a file the run did not write, or a live writer): nothing
        # of it is touched and the run is not cached as final
        summary = dict(status="error", solver=spec.solver,
                       reason=done.stderr.strip().removeprefix("error: "))
    elif done.returncode == 2:
        directory.mkdir(parents=True, exist_ok=True)
        summary = dict(status="refused", reason=done.stderr.strip().removeprefix("error: "),
                       solver=spec.solver, code_version=code_version(spec.solver))
        atomic_write(directory / "summary.json", json.dumps(summary, indent=2) + "\n")
    elif summary is None or done.returncode not in (0, 3):
        # a process killed mid-run leaves a "running" summary: the next sweep resumes it
        status = "interrupted" if run_state(summary) == "interrupted" else "error"
        tail = done.stderr.strip().splitlines()[-3:]
        summary = dict(summary or {}, status=status, solver=spec.solver,
                       reason=f"exit {done.returncode}: " + " | ".join(tail))
    return summary


def run_all(specs: list[RunSpec], root: Path, scheduler: str | None = None,
            workers: int | None = None, progress: bool = True,
            shipped: Path | None = None) -> dict[RunSpec, dict]:
    """Run every spec not already finished under `root`; returns spec -> summary (with its
    run `directory`).

    scheduler: the address of a dask scheduler whose workers make the runs (their code is
    checked against this one's first: ClusterError), else a local cluster of
    `workers`. `root` is made absolute here, so runs land where this process looks for them
    whatever a worker's working directory. shipped: a folder of shipped FEM runs
    (`shipped.SHIPPED_DIR`); a FEM run whose folder name (its key) is there is copied from
    it instead of made.
    """
    from dask.distributed import Client

    from .shipped import seed

    root = Path(root).expanduser().resolve()
    try:
        client = Client(scheduler, timeout=60) if scheduler else None
    except OSError as exc:
        raise ClusterError(f"cannot reach the scheduler at {scheduler}: {exc}") from None
    try:
        environment = remote_environment(client) if client else local_environment(workers)
        results, todo, busy, seeded = {}, [], [], 0
        directories, first_of, shared = {}, {}, {}
        for spec in dict.fromkeys(specs):
            # Computed once: the key hashes the code, which must not move under a running
            # sweep. Specs that resolve to the same case (the coarse rung and the ladder rung
            # at the coarse factor) share the directory of the first one: one run serves both.
            key = (spec.case, spec.solver, spec.key(environment))
            first = shared[spec] = first_of.setdefault(key, spec)
            directories[spec] = directories.get(first) or first.directory(root, environment)
            if first is not spec:
                continue
            if shipped is not None and spec.solver == "fem" and seed(directories[spec],
                                                                      shipped):
                seeded += 1
            plan = pending(directories[spec])
            if isinstance(plan, dict):
                results[spec] = plan
                if plan.get("status") == "running":
                    busy.append(directories[spec])
            else:
                todo.append((spec, directories[spec], plan))
        if progress:
            print(f"verify: {len(results) - len(busy)} runs cached, {len(todo)} to run",
                  file=sys.stderr)
            if seeded:
                print(f"verify: {seeded} of the cached FEM runs copied from {shipped} (made by "
                      "the same code, packages, threads and case; --fresh-fem makes them here)",
                      file=sys.stderr)
            if busy:
                print(f"verify: {len(busy)} runs are being made by another process, not "
                      f"started again (first: {busy[0]})", file=sys.stderr)
        if todo:
            # longest first, so the last worker does not start the biggest job at the end
            todo.sort(key=lambda item: -expected_cost(item[0], root))
            run_pending(todo, results, environment, client, workers, progress)
    finally:
        if client is not None:
            client.close()
    for spec, first in shared.items():
        results[spec] = dict(results[first], directory=str(directories[spec]))
    return results


def pending(directory: Path) -> dict | bool:
    """What a sweep does with a run folder: its summary when the run is finished or is being
    made by a live process elsewhere (never started twice), else whether to resume it (an
    interrupted or Ctrl-C'd run with a checkpoint) rather than start it afresh."""
    from .rundir import run_state

    summary = read_summary(directory)
    state = run_state(summary)
    if state == "failed" and (summary.get("reason") or "") == USER_INTERRUPT_REASON:
        state = "interrupted"  # not a result of the case: never cached as one
    if state in FINISHED:
        return summary
    if state == "running":
        return dict(summary, reason=f"being made by pid {summary.get('pid')} on "
                    f"{summary.get('host')}")
    return state == "interrupted" and (Path(directory) / "checkpoint.npz").exists()


def run_pending(todo, results, environment, client, workers, progress) -> None:
    """Run `todo` ((spec, directory, resume) triples) in the order given, into `results`,
    on `client`'s cluster, else on a local one of `workers`."""
    from dask.distributed import Client, LocalCluster, as_completed
    from tqdm import tqdm

    cluster = None
    if client is None:
        n = min(workers or usable_cores(), len(todo))
        # Workers only wait on run subprocesses (see execute), so threads are enough.
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=False,
                               dashboard_address=None, silence_logs=40)
        client = Client(cluster)
    try:
        futures = {}
        # dask's priorities keep the given order (highest first)
        for rank, (spec, directory, resume) in enumerate(todo):
            future = client.submit(execute, spec, str(directory), environment, resume,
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
        if cluster is not None:
            client.close()
            cluster.close()


# Wall time (s) of each shipped case's default run, one thread beside another run on two
# cores: it orders a sweep before any of its runs has been timed under the run root, so the
# longest (the forging's FEM) starts first instead of ending the sweep alone.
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
                 for s in map(read_summary, Path(root, case_folder(spec.case), spec.solver).glob(
                     f"{spec.label}-*")) if s]
        if any(timed):
            return float(max(timed))
    scale = dict(spec.meta).get("scale", 1.0)
    base = DEFAULT_RUN_WALL_S.get((case_folder(spec.case), spec.solver), UNKNOWN_CASE_WALL_S)
    return base * (1.0 / scale) ** (3 if spec.solver == "sph" else 2.5)
