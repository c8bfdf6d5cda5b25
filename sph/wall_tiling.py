"""Wall particles that tile a rigid die by its own conforming rows.

Mirror images copy the body's structure into the die, which is exact on a flat die but
cannot tile a fillet tighter than about two spacings (tests/test_sph_curved_wall.py). The
die's own rows do: row k is the inner offset of the die at depth (k + 1/2) dx (arcs of
R + s behind a concave fillet, arcs of R - s turning into a sharp corner behind a convex
one), resampled as near dx as fits, each particle holding its share of the row's strip
(length / n x dx, exact for arcs and corners alike). The offsets are shapely's buffers.

The solver does not use them. As a completion at rest they meet the curved-wall bounds the
images miss (tests/test_sph_curved_wall.py), but in a run they fall short in two ways:
- handed to the body as image slots of the particle nearest each one's mirror point, a wall
  particle is missed by a particle whose neighbour list lacks that owner (at a convex
  corner the mirror of a deep row lies far from it);
- seen through a wall list of each particle's own, with the owner's state mirrored, rows
  fixed in the die do not follow the contact layer as it thins and spreads: a block pressed
  flat lets its first rows close in on them, its pressure and die force fall, and it slides
  sideways on the die's lattice, where mirror images, which thin with the layer, are exact.
"""

from __future__ import annotations

import numpy as np
import shapely

from .contact import polyline_distance


def die_polygon(surface: np.ndarray, side: str, depth: float) -> shapely.Polygon:
    """The die body behind the surface polyline (x non-decreasing), closed `depth` beyond
    its lowest ("below") or highest ("above") point and widened by `depth` at both ends,
    so that no row's offset meets the closing edges within the surface's x range."""
    surface = np.asarray(surface, float)
    if side not in ("above", "below"):
        raise ValueError(f"side must be 'above' or 'below', not {side!r}")
    far = (surface[:, 1].min() - 2.0 * depth if side == "below"
           else surface[:, 1].max() + 2.0 * depth)
    x0, x1 = surface[0, 0] - depth, surface[-1, 0] + depth
    ring = np.vstack([surface, [[x1, surface[-1, 1]], [x1, far], [x0, far],
                                [x0, surface[0, 1]]]])
    return shapely.make_valid(shapely.Polygon(ring)).buffer(0.0)


def row_midlines(die: shapely.Polygon, surface: np.ndarray, s: float, spacing: float):
    """The pieces of the inner offset at depth s that face the surface: the offset's
    boundary with the parts nearer the closing edges (farther than s from the surface)
    cut away. Returns a list of (M, 2) polylines."""
    inner = die.buffer(-s, quad_segs=32)
    pieces = []
    for ring in getattr(inner, "geoms", [inner]):
        if ring.is_empty:
            continue
        pts = np.asarray(shapely.segmentize(ring.exterior, 0.05 * spacing).coords)
        near = polyline_distance(pts, surface) <= s + 1e-3 * spacing
        if near.all():
            pieces.append(pts)
            continue
        # the ring is closed: start it where it leaves the surface, then split the runs
        start = int(np.argmin(near))
        pts, near = np.roll(pts[:-1], -start, axis=0), np.roll(near[:-1], -start)
        edges = np.flatnonzero(np.diff(near.astype(np.int8)) != 0) + 1
        for run in np.split(np.arange(len(pts)), edges):
            if near[run[0]] and len(run) > 1:
                pieces.append(pts[run])
    return pieces


def resample(line: np.ndarray, spacing: float):
    """n = round(length / spacing) (at least 1) points at the centres of n equal pieces of
    the polyline, and the piece length."""
    seg = np.hypot(*np.diff(line, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(1, int(round(arc[-1] / spacing)))
    ds = arc[-1] / n
    at = (np.arange(n) + 0.5) * ds
    return np.column_stack([np.interp(at, arc, line[:, 0]), np.interp(at, arc, line[:, 1])]), ds


def die_wall_particles(surface: np.ndarray, side: str, spacing: float, rows: int):
    """Wall particles of a rigid die in its own frame.

    Parameters
    ----------
    surface : (K, 2) float array
        Die surface polyline, x non-decreasing.
    side : str
        "above" | "below": where the die body lies.
    spacing : float
        Row depth and target spacing along a row, m.
    rows : int
        Number of rows, from the surface inwards (their depth must cover the kernel's
        support, 2h, from the body's first row).

    Returns
    -------
    x : (W, 2) positions, m; vol : (W,) volumes, m^2 per m; depth : (W,) distance to the
    surface, m; normal : (W, 2) the die's outward normal at each particle's nearest surface
    point (the mirror that maps it into the body).
    """
    surface = np.asarray(surface, float)
    die = die_polygon(surface, side, (rows + 2) * spacing)
    xs, vols = [], []
    for k in range(rows):
        s = (k + 0.5) * spacing
        for line in row_midlines(die, surface, s, spacing):
            pts, ds = resample(line, spacing)
            xs.append(pts)
            vols.append(np.full(len(pts), ds * spacing))
    x = np.vstack(xs)
    nearest = shapely.shortest_line(shapely.points(x), shapely.LineString(surface))
    foot = shapely.get_coordinates(nearest).reshape(-1, 2, 2)[:, 1]
    away = foot - x
    depth = np.hypot(away[:, 0], away[:, 1])
    return x, np.concatenate(vols), depth, away / np.maximum(depth, 1e-300)[:, None]
