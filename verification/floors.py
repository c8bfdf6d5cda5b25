"""What each SPH-vs-FEM metric reads when SPH is exact: the FEM's own answer handed to a
synthetic particle set and compared back through the same path as an SPH run.

The synthetic set is the SPH run's own lattice moved by the FEM's motion (the particles' start
positions mapped through the FEM displacement field), so it has the run's particle count,
spacing and volumes but sits where the FEM body is. After an FEM remesh the FEM displacement
no longer starts at the original body; the set is then a body-fitted fill of the FEM body at
the SPH spacing: layers of particles (k + 1/2) spacings inside the FEM outline (the outer
one where a lattice's outer row sits), a spacing apart along each, each particle of volume
spacing^2. (The SPH particles themselves would carry the SPH outline's own error into the
floor.) The particle-position eqps norm reads zero on either set by construction: it
evaluates the FEM where the particles are, so it charges SPH no sampling error.
"""

from __future__ import annotations

import math

import meshio
import numpy as np
import pandas as pd

from . import metrics

MOVED = "fem-moved lattice"
FILL = "fill of the fem body"


def first_remesh(fem_run) -> float:
    """The reduction of the FEM run's first remesh (inf where it never remeshed; 0 where it
    remeshed but its log does not say when: then no displacement is trusted)."""
    log = fem_run.summary.get("remesh_log") or []
    reductions = [float(e["reduction"]) for e in log if "reduction" in e]
    if not reductions:
        return 0.0 if fem_run.summary.get("remeshes") else math.inf
    return min(reductions)


def displacement(mesh) -> np.ndarray:
    """The in-plane displacement (a VTU file stores three components)."""
    return np.asarray(mesh.point_data["displacement"], float)[:, :2]


def fem_reference_mesh(fem_mesh, fem_run, reduction: float):
    """The FEM mesh in the original body's coordinates (positions - displacement), or None
    where a remesh lies before `reduction`."""
    if reduction >= first_remesh(fem_run):
        return None
    return np.asarray(fem_mesh.points)[:, :2] - displacement(fem_mesh)


def start_positions(sph_mesh) -> np.ndarray:
    return np.asarray(sph_mesh.points)[:, :2] - displacement(sph_mesh)


def synthetic_particles(sph_mesh, fem_mesh, fem_run, reduction: float, volumes,
                        spacing: float, outline: np.ndarray):
    """(positions, volumes, method) of the exact-SPH particle set."""
    cells = fem_mesh.cells_dict["triangle6"]
    reference = fem_reference_mesh(fem_mesh, fem_run, reduction)
    if reference is not None:
        start = start_positions(sph_mesh)
        u = metrics.p2_interpolate(reference, cells, displacement(fem_mesh), start)
        keep = np.flatnonzero(np.isfinite(u).all(1))
        return start[keep] + u[keep], np.asarray(volumes, float)[keep], MOVED
    where = body_fill(outline, spacing)
    return where, np.full(len(where), spacing**2), FILL


def body_fill(outline: np.ndarray, spacing: float) -> np.ndarray:
    """Particles filling the closed `outline` as a lattice fills its start body: layers
    along the curves (k + 1/2) spacings inside (k = 0, 1, ...), a spacing apart along each,
    so the outer row sits half a spacing in and every particle has about spacing^2."""
    import matplotlib.pyplot as plt
    from matplotlib.path import Path as MplPath

    step = spacing / 4
    lo, hi = outline.min(0) - step, outline.max(0) + step
    xs, ys = np.arange(lo[0], hi[0] + step, step), np.arange(lo[1], hi[1] + step, step)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    inside = MplPath(outline).contains_points(grid)
    depth = np.zeros(len(grid))
    depth[inside] = metrics.distance_to_polygon(grid[inside], outline)
    levels = (np.arange(int(depth.max() / spacing + 0.5)) + 0.5) * spacing
    fig = plt.figure()
    curves = plt.contour(gx, gy, depth.reshape(gx.shape), levels=levels).allsegs
    plt.close(fig)
    points = [resample(seg, spacing) for level in curves for seg in level if len(seg) > 1]
    return np.vstack(points)


def resample(curve: np.ndarray, spacing: float) -> np.ndarray:
    """Points a spacing apart (evenly, by arc length) along a closed or open polyline."""
    length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
    count = max(1, int(round(length[-1] / spacing)))
    at = np.linspace(0.0, length[-1], count, endpoint=False)
    return np.column_stack([np.interp(at, length, curve[:, k]) for k in (0, 1)])


def sampling_floor(sph_mesh, fem_mesh, fem_run, reduction: float, volumes, spacing: float,
                   ref: metrics.FieldSampler, name: str = "eqps") -> dict:
    """The particle-position eqps norm, the common-grid eqps norm and the outline distances
    (m) of the exact-SPH set against the FEM (`ref` its sampler)."""
    fem_outline = ref.outline()
    where, vol, method = synthetic_particles(sph_mesh, fem_mesh, fem_run, reduction, volumes,
                                             spacing, fem_outline)
    cells = fem_mesh.cells_dict["triangle6"]
    values = metrics.p2_interpolate(fem_mesh.points, cells, fem_mesh.point_data[name], where)
    at_particles = metrics.particle_field_difference(where, vol, values, fem_mesh, name)
    synthetic = metrics.FieldSampler(where, {name: values, "volume": vol}, None, spacing)
    grid = metrics.field_difference(synthetic, ref, name)
    outline = metrics.outline_distance(synthetic.outline(), fem_outline)
    return dict(method=method, eqps_particles=at_particles["rel_l2"],
                eqps_grid=grid["rel_l2"], **{f"outline_{k}": v for k, v in outline.items()})


def marker_floor(sph_run, fem_run, h0: float) -> list[dict]:
    """Per FEM snapshot with a displacement from the original body: the FEM displacement at
    the SPH start lattice passed through the SPH marker fit (the solver's own MLS weights),
    minus the FEM's exact P2 value at each marker, as a fraction of h0: per marker and
    component, and max_abs over them."""
    from sph.kernels import KERNEL_CODES
    from sph.runner import marker_weights

    params = sph_run.case["sph"]
    markers = np.asarray(sph_run.case["loading"]["markers"], float).reshape(-1, 2)
    if not len(markers):
        return []
    _, first = sph_run.snapshot(0.0)
    start = start_positions(first)
    h = params["smoothing_ratio"] * params["spacing"]
    weights = marker_weights(start, markers, h, KERNEL_CODES[params["kernel"]])
    rows = []
    for snap in fem_run.summary.get("snapshots", []):
        r = snap["reduction"]
        if r <= 0:
            continue
        try:
            _, mesh = fem_run.snapshot(r)
        except (OSError, meshio.ReadError):
            continue  # a snapshot missing on disk is a failing check of its own
        reference = fem_reference_mesh(mesh, fem_run, r)
        if reference is None:
            continue
        cells, u = mesh.cells_dict["triangle6"], displacement(mesh)
        at_lattice = metrics.p2_interpolate(reference, cells, u, start)
        exact = metrics.p2_interpolate(reference, cells, u, markers)
        error = (np.array([c @ at_lattice[idx] for idx, c in weights]) - exact) / h0
        # markers on the outline find no element (NaN): the floor is then unknown, not 0
        finite = np.abs(error[np.isfinite(error)])
        row = dict(reduction=r, marker_floor_max_abs_h0=float(finite.max()) if finite.size
                   else math.nan)
        for k, (ux, uy) in enumerate(error):
            row[f"marker{k}_ux_fit_minus_exact_h0"] = float(ux)
            row[f"marker{k}_uy_fit_minus_exact_h0"] = float(uy)
        rows.append(row)
    return rows


def window_means(rows: np.ndarray, ref: pd.DataFrame, column: str = "force") -> np.ndarray:
    """A reference curve (piecewise linear through its rows) as an SPH run writes its force
    at reductions `rows`: the mean over each row's window, from the mid reduction before the
    row to the one after (the first from the row itself), the last row's half window carried
    to the row along the line from the row before (sph.runner: final_forces). The dies move
    at constant speed, so the travel-weighted mean is the mean over reduction."""
    r = np.asarray(rows, float)
    mids = 0.5 * (r[1:] + r[:-1])
    lo = np.concatenate([r[:1], mids])
    hi = np.concatenate([mids, r[-1:]])
    grid = np.union1d(np.asarray(ref["reduction"], float), np.concatenate([lo, hi]))
    values = np.interp(grid, ref["reduction"], ref[column])
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (values[1:] + values[:-1])
                                                 * np.diff(grid))])

    def mean(a, b):
        return (np.interp(b, grid, integral) - np.interp(a, grid, integral)) / (b - a)

    width = hi - lo
    out = np.where(width > 0, mean(lo, np.where(width > 0, hi, lo + 1.0)),
                   np.interp(r, ref["reduction"], ref[column]))
    if len(r) > 1 and width[-1] > 0:
        centre = 0.5 * (lo[-1] + hi[-1])
        out[-1] = out[-1] + (out[-1] - out[-2]) * (r[-1] - centre) / (centre - r[-2])
    return out


def force_floor(sph_history: pd.DataFrame, fem_history: pd.DataFrame, start: float) -> float:
    """The force check's value (max_abs relative, beyond `start`) when SPH is exact: the FEM
    force written as SPH writes its rows (window_means at the SPH row reductions), compared
    back through the check's own path (metrics.curve_difference)."""
    rows = np.asarray(sph_history["reduction"], float)
    if len(rows) < 2:
        return math.nan
    exact = pd.DataFrame(dict(reduction=rows, force=window_means(rows, fem_history)))
    return metrics.curve_difference(exact, fem_history, "force", start=start,
                                    relative=True)["max_abs"]
