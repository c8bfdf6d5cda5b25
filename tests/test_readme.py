"""The README's commands run as written, and the README stays short.

Every command in a ```sh block of README.md is either run here, as written, in a scratch folder
that holds the shipped case files where a checkout has them (the packages come from the
repository through PYTHONPATH, so numba's cache is the usual one), or named in NOT_RUN with the
reason. `python` is the interpreter running the tests.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"

# Commands these tests do not run, and why. Each must appear in the README, so the list
# cannot outlive the text.
NOT_RUN = {
    "make verify": "the full verification itself (and make builds .venv)",
    "make test": "the test suite itself",
    "make verify QUICK=1": "make builds .venv; `verify homogeneous_compression --quick` below "
                           "runs the same kind of coarse verify",
    "python -m verification verify disk_compression --set contact.friction=0.2":
        "the disk's full set: default, ladder and stability matrix",
    "make verify SCHEDULER=tcp://host:port ROOT=/shared/path": "needs a dask cluster",
    "python -m verification verify --scheduler tcp://host:port --root /shared/path":
        "needs a dask cluster",
}
# Run, but only in the slow suite (make verify): a dask cluster and the report, a minute.
SLOW = [
    "python -m verification verify homogeneous_compression --quick",
    "python -m verification report",
]
RESUME = "python -m verification run my_disk.toml --solver sph --set sph.spacing=5e-3 --resume"
INVALID_SET = "materials.aluminium.poisson_ratio=0.5"


def readme_commands() -> list[str]:
    """The command lines of the README's ```sh blocks, trailing comments removed."""
    blocks = re.findall(r"^```sh\n(.*?)^```", README.read_text(), flags=re.M | re.S)
    lines = [re.sub(r"\s+#.*$", "", line).strip() for b in blocks for line in b.splitlines()]
    return [line for line in lines if line]


def fast_commands() -> list[str]:
    return [c for c in readme_commands() if c not in NOT_RUN and c not in SLOW and c != RESUME]


def checkout_view(tmp_path: Path) -> Path:
    """A folder where the README's paths resolve but whose runs/ and reports/ are its own.

    Only the case files are copied: a folder `verification` without `__init__.py` is a
    namespace portion, which the repository's package on PYTHONPATH takes precedence over."""
    cases = tmp_path / "verification" / "cases"
    cases.mkdir(parents=True)
    for case in (REPO / "verification" / "cases").glob("*.toml"):
        (cases / case.name).write_text(case.read_text())
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    shim = bin_dir / "python"
    shim.write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    shim.chmod(0o755)
    return tmp_path


def environment(root: Path, **extra) -> dict:
    return dict(os.environ, PATH=f"{root / 'bin'}{os.pathsep}{os.environ['PATH']}",
                PYTHONPATH=str(REPO), MPLBACKEND="Agg", **extra)


def shell(command: str, root: Path, **extra) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "-c", command], cwd=root, env=environment(root, **extra),
                          capture_output=True, text=True, timeout=900)


def outputs_of_repo() -> dict:
    """Every file under the repository's runs/ and reports/, with its modification time."""
    found = {}
    for folder in ("runs", "reports"):
        for path in (REPO / folder).rglob("*"):
            if path.is_file():
                found[str(path)] = path.stat().st_mtime_ns
    return found


def test_readme_is_short():
    assert len(README.read_text().splitlines()) < 200


def test_skipped_commands_are_in_the_readme():
    commands = readme_commands()
    for command in [*NOT_RUN, *SLOW, RESUME]:
        assert command in commands, f"README no longer has: {command}"


def test_cheap_commands_run_as_written(tmp_path):
    root = checkout_view(tmp_path)
    before = outputs_of_repo()
    for command in fast_commands():
        done = shell(command, root)
        assert done.returncode == 0, f"{command}\n{done.stdout}\n{done.stderr}"
    assert outputs_of_repo() == before, "a README command wrote into the repository"

    # cp: the copy is the shipped case.
    copy = root / "my_disk.toml"
    assert copy.read_text() == (REPO / "verification/cases/disk_compression.toml").read_text()
    # schema: a template that TOML reads as printed, naming the keys of every section.
    template = (root / "every_key.toml").read_text()
    tomllib.loads(template)
    for key in ("youngs_modulus", "profile", "friction", "reduction", "spacing", "mesh_size"):
        assert re.search(rf"^\W*{key}\s*=", template, flags=re.M), key
    # show: a picture under the scratch reports/.
    assert list((root / "reports").glob("*/geometry.png"))
    # run: the run folder is named after the case file, and each run completed.
    for solver in ("sph", "fem"):
        run = root / "runs" / "my_disk" / solver
        assert json.loads((run / "summary.json").read_text())["status"] == "completed"
        for name in ("history.csv", "markers.csv", "resolved_case.toml", "log.txt",
                     "fields/fields.pvd"):
            assert (run / name).is_file(), name
    assert not (root / "runs" / "disk_compression").exists()


def test_the_invalid_value_example_prints_what_the_readme_shows(tmp_path):
    root = checkout_view(tmp_path)
    shown = re.search(r"^```text\n(error: .*)$", README.read_text(), flags=re.M).group(1)
    (root / "my_disk.toml").write_text(
        (REPO / "verification/cases/disk_compression.toml").read_text())
    done = shell(f"python -m verification run my_disk.toml --solver sph --set {INVALID_SET}",
                 root)
    assert done.returncode == 2
    assert done.stderr.strip() == shown
    assert not (root / "runs").exists()


def test_resume_command_continues_a_killed_run(tmp_path):
    from verification.rundir import run_state

    root = checkout_view(tmp_path)
    (root / "my_disk.toml").write_text(
        (REPO / "verification/cases/disk_compression.toml").read_text())
    first = RESUME.removesuffix(" --resume")
    run = root / "runs" / "my_disk" / "sph"
    proc = subprocess.Popen(["bash", "-c", f"exec {first} --quiet"], cwd=root,
                            env=environment(root, WORKBENCH_CHECKPOINT_S="0.2"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 600
    while not (run / "checkpoint.npz").exists():
        assert proc.poll() is None, "the run ended before its first checkpoint"
        assert time.time() < deadline, "no checkpoint within 10 minutes"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert run_state(json.loads((run / "summary.json").read_text())) == "interrupted"
    done = shell(RESUME, root)
    assert done.returncode == 0, done.stderr
    assert json.loads((run / "summary.json").read_text())["status"] == "completed"


@pytest.mark.slow
def test_verify_commands_run_as_written(tmp_path):
    root = checkout_view(tmp_path)
    before = outputs_of_repo()
    for command in SLOW:
        done = shell(command, root)
        assert done.returncode == 0, f"{command}\n{done.stdout}\n{done.stderr}"
        assert (root / "reports" / "index.html").is_file()
    assert (root / "reports" / "homogeneous_compression" / "index.html").is_file()
    assert outputs_of_repo() == before, "a README command wrote into the repository"
