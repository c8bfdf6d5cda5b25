"""The particle lattice of docs/contracts.md: reproducible counts for a given spacing.

Along each axis m = ceil(extent / dx - 1e-9) nodes centred on the body's bounding box, at
box_center + (k - (m - 1) / 2) dx; a node is kept when strictly inside the polygon. Each
particle's volume is its dx-square cell clipped to the outline, plus the clipped cells of
nodes left outside (each to its nearest particle): the volumes sum to the outline's area, so
the body holds the case's material at any spacing.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from scipy.spatial import cKDTree

from .contact import polyline_distance


def inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd ray casting: True for points inside the closed polygon (numpy, O(n M))."""
    x, y = points[:, 0], points[:, 1]
    inside = np.zeros(len(points), dtype=bool)
    px, py = polygon[:, 0], polygon[:, 1]
    qx, qy = np.roll(px, -1), np.roll(py, -1)
    for ax, ay, bx, by in zip(px, py, qx, qy, strict=True):
        crosses = (ay > y) != (by > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = ax + (y - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (x < xc)
    return inside


def lattice(polygon: np.ndarray, spacing: float) -> np.ndarray:
    """Lattice nodes strictly inside the closed polygon (M, 2), row by row (y, then x).

    Parameters
    ----------
    polygon : (M, 2) float array
        Closed counter-clockwise outline (last vertex joins the first).
    spacing : float
        Lattice spacing dx, m.

    Returns
    -------
    (N, 2) float array
    """
    nodes, keep = _nodes(polygon, spacing)
    return nodes[keep]


def lattice_volumes(polygon: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """The lattice of `lattice` and each particle's volume (m^2 per m of thickness).

    A particle gets the area of its cell inside the outline; a cell whose node lies outside
    (or on the outline) gives its inside area to the nearest particle (split equally where
    several are equally near). The cells tile a box
    that covers the outline, so the volumes sum to its area to round-off.

    Returns
    -------
    points : (N, 2) float array
    volumes : (N,) float array
    """
    polygon = np.asarray(polygon, dtype=float)
    nodes, keep = _nodes(polygon, spacing)
    half = 0.5 * spacing
    cells = shapely.box(nodes[:, 0] - half, nodes[:, 1] - half,
                        nodes[:, 0] + half, nodes[:, 1] + half)
    outline = shapely.Polygon(polygon)
    shapely.prepare(outline)
    area = np.full(len(nodes), spacing * spacing)
    cut = ~shapely.contains(outline, cells)
    area[cut] = shapely.area(shapely.intersection(cells[cut], outline))
    points = nodes[keep]
    volumes = area[keep]
    lost = ~keep & (area > 0.0)
    if lost.any() and len(points):
        # split among equally near particles, so a symmetric outline gets symmetric volumes
        k = min(8, len(points))
        dist, near = cKDTree(points).query(nodes[lost], k=k)
        dist, near = dist.reshape(-1, k), near.reshape(-1, k)
        tied = dist <= dist[:, :1] * (1.0 + 1e-9) + 1e-12 * spacing
        share = area[lost][:, None] * tied / tied.sum(axis=1, keepdims=True)
        np.add.at(volumes, near[tied], share[tied])
    return points, volumes


def _nodes(polygon: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """All nodes of the body's lattice box and which of them lie strictly inside."""
    polygon = np.asarray(polygon, dtype=float)
    lo, hi = polygon.min(axis=0), polygon.max(axis=0)
    center = 0.5 * (lo + hi)
    axes = []
    for d in range(2):
        m = max(1, math.ceil((hi[d] - lo[d]) / spacing - 1e-9))
        axes.append(center[d] + (np.arange(m) - (m - 1) / 2.0) * spacing)
    gx, gy = np.meshgrid(axes[0], axes[1])
    nodes = np.column_stack([gx.ravel(), gy.ravel()])
    keep = inside_polygon(nodes, polygon)
    closed = np.vstack([polygon, polygon[:1]])
    on_edge = polyline_distance(nodes[keep], closed) <= 1e-9 * spacing
    idx = np.flatnonzero(keep)
    keep[idx[on_edge]] = False
    return nodes, keep


def contact_distances(points: np.ndarray, polygon: np.ndarray, spacing: float,
                      share: float) -> tuple[np.ndarray, np.ndarray]:
    """Each particle's reference contact distance and half extent.

    The half extent is `share` spacings, capped at the particle's distance to the outline:
    its material layer in every direction. A particle with a lattice neighbour node outside
    the outline (a step of the staircase a curved outline cuts from the lattice) also carries
    the material beyond its half cell (`lattice_volumes` gives it the outside cells' area), so
    its contact distance grows by max(0, outline distance - spacing / 2) towards the outline.
    The particle body's face then sits on the outline, and the columns of a disk land on a
    die where the FEM's mesh does, not together once the die has passed the staircase."""
    polygon = np.asarray(polygon, dtype=float)
    dist = outline_distance(points, polygon)
    half = np.minimum(share * spacing, dist)
    outer = np.zeros(len(points), dtype=bool)
    for step in ((spacing, 0.0), (-spacing, 0.0), (0.0, spacing), (0.0, -spacing)):
        outer |= ~inside_polygon(points + np.array(step), polygon)
    beyond = dist - 0.5 * spacing
    return np.where(outer & (beyond > 1e-9 * spacing), half + beyond, half), half


def outline_distance(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance of each point to the closed outline."""
    polygon = np.asarray(polygon, dtype=float)
    return polyline_distance(points, np.vstack([polygon, polygon[:1]]))
