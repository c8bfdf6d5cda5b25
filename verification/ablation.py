"""What each piece of the SPH method changes: an ablation table for the disk and homogeneous
cases (SPH paper-method issue, item 5).

    python -m verification.ablation [--spacing-factor 2] [--fem disk_compression=RUN_DIR]
                                    [--out reports/ablation]

Each variant is the case's SPH run with one switch changed from the default (kernel
correction off, artificial stress off, Prandtl-Reuss instead of the radial return, the mirror
images off, the plastic volume projection on). Per run: bulge (width change / h0 and the
first marker's x displacement / h0 at the final reduction), force at the final reduction,
eqps max, area drift, |energy error| max, run time; against the exact answer (homogeneous
compression: force and width) and against a
FEM run directory when one is given (disk: width change, marker and force differences).
Variants that the solver does not provide yet (elastic die bodies) are listed with status
"not available" rather than left out.
Writes `ablation.csv` and `ablation.md` under --out (the run directories under --runs, a
temporary directory by default).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from .case import load_case
from .exact import homogeneous_compression
from .rundir import RunWriter

VARIANTS = [
    ("default (radial return, correction, artificial stress, images)", []),
    ("kernel correction off", ["sph.kernel_correction=false"]),
    ("artificial stress off", ["sph.artificial_stress=false"]),
    ("Prandtl-Reuss update", ["sph.update=prandtl_reuss"]),
    ("Prandtl-Reuss + return", ["sph.update=prandtl_reuss", "sph.prandtl_reuss_return=true"]),
    ("mirror images off", ["sph.wall_ghosts=false"]),
    ("volume projection on", ["sph.volume_projection=true"]),
]
MISSING = [
    ("elastic steel dies", "model = \"elastic\" dies are not implemented yet"),
]
CASES = ("homogeneous_compression", "disk_compression")


def run_one(name: str, sets: list[str], out: Path) -> tuple[str, dict, pd.DataFrame,
                                                             pd.DataFrame, float]:
    import sph

    case = load_case(name, sets)
    problem = case.problem()
    sph.check(problem)
    writer = RunWriter(out, "sph", case.resolved_toml(), quiet=True)
    writer.target = problem["loading"]["reduction"]
    t0 = time.perf_counter()
    try:
        extras = sph.run(problem, writer)
        status = "completed"
        writer.finish(status, "", extras)
    except sph.PhysicalFailure as exc:
        extras = {}
        status = f"failed: {exc}"
        writer.finish("failed", str(exc), {})
    wall = time.perf_counter() - t0
    hist = pd.read_csv(out / "history.csv")
    marks = pd.read_csv(out / "markers.csv") if (out / "markers.csv").exists() else None
    return status, problem, hist, marks, wall


def metrics(name, problem, hist, marks, fem_dir):
    h0 = problem["loading"]["h0"]
    last = hist.iloc[-1]
    r = float(last.reduction)
    row = dict(reduction=r, width_change_h0=(last.width - hist.width.iloc[0]) / h0,
               force=last.force, eqps_max=last.eqps_max,
               area_drift=last.area / hist.area.iloc[0] - 1,
               energy_error_max=float(np.abs(hist.energy_error).max()))
    if marks is not None and len(marks):
        m0 = marks[marks.marker == 0]
        row["marker0_dx_h0"] = float((m0.x.iloc[-1] - m0.x.iloc[0]) / h0)
    if name == "homogeneous_compression":
        rows = hist[hist.reduction >= 0.1]
        ex = homogeneous_compression(problem["workpiece"]["material"], h0,
                                     problem["loading"]["width0"], rows.reduction.values)
        row["force_err_exact_max"] = float(np.abs(rows.force.values / ex["force"] - 1).max())
        row["width_err_exact"] = float(rows.width.values[-1] / ex["width"][-1] - 1)
    if fem_dir is not None:
        fh = pd.read_csv(Path(fem_dir) / "history.csv")
        fm = pd.read_csv(Path(fem_dir) / "markers.csv")
        f_width = np.interp(r, fh.reduction, fh.width) - fh.width.iloc[0]
        row["bulge_diff_fem_h0"] = row["width_change_h0"] - f_width / h0
        rows = hist[hist.reduction >= 0.1]
        row["force_diff_fem_max"] = float(np.abs(
            rows.force.values / np.interp(rows.reduction.values, fh.reduction, fh.force)
            - 1).max())
        if "marker0_dx_h0" in row:
            f0 = fm[fm.marker == 0]
            row["marker0_diff_fem_h0"] = row["marker0_dx_h0"] - float(
                (np.interp(r, f0.reduction, f0.x) - f0.x.iloc[0]) / h0)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m verification.ablation")
    ap.add_argument("--spacing-factor", type=float, default=2.0,
                    help="SPH spacing = this x the case's (2 = the coarse rung)")
    ap.add_argument("--fem", action="append", default=[],
                    help="CASE=RUN_DIR of a FEM run to compare with (same geometry)")
    ap.add_argument("--cases", nargs="*", default=list(CASES))
    ap.add_argument("--out", default="reports/ablation")
    ap.add_argument("--runs", default=None,
                    help="where the run directories go (default: a temporary directory)")
    args = ap.parse_args(argv)
    import tempfile

    runs = Path(args.runs) if args.runs else Path(tempfile.mkdtemp(prefix="ablation_"))
    fem = dict(item.split("=", 1) for item in args.fem)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = []
    for name in args.cases:
        base = load_case(name)
        spacing = base.resolved["sph"]["spacing"] * args.spacing_factor
        for label, sets in VARIANTS:
            run_dir = runs / name / label.split(" (")[0].replace(" ", "_").replace(
                "+", "and")
            if run_dir.exists():
                import shutil

                shutil.rmtree(run_dir)
            status, problem, hist, marks, wall = run_one(
                name, [f"sph.spacing={spacing!r}"] + sets, run_dir)
            row = dict(case=name, variant=label, spacing=spacing, status=status,
                       wall_s=round(wall, 2))
            row.update(metrics(name, problem, hist, marks, fem.get(name)))
            table.append(row)
            print(f"{name:26s} {label:60s} {status[:40]:40s} {wall:6.1f} s", file=sys.stderr)
        for label, why in MISSING:
            table.append(dict(case=name, variant=label, spacing=spacing,
                              status=f"not available: {why}"))
    df = pd.DataFrame(table)
    df.to_csv(out / "ablation.csv", index=False)
    lines = ["# SPH ablation", "",
             f"SPH spacing = {args.spacing_factor:g} x the case's; final reduction of each run; "
             "bulge = width change / h0; FEM columns against the run directories given with "
             f"--fem ({', '.join(f'{k}: {v}' for k, v in fem.items()) or 'none'}).", ""]
    cols = [c for c in df.columns if c not in ("spacing",)]
    lines.append("| " + " | ".join(cols) + " |")
    lines.append("|" + "---|" * len(cols))
    for _, r in df.iterrows():
        cells = []
        for c in cols:
            v = r.get(c)
            if isinstance(v, float):
                cells.append("" if np.isnan(v) else f"{v:.4g}")
            else:
                cells.append(str(v))
        lines.append("| " + " | ".join(cells) + " |")
    (out / "ablation.md").write_text("\n".join(lines) + "\n")
    print(out / "ablation.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
