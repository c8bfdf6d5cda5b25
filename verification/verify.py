"""`verify`: run both solvers on each case (cached, through dask), then write the reports."""

from __future__ import annotations

import sys
from pathlib import Path

from .case import CASES_DIR
from .studies import specs_for

RUN_ROOT = Path("runs") / "verify"
REPORTS = Path("reports")


def shipped_cases() -> list[str]:
    return sorted(p.stem for p in CASES_DIR.glob("*.toml"))


def verify(cases, quick: bool = False, sets=(), scheduler: str | None = None,
           root: Path = RUN_ROOT, reports: Path = REPORTS, workers: int | None = None,
           fresh_fem: bool = False) -> int:
    """fresh_fem: make every FEM run here, never from the shipped runs (`shipped`)."""
    from . import report
    from .runner import ClusterError, run_all
    from .shipped import SHIPPED_DIR

    names = list(cases) or shipped_cases()
    specs = [spec for name in names for spec in specs_for(name, quick, sets, bool(cases))]
    left = [n for n in names if not any(s.case == n for s in specs)]
    if left:
        key = "quick" if quick else "full"
        print(f"{key} set: leaves out {', '.join(left)} ([compare] {key} = false; name a case "
              "to run it)")
    try:
        results = run_all(specs, root, scheduler=scheduler, workers=workers,
                          shipped=None if fresh_fem else SHIPPED_DIR)
    except ClusterError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for line in unfinished(specs, results):
        print(line)
    report.write_index(root, index_entries(specs, root, results))
    return write_reports(root, reports)


def unfinished(specs, results: dict) -> list[str]:
    """One line per run this sweep has no result of: interrupted (its process died; the next
    verify resumes it), still running elsewhere, or ended in an error."""
    from .rundir import run_state

    lines = []
    for s in dict.fromkeys(specs):
        state = run_state(results[s])
        if state in ("interrupted", "running", "error"):
            lines.append(f"{state:<11} {s.case}/{s.solver}/{s.label}: "
                         f"{results[s].get('reason', '')} ({results[s]['directory']})")
    return lines


def index_entries(specs, root: Path, results: dict) -> list[dict]:
    """What the report reads: each run's case, solver, study, directory and state."""
    from .rundir import run_state

    return [dict(case=s.case, solver=s.solver, label=s.label, study=s.study,
                 sets=list(s.sets), meta=[list(m) for m in s.meta],
                 directory=results[s]["directory"], status=run_state(results[s]))
            for s in specs]


def write_reports(root: Path = RUN_ROOT, reports: Path = REPORTS, allow_stale=False) -> int:
    """Rebuild the reports; exit 0 only when checks were made and every one passes, 2 when
    the index or shortfalls.toml cannot be read."""
    from . import report

    try:
        checks = report.build(root, reports, allow_stale=allow_stale)
    except (report.StaleRunError, report.ReportInputError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    failed = [c for c in checks if not c.passed]
    width = max((len(c.name) for c in checks), default=10)
    for c in checks:
        print(f"{'pass' if c.passed else 'FAIL'}  {c.case:<24} {c.name:<{width}} "
              f"{c.measured:10.4g} <= {c.tolerance:<8.4g} ({c.norm})")
    print(f"{len(checks) - len(failed)} of {len(checks)} checks pass; report: "
          f"{reports / 'index.html'}")
    for line in shortfall_lines(checks):
        print(line)
    if not checks:
        print(f"error: no check was made from {Path(root) / report.INDEX}", file=sys.stderr)
    return 1 if failed or not checks else 0


def shortfall_lines(checks) -> list[str]:
    """How the failures stand against shortfalls.toml, and its stale entries."""
    from . import report

    known = report.known_shortfalls()
    states = [(c, report.shortfall_state(c, known.get((c.case, c.name)))) for c in checks]
    failed = [s for c, s in states if not c.passed]
    lines = []
    if failed:
        unknown = len(failed) - failed.count("known")
        lines.append(f"{len(failed)} failing: {failed.count('known')} known shortfalls within "
                     f"their band, {unknown} NOT known shortfalls "
                     f"({failed.count('outside band')} of them outside their band)")
    lines += [f"stale shortfall entry: {c.case} / {c.name} passes ({c.measured:.4g} <= "
              f"{c.tolerance:.4g}); remove it from {report.SHORTFALLS_FILE.name}"
              for c, s in states if s == "stale"]
    return lines
