"""Solver-neutral geometry: workpiece outlines and die profiles as plain numpy arrays.

Curved pieces (disk outlines, profile fillets) are kept exactly as arcs for the closed-form
area and length, and sampled into polylines whose chord error (sagitta) stays below a given
tolerance. Both solvers receive only the sampled arrays, so they see identical geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from matplotlib.path import Path as MplPath


class GeometryError(ValueError):
    """A geometric rule is broken; `index` points at the offending vertex when known."""

    def __init__(self, message: str, index: int | None = None):
        super().__init__(message)
        self.index = index


@dataclass
class Arc:
    center: np.ndarray
    radius: float
    start_angle: float
    sweep: float  # signed, radians; > 0 counter-clockwise

    def point(self, angle_fraction: float) -> np.ndarray:
        a = self.start_angle + angle_fraction * self.sweep
        return self.center + self.radius * np.array([math.cos(a), math.sin(a)])

    def tangent(self, angle_fraction: float) -> np.ndarray:
        a = self.start_angle + angle_fraction * self.sweep
        s = 1.0 if self.sweep > 0 else -1.0
        return s * np.array([-math.sin(a), math.cos(a)])

    @property
    def length(self) -> float:
        return self.radius * abs(self.sweep)


def arc_segments(radius: float, sweep: float, tolerance: float, minimum: int = 2) -> int:
    """Number of chords so that the sagitta r (1 - cos(dθ/2)) stays below `tolerance`."""
    ratio = min(tolerance / radius, 1.0)
    step = 2.0 * math.acos(1.0 - ratio)
    return max(minimum, int(math.ceil(abs(sweep) / step)))


def sample_arc(arc: Arc, tolerance: float, include_end: bool = True) -> np.ndarray:
    n = arc_segments(arc.radius, arc.sweep, tolerance)
    fractions = np.linspace(0.0, 1.0, n + 1)
    if not include_end:
        fractions = fractions[:-1]
    return np.array([arc.point(f) for f in fractions])


def signed_area(polygon: np.ndarray) -> float:
    """Shoelace area of a closed polygon (last vertex joins the first); > 0 counter-clockwise."""
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def perimeter(polygon: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(polygon, -1, axis=0) - polygon, axis=1).sum())


def polyline_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def _segments_cross(p, q, a, b) -> np.ndarray:
    """Proper crossings of segments p[i]-q[i] with a[j]-b[j] (broadcast), touching excluded."""

    def orient(u, v, w):
        return (v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1]) - (
            v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0])

    d1, d2 = orient(a, b, p), orient(a, b, q)
    d3, d4 = orient(p, q, a), orient(p, q, b)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


def self_intersection(polygon: np.ndarray) -> tuple[int, int] | None:
    """First pair of non-adjacent edges (i, j) of a closed polygon that cross, else None."""
    n = len(polygon)
    p, q = polygon, np.roll(polygon, -1, axis=0)
    cross = _segments_cross(p[:, None, :], q[:, None, :], p[None, :, :], q[None, :, :])
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    adjacent = (np.abs(i - j) <= 1) | (np.abs(i - j) == n - 1)
    hits = np.argwhere(cross & ~adjacent)
    if len(hits):
        return int(hits[0][0]), int(hits[0][1])
    # Repeated vertices make zero-length edges that the crossing test cannot see.
    if np.any(np.linalg.norm(q - p, axis=1) == 0.0):
        k = int(np.argmax(np.linalg.norm(q - p, axis=1) == 0.0))
        return k, (k + 1) % n
    return None


def contains(polygon: np.ndarray, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Points strictly inside the polygon by more than `margin` (< 0 admits the boundary)."""
    path = MplPath(np.vstack([polygon, polygon[:1]]), closed=True)
    inside = path.contains_points(points)
    if margin == 0.0:
        return inside
    distance = distance_to_polyline(points, np.vstack([polygon, polygon[:1]]))
    if margin > 0:
        return inside & (distance > margin)
    return inside | (distance <= -margin)


def distance_to_polyline(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Euclidean distance from each point to an open polyline."""
    points = np.atleast_2d(points)
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    length2 = np.maximum((ab**2).sum(axis=1), 1e-300)
    t = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(axis=2) / length2, 0.0, 1.0)
    nearest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - nearest, axis=2).min(axis=1)


# --------------------------------------------------------------------------- workpiece shapes


@dataclass
class Outline:
    """A closed workpiece outline: sampled CCW polygon plus its exact area and perimeter."""

    polygon: np.ndarray
    exact_area: float
    exact_perimeter: float
    description: dict = field(default_factory=dict)


def disk_outline(center, diameter: float, tolerance: float) -> Outline:
    r = 0.5 * diameter
    n = arc_segments(r, 2 * math.pi, tolerance, minimum=64)
    n += -n % 8  # a vertex every 45°: the equator, the poles and the diagonals are sampled
    angles = 2 * math.pi * np.arange(n) / n
    polygon = np.column_stack([center[0] + r * np.cos(angles), center[1] + r * np.sin(angles)])
    return Outline(polygon, math.pi * r * r, 2 * math.pi * r,
                   dict(kind="disk", center=list(center), radius=r))


def rectangle_outline(center, width: float, height: float) -> Outline:
    cx, cy = center
    polygon = np.array([[cx - width / 2, cy - height / 2], [cx + width / 2, cy - height / 2],
                        [cx + width / 2, cy + height / 2], [cx - width / 2, cy + height / 2]])
    return Outline(polygon, width * height, 2 * (width + height),
                   dict(kind="rectangle", center=list(center), width=width, height=height))


def polygon_outline(vertices) -> Outline:
    polygon = np.asarray(vertices, dtype=float)
    if len(polygon) < 3:
        raise GeometryError("needs at least 3 vertices")
    crossing = self_intersection(polygon)
    if crossing is not None:
        raise GeometryError(f"polygon intersects itself (edges {crossing[0]} and {crossing[1]})",
                            crossing[0])
    area = signed_area(polygon)
    if area <= 0:
        raise GeometryError("vertices must be counter-clockwise (signed area is not positive)")
    return Outline(polygon, area, perimeter(polygon), dict(kind="polygon"))


# --------------------------------------------------------------------------- die profiles


@dataclass
class Profile:
    """A die surface: sampled polyline, its arcs, and exact length."""

    points: np.ndarray
    arcs: list[Arc]
    exact_length: float


def fillet_profile(vertices, radius: float, tolerance: float) -> Profile:
    """Round every interior corner of an open polyline with a tangent arc of `radius`.

    Raises GeometryError when the polyline is not x non-decreasing, doubles back, has repeated
    points, or a fillet does not fit between its neighbours.
    """
    pts = np.asarray(vertices, dtype=float)
    if len(pts) < 2:
        raise GeometryError("needs at least 2 points")
    dx = np.diff(pts[:, 0])
    if np.any(dx < 0):
        k = int(np.argmax(dx < 0)) + 1
        raise GeometryError(f"x must be non-decreasing (point {k} goes back)", k)
    edges = np.diff(pts, axis=0)
    lengths = np.linalg.norm(edges, axis=1)
    if np.any(lengths == 0):
        k = int(np.argmax(lengths == 0)) + 1
        raise GeometryError(f"repeated point {k}", k)
    units = edges / lengths[:, None]
    turn = np.zeros(len(pts))
    trim = np.zeros(len(pts))
    for i in range(1, len(pts) - 1):
        u, w = units[i - 1], units[i]
        turn[i] = math.atan2(u[0] * w[1] - u[1] * w[0], float(u @ w))
        if abs(abs(turn[i]) - math.pi) < 1e-9:
            raise GeometryError(f"profile doubles back at point {i}", i)
        if radius > 0 and abs(turn[i]) > 1e-12:
            trim[i] = radius * math.tan(abs(turn[i]) / 2)
    for i in range(len(edges)):
        if trim[i] + trim[i + 1] > lengths[i] * (1 + 1e-12):
            corner = i if trim[i] > 0 else i + 1
            raise GeometryError(
                f"fillet_radius {radius:g} m does not fit at point {corner} (needs "
                f"{trim[i] + trim[i + 1]:.4g} m of a {lengths[i]:.4g} m edge)", corner)
    sampled = [pts[0]]
    arcs = []
    length = float(lengths.sum())
    for i in range(1, len(pts) - 1):
        if trim[i] == 0.0:
            sampled.append(pts[i])
            continue
        u, w = units[i - 1], units[i]
        start = pts[i] - u * trim[i]
        left = np.array([-u[1], u[0]])
        center = start + (left if turn[i] > 0 else -left) * radius
        start_angle = math.atan2(start[1] - center[1], start[0] - center[0])
        arc = Arc(center, radius, start_angle, float(turn[i]))
        arcs.append(arc)
        sampled.extend(sample_arc(arc, tolerance))
        length += arc.length - 2 * trim[i]
    sampled.append(pts[-1])
    points = np.array(sampled)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-15])
    return Profile(points[keep], arcs, length)


def die_body(surface: np.ndarray, side: str, thickness: float) -> np.ndarray:
    """CCW polygon of a die body `thickness` deep behind its surface polyline."""
    offset = np.array([0.0, thickness if side == "above" else -thickness])
    back = surface[::-1] + offset
    polygon = np.vstack([surface, back])
    return polygon if signed_area(polygon) > 0 else polygon[::-1].copy()


def die_region(surface: np.ndarray, side: str, depth: float) -> np.ndarray:
    """A deep body polygon used to test which points a die occupies."""
    return die_body(surface, side, depth)
