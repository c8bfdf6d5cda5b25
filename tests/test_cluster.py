"""`verify --scheduler` against a real dask scheduler and two `dask worker` processes on
localhost: the runs land under the client's --root whatever the workers' working directory,
the report equals the one of a local sweep, and a worker with other code is refused."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

REPO = Path(__file__).resolve().parent.parent
CASE = "homogeneous_compression"
SHORTER = ("--set", "loading.reduction=0.25", "--set", "loading.snapshots=[0.25]")  # same checks


def environment(pythonpath: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(pythonpath))
    env.pop("FEM_NUM_THREADS", None)  # the sweep plans its own
    return env


class Processes:
    """Started processes with their logs, each stopped (SIGTERM, then SIGKILL) on close."""

    def __init__(self):
        self.started = []

    def start(self, command: list, log: Path, **kwargs) -> None:
        out = open(log, "w")
        self.started.append((subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT,
                                               **kwargs), out))

    def close(self) -> None:
        for process, _ in self.started:
            process.terminate()
        for process, out in self.started:
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=20)
            out.close()


def start_worker(started: Processes, scheduler_file: Path, cwd: Path, scratch: Path,
                 code: Path) -> None:
    """A `dask worker` of one thread importing the code under `code`, started in `cwd`."""
    cwd.mkdir(parents=True)
    started.start([sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file",
                   str(scheduler_file), "--nthreads", "1", "--no-nanny", "--no-dashboard",
                   "--local-directory", str(scratch), "--death-timeout", "60"],
                  scratch.parent / f"worker_{cwd.name}.log", cwd=cwd, env=environment(code))


def wait_for_workers(scheduler_file: Path, count: int, timeout_s: float = 120.0) -> str:
    from dask.distributed import Client

    deadline = time.time() + timeout_s
    while not scheduler_file.exists():
        assert time.time() < deadline, "the dask scheduler did not start"
        time.sleep(0.2)
    address = json.loads(scheduler_file.read_text())["address"]
    with Client(address, timeout=timeout_s) as client:
        client.wait_for_workers(count, timeout=timeout_s)
    return address


def verify(client_dir: Path, *args: str) -> subprocess.CompletedProcess:
    """`python -m verification verify CASE --quick ARGS` from `client_dir` (its reports/
    land there), to half the case's reduction: twice as fast, the same checks."""
    client_dir.mkdir(parents=True, exist_ok=True)
    return subprocess.run([sys.executable, "-m", "verification", "verify", CASE, "--quick",
                           *SHORTER, *args], cwd=client_dir, env=environment(REPO),
                          capture_output=True, text=True, timeout=600)


def run_folders(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.glob(f"{CASE}/*/*"))


@pytest.mark.slow
def test_verify_through_a_real_scheduler_equals_a_local_verify(tmp_path):
    """Three verifies through a dask scheduler and worker processes of their own: slow
    (`make verify` runs it), to keep `make test` within its time on two cores."""
    scheduler_file = tmp_path / "scheduler.json"
    scratch = tmp_path / "scratch"
    started = Processes()
    with contextlib.closing(started):
        started.start([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host",
                       "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file",
                       str(scheduler_file)], tmp_path / "scheduler.log", cwd=tmp_path,
                      env=environment(REPO))
        workers = [tmp_path / "worker_cwd" / name for name in ("a", "b")]
        for cwd in workers:
            start_worker(started, scheduler_file, cwd, scratch, REPO)
        address = wait_for_workers(scheduler_file, 2)

        remote = verify(tmp_path / "client_remote", "--scheduler", address, "--root",
                        str(tmp_path / "remote"))
        # two runs at a time on this machine, as the two one-thread workers: the same plan
        local = verify(tmp_path / "client_local", "--workers", "2", "--root",
                       str(tmp_path / "local"))
        for done in (remote, local):
            assert done.returncode in (0, 1), done.stderr[-2000:]
        for cwd in workers:
            assert not any(cwd.iterdir()), f"a run wrote into a worker's cwd: {cwd}"
        assert run_folders(tmp_path / "remote") == run_folders(tmp_path / "local") != []
        tables = [pd.read_csv(tmp_path / client / "reports" / "summary.csv")
                  for client in ("client_remote", "client_local")]
        assert len(tables[0]) >= 6, "too few checks were made"
        labels = ["case", "check", "norm", "tolerance", "passed"]
        pd.testing.assert_frame_equal(tables[0][labels], tables[1][labels])
        pd.testing.assert_series_equal(tables[0]["measured"], tables[1]["measured"],
                                       check_exact=False, rtol=1e-12, atol=0.0)

        # a worker running other code: verify names it and both versions, and runs nothing
        other = tmp_path / "other_code"
        for package in ("sph", "fem_reference", "verification"):
            shutil.copytree(REPO / package, other / package,
                            ignore=shutil.ignore_patterns("__pycache__"))
        with open(other / "sph" / "__init__.py", "a") as fh:
            fh.write("# another version\n")
        start_worker(started, scheduler_file, tmp_path / "worker_cwd" / "c", scratch, other)
        wait_for_workers(scheduler_file, 3)
        refused = verify(tmp_path / "client_refused", "--scheduler", address, "--root",
                         str(tmp_path / "refused"))
        assert refused.returncode == 2, refused.stderr[-2000:]
        from verification.runner import code_version

        message = refused.stderr.strip().splitlines()[-1]
        versions = set(re.findall(r"\b[0-9a-f]{16}\b", message))
        assert "worker tcp://127.0.0.1:" in message and "sph code version" in message, message
        assert code_version("sph") in versions and len(versions) == 2, message
        assert not (tmp_path / "refused" / CASE).exists()


def test_make_verify_hands_scheduler_and_root_to_verify_and_the_slow_tests():
    """`make verify SCHEDULER=... ROOT=...` (read with make -n: nothing is run; make is what
    runs this suite, so it is there)."""
    done = subprocess.run(["make", "-n", "-s", "verify", "SCHEDULER=tcp://node1:8786",
                           "ROOT=/shared/runs"], cwd=REPO, capture_output=True, text=True,
                          timeout=60, check=True)
    command = next(line for line in done.stdout.splitlines() if "verification verify" in line)
    assert "--scheduler tcp://node1:8786" in command and "--root /shared/runs" in command
    assert "WORKBENCH_RUN_ROOT=/shared/runs WORKBENCH_SCHEDULER=tcp://node1:8786" in done.stdout
