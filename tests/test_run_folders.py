"""Run folders: `--out` never loses a file of the user's, a copied case runs beside the shipped
one, and a killed run reads "interrupted" and resumes."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from verification.case import CASES_DIR, load_case
from verification.cli import main
from verification.rundir import RunWriter, run_state

ROOT = Path(__file__).resolve().parent.parent
FAST_FEM = ["--solver", "fem", "--quiet", "--set", "fem.mesh_size=4e-3"]


def summary_of(directory: Path) -> dict:
    return json.loads((directory / "summary.json").read_text())


def test_out_refuses_a_folder_of_foreign_files(tmp_path, capsys):
    out = tmp_path / "results"
    out.mkdir()
    (out / "notes.txt").write_text("my notes")
    code = main(["run", "homogeneous_compression", *FAST_FEM, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith(f"error: {out}: --out: is not empty and is not a run folder")
    assert "notes.txt" in err and "--force" in err
    assert (out / "notes.txt").read_text() == "my notes"
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_force_writes_beside_foreign_files_and_keeps_them(tmp_path, capsys):
    out = tmp_path / "results"
    (out / "fields").mkdir(parents=True)
    (out / "notes.txt").write_text("my notes")
    (out / "fields" / "drawing.svg").write_text("<svg/>")
    code = main(["run", "homogeneous_compression", *FAST_FEM, "--out", str(out), "--force"])
    assert code == 0, capsys.readouterr().err
    summary = summary_of(out)
    assert summary["status"] == "completed" and summary["compile_s"] >= 0.0
    assert (out / "notes.txt").read_text() == "my notes"
    assert (out / "fields" / "drawing.svg").read_text() == "<svg/>"


def test_a_run_folder_of_the_same_case_is_reused(tmp_path, capsys):
    """A second run into the same folder (what the verify cache does) replaces the first run's
    files, stale snapshots included, and keeps a file the user put there."""
    out = tmp_path / "run"
    assert main(["run", "homogeneous_compression", *FAST_FEM, "--out", str(out)]) == 0
    stale = out / "fields" / "snapshot_099.vtu"
    stale.write_text("from an earlier, longer run")
    (out / "notes.txt").write_text("mine")
    assert main(["run", "homogeneous_compression", *FAST_FEM, "--out", str(out)]) == 0
    assert not stale.exists()
    assert (out / "notes.txt").read_text() == "mine"
    assert summary_of(out)["status"] == "completed"


def test_a_run_folder_of_another_case_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "homogeneous_compression", *FAST_FEM, "--out", str(out)]) == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    capsys.readouterr()
    code = main(["run", "disk_compression", *FAST_FEM, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "holds a run of another case ('homogeneous_compression'" in err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_run_writer_removes_only_run_files(tmp_path):
    case = load_case("homogeneous_compression")
    out = tmp_path / "run"
    (out / "fields").mkdir(parents=True)
    ours = ["history.csv", "markers.csv", "log.txt", "checkpoint.npz", ".history.csv.tmp12",
            "fields/snapshot_004.vtu", "fields/fields.pvd"]
    theirs = ["notes.txt", "history.csv.bak", "fields/picture.png", "snapshot_000.vtu"]
    for name in ours + theirs:
        (out / name).write_text("x")
    RunWriter(out, "fem", case.resolved_toml(), quiet=True)
    for name in theirs:
        assert (out / name).read_text() == "x", name
    for name in ours:
        assert not (out / name).exists() or (out / name).read_text() != "x", name


def test_a_copied_case_runs_beside_the_shipped_one(tmp_path):
    """`cp disk_compression.toml my_disk.toml; run my_disk.toml` writes runs/my_disk/<solver>/
    (the [case] name inside is still the shipped one's) and leaves runs/<shipped>/ alone."""
    shutil.copy(CASES_DIR / "homogeneous_compression.toml", tmp_path / "my_block.toml")
    shipped = tmp_path / "runs" / "homogeneous_compression" / "sph"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    fast = ["--solver", "sph", "--quiet", "--set", "sph.spacing=4e-3"]

    def run(case):
        done = subprocess.run([sys.executable, "-m", "verification", "run", case, *fast],
                              cwd=tmp_path, env=env, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        return done

    run("homogeneous_compression")
    before = {p: p.read_bytes() for p in shipped.rglob("*") if p.is_file()}
    done = run("my_block.toml")
    copied = tmp_path / "runs" / "my_block" / "sph"
    assert f"completed: {Path('runs') / 'my_block' / 'sph'}" in done.stdout
    assert summary_of(copied)["status"] == "completed"
    assert {p: p.read_bytes() for p in shipped.rglob("*") if p.is_file()} == before
    # the shipped case's folder cannot be written by the copy without --force either
    refused = subprocess.run([sys.executable, "-m", "verification", "run", "my_block.toml",
                              *fast, "--out", str(shipped)], cwd=tmp_path, env=env,
                             capture_output=True, text=True)
    assert refused.returncode == 2 and "another case" in refused.stderr
    assert {p: p.read_bytes() for p in shipped.rglob("*") if p.is_file()} == before


def test_a_killed_run_reads_interrupted_and_resumes(tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, WORKBENCH_CHECKPOINT_S="1", PYTHONPATH=str(ROOT))
    command = [sys.executable, "-m", "verification", "run", "homogeneous_compression",
               "--solver", "sph", "--quiet", "--out", str(out), "--set", "sph.spacing=2e-3"]
    proc = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if (out / "checkpoint.npz").exists():
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed: make it longer"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed = summary_of(out)
    assert killed["status"] == "running" and killed["pid"] == proc.pid
    assert run_state(killed) == "interrupted"
    resumed = subprocess.run(command + ["--resume"], cwd=ROOT, env=env, capture_output=True,
                             text=True)
    assert resumed.returncode == 0, resumed.stderr
    summary = summary_of(out)
    assert summary["status"] == "completed" and run_state(summary) == "completed"
    assert "resumed from checkpoint" in (out / "log.txt").read_text()
    assert not (out / "checkpoint.npz").exists()
    history = np.loadtxt(out / "history.csv", delimiter=",", skiprows=1, usecols=2)
    assert history[-1] >= 0.5 - 1e-9 and np.all(np.diff(history) > 0)


def test_a_folder_another_live_process_writes_is_refused(tmp_path, capsys):
    """Two runs must not write one folder: a running summary whose owner is alive is refused
    (exit 2), and accepted once that process is gone (then the run is "interrupted")."""
    case = load_case("homogeneous_compression", ["fem.mesh_size=4e-3"])
    out = tmp_path / "run"
    RunWriter(out, "fem", case.resolved_toml(), quiet=True)  # abandoned, as by a crash
    owner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        summary = summary_of(out)
        summary["pid"] = owner.pid
        (out / "summary.json").write_text(json.dumps(summary))
        code = main(["run", "homogeneous_compression", *FAST_FEM, "--out", str(out)])
        err = capsys.readouterr().err
        assert code == 2 and f"a run is writing into it right now (pid {owner.pid}" in err
    finally:
        owner.kill()
        owner.wait()
    assert run_state(summary_of(out)) == "interrupted"
    assert main(["run", "homogeneous_compression", *FAST_FEM, "--out", str(out)]) == 0
