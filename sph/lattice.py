"""The particle lattice of docs/contracts.md: reproducible counts for a given spacing.

Along each axis m = ceil(extent / dx - 1e-9) nodes centred on the body's bounding box, at
box_center + (k - (m - 1) / 2) dx; a node is kept when strictly inside the polygon.
"""

from __future__ import annotations

import math

import numpy as np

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
    return nodes[keep]


def outline_distance(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance of each point to the closed outline."""
    polygon = np.asarray(polygon, dtype=float)
    return polyline_distance(points, np.vstack([polygon, polygon[:1]]))
