"""SPH regression: small runs reproduce the stored history and markers to the last bit.

Not an accuracy test (those compare against exact answers and the FEM): this one pins the
numbers, so a refactor that should not change them (argument records, renamed fields) is
checked bit for bit. The stored files under tests/regression/ were written by this module in
the pinned environment (the numba, numpy and llvmlite of the project's venv, one thread): a
different compiler or library version may legitimately change the last bits, and then the
data are regenerated, never the comparison loosened. Regenerate (only for a change that is
meant to alter the numbers, and say why in the commit) with

    PYTHONPATH=$PWD python tests/test_sph_regression.py --write

The runs cover each compiled path of the solver: rigid dies with mirror images (the default
homogeneous case and the coarse disk, to completion), elastic particle dies with friction
and the Prandtl-Reuss update, the exact volume projection with hourglass control and the
Wendland kernel, and the Shao-Lo projection without correction, ghosts or artificial stress.

Each run is a fresh process that loads its kernels from the numba cache, which a warm-up
process fills first: with hourglass control on, a `passes.momentum` compiled in the running
process gave results a few ulps off those of the same kernel loaded from the cache, so
a run's last bits depend on whether the cache was warm, and the data are those of a warm one.
"""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "regression"
FILES = ("history.csv", "markers.csv")

# name -> (case, --set overrides); each runs in seconds at these spacings
RUNS = {
    "homogeneous_2mm": ("homogeneous_compression", ["sph.spacing=2e-3"]),
    "disk_coarse": ("disk_compression", ["sph.spacing=2.28e-3"]),
    "disk_elastic_dies": ("disk_compression", [
        "sph.spacing=2.28e-3", "dies.upper.model=elastic", "dies.lower.model=elastic",
        "contact.friction=0.2", "sph.update=prandtl_reuss", "sph.prandtl_reuss_return=true",
        "loading.reduction=0.05", "loading.snapshots=[0.05]"]),
    "homogeneous_projection": ("homogeneous_compression", [
        "sph.spacing=2e-3", "sph.volume_projection=true", "sph.hourglass_control=10",
        "sph.kernel=wendland_c2", "contact.friction=0.1", "loading.reduction=0.1",
        "loading.snapshots=[0.1]"]),
    "homogeneous_shao_lo": ("homogeneous_compression", [
        "sph.spacing=2e-3", "sph.volume_projection=true", "sph.projection_operator=shao_lo",
        "sph.projection_min_support=1.9", "sph.kernel_correction=false",
        "sph.artificial_stress=false", "sph.wall_ghosts=false", "loading.reduction=0.1",
        "loading.snapshots=[0.1]"]),
}


WARM_UP = ["loading.reduction=0.01", "loading.snapshots=[0.01]"]


def run_in_process(name: str, out: Path, extra=()) -> None:
    from verification.case import load_case
    from verification.harness import run_case

    case, sets = RUNS[name]
    code, summary = run_case(load_case(case, [*sets, *extra]), "sph", out, quiet=True)
    if code != 0:
        raise RuntimeError(f"{name}: run failed ({summary.get('reason')})")


def subprocess_env() -> dict:
    env = dict(os.environ, SPH_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def warm_cache() -> None:
    """Compile every kernel the runs use into the numba cache (a short run of each)."""
    subprocess.run([sys.executable, __file__, "--warm"], check=True, env=subprocess_env(),
                   cwd=ROOT)


def run_sph(name: str, out: Path) -> Path:
    """Run one regression case with the SPH solver on one thread into `out`, in a fresh
    process whose kernels come from the (warm) numba cache."""
    subprocess.run([sys.executable, __file__, "--run", name, str(out)], check=True,
                   env=subprocess_env(), cwd=ROOT)
    return out


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def differences(stored: Path, fresh: Path) -> list[str]:
    """What differs between two CSV files: header, row count, and per column the number of
    values that are not bitwise equal with their largest relative difference."""
    head0, rows0 = read_csv(stored)
    head1, rows1 = read_csv(fresh)
    if head0 != head1:
        return [f"{stored.name}: columns {head1} instead of {head0}"]
    if len(rows0) != len(rows1):
        return [f"{stored.name}: {len(rows1)} rows instead of {len(rows0)}"]
    out = []
    for c, col in enumerate(head0):
        bad, worst = 0, 0.0
        for r0, r1 in zip(rows0, rows1, strict=True):
            a, b = float(r0[c]), float(r1[c])
            same = (a == b and math.copysign(1.0, a) == math.copysign(1.0, b)) or (
                math.isnan(a) and math.isnan(b))
            if not same:
                bad += 1
                worst = max(worst, abs(a - b) / max(abs(a), abs(b), 1e-300))
        if bad:
            out.append(f"{stored.name}: column {col}: {bad} of {len(rows0)} values differ, "
                       f"max relative difference {worst:.3e}")
    return out


@pytest.fixture(scope="module")
def warm():
    warm_cache()


@pytest.mark.parametrize("name", list(RUNS))
def test_sph_reproduces_stored_run_bitwise(name, tmp_path, warm):
    """Every column of history.csv and markers.csv equals the stored run to the bit."""
    out = run_sph(name, tmp_path / name)
    problems = []
    for f in FILES:
        problems += differences(DATA / name / f, out / f)
    assert not problems, "\n".join(problems)


def write() -> None:
    """Regenerate the stored data from the current code (see the module docstring)."""
    import shutil

    warm_cache()
    with tempfile.TemporaryDirectory() as tmp:
        for name in RUNS:
            out = run_sph(name, Path(tmp) / name)
            (DATA / name).mkdir(parents=True, exist_ok=True)
            for f in FILES:
                shutil.copyfile(out / f, DATA / name / f)
            print(f"wrote {DATA / name}")


def main(args: list[str]) -> None:
    """--write: regenerate the data; --warm and --run NAME OUT: the test's subprocesses."""
    sys.path.insert(0, str(ROOT))
    os.environ["SPH_NUM_THREADS"] = "1"
    if args[:1] == ["--write"]:
        write()
    elif args[:1] == ["--warm"]:
        with tempfile.TemporaryDirectory() as tmp:
            for name in RUNS:
                run_in_process(name, Path(tmp) / name, WARM_UP)
    elif args[:1] == ["--run"] and len(args) == 3:
        run_in_process(args[1], Path(args[2]))
    else:
        raise SystemExit("usage: python tests/test_sph_regression.py --write")


if __name__ == "__main__":
    main(sys.argv[1:])
