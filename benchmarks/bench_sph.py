"""SPH performance benchmark: writes reports/bench/sph.json (`make bench`).

For N ~ 1e3, 1e4, 1e5 particles of an elastic-plastic block under compression (the
homogeneous case at the solver's default h = 1.5 dx: 24 neighbours inside, 20-25 as the
target asks): steps, wall time,
particle-steps/s, pair interactions/s (N x neighbours_mean per step), the share of each physics
step; a bare one-pass pair loop (kernel gradient, momentum and velocity-gradient sums over the
same neighbour table, nothing else) as the ceiling and the full step's fraction of it; the
fitted slope of cost per step against N; the default disk case to 50 % (wall time); the
compile time apart; and whether a second process recompiles anything (numba cache).

Usage: .venv/bin/python benchmarks/bench_sph.py [--quick]   (--quick: skip N = 1e5 and the disk)
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numba
import numpy as np
from numba import njit, prange

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import sph  # noqa: E402
from sph import kernels  # noqa: E402
from sph.runner import choose_threads  # noqa: E402
from sph.solver import Simulation  # noqa: E402
from verification.case import load_case  # noqa: E402


@njit(cache=True, parallel=True)
def bare_pair_loop(x, v, m, rho, stress, nbr, count, h, acc, L):
    """Ceiling: one pass of kernel gradient + momentum + velocity-gradient sums."""
    n = x.shape[0]
    supp2 = 4.0 * h * h
    for i in prange(n):
        ax = 0.0
        ay = 0.0
        l0 = 0.0
        l1 = 0.0
        l2 = 0.0
        l3 = 0.0
        ri2 = 1.0 / (rho[i] * rho[i])
        for k in range(count[i]):
            j = nbr[i, k]
            dx0 = x[i, 0] - x[j, 0]
            dx1 = x[i, 1] - x[j, 1]
            r2 = dx0 * dx0 + dx1 * dx1
            if r2 >= supp2 or r2 == 0.0:
                continue
            r = math.sqrt(r2)
            g = kernels.kernel_dw(r, h, 0) / r
            wx = g * dx0
            wy = g * dx1
            rj2 = 1.0 / (rho[j] * rho[j])
            txx = stress[i, 0] * ri2 + stress[j, 0] * rj2
            tyy = stress[i, 1] * ri2 + stress[j, 1] * rj2
            txy = stress[i, 2] * ri2 + stress[j, 2] * rj2
            ax += m[j] * (txx * wx + txy * wy)
            ay += m[j] * (txy * wx + tyy * wy)
            vj = m[j] / rho[j]
            dv0 = v[j, 0] - v[i, 0]
            dv1 = v[j, 1] - v[i, 1]
            l0 += vj * dv0 * wx
            l1 += vj * dv0 * wy
            l2 += vj * dv1 * wx
            l3 += vj * dv1 * wy
        acc[i, 0] = ax
        acc[i, 1] = ay
        L[i, 0] = l0
        L[i, 1] = l1
        L[i, 2] = l2
        L[i, 3] = l3


def interacting_neighbours(x, nbr, count, support):
    """Mean number of neighbours strictly inside the kernel support (the list also holds the
    skin). At h = 1.5 dx the four lattice neighbours at 3 dx sit on the support's edge, where
    W = W' = 0; rounding puts some of them a hair inside, so they are left out by a relative
    margin of 1e-9 (they cost a kernel evaluation and add nothing)."""
    rows = np.arange(nbr.shape[1])[None, :] < count[:, None]
    d = x[:, None, :] - x[np.where(rows, nbr, 0)]
    inside = rows & ((d ** 2).sum(axis=2) < (support * (1.0 - 1e-9)) ** 2)
    return float(inside.sum(axis=1).mean())


def block_problem(n_target: int):
    side = 0.02
    m = int(round(math.sqrt(n_target)))
    spacing = side / m
    case = load_case("homogeneous_compression",
                     [f"sph.spacing={spacing!r}", "sph.ramp_time=0.0"])
    return case.problem()


def advance(sim: Simulation, steps: int) -> None:
    for _ in range(steps):
        sim.compute_rates()
        dt = sim.auto_dt(sim.vmax)
        sim.dt_last = dt
        sim.kick_drift(dt)
        sim.t += dt
        sim.dt_prev = dt
        sim.step_index += 1


def bench_block(n_target: int, steps: int) -> dict:
    problem = block_problem(n_target)
    sim = Simulation(problem)
    n = len(sim.workpiece.x)
    threads = choose_threads(n)
    numba.set_num_threads(threads)
    advance(sim, 5)  # warm-up (compiled already); start-up transients
    for s in sim.steps:
        s.seconds = 0.0
    sim.integrate_seconds = 0.0
    t0 = time.perf_counter()
    advance(sim, steps)
    wall = time.perf_counter() - t0
    b = sim.workpiece
    nmean = interacting_neighbours(b.x, b.nbr, b.count, 2.0 * b.h)
    entries = float(b.count.mean())  # neighbour-list entries, the Verlet skin included
    # bare loop on the same neighbour table, same thread count
    acc = np.zeros((n, 2))
    L = np.zeros((n, 4))
    bare_pair_loop(b.x, b.v, b.m, b.rho, b.stress, b.nbr, b.count, b.h, acc, L)
    reps = max(steps, 20)
    t1 = time.perf_counter()
    for _ in range(reps):
        bare_pair_loop(b.x, b.v, b.m, b.rho, b.stress, b.nbr, b.count, b.h, acc, L)
    bare = (time.perf_counter() - t1) / reps
    per_step = wall / steps
    pairs = n * nmean
    return dict(
        n_particles=n, neighbours_mean=nmean, list_entries_mean=entries,
        smoothing_ratio=sim.h / sim.spacing, threads=threads,
        steps=steps, wall_s=wall, seconds_per_step=per_step,
        particle_steps_per_s=n / per_step, pair_interactions_per_s=pairs / per_step,
        bare_loop_seconds=bare, bare_pair_interactions_per_s=pairs / bare,
        fraction_of_bare_loop=bare / per_step,
        step_shares=sim.physics_steps(),
    )


def compile_probe(cache_dir: str | None = None) -> dict:
    """A fresh process runs a tiny case; reports load/compile time and numba cache misses.

    With `cache_dir` the process uses that numba cache (empty on the first call: the compile
    time; filled on the second: a second run must not recompile)."""
    code = (
        "import time, json; t=time.perf_counter();"
        "import sph, numba;"
        "from sph import kernels, passes, material, contact, integrate, records;"
        "from verification.case import load_case;"
        "p=load_case('homogeneous_compression',['sph.spacing=4e-3','loading.reduction=0.01',"
        "'loading.snapshots=[0.01]']).problem(); sph.run(p);"
        "misses=0\n"
        "for mod in (kernels, passes, material, contact, integrate, records):\n"
        "    for f in vars(mod).values():\n"
        "        st=getattr(f,'stats',None)\n"
        "        if st is not None: misses+=sum(st.cache_misses.values())\n"
        "print(json.dumps(dict(seconds=time.perf_counter()-t, cache_misses=misses)))"
    )
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, env=env, timeout=900)
    if out.returncode != 0:
        return dict(error=out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_disk() -> dict:
    case = load_case("disk_compression")
    problem = case.problem()
    t0 = time.perf_counter()
    extras = sph.run(problem)
    wall = time.perf_counter() - t0
    return dict(wall_s=wall, n_particles=extras["n_particles"], steps=extras["steps"],
                particle_steps_per_s=extras["particle_steps_per_s"],
                energy_error_max=extras["energy_error_max"], final_force=extras["final_force"],
                threads=extras["numba_threads"], target_s=60.0, meets_target=wall < 60.0)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    quick = "--quick" in argv
    import tempfile

    with tempfile.TemporaryDirectory() as fresh:
        first = compile_probe(fresh)  # empty cache: compiles every kernel
        second = compile_probe(fresh)  # same cache: must load, not recompile
    compile_probe()  # make sure the project's own cache is filled for the timings below
    sizes = [(1_000, 400), (10_000, 100)] + ([] if quick else [(100_000, 20)])
    blocks = [bench_block(n, s) for n, s in sizes]
    ns = np.array([b["n_particles"] for b in blocks], float)
    cost = np.array([b["seconds_per_step"] for b in blocks])
    slope = float(np.polyfit(np.log(ns), np.log(cost), 1)[0]) if len(ns) > 1 else None
    big = [b for b in blocks if b["n_particles"] >= 9000]
    report = dict(
        machine=dict(cpus=os.cpu_count(), numba_threads=numba.config.NUMBA_NUM_THREADS),
        compile=dict(first_process=first, second_process=second,
                     recompiles_on_second_run=second.get("cache_misses", -1) > 0),
        blocks=blocks,
        cost_per_step_slope_vs_n=slope,
        targets=dict(
            particle_steps_per_s_at_least=1e6,
            fraction_of_bare_loop_at_least=0.35,
            met_particle_steps=all(b["particle_steps_per_s"] >= 1e6 for b in big),
            met_fraction=all(b["fraction_of_bare_loop"] >= 0.35 for b in big),
        ),
    )
    if not quick:
        report["disk_compression_default"] = bench_disk()
    out = ROOT / "reports" / "bench" / "sph.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
