"""FEM reference benchmark: the disk case to 50 % at three mesh sizes -> reports/bench/fem.json.

Per mesh size: n_nodes, n_elements, increments, newton_iterations_mean (and total), cutbacks,
remeshes, wall_s and cpu_s, and the shares of wall time in assembly, linear solve and contact.

Run: .venv/bin/python benchmarks/bench_fem.py [--sizes 2e-3,1.4e-3,1e-3] [--reduction 0.5]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import fem_reference  # noqa: E402
from verification.case import load_case  # noqa: E402
from verification.rundir import RunWriter  # noqa: E402


def one(size: float, reduction: float) -> dict:
    case = load_case("disk_compression", [f"fem.mesh_size={size!r}",
                                          f"loading.reduction={reduction!r}",
                                          f"loading.snapshots=[{reduction!r}]"])
    with tempfile.TemporaryDirectory() as tmp:
        writer = RunWriter(Path(tmp) / "run", "fem", case.resolved_toml(), quiet=True)
        load_before = os.getloadavg()[0]
        started = time.perf_counter()
        cpu_started = time.process_time()
        status = "completed"
        try:
            extras = fem_reference.run(case.problem(), writer)
        except fem_reference.PhysicalFailure as exc:
            status, extras = f"failed: {exc}", {}
        wall = time.perf_counter() - started
        cpu = time.process_time() - cpu_started
        last = writer.rows[-1]
    shares = extras.get("physics_steps", {})
    return dict(mesh_size=size, status=status, reduction_reached=last["reduction"],
                n_nodes=extras.get("n_nodes"),
                n_elements=extras.get("n_elements"),
                increments=extras.get("increments"),
                newton_iterations_mean=extras.get("newton_iterations_mean"),
                cutbacks=extras.get("cutbacks"), remeshes=extras.get("remeshes", 0),
                newton_iterations_total=(round(extras["newton_iterations_mean"]
                                               * extras["increments"])
                                         if extras.get("increments") else None),
                wall_s=wall,
                # this machine is shared: CPU time of this process (all its threads) is the
                # figure to compare between code versions; wall time counts the other load
                cpu_s=cpu, load_average_1min=[load_before, os.getloadavg()[0]],
                share_assembly=shares.get("assembly"),
                share_linear_solve=shares.get("linear_solve"),
                share_contact=shares.get("contact"),
                share_other=shares.get("line_search_and_output"),
                force_final=last["force"], width_final=last["width"],
                eqps_max_final=last["eqps_max"],
                threads=extras.get("threads"), linear_solver=extras.get("linear_solver"),
                # PARDISO's threads: MKL_NUM_THREADS, else the FEM's (linear.PardisoLU)
                mkl_threads=int(os.environ.get("MKL_NUM_THREADS", extras.get("threads") or 1)),
                max_penetration_ratio=extras.get("max_penetration_ratio"),
                min_angle_deg=extras.get("min_angle_deg"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", default="2e-3,1.4e-3,1e-3")
    parser.add_argument("--reduction", type=float, default=0.5)
    parser.add_argument("--out", default=str(ROOT / "reports" / "bench" / "fem.json"))
    args = parser.parse_args()
    runs = []
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for size in [float(s) for s in args.sizes.split(",")]:
        result = one(size, args.reduction)
        print(json.dumps(result), flush=True)
        runs.append(result)
        default = next((r for r in runs if r["mesh_size"] == 1e-3), None)
        report = dict(case="disk_compression", reduction=args.reduction,
                      cpu_count=os.cpu_count(), runs=runs,
                      target="default mesh (1 mm) to 50 % in under 60 s",
                      target_met=bool(default and default["status"] == "completed"
                                      and default["wall_s"] < 60.0))
        out.write_text(json.dumps(report, indent=2) + "\n")  # after every run
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
