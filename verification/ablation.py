"""What each piece of the SPH method changes: an ablation table for the disk and homogeneous
cases.

    python -m verification.ablation [--spacing-factor 2] [--fem disk_compression=RUN_DIR]
                                    [--out reports/ablation]

Each variant is the case's SPH run with one switch changed from the default (the plastic
volume projection on, kernel correction off with and without the projection, artificial
stress off, Prandtl-Reuss instead of the radial return, the mirror images off, elastic steel
dies instead of rigid ones) and the paper's method as a whole (Prandtl-Reuss, projection,
elastic dies). Per run: bulge (width change / h0 and the first marker's x displacement / h0
at the final reduction), force at the final reduction, eqps max, area drift (from the
densities, and from the particle positions alone), |energy error| max, wall and CPU time;
against the exact answer (homogeneous compression: force, width, area) and against a FEM run
directory when one is given (disk: width change, marker and force differences).
A FEM run given with --fem is also listed as a row of its own (its bulge, force, eqps max,
area, energy error, wall time).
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

STEEL = ["materials.steel.youngs_modulus=206e9", "materials.steel.poisson_ratio=0.3",
         "materials.steel.density=7800.0"]
ELASTIC_DIES = {
    # the disk's case file already gives the plates a steel material and a thickness
    "disk_compression": ["dies.upper.model=elastic", "dies.lower.model=elastic"],
    "homogeneous_compression": STEEL + [
        f"dies.{d}.{k}" for d in ("upper", "lower")
        for k in ("model=elastic", "material=steel", "thickness=0.004")],
}
# the paper's own projection is the Shao-Lo form
PAPER = ["sph.update=prandtl_reuss", "sph.volume_projection=true",
         "sph.projection_operator=shao_lo", "sph.projection_min_support=1.9"]
VARIANTS = [
    ("default (radial return, correction, artificial stress, images)", []),
    ("volume projection on (exact)", ["sph.volume_projection=true"]),
    ("volume projection, paper's Shao-Lo form", ["sph.volume_projection=true",
                                                 "sph.projection_operator=shao_lo",
                                                 "sph.projection_min_support=1.9"]),
    ("kernel correction off", ["sph.kernel_correction=false"]),
    ("kernel correction off + projection on", ["sph.kernel_correction=false",
                                               "sph.volume_projection=true"]),
    ("artificial stress off", ["sph.artificial_stress=false"]),
    ("Prandtl-Reuss update", ["sph.update=prandtl_reuss"]),
    ("Prandtl-Reuss + return", ["sph.update=prandtl_reuss", "sph.prandtl_reuss_return=true"]),
    ("mirror images off", ["sph.wall_ghosts=false"]),
    ("elastic steel dies", "elastic"),
    ("paper method (Prandtl-Reuss, projection, elastic dies)", "paper"),
]
CASES = ("homogeneous_compression", "disk_compression")


def variant_sets(case: str, sets) -> list[str]:
    """The overrides of one variant for one case (elastic dies need the case's die keys)."""
    if sets == "elastic":
        return list(ELASTIC_DIES[case])
    if sets == "paper":
        return list(ELASTIC_DIES[case]) + PAPER
    return list(sets)


def run_one(name: str, sets: list[str], out: Path) -> tuple[str, dict, pd.DataFrame,
                                                             pd.DataFrame, float, float]:
    """One SPH run into `out`; returns status, problem, history, markers, wall and CPU time
    (CPU time of this process, numba's threads included: the machine may be shared)."""
    import sph

    case = load_case(name, sets)
    problem = case.problem()
    sph.check(problem)
    writer = RunWriter(out, "sph", case.resolved_toml(), quiet=True)
    writer.target = problem["loading"]["reduction"]
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        extras = sph.run(problem, writer)
        status = "completed"
        writer.finish(status, "", extras)
    except sph.PhysicalFailure as exc:
        extras = {}
        status = f"failed: {exc}"
        writer.finish("failed", str(exc), {})
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    hist = pd.read_csv(out / "history.csv")
    marks = pd.read_csv(out / "markers.csv") if (out / "markers.csv").exists() else None
    return status, problem, hist, marks, wall, cpu


def last_snapshot(run_dir: Path) -> Path | None:
    files = sorted((Path(run_dir) / "fields").glob("snapshot_*.vtu"))
    return files[-1] if files else None


def centres_area_ratio(vtu: Path) -> float:
    """Area spanned by the particle centres now over the same at t = 0, from a snapshot:
    the Delaunay triangulation of the initial positions (x - displacement), each triangle's
    signed area now over its area then, summed. It reads the particle positions alone, not
    the densities, so it sees volume the particle arrangement gains or loses that the
    continuity equation (area = sum m / rho) does not."""
    import meshio
    from scipy.spatial import Delaunay

    mesh = meshio.read(vtu)
    x = np.asarray(mesh.points)[:, :2]
    x0 = x - np.asarray(mesh.point_data["displacement"])[:, :2]
    tri = Delaunay(x0).simplices

    def signed(p):
        a, c = p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]
        return a[:, 0] * c[:, 1] - a[:, 1] * c[:, 0]

    s0 = signed(x0)
    keep = np.abs(s0) > 1e-12 * np.abs(s0).max()  # drop the lattice's flat slivers
    return float(np.sum(signed(x)[keep] * np.sign(s0[keep])) / np.sum(np.abs(s0[keep])))


def exact_area_change(problem: dict, reductions) -> np.ndarray:
    """J - 1 of the exact homogeneous path: w h / (w0 h0) - 1 (the elastic volume change)."""
    reductions = np.asarray(reductions, dtype=float)
    w0 = problem["loading"]["width0"]
    ex = homogeneous_compression(problem["workpiece"]["material"], problem["loading"]["h0"],
                                 w0, reductions)
    return ex["width"] / w0 * (1.0 - reductions) - 1.0


def metrics(name, problem, hist, marks, fem_dir, run_dir=None):
    h0 = problem["loading"]["h0"]
    last = hist.iloc[-1]
    r = float(last.reduction)
    area_change = hist.area / hist.area.iloc[0] - 1
    row = dict(reduction=r, width_change_h0=(last.width - hist.width.iloc[0]) / h0,
               force=last.force, eqps_max=last.eqps_max,
               area_drift=float(area_change.iloc[-1]),
               energy_error_max=float(np.abs(hist.energy_error).max()))
    snap = last_snapshot(run_dir) if run_dir is not None else None
    if snap is not None and r > 0:
        row["centres_area_drift"] = centres_area_ratio(snap) - 1.0
    if marks is not None and len(marks):
        m0 = marks[marks.marker == 0]
        row["marker0_dx_h0"] = float((m0.x.iloc[-1] - m0.x.iloc[0]) / h0)
    if name == "homogeneous_compression":
        rows = hist[hist.reduction >= 0.1]
        ex = homogeneous_compression(problem["workpiece"]["material"], h0,
                                     problem["loading"]["width0"], rows.reduction.values)
        row["force_err_exact_max"] = float(np.abs(rows.force.values / ex["force"] - 1).max())
        row["width_err_exact"] = float(rows.width.values[-1] / ex["width"][-1] - 1)
        j = exact_area_change(problem, hist.reduction.values)
        row["area_err_exact_max"] = float(np.abs(area_change.values - j).max())
        if "centres_area_drift" in row:
            row["centres_area_err_exact"] = row["centres_area_drift"] - float(j[-1])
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


def fem_row(name: str, fem_dir: Path) -> dict:
    """The FEM reference run's own values, in the SPH rows' columns."""
    import json

    fh = pd.read_csv(Path(fem_dir) / "history.csv")
    fm = pd.read_csv(Path(fem_dir) / "markers.csv")
    summary = json.loads((Path(fem_dir) / "summary.json").read_text())
    h0 = fh.height.iloc[0]
    last = fh.iloc[-1]
    f0 = fm[fm.marker == 0]
    mesh = summary.get("mesh_size") or summary.get("resolution") or ""
    return dict(case=name, variant=f"FEM reference {mesh}".strip(), status=summary["status"],
                wall_s=round(float(summary["wall_time_s"]), 2), reduction=float(last.reduction),
                width_change_h0=(last.width - fh.width.iloc[0]) / h0, force=last.force,
                eqps_max=last.eqps_max, area_drift=last.area / fh.area.iloc[0] - 1,
                energy_error_max=float(np.abs(fh.energy_error).max()),
                marker0_dx_h0=float((f0.x.iloc[-1] - f0.x.iloc[0]) / h0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m verification.ablation")
    ap.add_argument("--spacing-factor", type=float, default=2.0,
                    help="SPH spacing = this x the case's (2 = the coarse rung)")
    ap.add_argument("--fem", action="append", default=[],
                    help="CASE=RUN_DIR of a FEM run to compare with (same geometry)")
    ap.add_argument("--cases", nargs="*", default=list(CASES))
    ap.add_argument("--variants", nargs="*", default=None,
                    help="only the variants whose label starts with one of these")
    ap.add_argument("--out", default="reports/ablation")
    ap.add_argument("--runs", default=None,
                    help="where the run directories go (default: a temporary directory)")
    args = ap.parse_args(argv)
    import tempfile

    runs = Path(args.runs) if args.runs else Path(tempfile.mkdtemp(prefix="ablation_"))
    fem = dict(item.split("=", 1) for item in args.fem)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants = [v for v in VARIANTS if args.variants is None
                or any(v[0].startswith(p) for p in args.variants)]
    table = []
    for name in args.cases:
        base = load_case(name)
        spacing = base.resolved["sph"]["spacing"] * args.spacing_factor
        for label, sets in variants:
            run_dir = runs / name / label.split(" (")[0].replace(" ", "_").replace(
                "+", "and")
            if run_dir.exists():
                import shutil

                shutil.rmtree(run_dir)
            status, problem, hist, marks, wall, cpu = run_one(
                name, [f"sph.spacing={spacing!r}"] + variant_sets(name, sets), run_dir)
            row = dict(case=name, variant=label, spacing=spacing, status=status,
                       wall_s=round(wall, 2), cpu_s=round(cpu, 2))
            row.update(metrics(name, problem, hist, marks, fem.get(name), run_dir))
            table.append(row)
            print(f"{name:26s} {label:60s} {status[:40]:40s} {wall:6.1f} s", file=sys.stderr)
        if name in fem:
            table.append(fem_row(name, Path(fem[name])))
    df = pd.DataFrame(table)
    df.to_csv(out / "ablation.csv", index=False)
    lines = ["# SPH ablation", "",
             f"SPH spacing = {args.spacing_factor:g} x the case's; final reduction of each run; "
             "bulge = width change / h0; area_drift = sum(m/rho) / its initial value - 1 "
             "(continuity); centres_area_drift = area spanned by the particle centres "
             "(positions only) / its initial value - 1; *_err_exact: against the exact "
             "homogeneous path, whose area change is the elastic volume change (with elastic "
             "dies the path is still the rigid-die one: part of the stroke compresses the "
             "plates); "
             "FEM columns "
             "against the run directories given with "
             f"--fem ({', '.join(f'{k}: {v}' for k, v in fem.items()) or 'none'}); wall_s on a "
             "shared machine (cpu_s: this process's CPU time).", ""]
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
