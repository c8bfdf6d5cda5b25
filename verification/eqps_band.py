"""Where the SPH - FEM eqps difference lies: near the outline or inside.

For each snapshot of a case's default runs (from the verify run cache), the relative L2
differences of the report (`report.snapshot_difference`): at the SPH particles (the check's
norm, `particles_*`) and on the common grid over the region inside both outlines (the
picture, `grid_*`), each beside its sampling floor; the same restricted to the points more
than k SPH spacings inside the FEM outline (k = 1, 2, 3), and the share of the squared
difference within 2 spacings of the outline.

Run: python -m verification.eqps_band CASE [--root runs/verify]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from . import report
from .metrics import Run, distance_to_polygon  # noqa: F401 (the band's distance)


def band_row(where, test, ref, weight, outline, spacing: float, prefix: str) -> dict:
    """rel_l2 of test - ref (weighted), beyond k spacings of `outline`, and the share of the
    squared difference within 2 spacings of it."""
    ok = np.isfinite(test) & np.isfinite(ref)
    depth = np.full(len(where), np.nan)
    depth[ok] = distance_to_polygon(where[ok], outline)
    squared, norm = weight * (test - ref) ** 2, weight * ref**2
    row = {f"{prefix}_rel_l2": float(np.sqrt(squared[ok].sum() / norm[ok].sum())),
           f"{prefix}_points": int(ok.sum())}
    for k in (1, 2, 3):
        inner = ok & (depth > k * spacing)
        row[f"{prefix}_rel_l2_beyond_{k}_spacings"] = float(
            np.sqrt(squared[inner].sum() / norm[inner].sum()))
    row[f"{prefix}_share_within_2_spacings"] = float(
        squared[ok & (depth <= 2 * spacing)].sum() / squared[ok].sum())
    return row


def band_table(sph: Run, fem: Run, reductions) -> list[dict]:
    rows = []
    for reduction in reductions:
        diff, outlines = report.snapshot_difference(sph, fem, reduction)
        gx, gy = np.meshgrid(diff["grid_x"], diff["grid_y"])
        grid = np.column_stack([gx.ravel(), gy.ravel()])
        at = diff["particles"]
        row = dict(reduction=reduction)
        row.update(band_row(at["where"], at["test"], at["ref"], at["volumes"],
                            outlines["fem"], sph.spacing, "particles"))
        row["particles_floor"] = diff["floor"]["eqps_particles"]
        row.update(band_row(grid, diff["test"].ravel(), diff["ref"].ravel(),
                            np.ones(len(grid)), outlines["fem"], sph.spacing, "grid"))
        row["grid_floor"] = diff["floor"]["eqps_grid"]
        rows.append(row)
    return rows


def default_runs(root: Path, case: str):
    """The SPH and FEM default runs of `case` that the sweep's index.json names (older runs
    under other cache keys stay in the cache beside them); ValueError saying what is
    missing."""
    try:
        entries = report.load_index(root)
    except (FileNotFoundError, report.ReportInputError) as exc:
        raise ValueError(str(exc)) from None
    runs = {}
    for solver in ("sph", "fem"):
        found = [e["directory"] for e in entries if e["case"] == case
                 and e["solver"] == solver and e["label"] == "default"]
        if len(found) != 1:
            raise ValueError(f"{Path(root) / report.INDEX}: names {len(found)} {solver} default "
                             f"runs of {case}, expected one (run `python -m verification "
                             f"verify {case}`)")
        runs[solver] = Run(Path(found[0]))
    return runs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("case")
    parser.add_argument("--root", type=Path, default=Path("runs") / "verify")
    args = parser.parse_args(argv)
    try:
        runs = default_runs(args.root, args.case)
    except ValueError as exc:
        parser.error(str(exc))
    snapshots = runs["sph"].case["loading"]["snapshots"]
    for row in band_table(runs["sph"], runs["fem"], snapshots):
        print("  ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                        for k, v in row.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
