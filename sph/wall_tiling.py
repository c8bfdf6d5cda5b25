"""Wall particles that tile a rigid die by its own conforming rows.

Mirror images copy the body's structure into the die, which is exact on a flat die but
cannot tile a fillet tighter than about two spacings (tests/test_sph_curved_wall.py). The
die's own rows do: row k is the inner offset of the die at depth (k + 1/2) dx (arcs of
R + s behind a concave fillet, arcs of R - s turning into a sharp corner behind a convex
one), resampled as near dx as fits, each particle holding its share of the row's strip
(length / n x dx, exact for arcs and corners alike). The offsets are shapely's buffers.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from numba import njit, prange

from .contact import polyline_distance


def die_polygon(surface: np.ndarray, side: str, depth: float) -> shapely.Polygon:
    """The die body behind the surface polyline (x non-decreasing), closed `depth` beyond
    its lowest ("below") or highest ("above") point and widened by `depth` at both ends,
    so that no row's offset meets the closing edges within the surface's x range."""
    surface = np.asarray(surface, float)
    x0, x1 = surface[0, 0], surface[-1, 0]
    if side == "below":
        far = surface[:, 1].min() - 2.0 * depth
        ends = [[x1 + depth, surface[-1, 1]], [x1 + depth, far], [x0 - depth, far],
                [x0 - depth, surface[0, 1]]]
    elif side == "above":
        far = surface[:, 1].max() + 2.0 * depth
        ends = [[x1 + depth, surface[-1, 1]], [x1 + depth, far], [x0 - depth, far],
                [x0 - depth, surface[0, 1]]]
    else:
        raise ValueError(f"side must be 'above' or 'below', not {side!r}")
    ring = np.vstack([surface, ends])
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
    foot = nearest_points(x, surface)
    away = foot - x
    depth = np.hypot(away[:, 0], away[:, 1])
    return x, np.concatenate(vols), depth, away / np.maximum(depth, 1e-300)[:, None]


def nearest_points(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Each point's nearest point on the polyline (numpy, O(n K))."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    out = np.empty_like(points)
    best = np.full(len(points), math.inf)
    for p, q in zip(a, ab, strict=True):
        t = np.clip(((points - p) @ q) / max(q @ q, 1e-300), 0.0, 1.0)
        f = p + t[:, None] * q
        d = np.hypot(*(points - f).T)
        closer = d < best
        best[closer] = d[closer]
        out[closer] = f[closer]
    return out


class WallTiling:
    """A rigid die's wall particles (die frame) binned into square cells of one spacing,
    for `tile_images`."""

    def __init__(self, surface: np.ndarray, side: str, spacing: float, h: float):
        rows = int(math.ceil(2.0 * h / spacing - 1e-9)) + 1
        self.x, self.vol, self.depth, self.normal = die_wall_particles(surface, side, spacing,
                                                                       rows)
        # the mirror point of each wall particle: where the body particle that owns it sits
        self.mirror = np.ascontiguousarray(self.x + 2.0 * self.depth[:, None] * self.normal)
        self.cell = float(spacing)
        self.origin = self.x.min(axis=0) - spacing
        ij = ((self.x - self.origin) / spacing).astype(np.int64)
        self.nx, self.ny = int(ij[:, 0].max()) + 2, int(ij[:, 1].max()) + 2
        key = ij[:, 0] + self.nx * ij[:, 1]
        self.items = np.argsort(key, kind="stable").astype(np.int64)
        self.start = np.searchsorted(key[self.items], np.arange(self.nx * self.ny + 1)
                                     ).astype(np.int64)

    def arrays(self):
        return (self.x, self.vol, self.normal, self.mirror, self.origin, self.cell, self.nx,
                self.ny, self.start, self.items)


@njit(cache=True, inline="always")
def owns(x, nbr, count, j, mx, my, d2):
    """Whether no neighbour of j is nearer than j (at squared distance d2) to (mx, my); a
    tie goes to the lower index."""
    for kk in range(count[j]):
        k = nbr[j, kk]
        ex = x[k, 0] - mx
        ey = x[k, 1] - my
        q2 = ex * ex + ey * ey
        if q2 < d2 or (q2 == d2 and k < j):
            return False
    return True


@njit(cache=True, parallel=True)
def tile_images(body, nb, im, die, spacing, ux, uy, wx, wvol, wnrm, wmirror, origin, cell,
                nx, ny, start, items):
    """Fill the image slots of the particles imaged by a tiled die with its wall particles.

    A wall particle belongs to the body particle nearest its mirror point (its reflection in
    the die surface), so the wall seen from the body is the die's own tiling whatever the
    die's curvature, and a particle sees it through its neighbours' slots as it sees their
    mirror images. Slot q of particle j: the wall particle at x_j + goff, mirrored about its
    own die normal gsn, of volume fraction gsw = gw_j V_wall / V_j (gw_j, from
    `select_ghosts`, brings it in and out with the contact); it carries j's state mirrored.
    Only wall particles whose mirror point is within one current lateral spacing of their
    owner count (none stands for a particle the body does not have there).

    Parameters
    ----------
    body : records.Particles
    nb : records.Neighbours
    im : records.Images, in/out
        Reads gdie, gn, ggap, gw; writes gk, goff, gsn, gsw of the particles with gdie = die.
    die : int
    spacing : float
        Initial spacing, m.
    ux, uy : float
        The die's displacement, m.
    wx, wvol, wnrm, wmirror, origin, cell, nx, ny, start, items
        `WallTiling.arrays()`.
    """
    x = body.x
    m = body.m
    rho = body.rho
    F = body.F
    nbr = nb.nbr
    count = nb.count
    gdie = im.gdie
    gn = im.gn
    ggap = im.ggap
    gw = im.gw
    gk = im.gk
    goff = im.goff
    gsn = im.gsn
    gsw = im.gsw
    slots = goff.shape[0]
    n = x.shape[0]
    for j in prange(n):
        if gdie[j] != die:
            continue
        gx = F[j, 0] * gn[j, 0] + F[j, 2] * gn[j, 1]
        gy = F[j, 1] * gn[j, 0] + F[j, 3] * gn[j, 1]
        lateral = spacing / max(math.sqrt(gx * gx + gy * gy), 1e-12)
        lim2 = lateral * lateral
        # j's own mirror image (die frame): its wall particles lie within 2 lateral of it
        px = x[j, 0] - ux - 2.0 * ggap[j] * gn[j, 0]
        py = x[j, 1] - uy - 2.0 * ggap[j] * gn[j, 1]
        reach = 2.0 * lateral + cell
        i0 = max(int((px - reach - origin[0]) / cell), 0)
        i1 = min(int((px + reach - origin[0]) / cell), nx - 1)
        j0 = max(int((py - reach - origin[1]) / cell), 0)
        j1 = min(int((py + reach - origin[1]) / cell), ny - 1)
        vj = m[j] / rho[j]
        used = 0
        for cj in range(j0, j1 + 1):
            for ci in range(i0, i1 + 1):
                c = ci + nx * cj
                for t in range(start[c], start[c + 1]):
                    w = items[t]
                    mx = wmirror[w, 0] + ux
                    my = wmirror[w, 1] + uy
                    ex = x[j, 0] - mx
                    ey = x[j, 1] - my
                    d2 = ex * ex + ey * ey
                    if d2 > lim2 or used >= slots or not owns(x, nbr, count, j, mx, my, d2):
                        continue
                    goff[used, j, 0] = wx[w, 0] + ux - x[j, 0]
                    goff[used, j, 1] = wx[w, 1] + uy - x[j, 1]
                    gsn[used, j, 0] = wnrm[w, 0]
                    gsn[used, j, 1] = wnrm[w, 1]
                    gsw[used, j] = gw[j] * wvol[w] / vj
                    used += 1
        gk[j] = used
