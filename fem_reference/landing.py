"""Dies that start apart from the workpiece: the load-free approach to first contact.

Quasi-statically a body between dies that do not both touch it carries no load and its
position is not determined by equilibrium (no inertia, no gravity): the dies close rigidly
until the stroke has used up both vertical clearances, and the body is taken along by the
rigid vertical translation that lets both dies touch it at that instant (zero strain, zero
force). The clearance of a die is the vertical travel to the body's outline points (the
contact points the penalty contact sees) and of its own vertices to the outline chords.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# Dies whose clearances add up to less than this fraction of h0 touch at t = 0
TOUCHING = 1e-6
# Bisection steps on the landing time (2^-80 of the bracket: round-off)
BISECTIONS = 80
# Bracket scan of the total clearance over the loading, in steps of the whole stroke
SCAN_STEPS = 400


class Landing(NamedTuple):
    """Where the dies first hold the body: the reduction, the body's rigid vertical shift and
    each die's displacement then. reduction 0 and shift 0 for dies touching at t = 0."""

    reduction: float
    shift: float
    die_disp: dict


def _vertical(points, chords_a, chords_b):
    """For each point the heights of the chords a-b spanning its x (n, m); NaN elsewhere."""
    x0, x1 = chords_a[:, 0], chords_b[:, 0]
    dx = x1 - x0
    lo, hi = np.minimum(x0, x1), np.maximum(x0, x1)
    px = points[:, :1]
    spans = (px >= lo) & (px <= hi) & (np.abs(dx) > 0)
    s = np.where(spans, (px - x0) / np.where(dx == 0, 1.0, dx), np.nan)
    return chords_a[:, 1] + s * (chords_b[:, 1] - chords_a[:, 1])


class Outline(NamedTuple):
    """The body as the landing sees it: points that touch (the contact points) and chords
    that die vertices touch."""

    points: np.ndarray  # (n, 2)
    chord_a: np.ndarray  # (m, 2) chord starts
    chord_b: np.ndarray  # (m, 2) and ends

    @classmethod
    def polygon(cls, polygon) -> Outline:
        polygon = np.asarray(polygon, float)
        return cls(polygon, polygon, np.roll(polygon, -1, axis=0))


def clearance(body: Outline, surface, side) -> float:
    """Vertical travel of a die (surface polyline, `side` "above" | "below") to touch the
    body; inf where their x ranges do not overlap. Negative once the die has moved into the
    body (minus the depth), so that the sum over both sides falls through zero at the
    landing."""
    die_y = _vertical(body.points, surface[:-1], surface[1:])  # die over/under body points
    body_y = _vertical(surface, body.chord_a, body.chord_b)  # body under/over die vertices
    sign = 1.0 if side == "above" else -1.0
    d = np.concatenate([(sign * (die_y - body.points[:, 1:2])).ravel(),
                        (sign * (surface[:, 1:2] - body_y)).ravel()])
    d = d[np.isfinite(d)]
    return float(d.min()) if d.size else np.inf


def side_clearance(body: Outline, dies, side, t) -> float:
    """The smallest clearance over the dies on `side` at time t (each die moved by v t)."""
    gaps = [clearance(body, die["surface"] + die["velocity"] * t, side)
            for die in dies if die["side"] == side]
    return min(gaps) if gaps else np.inf


def landing(body: Outline, dies, h0: float, closing_speed: float,
            target: float) -> Landing | None:
    """The first Landing at or before the target reduction (None: the dies do not both reach
    the body by then). Dies given as dicts with surface, side, velocity, name."""
    dies = [dict(d, surface=np.asarray(d["surface"], float),
                 velocity=np.asarray(d["velocity"], float)) for d in dies]

    def total(t):
        return (side_clearance(body, dies, "above", t)
                + side_clearance(body, dies, "below", t))

    rest = {d["name"]: np.zeros(2) for d in dies}
    if total(0.0) <= TOUCHING * h0:
        return Landing(0.0, 0.0, rest)
    t_end = target * h0 / closing_speed
    times = np.linspace(0.0, t_end, SCAN_STEPS + 1)
    lo = hi = None
    for a, b in zip(times[:-1], times[1:], strict=True):
        if total(b) <= 0.0:
            lo, hi = a, b
            break
    if hi is None:
        return None
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        if total(mid) > 0.0:
            lo = mid
        else:
            hi = mid
    t = hi
    # the body moves to meet the die above: by its clearance then (the die below's is minus
    # the same, to round-off)
    shift = side_clearance(body, dies, "above", t)
    return Landing(t * closing_speed / h0, shift,
                   {d["name"]: d["velocity"] * t for d in dies})
