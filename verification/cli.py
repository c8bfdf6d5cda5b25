"""Command line: `python -m verification {run,verify,show,schema,report,reference}`.

Exit codes: 0 done, 2 invalid input (one line naming file and key), 3 the run failed
physically (diverged, did not converge, penetrated a die).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .schema import CaseError

EPILOG = "Exit codes: 0 done, 2 invalid input, 3 the run failed physically."


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m verification",
        description="SPH / FEM verification workbench for plane-strain metal forming.",
        epilog=EPILOG)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run one case with one solver", epilog=EPILOG,
                         description="Run CASE (a file, or the name of a shipped case) with one "
                         "solver into its run directory.")
    run.add_argument("case", metavar="CASE")
    run.add_argument("--solver", required=True, choices=["sph", "fem"])
    run.add_argument("--out", metavar="DIR", type=Path,
                     help="the run directory itself (default runs/<case file name>/<solver>/, or "
                     "runs/<case>/<solver>/ for a shipped case given by name)")
    run.add_argument("--set", dest="sets", metavar="K=V", action="append", default=[],
                     help="override a case key, e.g. --set sph.spacing=2e-3 (repeatable)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--resume", action="store_true",
                     help="continue an interrupted run from its last checkpoint")
    run.add_argument("--force", action="store_true",
                     help="write into DIR even where it holds files that are not a run of this "
                     "case (only a run's own files are replaced; the others are kept)")

    verify = sub.add_parser("verify", help="run both solvers and write comparison reports",
                            epilog=EPILOG)
    verify.add_argument("cases", metavar="CASE", nargs="*",
                        help="cases to verify (default: every shipped case)")
    verify.add_argument("--quick", action="store_true", help="reduced set, coarse resolution")
    verify.add_argument("--set", dest="sets", metavar="K=V", action="append", default=[],
                        help="override applied to every run (repeatable)")
    verify.add_argument("--scheduler", metavar="ADDRESS",
                        help="send the runs to an existing Dask cluster instead of a local one")
    verify.add_argument("--workers", type=int, help="local Dask workers (default: cores)")
    verify.add_argument("--root", type=Path, default=Path("runs") / "verify",
                        help="where runs are cached (default runs/verify)")
    verify.add_argument("--fresh-fem", action="store_true",
                        help="make every FEM run here, none from verification/shipped_runs")

    ship = sub.add_parser("ship", help="ship the FEM runs of the last full verify as data "
                          "(verification/shipped_runs)", epilog=EPILOG)
    ship.add_argument("--root", type=Path, default=Path("runs") / "verify",
                      help="the sweep whose index.json names the runs (default runs/verify)")

    report = sub.add_parser("report", help="rebuild the reports from the run directories",
                            epilog=EPILOG)
    report.add_argument("--root", type=Path, default=Path("runs") / "verify")
    report.add_argument("--allow-stale", action="store_true",
                        help="compare runs made by another code version anyway")

    show = sub.add_parser("show", help="draw a case's geometry to scale", epilog=EPILOG,
                          description="Draw the workpiece outline and die profiles to scale, "
                          "with the SPH particles and the FEM mesh where those solvers exist.")
    show.add_argument("case", metavar="CASE")
    show.add_argument("--out", metavar="FILE.png", type=Path,
                      help="image file (default reports/<case file name>/geometry.png)")
    show.add_argument("--set", dest="sets", metavar="K=V", action="append", default=[])

    reference = sub.add_parser(
        "reference", help="make the shipped finer FEM reference (an hour or more per case)",
        epilog=EPILOG, description="Run each CASE's fine FEM rung and package it into "
        "verification/reference/<case>/ (not part of verify); with --from, package a finished "
        "FEM run folder instead of running.")
    reference.add_argument("cases", metavar="CASE", nargs="*",
                           help="default: every case with a reference mesh size")
    reference.add_argument("--from", dest="source", metavar="RUN_DIR", type=Path,
                           help="a completed FEM run folder of the one CASE to package")
    reference.add_argument("--mesh-size", type=float, help="the FEM mesh size [m]")
    reference.add_argument("--command", dest="made_by", metavar="COMMAND",
                           help="the command that made RUN_DIR (recorded)")

    sub.add_parser("schema", help="print every case key with its default, unit and range",
                   epilog=EPILOG)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return dispatch(args)
    except CaseError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def dispatch(args) -> int:
    if args.command == "schema":
        from .schema import schema_text

        print(schema_text())
        return 0
    from .case import load_case

    if args.command == "run":
        from .harness import default_run_dir, run_case

        case = load_case(args.case, args.sets)
        code, summary = run_case(case, args.solver, args.out, quiet=args.quiet,
                                 resume=args.resume, force=args.force)
        out = args.out or default_run_dir(case, args.solver)
        if code == 0:
            compiling = summary.get("compile_s") or 0.0
            extra = f", and {compiling:.1f} s compiling kernels" if compiling >= 0.1 else ""
            print(f"completed: {out} ({summary['wall_time_s']:.1f} s{extra})")
        else:
            print(f"failed: {summary['reason']}\n  run directory: {out}", file=sys.stderr)
        return code
    if args.command == "show":
        from .show import draw_case

        case = load_case(args.case, args.sets)
        out = args.out or Path("reports") / case.run_name / "geometry.png"
        notes = draw_case(case, out)
        for note in notes:
            print(note)
        print(f"wrote {out}")
        return 0
    if args.command == "verify":
        from .verify import verify

        return verify(args.cases, quick=args.quick, sets=args.sets, scheduler=args.scheduler,
                      root=args.root, workers=args.workers, fresh_fem=args.fresh_fem)
    if args.command == "ship":
        from .shipped import ship

        try:
            out = ship(args.root / "index.json")
        except (OSError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"shipped {len(out)} FEM runs to {out[0].parent.parent.parent}")
        return 0
    if args.command == "report":
        from .verify import write_reports

        return write_reports(args.root, allow_stale=args.allow_stale)
    if args.command == "reference":
        return make_reference(args)
    raise AssertionError(args.command)


def make_reference(args) -> int:
    from .reference import MESH_SIZES, ReferenceError, generate, package

    try:
        if args.source:
            if len(args.cases) > 1:
                raise ReferenceError("--from packages one run folder: name at most one CASE")
            out = package(args.source, args.cases[0] if args.cases else None,
                          command=args.made_by)
            print(f"packaged {args.source} -> {out}")
            return 0
        for case in args.cases or sorted(MESH_SIZES):
            print(f"{case}: running the reference FEM rung (an hour or more)", flush=True)
            print(f"wrote {generate(case, args.mesh_size)}")
    except ReferenceError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2 if args.source else 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
