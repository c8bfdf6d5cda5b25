"""What a sweep's runs cost: one row per run folder of the index, and where the time goes.

A run shared by two studies (the coarse rung is also a ladder rung and the perturbation
study's own-trigger run) is one folder and is counted once. A sweep on `workers` processes
takes at least its longest run, and at least its total run time over `workers`: that bound
is what the page states, beside the totals per solver and per case. The times are those the
runs recorded when they were made (a cached run may come from another day or load). A run
copied from the shipped runs (`shipped.seed`) is marked: a sweep from nothing with the same
key makes only the others.
"""

from __future__ import annotations

import html

import pandas as pd

from .shipped import SEEDED_KEY

COLUMNS = ["case", "solver", "labels", "studies", "status", "wall_time_s", "compile_s",
           "threads", "shipped", "directory"]


def run_time_table(entries) -> pd.DataFrame:
    """One row per distinct run folder of the index entries: its case, solver, the labels
    and studies that share it, its status, wall time (kernel compile excluded), compile
    time and threads as its summary.json records them (NaN where a run has none)."""
    from .rundir import read_summary

    rows = {}
    for e in entries:
        row = rows.get(e["directory"])
        if row is None:
            summary = read_summary(e["directory"]) or {}
            row = rows[e["directory"]] = dict(
                case=e["case"], solver=e["solver"], labels=[], studies=[],
                status=summary.get("status", "missing"),
                wall_time_s=float(summary.get("wall_time_s") or float("nan")),
                compile_s=float(summary.get("compile_s") or 0.0),
                threads=summary.get("threads"), shipped=SEEDED_KEY in summary,
                directory=e["directory"])
        for key, value in (("labels", e["label"]), ("studies", e["study"])):
            if value not in row[key]:
                row[key].append(value)
    table = pd.DataFrame(list(rows.values()), columns=COLUMNS)
    for key in ("labels", "studies"):
        table[key] = table[key].map(" ".join)
    return table


def sweep_bound(table: pd.DataFrame, workers: int) -> dict:
    """Total run time, the longest run (case/solver/labels) and the least wall time a sweep
    of these runs can take on `workers` processes, s (runs without a time left out)."""
    timed = table.dropna(subset=["wall_time_s"])
    if timed.empty:
        return dict(total_s=0.0, longest_s=0.0, longest="", bound_s=0.0, untimed=len(table))
    longest = timed.loc[timed["wall_time_s"].idxmax()]
    total = float(timed["wall_time_s"].sum())
    return dict(total_s=total, longest_s=float(longest["wall_time_s"]),
                longest=f"{longest['case']}/{longest['solver']}/{longest['labels']}",
                bound_s=max(float(longest["wall_time_s"]), total / max(workers, 1)),
                untimed=len(table) - len(timed))


def shipped_text(table: pd.DataFrame, workers: int) -> str:
    """The sentence on the runs copied from the shipped runs ("" when none was)."""
    shipped = table["shipped"].astype(bool)
    if not shipped.any():
        return ""
    made = sweep_bound(table[~shipped], workers)
    return (f" {int(shipped.sum())} of the runs "
            f"({table.loc[shipped, 'wall_time_s'].sum() / 60:.1f} min) were copied from "
            "<code>verification/shipped_runs</code> (made by the same code, packages, threads "
            f"and case), not made here: the runs it made need at least "
            f"{made['bound_s'] / 60:.1f} min on {workers} worker(s).")


def by_case_and_solver(table: pd.DataFrame) -> pd.DataFrame:
    """Runs, total and longest wall time (s) of each case and solver, the costliest first."""
    grouped = table.groupby(["case", "solver"], as_index=False).agg(
        runs=("directory", "size"), total_s=("wall_time_s", "sum"),
        longest_s=("wall_time_s", "max"))
    return grouped.sort_values("total_s", ascending=False, ignore_index=True)


def run_time_html(table: pd.DataFrame, workers: int) -> str:
    """The summary page's section: the sweep's bound, then the table per case and solver."""
    bound = sweep_bound(table, workers)
    per_solver = table.groupby("solver")["wall_time_s"].sum()
    solvers = ", ".join(f"{s.upper()} {t / 60:.1f} min" for s, t in per_solver.items())
    untimed = (f" {bound['untimed']} run(s) without a recorded time are left out."
               if bound["untimed"] else "")
    text = (f"<p>{len(table)} run folders, {bound['total_s'] / 60:.1f} min of run time in all "
            f"({solvers}; kernel compile excluded; each as its run measured it, whatever "
            f"else the machine ran then). The longest is "
            f"{html.escape(bound['longest'])}, {bound['longest_s'] / 60:.1f} min. Run from "
            f"nothing on {workers} worker(s), this sweep takes at least "
            f"{bound['bound_s'] / 60:.1f} min (the longest run, or the total over the "
            f"workers, whichever is more); each run's time is in "
            f"<code>run_times.csv</code>.{untimed}{shipped_text(table, workers)}</p>")
    grouped = by_case_and_solver(table)
    for key in ("total_s", "longest_s"):
        grouped[key] = grouped[key].round(1)
    return "<h2>Run time of this sweep</h2>" + text + grouped.to_html(index=False, border=0)
