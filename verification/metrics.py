"""Comparison metrics, computed from run directories alone (history, markers, fields).

Every metric names its norm: `max_abs` (largest absolute difference), `rel_l2` (L2 norm of the
difference over L2 norm of the reference: of a field over the particles, volume-weighted, or on
a uniform grid for the picture; of a curve over common reductions), `hausdorff` (symmetric
Hausdorff distance between outlines), `mean` and `p95` (mean and 95th percentile of the
nearest distances between outlines, both directions pooled).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.path import Path as MplPath
from scipy.spatial import cKDTree


@dataclass
class Run:
    """One finished run directory, read lazily."""

    directory: Path

    @cached_property
    def summary(self) -> dict:
        return json.loads((self.directory / "summary.json").read_text())

    @cached_property
    def case(self) -> dict:
        return tomllib.loads((self.directory / "resolved_case.toml").read_text())

    @cached_property
    def history(self) -> pd.DataFrame:
        return pd.read_csv(self.directory / "history.csv")

    @cached_property
    def markers(self) -> pd.DataFrame | None:
        path = self.directory / "markers.csv"
        return pd.read_csv(path) if path.exists() else None

    @property
    def solver(self) -> str:
        return self.summary["solver"]

    @property
    def completed(self) -> bool:
        return self.summary.get("status") == "completed"

    @property
    def spacing(self) -> float:
        return self.case["sph"]["spacing"] if self.solver == "sph" else self.case["fem"][
            "mesh_size"]

    def snapshot(self, reduction: float):
        """The snapshot nearest `reduction`: (reduction, meshio.Mesh), read once per run (the
        comparison, its floors and its figures all read the same files; none changes them)."""
        snaps = self.summary.get("snapshots", [])
        if not snaps:
            raise ValueError(f"{self.directory}: no snapshots")
        best = min(snaps, key=lambda s: abs(s["reduction"] - reduction))
        return best["reduction"], self._read_snapshot(best["file"])

    @cached_property
    def _snapshots(self) -> dict:
        return {}

    def _read_snapshot(self, name: str):
        import meshio

        if name not in self._snapshots:
            path = self.directory / name
            self._snapshots[name] = read_npz_snapshot(path) if path.suffix == ".npz" else \
                meshio.read(path)
        return self._snapshots[name]


def read_npz_snapshot(path: Path):
    """A snapshot shipped as npz (`reference.write_fields_npz`) as a meshio.Mesh in double
    precision, its vectors given a zero third component as a run's own snapshots have."""
    import meshio

    with np.load(path) as z:
        points = np.column_stack([z["points"].astype(float), np.zeros(len(z["points"]))])
        data = {}
        for k in z.files:
            if k.startswith("pd_"):
                value = z[k].astype(float)
                if value.ndim == 2 and value.shape[1] == 2:
                    value = np.column_stack([value, np.zeros(len(value))])
                data[k[3:]] = value
        return meshio.Mesh(points, [(str(z["cell_type"]), z["cells"])], point_data=data)


# --------------------------------------------------------------------------- curves


def common_reductions(a: pd.DataFrame, b: pd.DataFrame, start: float = 0.0, n: int = 200):
    lo = max(start, a["reduction"].min(), b["reduction"].min())
    hi = min(a["reduction"].max(), b["reduction"].max())
    return np.linspace(lo, hi, n) if hi > lo else np.array([])


def curve_difference(test: pd.DataFrame, ref: pd.DataFrame, column: str, start: float = 0.0,
                     relative: bool = False, scale: float = 1.0) -> dict:
    """test - ref of one history column on common reductions; max_abs and rel_l2 norms."""
    r = common_reductions(test, ref, start)
    if not len(r):
        return dict(max_abs=math.nan, rel_l2=math.nan, reduction=r, difference=r)
    a = np.interp(r, test["reduction"], test[column])
    b = np.interp(r, ref["reduction"], ref[column])
    diff = a - b
    if relative:
        diff = diff / np.maximum(np.abs(b), 1e-300)
    diff = diff / scale
    rel_l2 = float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))
    return dict(max_abs=float(np.abs(diff).max()), rel_l2=rel_l2, reduction=r, difference=diff)


def marker_displacements(run: Run) -> pd.DataFrame | None:
    """Per marker: reduction, ux, uy (displacement from the first row)."""
    m = run.markers
    if m is None or not len(m):
        return None
    first = m[m["time"] == m["time"].min()].set_index("marker")[["x", "y"]]
    out = m.copy()
    out["ux"] = out["x"] - first.loc[out["marker"], "x"].to_numpy()
    out["uy"] = out["y"] - first.loc[out["marker"], "y"].to_numpy()
    return out


def extent_changes(history: pd.DataFrame) -> pd.DataFrame:
    """Width and height changes since t = 0: the bulge, free of the offset a particle
    lattice's extent has at t = 0 (it spans whole spacings, the outline does not)."""
    out = history[["reduction"]].copy()
    out["width_change"] = history["width"] - history["width"].iloc[0]
    out["height_change"] = history["height"] - history["height"].iloc[0]
    return out


def bulge_difference(test: Run, ref: Run, h0: float) -> dict:
    """Width and height changes and marker displacements, test - ref, as fractions of h0
    (max_abs)."""
    result = {}
    a, b = extent_changes(test.history), extent_changes(ref.history)
    for column in ("width_change", "height_change"):
        result[column] = curve_difference(a, b, column, scale=h0)
    mt, mr = marker_displacements(test), marker_displacements(ref)
    if mt is not None and mr is not None:
        for marker in sorted(set(mt["marker"]) & set(mr["marker"])):
            a, b = mt[mt["marker"] == marker], mr[mr["marker"] == marker]
            for comp in ("ux", "uy"):
                result[f"marker{marker}_{comp}"] = curve_difference(a, b, comp, scale=h0)
    result["max_abs"] = max(v["max_abs"] for v in result.values() if isinstance(v, dict)
                            and math.isfinite(v["max_abs"])) if result else math.nan
    return result


# --------------------------------------------------------------------------- fields


def linear_on_triangles(points, triangles, value, where, candidates: int = 24):
    """Linear interpolation of nodal `value` at `where` on any triangle set (overlapping or
    degenerate triangles allowed): each point takes the first of the triangles with the
    nearest centroids that contains it (barycentric coordinates >= -1e-9), NaN when none."""
    tri = np.asarray(triangles)
    corners = points[tri]  # (T, 3, 2)
    centroid = corners.mean(1)
    k = min(candidates, len(tri))
    _, near = cKDTree(centroid).query(where, k=k)
    near = near.reshape(len(where), k)
    a, b, c = corners[near, 0], corners[near, 1], corners[near, 2]  # (n, k, 2)
    v0, v1, v2 = b - a, c - a, where[:, None, :] - a
    det = v0[..., 0] * v1[..., 1] - v0[..., 1] * v1[..., 0]
    safe = np.where(np.abs(det) > 1e-300, det, np.inf)
    l1 = (v2[..., 0] * v1[..., 1] - v2[..., 1] * v1[..., 0]) / safe
    l2 = (v0[..., 0] * v2[..., 1] - v0[..., 1] * v2[..., 0]) / safe
    l0 = 1.0 - l1 - l2
    inside = (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9) & np.isfinite(safe)
    first = inside.argmax(1)
    rows = np.arange(len(where))
    t = near[rows, first]
    f = value[tri[t]]
    out = (l0[rows, first] * f[:, 0] + l1[rows, first] * f[:, 1] + l2[rows, first] * f[:, 2])
    return np.where(inside.any(1), out, np.nan)


def cubic_spline_2d(q: np.ndarray, h: float) -> np.ndarray:
    """Cubic B-spline kernel (support 2h, 2D normalisation 10 / (7 pi h^2)), for
    post-processing only; the solvers carry their own."""
    w = np.zeros_like(q)
    a = q < 1
    w[a] = 1 - 1.5 * q[a] ** 2 + 0.75 * q[a] ** 3
    b = (q >= 1) & (q < 2)
    w[b] = 0.25 * (2 - q[b]) ** 3
    return w * 10.0 / (7.0 * math.pi * h * h)


@dataclass
class FieldSampler:
    """Sample a snapshot's point field at arbitrary points, and tell which points are inside
    the body. Particles: Shepard-normalised kernel sums; mesh: linear interpolation on the
    (sub-)triangulation."""

    points: np.ndarray
    data: dict
    triangles: np.ndarray | None
    spacing: float

    @classmethod
    def from_mesh(cls, mesh, spacing: float) -> FieldSampler:
        pts = np.asarray(mesh.points)[:, :2]
        cells = mesh.cells_dict
        tri = None
        if "triangle6" in cells:
            t = cells["triangle6"]
            # corner 0,1,2 and mid-side 3 (0-1), 4 (1-2), 5 (2-0): four linear sub-triangles
            tri = np.vstack([t[:, [0, 3, 5]], t[:, [3, 1, 4]], t[:, [5, 4, 2]], t[:, [3, 4, 5]]])
        elif "triangle" in cells:
            tri = cells["triangle"]
        return cls(pts, {k: np.asarray(v) for k, v in mesh.point_data.items()}, tri, spacing)

    @cached_property
    def smoothing(self) -> float:
        return 1.3 * self.spacing

    @cached_property
    def volumes(self) -> np.ndarray:
        if "volume" in self.data:
            return np.asarray(self.data["volume"], dtype=float)
        return np.full(len(self.points), self.spacing**2)

    def _kernel_sums(self, where: np.ndarray, value: np.ndarray | None):
        h = self.smoothing
        tree = cKDTree(self.points)
        grid_tree = cKDTree(where)
        pairs = grid_tree.sparse_distance_matrix(tree, 2 * h, output_type="coo_matrix")
        w = cubic_spline_2d(pairs.data / h, h) * self.volumes[pairs.col]
        colour = np.bincount(pairs.row, weights=w, minlength=len(where))
        if value is None:
            return colour, None
        num = np.bincount(pairs.row, weights=w * value[pairs.col], minlength=len(where))
        return colour, num

    def inside(self, where: np.ndarray) -> np.ndarray:
        if self.triangles is None:
            colour, _ = self._kernel_sums(where, None)
            return colour >= 0.5
        return MplPath(self.outline(), closed=True).contains_points(where)

    def sample(self, name: str, where: np.ndarray) -> np.ndarray:
        value = np.asarray(self.data[name], dtype=float)
        if self.triangles is None:
            colour, num = self._kernel_sums(where, value)
            return num / np.maximum(colour, 1e-300)
        import matplotlib.tri as mtri

        triangulation = mtri.Triangulation(self.points[:, 0], self.points[:, 1], self.triangles)
        try:
            out = mtri.LinearTriInterpolator(triangulation, value)(where[:, 0], where[:, 1])
        except RuntimeError:
            # matplotlib's trapezoid-map finder refuses triangles that overlap (a strongly
            # distorted FEM mesh: the forging at 70 % between remeshes)
            return linear_on_triangles(self.points, self.triangles, value, where)
        return np.ma.filled(out, np.nan)

    def outline(self) -> np.ndarray:
        """The body's outline as a closed polygon (largest loop)."""
        if self.triangles is not None:
            return mesh_boundary_loop(self.points, self.triangles)
        return particle_outline(self)


def mesh_boundary_loop(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Edges used by one triangle only, chained into the longest closed loop."""
    edges = np.vstack([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    _, index, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    boundary = edges[index[counts == 1]]
    nxt = {int(a): int(b) for a, b in boundary}
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, node = [], start
        while node not in seen and node in nxt:
            seen.add(node)
            loop.append(node)
            node = nxt[node]
        loops.append(loop)
    best = max(loops, key=len)
    return points[best]


def particle_outline(sampler: FieldSampler) -> np.ndarray:
    """The 0.5 level of the SPH colour function: half a spacing beyond the outer particles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    step = sampler.spacing / 4
    lo = sampler.points.min(axis=0) - 3 * sampler.smoothing
    hi = sampler.points.max(axis=0) + 3 * sampler.smoothing
    xs = np.arange(lo[0], hi[0] + step, step)
    ys = np.arange(lo[1], hi[1] + step, step)
    gx, gy = np.meshgrid(xs, ys)
    colour, _ = sampler._kernel_sums(np.column_stack([gx.ravel(), gy.ravel()]), None)
    fig = plt.figure()
    contour = plt.contour(gx, gy, colour.reshape(gx.shape), levels=[0.5])
    segments = contour.allsegs[0]
    plt.close(fig)
    return max(segments, key=len)


def outline_distance(a: np.ndarray, b: np.ndarray) -> dict:
    """Symmetric Hausdorff, mean and 95th-percentile nearest distances between two closed
    outlines (m); mean and p95 pool both directions, so a local tip weighs by its length."""
    # from points along one outline to the other's edges: no chord-sampling error
    ab, ba = distance_to_polygon(densify(a), b), distance_to_polygon(densify(b), a)
    hausdorff = max(ab.max(), ba.max())
    mean = 0.5 * (ab.mean() + ba.mean())
    p95 = np.percentile(np.concatenate([ab, ba]), 95.0)
    return dict(hausdorff=float(hausdorff), mean=float(mean), p95=float(p95))


def distance_to_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance of each point to the closed polygon's edges."""
    start, vector = polygon, np.roll(polygon, -1, axis=0) - polygon
    out = np.empty(len(points))
    for i in range(0, len(points), 512):  # chunks: points x edges arrays stay small
        rel = points[i:i + 512, None, :] - start[None]
        length2 = np.maximum((vector * vector).sum(-1), 1e-300)  # a repeated vertex: its point
        s = np.clip((rel * vector[None]).sum(-1) / length2, 0.0, 1.0)
        offset = rel - s[..., None] * vector[None]
        out[i:i + 512] = np.sqrt((offset * offset).sum(-1)).min(1)
    return out


def densify(polygon: np.ndarray, pieces: int = 8) -> np.ndarray:
    closed = np.vstack([polygon, polygon[:1]])
    t = np.linspace(0, 1, pieces, endpoint=False)
    return (closed[:-1, None, :] + t[None, :, None] * np.diff(closed, axis=0)[:, None, :]
            ).reshape(-1, 2)


def field_difference(test: FieldSampler, ref: FieldSampler, name: str = "eqps",
                     step: float | None = None) -> dict:
    """test - ref of a point field on a uniform grid over the region inside both bodies."""
    step = step or 0.5 * min(test.spacing, ref.spacing)
    lo = np.maximum(test.points.min(axis=0), ref.points.min(axis=0))
    hi = np.minimum(test.points.max(axis=0), ref.points.max(axis=0))
    xs = np.arange(lo[0], hi[0] + step / 2, step)
    ys = np.arange(lo[1], hi[1] + step / 2, step)
    gx, gy = np.meshgrid(xs, ys)
    where = np.column_stack([gx.ravel(), gy.ravel()])
    mask = test.inside(where) & ref.inside(where)
    a = np.full(len(where), np.nan)
    b = np.full(len(where), np.nan)
    a[mask] = test.sample(name, where[mask])
    b[mask] = ref.sample(name, where[mask])
    ok = mask & np.isfinite(a) & np.isfinite(b)
    diff = a - b
    rel_l2 = float(np.linalg.norm(diff[ok]) / max(np.linalg.norm(b[ok]), 1e-300))
    return dict(rel_l2=rel_l2, max_abs=float(np.abs(diff[ok]).max()) if ok.any() else math.nan,
                ref_max=float(np.abs(b[ok]).max()) if ok.any() else math.nan,
                grid_x=xs, grid_y=ys, test=a.reshape(gx.shape), ref=b.reshape(gx.shape),
                points=int(ok.sum()))


# --------------------------------------------------------------------------- at the particles


def p2_shape(xi: np.ndarray, eta: np.ndarray):
    """Quadratic triangle shape functions (meshio triangle6 order) and their (xi, eta)
    derivatives: arrays (..., 6) and (..., 6, 2)."""
    l1, l2, l3 = 1.0 - xi - eta, xi, eta
    n = np.stack([l1 * (2 * l1 - 1), l2 * (2 * l2 - 1), l3 * (2 * l3 - 1),
                  4 * l1 * l2, 4 * l2 * l3, 4 * l3 * l1], axis=-1)
    d1, d2, d3 = (-1.0, -1.0), (1.0, 0.0), (0.0, 1.0)

    def grad(pairs):
        return np.stack([sum(c * g[k] for c, g in pairs) for k in (0, 1)], axis=-1)

    dn = np.stack([grad([(4 * l1 - 1, d1)]), grad([(4 * l2 - 1, d2)]),
                   grad([(4 * l3 - 1, d3)]), grad([(4 * l1, d2), (4 * l2, d1)]),
                   grad([(4 * l2, d3), (4 * l3, d2)]), grad([(4 * l3, d1), (4 * l1, d3)])],
                  axis=-2)
    return n, dn


def p2_interpolate(points, cells6, value, where, candidates: int = 16, tol: float = 1e-9):
    """The FEM's own interpolation of nodal `value` ((N,) or (N, c)) at `where`: the
    isoparametric P2 map of each candidate element inverted by Newton's method, the first
    element containing the point taken. NaN outside the mesh."""
    points, where = np.asarray(points, float)[:, :2], np.asarray(where, float).reshape(-1, 2)
    cells6 = np.asarray(cells6)
    value = np.asarray(value, float)
    vec = value.reshape(len(points), -1)
    nodes = points[cells6]  # (T, 6, 2)
    k = min(candidates, len(cells6))
    _, near = cKDTree(nodes[:, :3].mean(1)).query(where, k=k)
    near = near.reshape(len(where), k)
    x = nodes[near]  # (n, k, 6, 2)
    xi = np.full(x.shape[:2] + (2,), 1.0 / 3.0)  # from the centroid: the first step is linear
    for _ in range(8):
        n, dn = p2_shape(xi[..., 0], xi[..., 1])
        residual = np.einsum("nki,nkid->nkd", n, x) - where[:, None, :]
        jac = np.einsum("nkid,nkie->nkde", x, dn)
        ok = np.abs(np.linalg.det(jac)) > 1e-300
        step = np.zeros_like(xi)
        step[ok] = np.linalg.solve(jac[ok], residual[ok][..., None])[..., 0]
        xi = np.clip(xi - step, -1.0, 2.0)
    n, _ = p2_shape(xi[..., 0], xi[..., 1])
    size = np.linalg.norm(x[..., 1, :] - x[..., 0, :], axis=-1)
    converged = np.linalg.norm(np.einsum("nki,nkid->nkd", n, x) - where[:, None, :],
                               axis=-1) <= 1e-8 * size
    bary = np.stack([1 - xi[..., 0] - xi[..., 1], xi[..., 0], xi[..., 1]], axis=-1)
    inside = converged & (bary >= -tol).all(-1)
    first = inside.argmax(1)
    rows = np.arange(len(where))
    out = np.einsum("ni,nic->nc", n[rows, first], vec[cells6[near[rows, first]]])
    out[~inside.any(1)] = np.nan
    return out.reshape((len(where),) + value.shape[1:])


def particle_volumes(mesh, spacing: float, rho0: float | None) -> np.ndarray:
    """Each particle's current volume, m * / rho = spacing^2 rho0 / rho (the mass the lattice
    gave it); spacing^2 where the snapshot or the case carries no density."""
    data = mesh.point_data
    if "volume" in data:
        return np.asarray(data["volume"], float)
    if "density" in data and rho0:
        return spacing**2 * rho0 / np.asarray(data["density"], float)
    return np.full(len(mesh.points), spacing**2)


def particle_field_difference(where, volumes, values, fem_mesh, name: str = "eqps") -> dict:
    """test - FEM of a field at the particles: the FEM's P2 field evaluated at each particle,
    volume-weighted rel_l2 and max_abs over the particles inside the FEM body; nothing is
    cropped. `outside_share` is the volume share of particles outside the FEM body."""
    where = np.asarray(where, float)[:, :2]
    cells = fem_mesh.cells_dict["triangle6"]
    ref = p2_interpolate(fem_mesh.points, cells, fem_mesh.point_data[name], where)
    values, volumes = np.asarray(values, float), np.asarray(volumes, float)
    ok = np.isfinite(ref) & np.isfinite(values)
    diff = values - ref
    rel_l2 = float(np.sqrt(np.sum(volumes[ok] * diff[ok] ** 2)
                           / max(np.sum(volumes[ok] * ref[ok] ** 2), 1e-300)))
    return dict(rel_l2=rel_l2 if ok.any() else math.nan,
                max_abs=float(np.abs(diff[ok]).max()) if ok.any() else math.nan,
                ref_max=float(np.abs(ref[ok]).max()) if ok.any() else math.nan,
                outside_share=float(volumes[~ok].sum() / volumes.sum()),
                where=where, volumes=volumes, test=values, ref=ref, points=int(ok.sum()))


# --------------------------------------------------------------------------- force


def impulse_force(history: pd.DataFrame) -> pd.DataFrame:
    """The force averaged over each history interval, change of external work over change of
    stroke, at the interval's mid reduction: free of single-step contact samples."""
    dw = np.diff(history["external_work"].to_numpy())
    ds = np.diff(history["stroke"].to_numpy())
    r = history["reduction"].to_numpy()
    ok = ds > 0
    return pd.DataFrame(dict(reduction=0.5 * (r[1:] + r[:-1])[ok], force=(dw / np.where(
        ds > 0, ds, 1.0))[ok]))


def force_norms(sph: pd.DataFrame, fem: pd.DataFrame, start: float) -> dict:
    """SPH vs FEM force beyond `start`, relative: max_abs and rel_l2 of the single-step SPH
    samples and of the impulse-averaged SPH force (FEM force as is: implicit, no noise)."""
    out = {}
    for label, curve in (("sampled", sph), ("impulse", impulse_force(sph))):
        d = curve_difference(curve, fem, "force", start=start, relative=True)
        out[f"{label}_max_abs"], out[f"{label}_rel_l2"] = d["max_abs"], d["rel_l2"]
    return out
