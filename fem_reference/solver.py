"""Newton-Raphson with line search, and load stepping with automatic cutback."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .model import Inverted, Loads, Model


class NotConverged(Exception):
    def __init__(self, message, element=None, residual=None):
        self.element, self.residual = element, residual
        super().__init__(message)


@dataclass
class Timers:
    assembly: float = 0.0
    solve: float = 0.0
    contact: float = 0.0
    total: float = 0.0


@dataclass
class Controller:
    """The increment controller between calls of advance (a remesh, a resumed run): the next
    step, and the last converged increment's displacement and step, the predictor of the
    next one. step None: nothing converged yet."""

    step: float | None = None
    last_du: np.ndarray | None = None
    last_step: float | None = None


@dataclass
class Stats:
    increments: int = 0
    iterations: list = field(default_factory=list)
    cutbacks: int = 0
    residuals: list = field(default_factory=list)  # residual history of each increment
    timers: Timers = field(default_factory=Timers)


def _dot(a, b) -> float:
    """a . b without BLAS: OpenBLAS runs dot products of vectors this long on its thread pool,
    whose spinning threads then slow the factorisation beside them on a shared machine."""
    return float(np.einsum("i,i->", a, b))


def _norm(a) -> float:
    return float(np.sqrt(_dot(a, a)))


def _free_residual(model: Model, R):
    """Out-of-balance force on the free dofs, less the gauge reactions (least squares)."""
    r = R[model.free]
    if model.gauge is not None:
        C, inverse_gram = model.gauge_on_free()
        # the least-squares multipliers of C^T lam = r (C has full row rank)
        lam = inverse_gram @ np.array([_dot(row, r) for row in C])
        for k, row in enumerate(C):  # not C.T @ lam: BLAS threads spin (see _dot)
            r = r - lam[k] * row
    return r


# Energy-slope tolerance of the line search: |s(alpha)| <= LINE_SEARCH_TOL |s(0)|. The plastic
# tangent at the contact edge overshoots, and a tight search stops the bouncing between
# elastic and plastic states sooner (fewer Newton iterations than a loose one).
LINE_SEARCH_TOL = 0.2


# Largest nodal move of one Newton step, in units of the smallest element at that node. The
# plastic tangent is soft along the flow (Swift hardening at eqps ~ 1 is ~5e-4 E), so a residual
# left by elastic/plastic switching near the contact edge can produce steps of many elements,
# which invert an element at every halving and cut the increment back. Capped, the step stays
# in the region where the tangent holds; up to INVERSION_HALVINGS halvings for the rest.
STEP_CAP = 0.5
INVERSION_HALVINGS = 8


def _step_cap(model: Model, u, du) -> float:
    """The largest alpha <= 1 that moves no node by more than STEP_CAP x the smallest
    element (vertex triangle, current configuration, size sqrt(2 area)) it belongs to."""
    x = model.positions(u)
    p = x[model.mesh.t.T]
    a = p[:, 1] - p[:, 0]
    b = p[:, 2] - p[:, 0]
    size = np.sqrt(np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    node_size = np.full(model.nn, np.inf)
    np.minimum.at(node_size, model.enodes.ravel(), np.repeat(size, model.enodes.shape[1]))
    move = np.hypot(*du.reshape(-1, 2).T)
    ratio = float((move / node_size).max())
    return 1.0 if ratio <= STEP_CAP else STEP_CAP / ratio


# Energy-slope evaluations of the line search (inversion halvings not counted): a search cut
# short leaves a poor step, and the increment is more often cut back.
LINE_SEARCH_TRIES = 8


def _line_search(model: Model, loads: Loads, u, du, R0, tries: int = LINE_SEARCH_TRIES,
                 slope_tol: float = LINE_SEARCH_TOL):
    """Step length along du: the full step (capped at STEP_CAP elements of nodal move) unless
    it leaves the energy slope s = du . R above slope_tol |s(0)|; then regula falsi on s(alpha)
    (Crisfield), at most `tries` evaluations. Steps that invert an element are halved, up to
    INVERSION_HALVINGS times."""
    f = model.free
    s0 = _dot(du[f], R0[f])
    alpha = _step_cap(model, u, du)
    lo, hi, s_lo, s_hi = 0.0, None, s0, None
    best = None
    evaluations = halvings = 0
    while evaluations < tries:
        try:
            Rt, _, _ = model.evaluate(u + alpha * du, loads, tangent=False, trial_state=False)
        except Inverted:
            halvings += 1
            if halvings > INVERSION_HALVINGS:
                break
            hi, s_hi = alpha, None
            alpha *= 0.5
            continue
        evaluations += 1
        s = _dot(du[f], Rt[f])
        if best is None or abs(s) < best[1]:
            best = (alpha, abs(s))
        if abs(s) <= slope_tol * abs(s0):
            return alpha
        if s < 0:  # still descending: the root lies beyond alpha
            lo, s_lo = alpha, s
            if hi is None:
                return alpha  # the (capped) full step undershoots: take it
        else:
            hi, s_hi = alpha, s
        if s_hi is None:
            alpha = 0.5 * (lo + hi)
        else:
            alpha = lo - s_lo * (hi - lo) / (s_hi - s_lo)
            alpha = min(max(alpha, lo + 0.1 * (hi - lo)), hi - 0.1 * (hi - lo))
    if best is None:
        raise NotConverged("every line-search step inverts an element")
    return best[0]


def _full_step(model: Model, u, du):
    """du, halved (up to INVERSION_HALVINGS times) while it inverts an element: the check of
    a step taken without a line search, by the deformation gradient alone."""
    for _ in range(INVERSION_HALVINGS + 1):
        try:
            model.deformation_gradient_checked(u + du)
            return du
        except Inverted:
            du = 0.5 * du
    raise NotConverged("every step inverts an element")


# Iterations granted beyond newton_max_iter to an increment that is converging quadratically
# when it reaches the limit: one or two iterations short of convergence, a cutback would
# throw away all the iterations already made.
EXTRA_ITERATIONS = 4


# Iterations granted beyond newton_max_iter to an increment whose relative residual is below
# STEADY_LEVEL and still falls steadily (halved over the last three iterations): a cutback
# costs the iterations made and two half increments after it.
STEADY_EXTRA_ITERATIONS = 10
STEADY_LEVEL = 1e-1


def _steady_fall(history):
    """The relative residual is below STEADY_LEVEL and at most half what it was three
    iterations ago."""
    return (len(history) >= 4 and history[-1] <= STEADY_LEVEL
            and history[-1] <= 0.5 * history[-4])


def _quadratic_tail(history, tol):
    """The last relative residuals are in Newton's quadratic range: below 1e4 tol and each of
    the last two steps reduced the residual at least 10-fold."""
    return (len(history) >= 3 and history[-1] <= 1e4 * tol
            and history[-1] <= 0.1 * history[-2] and history[-2] <= 0.1 * history[-3])


def newton(model: Model, loads: Loads, params: dict, stats: Stats | None = None,
           predictor: np.ndarray | None = None):
    """Equilibrium at `loads`, starting from the committed state. Returns (u, out, history)."""
    tol, max_iter = params["newton_tol"], params["newton_max_iter"]
    stats = stats or Stats()
    u = model.u.copy()
    dp = None
    if len(model.fixed):
        dp = loads.prescribed - u[model.fixed]
    if predictor is not None:
        trial = u + predictor
        if dp is not None:
            trial[model.fixed] = loads.prescribed
        try:
            model.deformation_gradient_checked(trial)
            u, dp = trial, None
        except Inverted:
            pass  # from the committed state, the prescribed dofs by the linearised predictor
    history = []
    last_du = None
    limit = max_iter
    it = -1
    while it < limit:
        it += 1
        t0 = time.perf_counter()
        try:
            R, K, out = model.evaluate(u, loads, tangent=True)
        except Inverted as exc:
            raise NotConverged(f"element {exc.element} inverted (J = {exc.jacobian:.3g}) at "
                               f"Newton iteration {it}", exc.element) from None
        stats.timers.assembly += time.perf_counter() - t0
        if dp is not None and it == 0:
            # linearised prescribed-displacement predictor: K_ff du_f = -R_f - K_fp du_p
            R = R + K[:, model.fixed] @ dp
        r = _free_residual(model, R)
        norm = _norm(r)
        ref = max(_norm(out["fint"]), _norm(out["fext"] + out["fcon"]), 1e-300)
        history.append(norm / ref)
        if not np.isfinite(norm):
            raise NotConverged(f"non-finite residual at Newton iteration {it}")
        if norm <= tol * ref and not (dp is not None and it == 0):
            return u, out, history, it
        # stagnation at round-off / polyline-vertex level: tiny residual and a correction
        # below 1e-10 of the increment
        if (it > 0 and norm <= 100 * tol * ref and last_du is not None
                and np.abs(last_du).max() <= 1e-10 * max(np.abs(u - model.u).max(), 1e-300)):
            return u, out, history, it
        # stagnation within 10 x tol (a contact point toggling between two segments of a
        # sampled fillet): no progress over the last three iterations
        if (norm <= 10 * tol * ref and len(history) >= 4
                and min(history[-3:]) >= 0.5 * history[-4]):
            return u, out, history, it
        if it == limit and _quadratic_tail(history, tol) and limit < max_iter + EXTRA_ITERATIONS:
            limit += 1
        elif (it == limit and _steady_fall(history) and limit < max_iter
              + params.get("steady_extra_iterations", STEADY_EXTRA_ITERATIONS)):
            limit += 1
        if it == limit:
            break
        t0 = time.perf_counter()
        du = model.solve_linear(K, -R)
        if dp is not None and it == 0:
            du[model.fixed] = dp
            dp = None
            u = u + du
            stats.timers.solve += time.perf_counter() - t0
            continue
        stats.timers.solve += time.perf_counter() - t0
        if not np.all(np.isfinite(du)):
            raise NotConverged(f"singular tangent at Newton iteration {it}")
        near = norm <= 1e3 * tol * ref  # quadratic range: the slope test is round-off there
        if near or not params["line_search"]:
            # the full step; the next iteration's evaluation is the only one at this point
            # (a separate one here only looked for inversion)
            last_du = _full_step(model, u, du)
        else:
            last_du = _line_search(model, loads, u, du, R,
                                   params.get("line_search_tries", LINE_SEARCH_TRIES),
                                   params.get("line_search_tol", LINE_SEARCH_TOL)) * du
        u = u + last_du
    worst = np.argmax(np.abs(R.reshape(-1, 2)).sum(1))
    raise NotConverged(f"no convergence in {it} Newton iterations (relative residual "
                       f"{history[-1]:.3g}, largest at node {worst})", residual=history[-1])


def _step_towards(step: float, remaining: float) -> float:
    """The increment to take towards a stop `remaining` away: the whole rest when it is
    within 0.1 % of the step, half of it when it is under two steps (two even increments
    instead of a full one and a sliver: a sliver before a snapshot costs as many Newton
    iterations as a full increment)."""
    if remaining <= step * (1.0 + 1e-3):
        return remaining
    if remaining < 2.0 * step:
        return 0.5 * remaining
    return step


def _next_step(step: float, taken: float, it: int, params: dict) -> float:
    """Step after a converged increment. Newton's iterations grow slowly with the increment's
    size here, so the step grows back after a cutback unless the increment was hard: x 2
    after a very easy one (at most half of easy_iterations), x 1.5 after an easy one. A step
    shortened only to land on a stop does not shrink the step that follows."""
    easy = params.get("easy_iterations", 12)
    base = max(step, taken)
    if it <= easy // 2:
        return min(2.0 * base, params["max_increment"])
    if it <= easy:
        return min(1.5 * base, params["max_increment"])
    return base


@dataclass
class Stepping:
    """Where advance stands: the load reached, the next step, the predictor (the last
    converged increment and its step) and the cutbacks in a row since it."""

    lam: float
    step: float
    last_du: np.ndarray | None = None
    last_step: float | None = None
    cuts: int = 0

    @classmethod
    def begin(cls, start: float, step: float, controller: Controller | None) -> Stepping:
        if controller is not None and controller.step is not None:
            return cls(start, controller.step, controller.last_du, controller.last_step)
        return cls(start, step)


def advance(model: Model, start: float, stop: float, load_at, params: dict, stats: Stats,
            on_converged=None, step: float | None = None, stops=(), controller=None,
            screen=None):
    """Step the load parameter from start to stop with cutback on failure.

    load_at(lam) -> Loads. Steps grow by 1.5 after easy increments up to params
    "max_increment" and halve on failure down to "min_increment", at most "max_cutbacks"
    halvings in a row. Every value in `stops` is hit exactly. on_converged(lam, out, it)
    is called after each commit. Returns the step size to use next.

    controller: an optional Controller, read at the start (a resumed run, a remesh) and
    updated before each on_converged call (a checkpoint).

    screen(lam, u, out): an optional check of a converged increment before it is committed; it
    may raise NotConverged (the increment is cut back) or any other exception (propagated,
    nothing committed).
    """
    at = Stepping.begin(start, step or params["increment"], controller)
    stops = sorted([s for s in stops if start < s < stop]) + [stop]
    slack = 1e-12 * max(1.0, abs(stop))
    while at.lam < stop - slack:
        target = min(s for s in stops if s > at.lam + slack)
        trial_step = _step_towards(at.step, target - at.lam)
        new = at.lam + trial_step
        try:
            u, out, hist, it = solve_increment(model, load_at(new), params, stats,
                                               predict(at, trial_step, params), screen, new)
        except NotConverged as exc:
            cut_back(at, exc, trial_step, params, stats, f"{start:g} -> {new:.6g}")
            continue
        commit(model, at, u, out, trial_step, new, hist, it, params, stats)
        if controller is not None:
            controller.step, controller.last_du, controller.last_step = (
                at.step, at.last_du, at.last_step)
        if on_converged is not None:
            on_converged(at.lam, out, it)
    return at.step


def predict(at: Stepping, trial_step: float, params: dict) -> np.ndarray | None:
    """The last converged increment scaled to this step: Newton's first iterate."""
    if at.last_du is not None and params.get("predictor", True):
        return at.last_du * (trial_step / at.last_step)
    return None


def solve_increment(model: Model, loads: Loads, params: dict, stats: Stats, predictor,
                    screen, lam: float):
    """Newton to equilibrium at `loads`, then the caller's quality check of the result
    (NotConverged from either cuts the increment back)."""
    u, out, hist, it = newton(model, loads, params, stats, predictor=predictor)
    if screen is not None:
        screen(lam, u, out)
    return u, out, hist, it


def cut_back(at: Stepping, exc: NotConverged, trial_step: float, params: dict, stats: Stats,
             span: str) -> None:
    """Halve the step after a failed increment, or give up (raise `exc`, naming the
    increment) past max_cutbacks in a row or below min_increment."""
    stats.cutbacks += 1
    at.cuts += 1
    at.step = 0.5 * trial_step
    if at.cuts >= params.get("predictor_cutbacks", 2):
        # the last converged increment, scaled to the shorter step, stays the predictor for
        # the first retries: without it every contact point starts a whole die increment
        # deep, and Newton can fail where it converges with it
        at.last_du = None
    if at.cuts > params["max_cutbacks"] or at.step < params["min_increment"]:
        exc.args = (f"increment {stats.increments + 1} ({span}): {exc.args[0]}; gave up "
                    f"after {at.cuts - 1} cutbacks (step {trial_step:.3g})",)
        exc.lam = at.lam + trial_step
        raise exc


def commit(model: Model, at: Stepping, u, out, trial_step: float, lam: float, hist, it: int,
           params: dict, stats: Stats) -> None:
    """Take the converged increment: the model's state, the predictor of the next one and
    the next step."""
    at.cuts = 0
    at.last_du = u - model.u
    at.last_step = trial_step
    model.commit(u, out)
    at.lam = lam
    stats.increments += 1
    stats.iterations.append(it)
    stats.residuals.append(hist)
    at.step = _next_step(at.step, trial_step, it, params)
