"""Run one case with one solver into its run directory.

The harness validates the case, asks the solver to check its own section, and only then
creates the run directory, so bad input never leaves partial output that looks like a result.
"""

from __future__ import annotations

import importlib
import os
import shutil
import sys
import time
import traceback
from contextlib import contextmanager
from pathlib import Path

from numba.core import event

from .case import Case
from .rundir import ResumeError, RunWriter, read_summary, reuse_refusal, run_state
from .runner import code_version
from .schema import CaseError

SOLVER_PACKAGES = {"sph": "sph", "fem": "fem_reference"}
EXIT_OK, EXIT_INPUT, EXIT_FAILED = 0, 2, 3


def solver_module(name: str):
    if name not in SOLVER_PACKAGES:
        raise CaseError("--solver", "", f"unknown solver '{name}' (one of: sph, fem)")
    return importlib.import_module(SOLVER_PACKAGES[name])


def default_run_dir(case: Case, solver: str) -> Path:
    """runs/<case file stem>/<solver>/ for a case given as a file, runs/<name>/<solver>/ for a
    shipped case given by name."""
    return Path("runs") / case.run_name / solver


def check_problem(case: Case, solver: str) -> dict:
    """The problem dict, after the solver has checked its own parameters (CaseError if not)."""
    module = solver_module(solver)
    problem = case.problem()
    check = getattr(module, "check", None)
    if check is None:
        raise CaseError(case.source, solver, f"the {solver} solver is not available yet")
    try:
        check(problem)
    except module.InputError as exc:
        key = getattr(exc, "key", solver)
        raise CaseError(case.source, key, getattr(exc, "message", str(exc)),
                        show_value=False) from None
    return problem


COMPILING = "compiling kernels (first run only)"


class CompileListener(event.Listener):
    """Announces numba's first compilation of a run and adds up the time spent compiling onto
    the writer, which reports it apart from the run's wall time. Compilations nest (a kernel
    compiles the kernels it calls), so only the outermost spans are timed."""

    def __init__(self, writer: RunWriter):
        self.writer = writer
        self.depth = 0
        self.began = 0.0
        self.seconds = 0.0
        self.spans = 0

    def on_start(self, ev) -> None:
        if self.depth == 0:
            if self.spans == 0:
                self.writer.announce(COMPILING)
            self.began = time.perf_counter()
        self.depth += 1

    def on_end(self, ev) -> None:
        self.depth -= 1
        if self.depth == 0:
            spent = time.perf_counter() - self.began
            self.seconds += spent
            self.spans += 1
            self.writer.compile_s += spent

    @contextmanager
    def installed(self):
        with event.install_listener("numba:compile", self):
            yield self


MIN_FREE_BYTES = 64 * 2**20


class OutputError(CaseError):
    """The run directory cannot be written: found at start, before any solver work."""


def preflight_output(out: Path, resolved_case: str | None = None, force: bool = False) -> None:
    """Fail at start, with one line, when the run directory cannot be written or the disk is
    (nearly) full, rather than with a traceback halfway through a run; and, unless `force`,
    when it is a folder of someone else's files or of another case's run."""
    out = Path(out)
    if resolved_case is not None and not force:
        why = reuse_refusal(out, resolved_case)
        if why:
            raise OutputError(str(out), "--out", f"{why}; choose another folder, or pass "
                              "--force to write the run into it (its other files are kept)",
                              show_value=False)
    parent = out.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        probe = parent / f".write_probe_{os.getpid()}"
        probe.write_bytes(b"probe")
        probe.unlink()
    except OSError as exc:
        raise OutputError(str(out), "--out", f"cannot write the run directory here "
                          f"({exc.strerror or exc})", show_value=False) from None
    free = shutil.disk_usage(parent).free
    if free < MIN_FREE_BYTES:
        raise OutputError(str(out), "--out", f"only {free / 2**20:.1f} MiB free on this disk; a "
                          f"run needs at least {MIN_FREE_BYTES / 2**20:.0f} MiB",
                          show_value=False)


def run_case(case: Case, solver: str, out: Path | None = None, quiet: bool = False,
             resume: bool = False, force: bool = False) -> tuple[int, dict]:
    """Run `case` with `solver` into `out`; returns (exit code, summary).

    Raises CaseError (exit 2) before any output exists when the input is invalid, or when
    `out` holds files that are not a run of this case (unless `force`). With `resume`,
    continues from the run directory's last checkpoint.
    """
    module = solver_module(solver)
    out = Path(out) if out is not None else default_run_dir(case, solver)
    preflight_output(out, case.resolved_toml(), force)
    problem = check_problem(case, solver)
    if not resume and not quiet and run_state(read_summary(out)) == "interrupted" and (
            out / "checkpoint.npz").exists():
        print(f"note: {out} holds an interrupted run; starting afresh (--resume continues it "
              "from its checkpoint)", file=sys.stderr)
    try:
        writer = RunWriter(out, solver, case.resolved_toml(), quiet=quiet, resume=resume)
    except ResumeError as exc:
        raise CaseError(str(out), "--resume", str(exc).split(": ", 1)[-1],
                        show_value=False) from None
    writer.target = problem["loading"]["reduction"]
    version = dict(code_version=code_version(solver), overrides=list(case.overrides))
    if resume:
        writer.log("resumed from checkpoint")
    try:
        with CompileListener(writer).installed():
            extra = module.run(problem, writer) or {}
    except module.PhysicalFailure as exc:
        writer.log(f"FAILED: {exc}")
        return EXIT_FAILED, writer.finish("failed", str(exc), version)
    except KeyboardInterrupt:
        writer.finish("failed", "interrupted by the user", version)
        raise
    except Exception as exc:  # a solver bug: record it, never leave a "running" summary
        writer.log(traceback.format_exc())
        writer.finish("failed", f"internal error: {type(exc).__name__}: {exc}", version)
        raise
    extra = {k: v for k, v in dict(extra).items() if k not in ("wall_time_s", "compile_s")}
    return EXIT_OK, writer.finish("completed", "", {**extra, **version})
