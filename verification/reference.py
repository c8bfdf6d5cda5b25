"""The shipped finer FEM reference: one FEM run per case, a rung finer than the ladder, computed
once and shipped as data under `verification/reference/<case>/`.

The folder holds what the report reads from a run folder: `history.csv`, `markers.csv`,
`resolved_case.toml`, `summary.json` (the FEM code version, the command, its wall time) and
the snapshot fields as compressed `fields/snapshot_NNN.npz` (points, P2 connectivity, point
data, in single precision: the comparisons' differences are far above its round-off). The
report uses it only while its FEM code version is the current one and its physics is the
case's (`shipped_for`), and says so either way.

    python -m verification reference [CASE ...]          # run and package (an hour or more)
    python -m verification reference CASE --from RUN_DIR # package a finished run folder
"""

from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from . import metrics
from .runner import ROOT, code_version

REFERENCE_DIR = Path(__file__).with_name("reference")
# One rung finer than each case's default FEM mesh: the finest that completes in about an hour.
MESH_SIZES = {"disk_compression": 0.5e-3, "die_forging": 0.7e-3}
# The point data shipped: what the comparisons read (eqps; displacement gives the initial
# positions) and the von Mises stress; the stress components (a third of the size) stay in the
# run folder.
SHIPPED_POINT_DATA = ("eqps", "displacement", "stress_mises")
# Keys of a run's summary that describe the process, not the result: not shipped.
PROCESS_KEYS = ("pid", "host", "heartbeat", "snapshots")
# Resolved-case sections that do not change the FEM's answer (the mesh size is the rung).
NOT_PHYSICS = ("case", "compare", "sph")


class ReferenceError(RuntimeError):
    pass


class ReferenceRun(metrics.Run):
    """A shipped reference read as a run folder (its npz snapshots: `metrics.Run`)."""


def write_fields_npz(mesh, path: Path) -> None:
    """One snapshot, compressed, in single precision (the positions to a nanometre on a
    workpiece of centimetres): points, connectivity (int32) and SHIPPED_POINT_DATA, vectors
    with their two in-plane components."""
    cell_type, cells = next(iter(mesh.cells_dict.items()))
    data = {}
    for name in SHIPPED_POINT_DATA:
        if name not in mesh.point_data:
            continue
        value = np.asarray(mesh.point_data[name])
        if value.ndim == 2 and value.shape[1] == 3:
            value = value[:, :2]
        data[f"pd_{name}"] = value.astype(np.float32)
    with open(path, "wb") as fh:
        np.savez_compressed(fh, points=np.asarray(mesh.points)[:, :2].astype(np.float32),
                            cells=cells.astype(np.int32), cell_type=np.array(cell_type), **data)


def default_command(case: str, run) -> str:
    """The command that made `run`, from the overrides its summary records (a run without a
    record: its mesh size)."""
    overrides = run.summary.get("overrides") or [f"fem.mesh_size={run.spacing!r}"]
    sets = " ".join(f"--set {shlex.quote(s)}" for s in overrides)
    return f"python -m verification run {case} --solver fem {sets}"


def package(run_dir: Path | str, case: str | None = None, root: Path | None = None,
            command: str | None = None) -> Path:
    """Package a completed FEM run folder as the shipped reference of its case; returns the
    reference folder (an earlier one is replaced whole)."""
    run = metrics.Run(Path(run_dir))
    try:
        summary = run.summary
    except (OSError, ValueError) as exc:
        raise ReferenceError(f"{run_dir}: no readable summary.json ({exc})") from None
    if summary.get("solver") != "fem" or summary.get("status") != "completed":
        raise ReferenceError(f"{run_dir}: a {summary.get('solver')} run with status "
                             f"{summary.get('status')!r} ({summary.get('reason', '')}); only a "
                             "completed FEM run is shipped as the reference")
    if not summary.get("code_version"):
        raise ReferenceError(f"{run_dir}: summary.json has no code_version")
    case = case or run.case["case"]["name"]
    dest = Path(root or REFERENCE_DIR) / Path(case).stem
    return write_compact(run, dest, ("history.csv", "markers.csv", "resolved_case.toml"),
                         lambda snap: snap["reduction"] > 0,
                         dict(mesh_size=run.spacing, command=command or default_command(case, run),
                              packaged_from=str(Path(run_dir).resolve())))


def write_compact(run: metrics.Run, dest: Path, files, keep_snapshot, extra: dict) -> Path:
    """Write `run` in the shipped compact form to `dest` (replaced whole): the named small
    files, each snapshot `keep_snapshot` accepts as npz, and its summary without process keys
    and with `extra`. Returns dest."""
    import meshio

    tmp = dest.with_name(f".{dest.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "fields").mkdir(parents=True)
    for name in files:
        if (run.directory / name).exists():
            shutil.copyfile(run.directory / name, tmp / name)
    snapshots = []
    for k, snap in enumerate(s for s in run.summary.get("snapshots", []) if keep_snapshot(s)):
        name = f"fields/snapshot_{k:03d}.npz"
        write_fields_npz(meshio.read(run.directory / snap["file"]), tmp / name)
        snapshots.append(dict(snap, file=name))
    shipped = {k: v for k, v in run.summary.items() if k not in PROCESS_KEYS}
    shipped.update(snapshots=snapshots, **extra)
    (tmp / "summary.json").write_text(json.dumps(shipped, indent=2) + "\n")
    shutil.rmtree(dest, ignore_errors=True)
    dest.parent.mkdir(parents=True, exist_ok=True)
    os.replace(tmp, dest)
    return dest


def generate(case: str, mesh_size: float | None = None, root: Path | None = None,
             keep: Path | None = None) -> Path:
    """Run the case's fine FEM rung into a temporary folder (or `keep`) and package it."""
    from .case import load_case
    from .studies import reference_sets

    mesh_size = mesh_size or MESH_SIZES.get(Path(case).stem)
    if not mesh_size:
        raise ReferenceError(f"{case}: no reference mesh size known; pass --mesh-size")
    sets = [f"fem.mesh_size={mesh_size!r}"] + list(reference_sets(load_case(case), "fem"))
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="reference-")) / "fem"
    command = ["-m", "verification", "run", case, "--solver", "fem", "--out", str(work),
               "--quiet"] + [a for s in sets for a in ("--set", s)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    done = subprocess.run([sys.executable, *command], env=env)
    if done.returncode != 0:
        raise ReferenceError(f"{case}: the reference run ended with exit {done.returncode} "
                             f"(run folder {work})")
    shown = " ".join(shlex.quote(a) for a in ["python", *command])
    dest = package(work, case, root, command=shown)
    if not keep:
        shutil.rmtree(work.parent, ignore_errors=True)
    return dest


def physics_differences(reference_case: dict, run_case: dict) -> list[str]:
    """The resolved-case keys (section.key) that differ between the reference and a FEM run,
    leaving out what does not change the FEM's answer and the mesh size itself."""
    out = []
    for section in sorted(set(reference_case) | set(run_case)):
        if section in NOT_PHYSICS:
            continue
        a, b = reference_case.get(section, {}), run_case.get(section, {})
        if not isinstance(a, dict) or not isinstance(b, dict):
            out += [section] if a != b else []
            continue
        out += [f"{section}.{k}" for k in sorted(set(a) | set(b))
                if (section, k) != ("fem", "mesh_size") and a.get(k) != b.get(k)]
    return out


def shipped_for(case: str, fem_run=None, root: Path | None = None):
    """(the shipped reference as a run, or None; a sentence for the report saying which and
    why). It is used only while made by the current FEM code version and, where a FEM run of
    the comparison is given, with the same physics."""
    folder = Path(root or REFERENCE_DIR) / Path(case).stem
    if not (folder / "summary.json").exists():
        return None, "No shipped FEM reference for this case: the FEM ladder alone."
    ref = ReferenceRun(folder)
    made, current = ref.summary.get("code_version"), code_version("fem")
    h = f"{ref.spacing * 1e3:g} mm"
    if made != current:
        return None, (f"The shipped FEM reference ({h}) was made by FEM code version {made}, "
                      f"the current one is {current}: it is NOT used, and the reference comes "
                      "from the FEM ladder alone (`make reference` regenerates it).")
    differ = physics_differences(ref.case, fem_run.case) if fem_run is not None else []
    if differ:
        return None, (f"The shipped FEM reference ({h}) was made with other values of "
                      f"{', '.join(differ[:6])} than this case's FEM runs: it is NOT used.")
    wall = ref.summary.get("wall_time_s", math.nan)
    return ref, (f"The shipped FEM reference ({h}, FEM code version {made}, {wall:.0f} s) is "
                 "the FEM ladder's finest rung.")


def main(argv=None) -> int:
    from .cli import main as cli_main

    return cli_main(["reference", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
