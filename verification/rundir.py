"""The run directory both solvers write through, and the harness and users read.

A solver is handed a `RunWriter` and calls `history`, `markers`, `snapshot`, `progress` and
`log`; the harness calls `finish`. Every file is written atomically (temporary name, then
rename), so a reader never sees half a file. Layout (docs/contracts.md):

    history.csv  markers.csv  fields/fields.pvd  fields/snapshot_NNN.vtu
    summary.json  resolved_case.toml  log.txt  checkpoint.npz (while a run is unfinished)
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import re
import socket
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

HISTORY_COLUMNS = [
    "time", "stroke", "reduction", "force", "width", "height", "area", "eqps_max",
    "kinetic_energy", "internal_energy", "plastic_work", "external_work", "energy_error",
]
MARKER_COLUMNS = ["time", "reduction", "marker", "x", "y"]
REQUIRED_POINT_DATA = ["eqps", "stress_xx", "stress_yy", "stress_xy", "stress_zz",
                       "displacement"]
# A "running" summary whose heartbeat is older than this is taken as interrupted even where
# its owner's pid cannot be checked (another host).
HEARTBEAT_STALE_S = 600.0
# What a run writes into its folder (and the temporaries it writes them through): the only
# files a run ever deletes, so that `--out` into a folder of one's own never loses a file.
RUN_FILES = ("history.csv", "markers.csv", "summary.json", "resolved_case.toml", "log.txt",
             "checkpoint.npz", "remesh_log.csv")
RUN_FILE_PATTERNS = tuple(f".{name}.tmp*" for name in RUN_FILES) + (".checkpoint.tmp*.npz",)
FIELD_FILE_PATTERNS = ("snapshot_*.vtu", "fields.pvd", ".snapshot_*.vtu.tmp", ".fields.pvd.tmp*")
PACKAGES = ["numpy", "numba", "scipy", "scikit-fem", "meshio", "gmsh", "pyvista", "pandas",
            "matplotlib"]


class ResumeError(RuntimeError):
    """A run cannot be resumed (no checkpoint, or the case changed since)."""


def atomic_write(path: Path | str, data: str | bytes) -> None:
    """Write `data` to `path` through a temporary file and a rename: a reader sees the old
    file or the new one, never half of one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(tmp, mode) as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def git_commit() -> str:
    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        commit = out.stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--",
                                "sph", "fem_reference", "verification"], capture_output=True,
                               text=True, timeout=5).stdout.strip()
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def owner_alive(summary: dict) -> bool | None:
    """Whether the process that wrote a running summary still exists: None when that
    cannot be told from here (another host, or no pid recorded)."""
    pid, host = summary.get("pid"), summary.get("host")
    if not pid or host != socket.gethostname():
        return None
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def run_state(summary: dict | None) -> str | None:
    """A run's status as its readers should show it: the summary's own status, except that a
    "running" run whose owner is gone (or whose heartbeat is stale) is "interrupted"."""
    if summary is None:
        return None
    status = summary.get("status")
    if status != "running":
        return status
    alive = owner_alive(summary)
    if alive is False:
        return "interrupted"
    heartbeat = summary.get("heartbeat")
    if alive is None and heartbeat is not None and time.time() - heartbeat > HEARTBEAT_STALE_S:
        return "interrupted"
    return status


def read_summary(directory: Path | str) -> dict | None:
    """A run folder's summary.json, or None where it has none (or half of one)."""
    try:
        return json.loads((Path(directory) / "summary.json").read_text())
    except (OSError, ValueError):
        return None


def run_files(directory: Path) -> list[Path]:
    """The files in `directory` that a run writes (outputs and their temporaries)."""
    directory = Path(directory)
    found = [directory / name for name in RUN_FILES if (directory / name).is_file()]
    found += [p for pattern in RUN_FILE_PATTERNS for p in directory.glob(pattern)]
    fields = directory / "fields"
    if fields.is_dir():
        found += [p for pattern in FIELD_FILE_PATTERNS for p in fields.glob(pattern)]
    return [p for p in dict.fromkeys(found) if p.is_file()]


def foreign_entries(directory: Path) -> list[Path]:
    """What `directory` holds that no run wrote (a folder `fields` of run files excepted)."""
    directory = Path(directory)
    ours = set(run_files(directory))
    foreign = []
    for entry in sorted(directory.iterdir()):
        if entry.name == "fields" and entry.is_dir():
            foreign += [p for p in sorted(entry.iterdir()) if p not in ours]
        elif entry not in ours:
            foreign.append(entry)
    return foreign


def clear_run_files(directory: Path) -> None:
    """Remove an earlier run's outputs from `directory`, and nothing else."""
    for path in run_files(directory):
        path.unlink(missing_ok=True)


_RESOLVED_HEADER = re.compile(r"# Resolved case: built-in defaults < (.*) < --set overrides")


def case_identity(resolved_text: str) -> tuple[str | None, str | None]:
    """(case name, stem of the case file) of a resolved case's TOML text: what makes two run
    folders runs of the same case. The stem is None where the header does not name a file."""
    import tomllib

    try:
        name = tomllib.loads(resolved_text).get("case", {}).get("name")
    except tomllib.TOMLDecodeError:
        name = None
    match = _RESOLVED_HEADER.search(resolved_text.split("\n", 1)[0])
    stem = Path(match.group(1).removesuffix(" (with --set)")).stem if match else None
    return name, stem


def reuse_refusal(directory: Path, resolved_case: str) -> str | None:
    """Why a run of `resolved_case` must not write into `directory` without --force, or None
    where it may: the folder is absent or empty, or is a run folder of the same case (one
    holding a summary.json and resolved_case.toml of that case) not being written right now."""
    directory = Path(directory)
    if not directory.exists():
        return None
    if not directory.is_dir():
        return "is a file, not a folder"
    if not any(directory.iterdir()):
        return None
    stored = directory / "resolved_case.toml"
    summary = read_summary(directory)
    if stored.is_file() and summary is not None:
        theirs, ours = case_identity(stored.read_text()), case_identity(resolved_case)
        same_file = theirs[1] == ours[1] or None in (theirs[1], ours[1])
        if theirs[0] != ours[0] or not same_file:
            return (f"holds a run of another case ('{theirs[0]}' from {theirs[1]}.toml, this "
                    f"is '{ours[0]}' from {ours[1]}.toml)")
        if writing_now(summary):
            return (f"a run is writing into it right now (pid {summary.get('pid')} on "
                    f"{summary.get('host')})")
        return None
    foreign = foreign_entries(directory)
    if not foreign and summary is not None and not stored.exists():
        return None  # a refused run leaves its summary only
    shown = foreign or sorted(directory.iterdir())
    names = ", ".join(p.name for p in shown[:3]) + (", ..." if len(shown) > 3 else "")
    return f"is not empty and is not a run folder of this case (it holds {names})"


def writing_now(summary: dict) -> bool:
    """A running summary whose owner is another live process here, with a fresh heartbeat
    (this process's own unfinished writer is one it abandoned, as a crash would)."""
    heartbeat = summary.get("heartbeat") or 0.0
    mine = summary.get("pid") == os.getpid() and summary.get("host") == socket.gethostname()
    return (summary.get("status") == "running" and not mine
            and owner_alive(summary) is True and time.time() - heartbeat < HEARTBEAT_STALE_S)


def package_versions(names=PACKAGES) -> dict[str, str | None]:
    """Python's version and each named package's as installed here (None when missing)."""
    versions = {"python": platform.python_version()}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


class RunWriter:
    """Streams one run's outputs into its directory.

    Parameters
    ----------
    directory : Path
        The run directory itself. An earlier run's files in it are removed first, so they
        never sit beside new ones; files a run does not write are left alone.
    solver : str
        "sph" or "fem".
    resolved_case : str
        The resolved case as TOML text, written beside every output.
    quiet : bool
        No progress bar, and no announcements, on stderr.
    resume : bool
        Continue from the directory's checkpoint (ResumeError where there is none, or where the
        case changed since).
    checkpoint_interval_s : float, optional
        Seconds between checkpoints (default: $WORKBENCH_CHECKPOINT_S, else 120).
    """

    def __init__(self, directory: Path | str, solver: str, resolved_case: str,
                 quiet: bool = False, resume: bool = False,
                 checkpoint_interval_s: float | None = None) -> None:
        self.directory = Path(directory)
        self.solver = solver
        self.quiet = quiet
        self.started = time.time()
        self.rows: list[dict] = []
        self.marker_rows: list[list[float | int]] = []
        self.snapshots: list[tuple[float, str, float]] = []
        self.extra_columns: list[str] = []
        self.last_flush = 0.0
        self.finished = False
        self._bar: Any = None  # the tqdm bar, made at the first progress report
        self.target: float | None = None  # the reduction the bar runs to
        self.elapsed_before = 0.0  # wall time spent before a resume
        self.compile_before = 0.0  # of it, compiling kernels
        self.compile_s = 0.0  # compiling kernels since this writer started (the harness adds)
        self.checkpoint_interval_s = float(
            checkpoint_interval_s if checkpoint_interval_s is not None
            else os.environ.get("WORKBENCH_CHECKPOINT_S", 120.0))
        self.last_checkpoint = time.time()
        self._solver_state: dict[str, np.ndarray] | None = None
        self._versions, self._commit = package_versions(), git_commit()  # once: heartbeats
        if resume:
            self._load_checkpoint(resolved_case)
        else:
            if self.directory.exists():
                clear_run_files(self.directory)
            (self.directory / "fields").mkdir(parents=True, exist_ok=True)
            atomic_write(self.directory / "resolved_case.toml", resolved_case)
        self._summary(dict(status="running", reason=""))

    # ----------------------------------------------------------------- checkpoints
    def checkpoint_due(self) -> bool:
        """True when the last checkpoint is older than the checkpoint interval."""
        return time.time() - self.last_checkpoint >= self.checkpoint_interval_s

    def save_checkpoint(self, state: dict) -> None:
        """Store the solver's state (flat dict of arrays and scalars) with the outputs written
        so far, atomically; `--resume` continues from here."""
        self.flush()
        progress = dict(rows=self.rows, marker_rows=self.marker_rows,
                        snapshots=self.snapshots, extra_columns=self.extra_columns,
                        elapsed=self.elapsed_before + time.time() - self.started,
                        compile=self.compile_before + self.compile_s)
        arrays = {f"s_{k}": np.asarray(v) for k, v in state.items()}
        arrays["writer_progress"] = np.array(json.dumps(progress))
        path = self.directory / "checkpoint.npz"
        tmp = self.directory / f".checkpoint.tmp{os.getpid()}.npz"
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        self.last_checkpoint = time.time()

    def resume_state(self) -> dict[str, np.ndarray] | None:
        """The solver state of the checkpoint this writer resumed from, or None."""
        return self._solver_state

    def _load_checkpoint(self, resolved_case: str) -> None:
        path = self.directory / "checkpoint.npz"
        if not path.exists():
            raise ResumeError(f"{self.directory}: no checkpoint to resume from")
        stored = (self.directory / "resolved_case.toml").read_text()
        if stored != resolved_case:
            raise ResumeError(f"{self.directory}: the case changed since the checkpoint was "
                              "written; start a fresh run instead of --resume")
        with np.load(path) as data:
            progress = json.loads(str(data["writer_progress"]))
            self._solver_state = {k[2:]: data[k] for k in data.files if k.startswith("s_")}
        self.rows = progress["rows"]
        self.marker_rows = progress["marker_rows"]
        self.snapshots = [tuple(s) for s in progress["snapshots"]]
        self.extra_columns = progress["extra_columns"]
        self.elapsed_before = progress["elapsed"]
        self.compile_before = progress.get("compile", 0.0)
        self.flush()
        self._write_pvd()

    # ----------------------------------------------------------------- solver-facing API
    def history(self, row: dict) -> None:
        """Append one output row (SI units). Must hold every column of HISTORY_COLUMNS."""
        missing = [c for c in HISTORY_COLUMNS if c not in row]
        if missing:
            raise ValueError(f"history row lacks {missing}")
        bad = [k for k, v in row.items() if not math.isfinite(float(v))]
        if bad:
            raise ValueError(f"history row has non-finite {bad}: the solver must stop first")
        for key in row:
            if key not in HISTORY_COLUMNS and key not in self.extra_columns:
                self.extra_columns.append(key)
        self.rows.append({k: float(v) for k, v in row.items()})
        self.progress(row["reduction"])
        if time.time() - self.last_flush > 2.0:
            self.flush()

    def markers(self, time_s: float, reduction: float, positions: np.ndarray) -> None:
        """Positions (n, 2) of the case's markers at this output step."""
        for k, (x, y) in enumerate(np.asarray(positions, dtype=float)):
            self.marker_rows.append([float(time_s), float(reduction), k, float(x), float(y)])

    def table(self, name: str, columns: list[str], rows: list[dict]) -> None:
        """Write a solver's own table (a CSV named in RUN_FILES, e.g. the FEM's remesh log)
        into the run folder, whole and atomically: one row per dict, in `columns` order."""
        if name not in RUN_FILES or not name.endswith(".csv"):
            raise ValueError(f"table {name!r}: not a CSV file of RUN_FILES {RUN_FILES}")
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(columns)
        writer.writerows([row[c] for c in columns] for row in rows)
        atomic_write(self.directory / name, out.getvalue())

    def snapshot(self, reduction: float, time_s: float, points: np.ndarray, point_data: dict,
                 cells: tuple[str, np.ndarray] | None = None) -> Path:
        """Write one VTU: particles as vertex cells (cells=None) or a mesh ("triangle6", conn).

        point_data holds at least REQUIRED_POINT_DATA; 2-vectors are padded to 3 components.
        """
        import meshio

        missing = [k for k in REQUIRED_POINT_DATA if k not in point_data]
        if missing:
            raise ValueError(f"snapshot lacks point data {missing}")
        points = np.asarray(points, dtype=float)
        xyz = np.column_stack([points, np.zeros(len(points))])
        data = {}
        for name, value in point_data.items():
            value = np.asarray(value, dtype=float)
            if value.ndim == 2 and value.shape[1] == 2:
                value = np.column_stack([value, np.zeros(len(value))])
            data[name] = value
        if cells is None:
            cells = ("vertex", np.arange(len(points)).reshape(-1, 1))
        index = len(self.snapshots)
        name = f"snapshot_{index:03d}.vtu"
        path = self.directory / "fields" / name
        mesh = meshio.Mesh(xyz, [cells], point_data=data)
        tmp = path.with_name(f".{name}.tmp")
        meshio.write(tmp, mesh, file_format="vtu")
        os.replace(tmp, path)
        self.snapshots.append((float(reduction), name, float(time_s)))
        self._write_pvd()
        self.flush()
        return path

    def progress(self, reduction: float, message: str = "") -> None:
        if self.quiet or self.target is None:
            return
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(total=round(self.target * 1000), unit="‰", file=sys.stderr,
                             desc=f"{self.solver} reduction", dynamic_ncols=True,
                             bar_format="{desc} {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt}"
                             " [{elapsed}<{remaining}] {postfix}")
        value = min(round(reduction * 1000), self._bar.total)
        if value > self._bar.n:
            self._bar.update(value - self._bar.n)
        if message:
            self._bar.set_postfix_str(message, refresh=False)

    def announce(self, message: str) -> None:
        """A line for the log and, unless quiet, for the person waiting at the terminal."""
        self.log(message)
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.write(message, file=sys.stderr)
        else:
            print(message, file=sys.stderr, flush=True)

    def log(self, message: str) -> None:
        with open(self.directory / "log.txt", "a") as fh:
            fh.write(f"[{time.time() - self.started:9.2f} s] {message}\n")

    # ----------------------------------------------------------------- harness-facing API
    def flush(self) -> None:
        columns = HISTORY_COLUMNS + self.extra_columns
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(columns)
        for row in self.rows:
            writer.writerow([repr(row.get(c, float("nan"))) for c in columns])
        atomic_write(self.directory / "history.csv", out.getvalue())
        if not self.finished:
            self._summary(dict(status="running", reason=""))  # the heartbeat
        if self.marker_rows:
            out = io.StringIO()
            writer = csv.writer(out, lineterminator="\n")
            writer.writerow(MARKER_COLUMNS)
            for r in self.marker_rows:
                writer.writerow([repr(r[0]), repr(r[1]), r[2], repr(r[3]), repr(r[4])])
            atomic_write(self.directory / "markers.csv", out.getvalue())
        self.last_flush = time.time()

    def finish(self, status: str, reason: str = "", extra: dict | None = None) -> dict:
        if self._bar is not None:
            self._bar.close()
        self.flush()
        summary = dict(status=status, reason=reason, **(extra or {}))
        summary = self._summary(summary)
        if status == "completed":
            (self.directory / "checkpoint.npz").unlink(missing_ok=True)
        self.finished = True
        return summary

    def _write_pvd(self) -> None:
        entries = "\n".join(f'    <DataSet timestep="{r!r}" part="0" file="{name}"/>'
                            for r, name, _ in self.snapshots)
        if not self.snapshots:
            entries = ""
        text = ('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n'
                f"  <Collection>\n{entries}\n  </Collection>\n</VTKFile>\n")
        atomic_write(self.directory / "fields" / "fields.pvd", text)

    def _summary(self, fields: dict) -> dict:
        # compiling kernels is reported apart: it happens on a machine's first run only
        elapsed = self.elapsed_before + time.time() - self.started
        compile_s = self.compile_before + self.compile_s
        summary = dict(
            solver=self.solver,
            wall_time_s=elapsed - compile_s,
            compile_s=compile_s,
            snapshots=[dict(reduction=r, file=f"fields/{n}", time=t)
                       for r, n, t in self.snapshots],
            versions=self._versions,
            git_commit=self._commit,
            threads=int(os.environ.get("NUMBA_NUM_THREADS", os.cpu_count() or 1)),
            pid=os.getpid(),
            host=socket.gethostname(),
            heartbeat=time.time(),
        )
        summary.update(fields)
        atomic_write(self.directory / "summary.json",
                     json.dumps(summary, indent=2, default=_json_default) + "\n")
        return summary


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value)}")
