"""The forming run: a workpiece pressed between rigid dies, written through the run writer."""

from __future__ import annotations

import time

import numpy as np

from . import material as mat
from .errors import InputError, PhysicalFailure
from .meshing import mesh_outline, size_function
from .model import Model
from .parameters import defaults
from .solver import NotConverged, Stats, advance, newton


def settings(problem: dict) -> dict:
    p = defaults()
    p.update(problem.get("fem", {}))
    return p


def check(problem: dict) -> None:
    p = settings(problem)
    for die in problem["dies"]:
        if die["model"] != "rigid":
            raise InputError(f"dies.{die['name']}.model", "the FEM reference models rigid dies "
                             "only (set model = \"rigid\")")
    if p["max_increment"] < p["increment"]:
        raise InputError("fem.max_increment", f"must be >= fem.increment ({p['increment']:g})")
    if p["min_increment"] > p["increment"]:
        raise InputError("fem.min_increment", f"must be <= fem.increment ({p['increment']:g})")
    for key in ("angle", "jacobian_ratio"):
        if p[f"remesh_min_{key}"] < p[f"min_{key}"]:
            raise InputError(f"fem.remesh_min_{key}", f"must be >= fem.min_{key} "
                             f"({p[f'min_{key}']:g}): remesh before the run would fail")
    if p["remesh_at"] >= problem["loading"]["reduction"]:
        raise InputError("fem.remesh_at", "must be < loading.reduction "
                         f"({problem['loading']['reduction']:g}), or 0 for none")
    if p["linear_solver"] == "pardiso":
        from .linear import pardiso_available

        if not pardiso_available():
            raise InputError("fem.linear_solver", "\"pardiso\" needs pypardiso and MKL "
                             "(x86-64), not importable here; use \"superlu\" or \"auto\"")
    h0 = problem["loading"]["h0"]
    if p["mesh_size"] > 0.5 * h0:
        raise InputError("fem.mesh_size", f"must be <= h0 / 2 = {0.5 * h0:.4g} m")
    boundary = np.asarray(problem["workpiece"]["boundary"], float)
    for die in problem["dies"]:
        from .meshing import polyline_distance
        surface = np.asarray(die["surface"], float)
        gap = min(polyline_distance(boundary, surface).min(),
                  polyline_distance(surface, np.vstack([boundary, boundary[:1]])).min())
        if gap > 1e-6 * h0:
            raise InputError(f"dies.{die['name']}.profile",
                             f"the FEM reference needs every die touching the workpiece at "
                             f"t = 0 (gap {gap:.3g} m): its body is held by the dies alone")


def contact_size(problem: dict) -> float:
    p = settings(problem)
    return p["mesh_size"] * p["die_refinement"]


def mesh(problem: dict):
    """The initial scikit-fem MeshTri2 of the workpiece (for `show` and for run)."""
    p = settings(problem)
    surfaces = [np.asarray(d["surface"], float) for d in problem["dies"]]
    size = size_function(p["mesh_size"], surfaces, p["die_refinement"], p["refinement_band"])
    return mesh_outline(np.asarray(problem["workpiece"]["boundary"], float), size)


def build_model(problem: dict, m=None) -> Model:
    p = settings(problem)
    m = mesh(problem) if m is None else m
    dies = [dict(name=d["name"], side=d["side"], surface=d["surface"]) for d in problem["dies"]]
    return Model(m, problem["workpiece"]["material"], intorder=p["quadrature_order"],
                 fbar=p["volumetric"] == "mean_dilatation", dies=dies,
                 friction=problem["contact"]["friction"], contact_penalty=p["contact_penalty"],
                 friction_penalty=p["friction_penalty"], contact_size=contact_size(problem),
                 gauge=p["gauge"], linear_solver=p["linear_solver"])


def marker_map(model: Model, markers: np.ndarray):
    """Sparse (n, N) interpolation of nodal values at material points of the reference mesh
    (a point just outside the meshed curve takes the nearest boundary point's value)."""
    from .remesh import probes

    if len(markers) == 0:
        return None
    return probes(model.X, model.enodes, model.mesh.t.T, markers, model.boundary_edges)[0]


# (gmsh algorithm, re-equilibration stages, element size factor) tried in turn at a
# remesh: another mesh of the same outline when the first one's re-equilibration fails (a
# different mesh resolves the contact zone differently), then finer ones, for this remesh
# only (the next remesh goes back to the case's size).
REMESH_ATTEMPTS = ((6, 8, 1.0), (5, 32, 1.0), (6, 32, 0.75), (5, 64, 0.5))


class RemeshNeeded(Exception):
    """Raised from the increment callback, after the row is written, when the committed mesh
    is too distorted to go on, or from the screen of a converged increment, which then is
    not committed (a remesh of the committed state follows)."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(reason)


def plastic_dissipation(material: dict, e0, e1):
    """Exact int_{e0}^{e1} sigma_y(e) de at each point (J2 with isotropic hardening
    dissipates sigma_y d eqps, whatever the path between the two states)."""
    law = material["hardening"]
    s0 = material["yield_stress"]
    if law == "none":
        return s0 * (e1 - e0)
    if law == "linear":
        h = material["hardening_modulus"]
        return s0 * (e1 - e0) + 0.5 * h * (e1**2 - e0**2)
    k, n = material["swift_k"], material["swift_n"]
    eps0 = material.get("swift_eps0") or (s0 / k) ** (1.0 / n)
    return k / (n + 1.0) * ((eps0 + e1) ** (n + 1.0) - (eps0 + e0) ** (n + 1.0))


def die_work(f0, f1, d0, d1, exponent=None) -> float:
    """Work done by one die from (force on the die f0, displacement d0) to (f1, d1), the die
    moving along a straight line from d = 0.

    The resisting force F_s = -f . e (e the direction of motion) is taken as the power law
    c s^p through both end states (s = |d|), integrated exactly: (F1 s1 - F0 s0) / (1 + p).
    The trapezoidal rule is exact for a linear force only; a force rising like s^p from first
    contact (p ~ 0.5 for a disk pressed flat, p ~ 0.2 for a Swift-hardening block just past
    yield) makes it low by 0.5 - 1 / (1 + p) of the increment's work, whatever the increment.
    From s0 = 0 the exponent must be given (the caller estimates it); without it, and when
    the forces change sign, the trapezoidal rule."""
    step = np.asarray(d1, float) - np.asarray(d0, float)
    length = float(np.hypot(*step))
    if length == 0.0:
        return 0.0
    e = step / length
    F0, F1 = -float(np.dot(f0, e)), -float(np.dot(f1, e))
    s0, s1 = float(np.hypot(*d0)), float(np.hypot(*d1))
    trapezoid = 0.5 * (F0 + F1) * (s1 - s0)
    if F1 <= 0.0 or F0 < 0.0 or (F0 == 0.0) != (s0 == 0.0):
        return trapezoid
    if s0 == 0.0:
        p = exponent
    else:
        p = np.log(F1 / F0) / np.log(s1 / s0) if F0 > 0 else None
    if p is None or not np.isfinite(p) or abs(1.0 + p) < 0.1 or abs(p) > 10.0:
        return trapezoid
    return (F1 * s1 - F0 * s0) / (1.0 + p)


def remesh_size(problem: dict, die_disp: dict):
    """The initial mesh's size function with the dies at their current positions."""
    p = settings(problem)
    surfaces = [np.asarray(d["surface"], float) + np.asarray(die_disp.get(d["name"], (0, 0)))
                for d in problem["dies"]]
    return size_function(p["mesh_size"], surfaces, p["die_refinement"], p["refinement_band"])


# An element's smallest angle triggers a remesh only once it has also lost this share of the
# angle it had when its mesh was made: where the outline itself has a sharp corner (a fold
# pressed against a die), every fresh mesh has a small angle there, and a remesh on the
# absolute threshold alone would come back after every increment.
ANGLE_LOSS = 0.2


def angle_remesh_element(model: Model, q, threshold: float):
    """The element (index, smallest angle, that angle when its mesh was made) whose smallest
    angle q (model.quality()) is below `threshold` and below (1 - ANGLE_LOSS) x its angle on
    the undeformed mesh, the lowest such; None if none."""
    worn = (q < threshold) & (q < (1.0 - ANGLE_LOSS) * model.meshed_angles)
    if not worn.any():
        return None
    e = int(np.flatnonzero(worn)[np.argmin(q[worn])])
    return e, float(q[e]), float(model.meshed_angles[e])


def jacobian_ratio(model: Model, u=None):
    """min / mean of J over each element's quadrature points (relative to its mesh), at u
    (default: the committed displacement)."""
    F = model.deformation_gradient(model.u if u is None else u)
    J = F[..., 0, 0] * F[..., 1, 1] - F[..., 0, 1] * F[..., 1, 0]
    return J.min(1) / J.mean(1)


def run(problem: dict, writer) -> dict:
    from . import remesh

    started = time.perf_counter()
    check(problem)
    p = settings(problem)
    load = problem["loading"]
    h0, target, vc = load["h0"], load["reduction"], load["closing_speed"]
    t_build = time.perf_counter()
    model = build_model(problem)
    t_build = time.perf_counter() - t_build
    initial = (model.u.copy(), model.state.copy())
    material = problem["workpiece"]["material"]
    h_c = contact_size(problem)
    velocity = {d["name"]: np.asarray(d["velocity"], float) for d in problem["dies"]}
    sides = {d["name"]: d["side"] for d in problem["dies"]}
    force_die = load["force_die"]
    # markers are material points: their position in the current reference mesh, and the
    # interpolation of the displacement there
    marker_base = np.asarray(load["markers"], float).reshape(-1, 2)
    probe = marker_map(model, marker_base)
    # volume ratio of the current reference mesh to the original body (1 until a remesh)
    j0 = np.ones((model.ne, model.nq))
    remesh_log = []
    writer.log(f"fem: {model.ne} P2 elements, {model.nn} nodes, {model.nq} quadrature points "
               f"per element, volumetric = {p['volumetric']}, contact penalty "
               f"{model.contact.kn:.3g} N/m^3, mu = {model.contact.mu:g}")

    def time_at(r):
        return r * h0 / vc

    def load_at(r):
        from .model import Loads
        t = time_at(r)
        return Loads(die_displacement={k: v * t for k, v in velocity.items()})

    stats = Stats()
    acc = dict(external=0.0, plastic=0.0, friction=0.0, die_force={k: np.zeros(2)
                                                                    for k in velocity},
               die_disp={k: np.zeros(2) for k in velocity}, min_angle=180.0, pen=0.0,
               reduction=0.0, last_remesh_increment=-1, contact_time=0.0, exponent={})

    def first_exponent(r, out):
        """Exponent p of the die forces F ~ s^p over the first increment, from a second
        (uncommitted) solution at half its stroke from the initial state: the work of that
        increment is F1 s1 / (1 + p) (die_work)."""
        saved = (model.u, model.state, model.contact.ft, model.contact.die_of,
                 dict(model.contact.die_disp))
        model.u, model.state = initial[0].copy(), initial[1].copy()
        c = model.contact
        c.ft, c.die_of = np.zeros_like(c.ft), np.full_like(c.die_of, -1)
        c.die_disp = {k: np.zeros(2) for k in c.die_disp}
        try:
            _, half, _, _ = newton(model, load_at(0.5 * r), p, Stats())
        except NotConverged:
            half = None
        finally:
            model.u, model.state, c.ft, c.die_of, c.die_disp = saved
        exponents = {}
        if half is not None:
            for k in velocity:
                step = load_at(r).die_displacement[k]
                e = step / max(float(np.hypot(*step)), 1e-300)
                f1 = -float(out["contact"]["die_force"][k] @ e)
                fh = -float(half["contact"]["die_force"][k] @ e)
                if f1 > 0 and fh > 0:
                    exponents[k] = float(np.log(f1 / fh) / np.log(2.0))
        return exponents

    def reaction(info):
        """Force on force_die (N/m, positive in compression) from a contact evaluation."""
        if info is None:
            return 0.0
        fy = info["die_force"][force_die][1]
        return float(fy if sides[force_die] == "above" else -fy)

    def width_of(m):
        b = m.positions()[m.boundary_nodes]
        return float(b[:, 0].max() - b[:, 0].min())

    def record(r, out):
        """One history row (and marker row) for the committed state at reduction r."""
        t = time_at(r)
        x = model.positions()
        b = x[model.boundary_nodes]
        info = out.get("contact") if out else None
        fdie = info["die_force"] if info else {k: np.zeros(2) for k in velocity}
        ddisp = info["die_disp"] if info else {k: np.zeros(2) for k in velocity}
        for k in velocity:
            acc["external"] += die_work(acc["die_force"][k], fdie[k], acc["die_disp"][k],
                                        ddisp[k], acc["exponent"].get(k))
            acc["die_force"][k], acc["die_disp"][k] = fdie[k].copy(), ddisp[k].copy()
        half_width = 0.0
        if info is not None:
            k = [d["name"] for d in model.contact.dies].index(force_die)
            sel = info["active"] & (info["which"] == k)
            fn = info["fn"][sel]
            if fn.sum() > 0:
                xs = info["x"][sel, 0]
                xc = (fn * xs).sum() / fn.sum()
                # 2 x the rms lever arm: exactly a for a Hertzian p0 sqrt(1 - x^2 / a^2)
                half_width = 2.0 * float(np.sqrt((fn * (xs - xc) ** 2).sum() / fn.sum()))
        internal = float((model.w * mat.elastic_energy(material, model.state.be)).sum())
        penalty = info["penalty_energy"] if info else 0.0
        quality = model.quality()
        jmin = float(jacobian_ratio(model).min())
        row = dict(time=t, stroke=r * h0, reduction=r, force=reaction(info),
                   width=float(b[:, 0].max() - b[:, 0].min()),
                   height=float(b[:, 1].max() - b[:, 1].min()),
                   area=model.area(),
                   eqps_max=float(model.state.eqps.max()), kinetic_energy=0.0,
                   internal_energy=internal, plastic_work=acc["plastic"],
                   external_work=acc["external"],
                   # relative, dimensionless (the contract): (W_ext - stored - dissipated)
                   # / max(W_ext, tiny)
                   energy_error=(acc["external"] - internal - acc["plastic"] - acc["friction"]
                                 - penalty) / max(abs(acc["external"]), 1e-300),
                   energy_residual=acc["external"] - internal - acc["plastic"]
                   - acc["friction"] - penalty,
                   friction_work=acc["friction"], contact_energy=penalty,
                   increments=stats.increments, newton_iterations=(stats.iterations[-1]
                                                                   if stats.iterations else 0),
                   cutbacks=stats.cutbacks, min_angle_deg=float(quality.min()),
                   penetration_ratio=(info["penetration"] / h_c if info else 0.0),
                   contact_half_width=half_width, jacobian_ratio_min=jmin,
                   remeshes=len(remesh_log))
        acc["min_angle"] = min(acc["min_angle"], row["min_angle_deg"])
        acc["jratio"] = min(acc.get("jratio", 1.0), jmin)
        acc["pen"] = max(acc["pen"], row["penetration_ratio"])
        acc["pen_m"] = max(acc.get("pen_m", 0.0), info["penetration"] if info else 0.0)
        if remesh_log and "history_jump" not in remesh_log[-1]:
            # the first row after a remesh against the force history before it, extrapolated:
            # whether the force the history shows is continuous across the remesh
            e = remesh_log[-1]
            expected = float(np.polyval(e["force_fit_before"], r))
            e["force_next_row"], e["reduction_next_row"] = row["force"], r
            e["history_jump"] = (row["force"] - expected) / max(abs(expected), 1e-300)
        writer.history(row)
        if probe is not None:
            writer.markers(t, r, marker_base + (probe @ model.u.reshape(-1, 2)))
        return row

    def snapshot(r):
        # sigma = tau / (volume ratio to the original body); Model.cauchy divides by the
        # ratio to the current reference mesh only
        sig = model.cauchy() / j0[..., None]
        nodal_s = model.nodal_average(sig)
        nodal_e = model.nodal_average(model.state.eqps[..., None])[:, 0]
        data = dict(eqps=np.maximum(nodal_e, 0.0), stress_xx=nodal_s[:, 0],
                    stress_yy=nodal_s[:, 1], stress_xy=nodal_s[:, 2], stress_zz=nodal_s[:, 3],
                    stress_mises=mat.mises(nodal_s), displacement=model.u.reshape(-1, 2))
        writer.snapshot(r, time_at(r), model.positions(), data, cells=("triangle6", model.enodes))

    def can_remesh(r):
        return len(remesh_log) < p["max_remeshes"] and r < target - 1e-12

    def add_dissipation(out, m=None):
        m = model if m is None else m
        if m.plastic:
            acc["plastic"] += float((m.w * plastic_dissipation(
                material, out["eqps"] - out["dgamma"], out["eqps"])).sum())

    def on_converged(r, out, it):
        info = out.get("contact")
        q = model.quality()
        e = int(np.argmin(q))
        ratio = jacobian_ratio(model)
        ej = int(np.argmin(ratio))
        forced = p["remesh_at"] > 0 and abs(r - p["remesh_at"]) < 1e-9
        worn = angle_remesh_element(model, q, p["remesh_min_angle"])
        remesh_now = can_remesh(r) and (worn is not None or forced
                                        or ratio[ej] < p["remesh_min_jacobian_ratio"])
        if q[e] < p["min_angle"] and not remesh_now:
            raise PhysicalFailure(
                f"fem: increment {stats.increments}, reduction {r:.4f}: element {e} has a "
                f"smallest angle of {q[e]:.2f} deg < fem.min_angle = {p['min_angle']:g} deg "
                f"(mesh too distorted; {len(remesh_log)} of fem.max_remeshes = "
                f"{p['max_remeshes']} remeshes used)")
        if ratio[ej] < p["min_jacobian_ratio"] and not remesh_now:
            c = model.positions()[model.enodes[ej, :3]].mean(0)
            raise PhysicalFailure(
                f"fem: increment {stats.increments}, reduction {r:.4f}: element {ej} at "
                f"({c[0]:.4g}, {c[1]:.4g}) m has a Jacobian ratio min/mean J = "
                f"{ratio[ej]:.3g} < fem.min_jacobian_ratio = {p['min_jacobian_ratio']:g} "
                f"(element folding; {len(remesh_log)} of fem.max_remeshes = "
                f"{p['max_remeshes']} remeshes used)")
        if info is not None and info["penetration"] > p["max_penetration"] * h_c:
            k = int(np.argmax(np.where(info["active"], -info["gap"], 0.0)))
            raise PhysicalFailure(
                f"fem: increment {stats.increments}, reduction {r:.4f}: node "
                f"{model.contact.nodes[k]} penetrates a die by {info['penetration']:.3g} m = "
                f"{info['penetration'] / h_c:.3g} element sizes > fem.max_penetration")
        add_dissipation(out)
        if info is not None and model.contact.mu > 0:
            slip = info.get("slip_work", 0.0)
            acc["friction"] += slip
        acc["reduction"] = r
        if stats.increments == 1 and info is not None:
            acc["exponent"] = first_exponent(r, out)
        record(r, out)
        writer.log(f"fem: increment {stats.increments} reduction {r:.5f}: {it} Newton "
                   "iterations, relative residuals "
                   + " ".join(f"{h:.2e}" for h in stats.residuals[-1]))
        writer.progress(r, f"inc {stats.increments} it {it} cut {stats.cutbacks}"
                        + (f" remesh {len(remesh_log)}" if remesh_log else ""))
        if any(abs(r - s) < 1e-9 for s in snaps):
            snapshot(r)
        if remesh_now:
            if forced:
                raise RemeshNeeded(f"forced at fem.remesh_at = {p['remesh_at']:g}")
            if worn is not None:
                raise RemeshNeeded(f"element {worn[0]}: smallest angle {worn[1]:.2f} deg "
                                   f"({worn[2]:.2f} deg when meshed) < fem.remesh_min_angle = "
                                   f"{p['remesh_min_angle']:g}")
            raise RemeshNeeded(f"element {ej}: Jacobian ratio {ratio[ej]:.3g} < "
                               f"fem.remesh_min_jacobian_ratio = "
                               f"{p['remesh_min_jacobian_ratio']:g}")

    def re_equilibrate(new, loads, stages, number):
        """Equilibrium of the transferred state on the new mesh at fixed dies: Newton from
        it at once, else the out-of-balance force released in `stages` steps."""
        backup = new.state.copy()
        try:
            return newton(new, loads, p, stats)
        except NotConverged:
            writer.log(f"fem: remesh {number}: direct re-equilibration failed, releasing "
                       f"the out-of-balance force in {stages} steps")
            new.state = backup.copy()
            new.u = np.zeros(new.ndof)
            return remesh.relaxed_equilibrium(new, loads, p, stats, stages,
                                              on_commit=lambda o: add_dissipation(o, new))

    def do_remesh(r, reason):
        """New mesh of the current outline, state moved onto it, equilibrium restored at the
        same die positions; one entry of the remesh log."""
        nonlocal model, probe, marker_base, j0
        t0 = time.perf_counter()
        old = model
        loads = load_at(r)
        last = writer.rows[-1]
        size = remesh_size(problem, loads.die_displacement)
        current_markers = marker_base + (probe @ old.u.reshape(-1, 2) if probe is not None
                                         else 0.0)
        failure = None
        for attempt, (algorithm, stages, factor) in enumerate(REMESH_ATTEMPTS):
            plastic_before = acc["plastic"]
            try:
                mesh_new, darea, laps = remesh.remesh_mesh(
                    old, (lambda x, f=factor: f * size(x)) if factor != 1.0 else size,
                    algorithm=algorithm)
            except RuntimeError as exc:
                # e.g. an outline pinched into two bodies (resolve_laps refuses it)
                failure = f"the deformed outline could not be meshed: {exc}"
                continue
            new = build_model(problem, mesh_new)
            j0_new, outside = remesh.transfer_state(old, new)
            remesh.transfer_contact(old, new)
            try:
                u, out, hist, it = re_equilibrate(new, loads, stages, len(remesh_log) + 1)
                # a remesh must hand on a mesh that can go on: a re-equilibration that
                # folds an element past the hard limits failed. Past the remesh triggers
                # only, the next increment remeshes again.
                j_new = float(jacobian_ratio(new, u).min())
                angle_new = float(new.quality(u).min())
                if j_new < p["min_jacobian_ratio"] or angle_new < p["min_angle"]:
                    raise NotConverged(
                        f"its equilibrium distorts the new mesh (Jacobian ratio {j_new:.3g},"
                        f" fem.min_jacobian_ratio = {p['min_jacobian_ratio']:g}; smallest "
                        f"angle {angle_new:.3g} deg, fem.min_angle = {p['min_angle']:g})")
                break
            except NotConverged as exc:
                acc["plastic"] = plastic_before  # the failed attempt's stages do not count
                failure = (f"the re-equilibration on the new mesh ({new.ne} elements) "
                           f"failed: {exc.args[0]}")
                if attempt + 1 < len(REMESH_ATTEMPTS):
                    a, _, s = REMESH_ATTEMPTS[attempt + 1]
                    writer.log(f"fem: remesh {len(remesh_log) + 1}: {failure}; meshing "
                               f"again with gmsh algorithm {a}, {s:g} x the element size")
        else:
            raise PhysicalFailure(
                f"fem: remesh {len(remesh_log) + 1} at reduction {r:.4f} ({reason}): "
                f"{failure}")
        lap_share = sum(e["area_added"] for e in laps) / old.area()
        poly = remesh.outline(old)
        perimeter = float(np.hypot(*(np.roll(poly, -1, axis=0) - poly).T).sum())
        acc["contact_time"] += old.contact_time
        acc["fallbacks"] = acc.get("fallbacks", 0) + old.solve_fallbacks
        model, j0 = new, j0_new
        add_dissipation(out)
        model.commit(u, out)
        marker_base = current_markers
        probe = marker_map(model, marker_base)
        info = out.get("contact")
        force_after = reaction(info)
        for k in velocity:
            # the dies do not move during the re-equilibration: no external work, only the
            # force the next increment's work starts from
            acc["die_force"][k] = info["die_force"][k].copy()
        # the force history before the remesh: a quadratic fit over its last 10 % of
        # reduction (single rows scatter on coarse meshes, and a convex force curve is
        # missed by a straight line)
        recent = [w for w in writer.rows if w["reduction"] >= r - 0.1]
        degree = min(2, len(recent) - 1)
        fit = (np.polyfit([w["reduction"] for w in recent], [w["force"] for w in recent],
                          degree) if degree >= 1 else np.array([last["force"]]))
        entry = dict(reduction=r, increment=stats.increments, reason=reason,
                     force_fit_before=[float(c) for c in fit],
                     elements_old=old.ne, elements_new=model.ne, nodes_old=old.nn,
                     nodes_new=model.nn, area_change=darea, outside_share=outside,
                     # folds closed before meshing: their count, the area they changed
                     # (+ a void filled, - material covered twice) as a share of the area
                     laps=len(laps), lap_area_change=lap_share, lap_events=laps,
                     # the rest of the area change as a mean normal offset of the outline,
                     # in elements
                     outline_offset_over_h=abs(darea - lap_share) * old.area()
                     / (perimeter * p["mesh_size"]),
                     force_before=last["force"], force_after=force_after,
                     force_jump=(force_after - last["force"]) / max(abs(last["force"]),
                                                                    1e-300),
                     eqps_max_before=last["eqps_max"],
                     eqps_max_after=float(model.state.eqps.max()),
                     width_before=last["width"], width_after=width_of(model),
                     jacobian_ratio_after=j_new, min_angle_after=angle_new,
                     newton_iterations=it, wall_s=time.perf_counter() - t0)
        entry["eqps_max_jump"] = entry["eqps_max_after"] - entry["eqps_max_before"]
        entry["width_jump_over_h0"] = (entry["width_after"] - entry["width_before"]) / h0
        remesh_log.append(entry)
        acc["last_remesh_increment"] = stats.increments
        if controller.get("last_du") is not None:
            # the last increment's displacement field, moved to the new nodes: the next
            # increment's predictor (without it Newton from the bare committed state on
            # penalty contact is slow, or fails)
            nodes, _ = remesh.probes(old.positions(), old.enodes, old.mesh.t.T, model.X,
                                     old.boundary_edges)
            controller["last_du"] = (nodes @ controller["last_du"].reshape(-1, 2)).ravel()
        for e in laps:
            writer.log(f"fem: remesh {len(remesh_log)}: outline lap ({e['kind']}) closed at "
                       f"({e['x']:.4g}, {e['y']:.4g}) m, area {e['area_added']:+.3g} m^2")
        writer.log(f"fem: remesh {len(remesh_log)} at reduction {r:.5f} ({reason}): "
                   f"{old.ne} -> {model.ne} elements, area change {darea:.3g}, force jump "
                   f"{entry['force_jump']:.3g}, eqps_max {entry['eqps_max_before']:.4g} -> "
                   f"{entry['eqps_max_after']:.4g}, width jump "
                   f"{entry['width_jump_over_h0']:.3g} h0, {it} Newton iterations")

    controller = {}
    start = 0.0

    def save_checkpoint(r):
        import json

        c = model.contact
        st = model.state
        state = dict(reduction=r, X=model.X, u=model.u, be=st.be, eqps=st.eqps,
                     fbar_inv=st.fbar_inv, tau=st.tau, jbar=st.jbar,
                     step=controller["step"],
                     last_step=(controller["last_step"] if controller.get("last_step")
                                is not None else np.nan),
                     last_du=(controller["last_du"] if controller.get("last_du") is not None
                              else np.zeros(0)),
                     increments=stats.increments,
                     iterations=np.asarray(stats.iterations, dtype=np.int64),
                     cutbacks=stats.cutbacks, external=acc["external"],
                     plastic=acc["plastic"], friction=acc["friction"],
                     min_angle=acc["min_angle"], pen=acc["pen"], pen_m=acc.get("pen_m", 0.0),
                     jratio=acc.get("jratio", 1.0), reduction_now=acc["reduction"],
                     fallbacks=acc.get("fallbacks", 0) + model.solve_fallbacks,
                     last_remesh_increment=acc["last_remesh_increment"],
                     remesh_log=json.dumps(remesh_log),
                     # the current mesh (a remesh replaces the generated one), its weights
                     # (original-body volumes) and the markers' reference positions
                     mesh_doflocs=model.mesh.doflocs, mesh_t=model.mesh.t, w=model.w, j0=j0,
                     marker_base=marker_base)
        for k in velocity:
            state[f"die_force_{k}"] = acc["die_force"][k]
            state[f"die_disp_{k}"] = acc["die_disp"][k]
        if c is not None:
            state.update(contact_ft=c.ft, contact_die_of=c.die_of, contact_weights=c.weights)
            for k, v in c.die_disp.items():
                state[f"contact_die_disp_{k}"] = v
        writer.save_checkpoint(state)

    def restore(state):
        import json

        from skfem import MeshTri2

        nonlocal model, probe, marker_base, j0
        remesh_log[:] = json.loads(str(state["remesh_log"]))
        if remesh_log:
            mesh_new = MeshTri2(np.array(state["mesh_doflocs"], float),
                                np.array(state["mesh_t"]))
            model = build_model(problem, mesh_new)
            model.w = np.array(state["w"], float)
            model.volume = model.w.sum(1)
            j0 = np.array(state["j0"], float)
            marker_base = np.array(state["marker_base"], float).reshape(-1, 2)
            probe = marker_map(model, marker_base)
        if not np.array_equal(np.asarray(state["X"]), model.X):
            raise RuntimeError("fem: the checkpoint's mesh differs from the regenerated mesh")
        st = model.state
        model.u = np.array(state["u"], float)
        st.be, st.eqps = np.array(state["be"]), np.array(state["eqps"])
        st.fbar_inv, st.tau = np.array(state["fbar_inv"]), np.array(state["tau"])
        st.jbar = np.array(state["jbar"])
        last_du = np.array(state["last_du"], float)
        controller.update(step=float(state["step"]),
                          last_step=(None if np.isnan(float(state["last_step"]))
                                     else float(state["last_step"])),
                          last_du=last_du if last_du.size else None)
        stats.increments = int(state["increments"])
        stats.iterations = [int(i) for i in np.asarray(state["iterations"])]
        stats.cutbacks = int(state["cutbacks"])
        for k in ("external", "plastic", "friction", "min_angle", "pen", "pen_m", "jratio"):
            acc[k] = float(state[k])
        acc["reduction"] = float(state["reduction_now"])
        acc["last_remesh_increment"] = int(state["last_remesh_increment"])
        acc["fallbacks"] = int(state["fallbacks"]) if "fallbacks" in state else 0
        for k in velocity:
            acc["die_force"][k] = np.array(state[f"die_force_{k}"], float)
            acc["die_disp"][k] = np.array(state[f"die_disp_{k}"], float)
        c = model.contact
        if c is not None:
            c.weights = np.array(state["contact_weights"], float)
            c.ft = np.array(state["contact_ft"], float)
            c.die_of = np.array(state["contact_die_of"], int)
            for k in c.die_disp:
                c.die_disp[k] = np.array(state[f"contact_die_disp_{k}"], float)
        return float(state["reduction"])

    snaps = [float(s) for s in load["snapshots"]] + [target]
    resumed = writer.resume_state() if hasattr(writer, "resume_state") else None
    if resumed is not None:
        start = restore(resumed)
        writer.log(f"fem: resumed at reduction {start:.5f}, increment {stats.increments}")
    else:
        record(0.0, None)
        snapshot(0.0)

    def screen(r, u, out):
        """A converged increment that leaves an element past the hard limits (fem.min_angle,
        fem.min_jacobian_ratio) is not committed while a remesh is possible: no row is
        written from a nearly folded element and no state is moved off it. The last committed
        state is remeshed instead, or, right after a remesh (remeshing it again changes
        nothing), the increment is cut back."""
        if acc["reduction"] <= 0.0 or not can_remesh(acc["reduction"]):
            # nothing committed yet (a remesh of the undeformed mesh changes nothing), or no
            # remesh left: on_converged judges the increment
            return
        q = model.quality(u)
        ratio = jacobian_ratio(model, u)
        e, ej = int(np.argmin(q)), int(np.argmin(ratio))
        if q[e] >= p["min_angle"] and ratio[ej] >= p["min_jacobian_ratio"]:
            return
        what = (f"element {e}: smallest angle {q[e]:.2f} deg < fem.min_angle = "
                f"{p['min_angle']:g}" if q[e] < p["min_angle"] else
                f"element {ej}: Jacobian ratio {ratio[ej]:.3g} < fem.min_jacobian_ratio = "
                f"{p['min_jacobian_ratio']:g}")
        if stats.increments > acc["last_remesh_increment"]:
            raise RemeshNeeded(f"the increment to {r:.5f} would leave {what}: the state at "
                               f"{acc['reduction']:.5f} remeshed instead")
        raise NotConverged(f"the increment to {r:.5f} would leave {what} (just remeshed)", ej)

    def on_converged_and_checkpoint(r, out, it):
        on_converged(r, out, it)
        if hasattr(writer, "checkpoint_due") and writer.checkpoint_due() and r < target:
            save_checkpoint(r)

    while True:
        try:
            advance(model, start, target, load_at, p, stats, on_converged_and_checkpoint,
                    stops=snaps + ([p["remesh_at"]] if p["remesh_at"] > 0 else []),
                    controller=controller, screen=screen)
            break
        except RemeshNeeded as exc:
            reason = exc.reason
        except NotConverged as exc:
            el = f", element {exc.element}" if exc.element is not None else ""
            r = acc["reduction"]
            # a stall right after a remesh (no increment since) would loop: fail instead
            if not (can_remesh(r) and r > 0 and stats.increments > acc["last_remesh_increment"]):
                raise PhysicalFailure(
                    f"fem: {exc.args[0]}{el} (reduction {getattr(exc, 'lam', 0):.5f}; "
                    f"{len(remesh_log)} of fem.max_remeshes = {p['max_remeshes']} remeshes "
                    "used)") from None
            reason = f"Newton stall after the last cutback: {exc.args[0]}{el}"
        start = acc["reduction"]
        do_remesh(start, reason)
        if hasattr(writer, "checkpoint_due") and writer.checkpoint_due() and start < target:
            save_checkpoint(start)
    wall = time.perf_counter() - started
    tm = stats.timers
    writer.log(f"fem: {stats.increments} increments, {sum(stats.iterations)} Newton "
               f"iterations, {stats.cutbacks} cutbacks, {len(remesh_log)} remeshes, "
               f"{wall:.1f} s")
    contact = model.contact_time + acc["contact_time"]
    other = max(wall - tm.assembly - tm.solve - t_build, 0.0)
    return dict(
        n_nodes=model.nn, n_elements=model.ne, steps=stats.increments,
        increments=stats.increments,
        newton_iterations_mean=float(np.mean(stats.iterations)) if stats.iterations else 0.0,
        cutbacks=stats.cutbacks, remeshes=len(remesh_log), remesh_log=remesh_log,
        linear_solver=model.linear_solver,
        threads=model.threads,  # of the compiled element passes (model.choose_threads)
        # PARDISO solutions whose residual was above linear.PARDISO_RESIDUAL, redone by SuperLU
        linear_solver_fallbacks=acc.get("fallbacks", 0) + model.solve_fallbacks,
        max_penetration_ratio=acc["pen"],
        max_penetration=acc.get("pen_m", 0.0),
        min_angle_deg=acc["min_angle"], jacobian_ratio_min=acc.get("jratio", 1.0),
        physics_steps=dict(mesh=t_build / wall, assembly=max(tm.assembly - contact, 0) / wall,
                           contact=contact / wall, linear_solve=tm.solve / wall,
                           line_search_and_output=other / wall),
        formulation="TL P2 + element-mean dilatation (F-bar), Hencky J2 exponential map, "
                    "penalty rigid contact; remeshing with total Lagrangian from the last "
                    "mesh",
    )
