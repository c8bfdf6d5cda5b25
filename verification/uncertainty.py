"""The reference's own uncertainty: grid convergence over a solver's resolution ladder.

The numerics follow Celik et al. 2008 (J. Fluids Eng. 130, 078001), after Roache's grid
convergence index: from the three finest rungs (spacings h1 < h2 < h3, values f1, f2, f3) the
observed order p solves, by fixed-point iteration (the ratios r21 = h2/h1, r32 = h3/h2 need not
be equal),

    p = |ln|e32/e21| + ln((r21^p - s) / (r32^p - s))| / ln r21,   e21 = f2 - f1, e32 = f3 - f2,
    s = sign(e32/e21);

the Richardson value is (r21^p f1 - f2) / (r21^p - 1), and the band on f1 (the GCI) is
Fs |f1 - f2| / (r21^p - 1) with Fs = 1.25. Only monotonic convergence (differences of one sign
that a positive order explains) earns a GCI: an oscillating or diverging triple has no
asymptotic order to extrapolate with, and its band is then the spread (largest minus smallest)
of the three finest rungs ("spread").
Two rungs give a GCI with an assumed order and Fs = 3 ("gci2"); one rung, none ("none").
An observed order outside [ORDER_FLOOR, ORDER_LIMIT] is not an asymptotic rate: the GCI then
uses the nearer limit, with Fs = 3.

What gets which band, and why:

- Scalars (force at a fixed reduction, width and height changes, each marker's displacement
  components, eqps maximum and mean at a snapshot) are single numbers per rung, to which the
  procedure above applies as it stands.
- Field and outline quantities (eqps field, outline) are compared as distances between two
  bodies (relative L2, Hausdorff). A distance has no sign and no common origin across rungs,
  so "Richardson on distances" extrapolates a norm, not a solution, and is ill-posed. Their
  band is the distance between the two finest rungs themselves ("spread"): with a converging
  ladder it bounds the finest rung's own distance from the converged answer by roughly
  1 / (r^p - 1), which is about one for the first-order convergence plasticity with contact
  allows.

- Where the FEM remeshes, which remeshes it takes is a threshold's choice, not a convergence
  property: runs with the remesh trigger perturbed (Perturbation) give a spread at the final
  reduction (max - min of a scalar, the largest pairwise distance of a field or outline),
  added to the ladder's band there (method "...+perturbation").

Every band is absolute, in the quantity's own units. The band of a coarser rung's value
(the comparison's FEM rung when a finer reference exists) is its distance from the finest rung
plus the finest rung's band: the triangle inequality on the interval that holds the converged
value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SAFETY_THREE_GRIDS = 1.25
SAFETY_TWO_GRIDS = 3.0
# The order assumed with two rungs: plasticity with contact (a yield front, contact edges)
# converges at first order at best in practice; assuming less than the formal order widens
# the band rather than narrowing it.
ASSUMED_ORDER = 1.0
# The largest order a band may rest on. An observed order far above what P2 elements can give
# a yield front with contact (2 at best) is a coincidence of three rungs, not an asymptotic
# rate, and its GCI would be vanishingly small (r^11 - 1 in the denominator): such an
# estimate uses this order with the two-grid safety factor instead (Roache's advice when
# the observed order is not trusted).
ORDER_LIMIT = 2.0
# The smallest: an observed order near zero puts r^p - 1 near zero under the GCI and makes the
# band any size. Following Oberkampf & Roy (2010, sec. 8.7),
# the order a band rests on is kept within [ORDER_FLOOR, ORDER_LIMIT], with Fs = 3 outside.
ORDER_FLOOR = 0.5


@dataclass(frozen=True)
class Estimate:
    """A quantity's value on the finest rung and the band that holds the converged value."""

    method: str  # "gci3" | "gci2" | "spread" | "none"
    convergence: str  # monotonic | oscillatory | divergent | grid-independent | two rungs | ...
    finest: float  # the finest rung's value
    band: float  # absolute half-width of the band about `finest` (nan for "none")
    order: float = math.nan  # observed (gci3) or assumed (gci2) order
    extrapolated: float = math.nan  # Richardson value (gci3, gci2)
    spacing: float = math.nan  # the finest rung's spacing
    rungs: int = 0

    @property
    def best(self) -> float:
        """The best estimate of the converged value: Richardson's where there is one."""
        return self.extrapolated if math.isfinite(self.extrapolated) else self.finest

    def band_at(self, value: float) -> float:
        """The band of another rung's value of the same quantity: its distance from the finest
        rung plus the finest rung's band."""
        return abs(value - self.finest) + self.band


def convergence_kind(f1: float, f2: float, f3: float, r21: float, r32: float) -> str:
    """Celik's classification (finest first): differences of opposite sign oscillate; of the
    same sign they converge monotonically where a positive order explains them, and diverge
    where none does (with r21 != r32, e21 / e32 < 1 alone does not decide it)."""
    e21, e32 = f2 - f1, f3 - f2
    if e21 == 0.0 and e32 == 0.0:
        return "grid-independent"
    if e21 * e32 < 0.0:
        return "oscillatory"
    if e32 == 0.0:
        return "divergent"
    if e21 == 0.0:
        return "monotonic"  # converged at the two finest rungs; no order to extrapolate with
    p = observed_order(f1, f2, f3, r21, r32, signed=True)
    return "monotonic" if math.isfinite(p) and p > 0.0 else "divergent"


def observed_order(f1: float, f2: float, f3: float, r21: float, r32: float,
                   signed: bool = False, tol: float = 1e-13, max_iter: int = 500) -> float:
    """Observed order from three rungs (finest first), fixed-point iteration of Celik's
    eq. (3); nan where a difference is zero or the iteration does not settle. `signed`: without
    Celik's absolute value, nan where no positive order explains the differences."""
    e21, e32 = f2 - f1, f3 - f2
    if e21 == 0.0 or e32 == 0.0 or r21 <= 1.0 or r32 <= 1.0:
        return math.nan
    s = math.copysign(1.0, e32 / e21)
    log_ratio = math.log(abs(e32 / e21))
    p = 1.0  # any positive start: the map contracts for the ratios a ladder uses
    for _ in range(max_iter):
        denominator = r32**p - s
        inner = (r21**p - s) / denominator if denominator != 0.0 else -1.0
        if inner <= 0.0:
            return math.nan
        new = (log_ratio + math.log(inner)) / math.log(r21)
        if signed and new <= 0.0:
            return math.nan
        new = abs(new)
        if abs(new - p) <= tol * max(1.0, abs(new)):
            return new
        p = new
    return math.nan


def richardson(f1: float, f2: float, r21: float, p: float) -> float:
    """Richardson-extrapolated value from the two finest rungs."""
    return (r21**p * f1 - f2) / (r21**p - 1.0)


def gci(f1: float, f2: float, r21: float, p: float, safety: float) -> float:
    """Grid convergence index of the finest rung, absolute (Celik's relative GCI times |f1|)."""
    return safety * abs(f1 - f2) / (r21**p - 1.0)


def estimate(values, spacings, assumed_order: float = ASSUMED_ORDER) -> Estimate:
    """The band of one scalar over a ladder (rungs in any order; a non-finite value is dropped,
    a repeated spacing keeps its last value)."""
    rungs = sorted({float(h): float(f) for f, h in zip(values, spacings, strict=True)
                    if math.isfinite(f) and math.isfinite(h) and h > 0}.items())
    if not rungs:
        return Estimate("none", "no rungs", math.nan, math.nan)
    (h1, f1), n = rungs[0], len(rungs)
    if n == 1:
        return Estimate("none", "one rung", f1, math.nan, spacing=h1, rungs=1)
    h2, f2 = rungs[1]
    r21 = h2 / h1
    if n == 2:
        return Estimate("gci2", "two rungs", f1, gci(f1, f2, r21, assumed_order,
                                                     SAFETY_TWO_GRIDS), assumed_order,
                        richardson(f1, f2, r21, assumed_order), h1, 2)
    h3, f3 = rungs[2]
    kind = convergence_kind(f1, f2, f3, r21, h3 / h2)
    p = observed_order(f1, f2, f3, r21, h3 / h2, signed=True) if kind == "monotonic" else math.nan
    if not (math.isfinite(p) and p > 0.0):
        spread = max(f1, f2, f3) - min(f1, f2, f3)
        return Estimate("spread", kind, f1, spread, spacing=h1, rungs=n)
    # (with a margin for the round-off of an exact order-2 ladder)
    if p > ORDER_LIMIT * (1.0 + 1e-9) or p < ORDER_FLOOR:
        q = min(max(p, ORDER_FLOOR), ORDER_LIMIT)
        return Estimate("gci3", f"{kind}, observed order {p:.3g} limited to {q:g}",
                        f1, gci(f1, f2, r21, q, SAFETY_TWO_GRIDS), q,
                        richardson(f1, f2, r21, q), h1, n)
    return Estimate("gci3", kind, f1, gci(f1, f2, r21, p, SAFETY_THREE_GRIDS), p,
                    richardson(f1, f2, r21, p), h1, n)


def distance_estimate(distance_two_finest: float, spacing: float = math.nan,
                      rungs: int = 2) -> Estimate:
    """The band of a field or outline distance: the distance between the two finest rungs."""
    if not math.isfinite(distance_two_finest):
        return Estimate("none", "fewer than two rungs", math.nan, math.nan, spacing=spacing,
                        rungs=rungs)
    return Estimate("spread", "distance between the two finest rungs", 0.0,
                    float(distance_two_finest), spacing=spacing, rungs=rungs)


def pointwise(curves: np.ndarray, spacings, assumed_order: float = ASSUMED_ORDER):
    """Per column of `curves` (rungs x points): the best value, the band about it (arrays), and
    each point's method: a curve's reference made of scalar estimates. The band is taken about
    the best value itself (band_at), not about the finest rung."""
    estimates = [estimate(curves[:, j], spacings, assumed_order) for j in range(curves.shape[1])]
    best = np.array([e.best for e in estimates])
    band = np.array([e.band_at(e.best) for e in estimates])
    return best, band, [e.method for e in estimates]


# --------------------------------------------------------------------------- a ladder's runs


SHIPPED = "shipped reference"  # the label of the shipped FEM reference's rung
SNAPSHOT_MATCH = 0.01  # a snapshot this far (in reduction) from the one asked for is no match


class Rung:
    """One completed run of a ladder, with its snapshots read once."""

    def __init__(self, run, label: str = ""):
        self.run = run
        self.label = label or run.directory.name
        self._samplers: dict = {}
        self._outlines: dict = {}
        self._distances: dict = {}

    @property
    def solver(self) -> str:
        return self.run.solver

    @property
    def spacing(self) -> float:
        return self.run.spacing

    def sampler(self, reduction: float):
        """The FieldSampler of the snapshot at `reduction`, None where the run has none."""
        from .metrics import FieldSampler

        if reduction not in self._samplers:
            found = None
            try:
                r, mesh = self.run.snapshot(reduction)
                if abs(r - reduction) <= SNAPSHOT_MATCH:
                    found = FieldSampler.from_mesh(mesh, self.spacing)
            except (ValueError, OSError):
                pass
            self._samplers[reduction] = found
        return self._samplers[reduction]

    def outline(self, reduction: float):
        if reduction not in self._outlines:
            sampler = self.sampler(reduction)
            self._outlines[reduction] = None if sampler is None else sampler.outline()
        return self._outlines[reduction]


def at(history, column: str, reduction: float) -> float:
    """A history column at `reduction`, nan outside the run's range."""
    r = history["reduction"].to_numpy()
    if not len(r) or reduction < r.min() - 1e-12 or reduction > r.max() + 1e-12:
        return math.nan
    return float(np.interp(reduction, r, history[column].to_numpy()))


def eqps_mean(sampler) -> float:
    """Area-weighted mean eqps: particle volumes, or the (sub-)triangles' areas."""
    value = np.asarray(sampler.data["eqps"], dtype=float)
    if sampler.triangles is None:
        return float(np.sum(sampler.volumes * value) / np.sum(sampler.volumes))
    p = sampler.points[sampler.triangles]
    area = 0.5 * np.abs((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                        - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
    return float(np.sum(area * value[sampler.triangles].mean(1)) / np.sum(area))


def scalars(rung: Rung, reductions, start: float, fields: bool = True) -> dict:
    """(metric, reduction) -> value for every scalar quantity the comparison looks at (those of
    the snapshot fields only with `fields`)."""
    from . import metrics

    run, out = rung.run, {}
    changes = metrics.extent_changes(run.history)
    markers = metrics.marker_displacements(run)
    for r in reductions:
        if r >= start:
            out["force", r] = at(run.history, "force", r)
        for column in ("width_change", "height_change"):
            out[column, r] = at(changes, column, r)
        if markers is not None:
            for k in sorted(set(markers["marker"])):
                m = markers[markers["marker"] == k]
                for comp in ("ux", "uy"):
                    out[f"marker{k}_{comp}", r] = at(m, comp, r)
        sampler = rung.sampler(r) if fields else None
        if sampler is not None and "eqps" in sampler.data:
            out["eqps_max", r] = float(np.nanmax(sampler.data["eqps"]))
            out["eqps_mean", r] = eqps_mean(sampler)
    return out


def distances(test: Rung, ref: Rung, reduction: float) -> tuple[float, float]:
    """(eqps rel_l2 of test against ref, outline Hausdorff distance in m) at a snapshot."""
    from . import metrics

    key = (str(ref.run.directory), reduction)
    if key not in test._distances:
        a, b = test.sampler(reduction), ref.sampler(reduction)
        if a is None or b is None:
            test._distances[key] = (math.nan, math.nan)
        else:
            diff = metrics.field_difference(a, b, "eqps")
            outline = metrics.outline_distance(test.outline(reduction), ref.outline(reduction))
            test._distances[key] = (diff["rel_l2"], outline["hausdorff"])
    return test._distances[key]


def ladder_distance(rungs: list[Rung], of: Rung, reduction: float) -> tuple[float, float]:
    """The distance band of `of`'s fields: its distance from the finest rung plus the distance
    between the two finest rungs (each against the finer one), per (eqps, outline)."""
    rungs = sorted(rungs, key=lambda g: g.spacing)
    if len(rungs) < 2:
        return math.nan, math.nan
    finest = distances(rungs[1], rungs[0], reduction)
    if of.spacing <= rungs[0].spacing:
        return finest
    own = distances(of, rungs[0], reduction)
    return own[0] + finest[0], own[1] + finest[1]


# --------------------------------------------------------------------------- remesh path


def is_bulge_part(key: str) -> bool:
    """A scalar the bulge check reads: the width and height changes and the markers."""
    return key in ("width_change", "height_change") or key.startswith("marker")


@dataclass(frozen=True)
class Perturbation:
    """What the remesh path alone changes: FEM runs at one resolution that differ only in the
    remesh trigger, at one reduction. Scalars (scalars()' names) get max - min over the runs in
    their own units; the eqps field and the outline the largest distance between two of the
    runs (rel_l2 each way; Hausdorff in m), as the ladder's distance bands are measured."""

    reduction: float
    scalars: dict  # name -> spread (nan where a run lacks the quantity)
    field: float
    outline: float
    runs: int

    def at(self, reduction: float) -> bool:
        return abs(reduction - self.reduction) <= SNAPSHOT_MATCH

    def bulge(self, h0: float) -> float:
        """The largest spread of the bulge check's components (widths, heights, markers), / h0."""
        parts = [v for k, v in self.scalars.items() if is_bulge_part(k)]
        return max(parts) / h0 if parts and all(map(math.isfinite, parts)) else math.nan


def perturbation_spread(rungs: list[Rung], reduction: float) -> Perturbation:
    """The spread of `rungs` (two or more runs) at `reduction`; nan throughout with fewer."""
    if len(rungs) < 2:
        return Perturbation(reduction, {}, math.nan, math.nan, len(rungs))
    values = [scalars(g, [reduction], -math.inf) for g in rungs]
    spread = {}
    for key in sorted(set().union(*values)):
        got = [v.get(key, math.nan) for v in values]
        spread[key[0]] = (max(got) - min(got) if all(map(math.isfinite, got)) else math.nan)
    pairs = [distances(a, b, reduction) for a in rungs for b in rungs if a is not b]
    worst = [max(d[k] for d in pairs) if all(math.isfinite(d[k]) for d in pairs) else math.nan
             for k in (0, 1)]
    return Perturbation(reduction, spread, worst[0], worst[1], len(rungs))


def widened(band: float, extra: float) -> tuple[float, bool]:
    """A band plus the remesh-path spread where there is one (and whether it was added)."""
    return (band + extra, True) if math.isfinite(extra) else (band, False)


def fem_differences(rungs: list[Rung], reduction: float, h0: float) -> list[dict]:
    """Each FEM rung against the next finer one at `reduction`: force relative to the finer
    rung's, width and height changes and the largest bulge component over h0, eqps max, and
    the eqps field's rel_l2 and the outlines' Hausdorff distance (m)."""
    rungs = sorted(rungs, key=lambda g: g.spacing)
    rows = []
    for fine, coarse in zip(rungs, rungs[1:], strict=False):
        a, b = (scalars(g, [reduction], -math.inf) for g in (coarse, fine))
        diff = {k[0]: a[k] - b[k] for k in set(a) & set(b)}
        bulge = [abs(v) for k, v in diff.items()
                 if is_bulge_part(k)]
        field, outline = distances(coarse, fine, reduction)
        force = b.get(("force", reduction), math.nan)
        rows.append(dict(rungs=f"{coarse.label} - {fine.label}", coarse_spacing=coarse.spacing,
                         fine_spacing=fine.spacing,
                         force_rel=diff.get("force", math.nan) / abs(force),
                         width_change_over_h0=diff.get("width_change", math.nan) / h0,
                         height_change_over_h0=diff.get("height_change", math.nan) / h0,
                         bulge_max_over_h0=max(bulge) / h0 if bulge else math.nan,
                         eqps_max=diff.get("eqps_max", math.nan), eqps_rel_l2=field,
                         outline_hausdorff_m=outline))
    return rows


# --------------------------------------------------------------------------- the table


COLUMNS = ["metric", "snapshot", "sph_minus_fem", "fem_uncertainty", "sph_uncertainty",
           "sampling_floor", "observed_order_fem", "observed_order_sph", "method"]
FIELD_METRIC = "eqps field rel_l2"
OUTLINE_METRIC = "outline hausdorff / spacing"
FORCE_CURVE_METRIC = "force curve rel_l2"
PERTURBED = "+perturbation"  # the method's suffix where the remesh-path spread is in the band


def metric_name(key: str) -> str:
    """A scalar's name in the table, with the unit its numbers are in."""
    if key == "force":
        return "force / FEM force"
    if key.startswith("marker"):
        k, comp = key[len("marker"):].split("_")
        return f"marker {k} {comp} / h0"
    if key in ("width_change", "height_change"):
        return f"{key.replace('_', ' ')} / h0"
    return key.replace("_", " ")


def order_of(e: Estimate) -> float:
    return e.order if e.method == "gci3" else math.nan


def scalar_rows(pair: tuple[Rung, Rung], ladders: dict, h0: float, reductions,
                start: float, perturbation: Perturbation | None = None) -> list[dict]:
    """One row per scalar and snapshot: SPH - FEM of the pair and each side's band, scaled to
    the metric's unit (force relative to the FEM's, lengths over h0); at the `perturbation`'s
    reduction the FEM's band also holds its remesh-path spread (method "...+perturbation")."""
    values = {s: {g.spacing: scalars(g, reductions, start) for g in ladders[s]} for s in ladders}
    own = {r.solver: scalars(r, reductions, start) for r in pair}
    rows = []
    for key in sorted(set(own["sph"]) & set(own["fem"]), key=lambda k: (k[0], k[1])):
        name, r = key
        est = {s: estimate([v.get(key, math.nan) for v in values[s].values()],
                           list(values[s])) for s in ("sph", "fem")}
        fem = own["fem"][key]
        scale = abs(fem) if name == "force" else (h0 if name not in ("eqps_max", "eqps_mean")
                                                  else 1.0)
        if not (math.isfinite(scale) and scale > 0):
            continue
        extra = (perturbation.scalars.get(name, math.nan)
                 if perturbation is not None and perturbation.at(r) else math.nan)
        band, added = widened(est["fem"].band_at(fem), extra)
        rows.append(dict(metric=metric_name(name), snapshot=r,
                         sph_minus_fem=(own["sph"][key] - fem) / scale,
                         fem_uncertainty=band / scale,
                         sph_uncertainty=est["sph"].band_at(own["sph"][key]) / scale,
                         sampling_floor=math.nan, observed_order_fem=order_of(est["fem"]),
                         observed_order_sph=order_of(est["sph"]),
                         method=est["fem"].method + PERTURBED * added))
    return rows


def distance_rows(pair: tuple[Rung, Rung], ladders: dict, reductions,
                  measured: dict | None = None,
                  perturbation: Perturbation | None = None) -> list[dict]:
    """One eqps-field row and one outline row per snapshot: the pair's distance and each side's
    distance band. `measured`: reduction -> (rel_l2, hausdorff / spacing) the comparison
    already computed, used as they are so that the table and the checks agree. At the
    `perturbation`'s reduction the FEM's band also holds its remesh-path spread."""
    sph, fem = pair
    rows = []
    for r in reductions:
        got = (measured or {}).get(r)
        if got is None:
            d = distances(sph, fem, r)
            got = (d[0], d[1] / sph.spacing)
        band = {s: ladder_distance(ladders[s], pair[i], r) for i, s in enumerate(("sph", "fem"))}
        spread = ((perturbation.field, perturbation.outline)
                  if perturbation is not None and perturbation.at(r) else (math.nan, math.nan))
        for k, metric, scale in ((0, FIELD_METRIC, 1.0), (1, OUTLINE_METRIC, sph.spacing)):
            fem_band = distance_estimate(band["fem"][k] / scale)
            value, added = widened(fem_band.band, spread[k] / scale)
            rows.append(dict(metric=metric, snapshot=r, sph_minus_fem=got[k],
                             fem_uncertainty=value,
                             sph_uncertainty=band["sph"][k] / scale,
                             sampling_floor=math.nan, observed_order_fem=math.nan,
                             observed_order_sph=math.nan,
                             method=fem_band.method + PERTURBED * added))
    return rows


def curve_distance(test, ref, column: str, start: float) -> float:
    from . import metrics

    return metrics.curve_difference(test.run.history, ref.run.history, column,
                                    start=start)["rel_l2"]


def force_curve_row(pair: tuple[Rung, Rung], ladders: dict, start: float) -> dict:
    """The force curve's rel_l2 distance, with the same distance band as a field's."""
    band = {}
    for i, solver in enumerate(("sph", "fem")):
        rungs = sorted(ladders[solver], key=lambda g: g.spacing)
        if len(rungs) < 2:
            band[solver] = math.nan
            continue
        own = pair[i]
        extra = (curve_distance(own, rungs[0], "force", start)
                 if own.spacing > rungs[0].spacing else 0.0)
        band[solver] = extra + curve_distance(rungs[1], rungs[0], "force", start)
    fem_band = distance_estimate(band["fem"])
    return dict(metric=FORCE_CURVE_METRIC, snapshot=math.nan,
                sph_minus_fem=curve_distance(pair[0], pair[1], "force", start),
                fem_uncertainty=fem_band.band, sph_uncertainty=band["sph"],
                sampling_floor=math.nan, observed_order_fem=math.nan,
                observed_order_sph=math.nan, method=fem_band.method)


# --------------------------------------------------------------------------- the checks


def scalar_band(ladder: list[Rung], key: str, reduction: float, value: float) -> float:
    """The band of `value` (one FEM rung's scalar `key` at `reduction`) over the ladder."""
    got = [scalars(g, [reduction], -math.inf, fields=False).get((key, reduction), math.nan)
           for g in ladder]
    return estimate(got, [g.spacing for g in ladder]).band_at(value)


def perturbed_reductions(reductions, perturbation: Perturbation | None) -> list[float]:
    """The reductions a max-norm band is sampled at: every fourth compared one, and the
    perturbation's where it lies within the compared range (its spread is known there only)."""
    out = [float(r) for r in reductions[::4]]
    if perturbation is not None and len(reductions) and (
            reductions[0] - 1e-9 <= perturbation.reduction <= reductions[-1] + 1e-9):
        out = [r for r in out if not perturbation.at(r)] + [perturbation.reduction]
    return out


def force_check_band(pair: tuple[Rung, Rung], ladder: list[Rung], start: float,
                     perturbation: Perturbation | None = None) -> float:
    """The FEM's band, relative to its force, largest over the compared reductions: a max-norm
    difference is bounded by the reference's largest error, wherever that lies (with the
    remesh-path spread at the perturbation's reduction)."""
    from . import metrics

    sph, fem = pair
    d = metrics.curve_difference(sph.run.history, fem.run.history, "force", start=start,
                                 relative=True)
    bands = []
    for r in perturbed_reductions(d["reduction"], perturbation):
        value = at(fem.run.history, "force", r)
        extra = perturbation.scalars.get("force", math.nan) if (
            perturbation is not None and perturbation.at(r)) else math.nan
        band = widened(scalar_band(ladder, "force", r, value), extra)[0]
        bands.append(band / abs(value))
    return float(np.nanmax(bands)) if bands and np.isfinite(bands).any() else math.nan


def bulge_check_band(pair: tuple[Rung, Rung], ladder: list[Rung], h0: float,
                     perturbation: Perturbation | None = None) -> float:
    """The FEM's band, over h0, largest over the bulge check's components and reductions (as
    for the force: the check is a max norm; the remesh-path spread as there)."""
    from . import metrics

    sph, fem = pair
    parts = {k: v for k, v in metrics.bulge_difference(sph.run, fem.run, h0).items()
             if isinstance(v, dict) and math.isfinite(v["max_abs"])}
    if not parts:
        return math.nan
    bands = []
    for key, part in parts.items():
        for r in perturbed_reductions(part["reduction"], perturbation):
            value = scalars(fem, [r], math.inf, fields=False).get((key, r), math.nan)
            extra = perturbation.scalars.get(key, math.nan) if (
                perturbation is not None and perturbation.at(r)) else math.nan
            bands.append(widened(scalar_band(ladder, key, r, value), extra)[0] / h0)
    return float(np.nanmax(bands)) if bands and np.isfinite(bands).any() else math.nan


def attach(checks, tag: str, rows: list[dict], pair, ladders: dict, h0: float,
           start: float, perturbation: Perturbation | None = None) -> None:
    """Give each SPH-vs-FEM check of one study (`tag`, e.g. "[default]") the FEM's band in the
    check's own units (the rows' and the max-norm bands hold the `perturbation`'s spread at
    its reduction), and copy the check's sampling floor into its table row."""
    fields = [row for row in rows if row["metric"] == FIELD_METRIC]
    outlines = [row for row in rows if row["metric"] == OUTLINE_METRIC]
    for c in checks:
        if not c.name.startswith(tag):
            continue
        row = None
        if "force SPH vs FEM" in c.name and c.norm == "max_abs relative":
            c.reference_band = force_check_band(pair, ladders["fem"], start, perturbation)
        elif "bulge" in c.name:
            c.reference_band = bulge_check_band(pair, ladders["fem"], h0, perturbation)
        elif "eqps field" in c.name and fields:
            row = max(fields, key=lambda x: x["sph_minus_fem"]
                      if math.isfinite(x["sph_minus_fem"]) else -math.inf)
        elif "outline" in c.name and "hausdorff" in c.norm and outlines:
            row = outlines[-1]
        if row is not None:
            c.reference_band = row["fem_uncertainty"]
            if math.isfinite(getattr(c, "sampling_floor", math.nan)):
                row["sampling_floor"] = c.sampling_floor


def ladder_rungs(runs, reference=None,
                 studies=("ladder", "default", "coarse")) -> dict[str, list[Rung]]:
    """The completed runs of a case's ladder by solver, finest first, one per spacing; the
    shipped FEM reference (a Run, or None) joins the FEM's as its finest rung."""
    out: dict[str, dict] = {"sph": {}, "fem": {}}
    for entry, run in runs:
        if entry["study"] in studies and run.completed:
            out[run.solver].setdefault(run.spacing, Rung(run, entry["label"]))
    if reference is not None:
        out["fem"].setdefault(reference.spacing, Rung(reference, SHIPPED))
    return {s: sorted(v.values(), key=lambda g: g.spacing) for s, v in out.items()}


def rung_of(run, ladders: dict) -> Rung:
    """The ladder's Rung of `run` (sharing its snapshots), else a new one."""
    for rung in ladders.get(run.solver, []):
        if rung.run.directory == run.directory:
            return rung
    return Rung(run)
