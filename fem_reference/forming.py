"""The forming run: a workpiece pressed between rigid dies, written through the run writer."""

from __future__ import annotations

import time

import numpy as np

from . import material as mat
from .errors import InputError, PhysicalFailure
from .meshing import mesh_outline, size_function
from .model import Model
from .parameters import defaults
from .solver import NotConverged, Stats, advance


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
                 gauge=p["gauge"])


def p2_shape(xi):
    """P2 triangle shape functions and reference gradients at (n, 2) reference points."""
    r, s = xi[:, 0], xi[:, 1]
    t = 1 - r - s
    N = np.column_stack([t * (2 * t - 1), r * (2 * r - 1), s * (2 * s - 1), 4 * r * t,
                         4 * r * s, 4 * s * t])
    dr = np.column_stack([1 - 4 * t, 4 * r - 1, 0 * r, 4 * (t - r), 4 * s, -4 * s])
    ds = np.column_stack([1 - 4 * t, 0 * r, 4 * s - 1, -4 * r, 4 * r, 4 * (t - s)])
    return N, np.stack([dr, ds], axis=-1)


def locate(model: Model, points: np.ndarray):
    """(element, reference coordinates) of points in the curved P2 reference mesh: the
    isoparametric map inverted by Newton in the nearest candidate elements."""
    Xe = model.X[model.enodes]  # (E, 6, 2)
    cen = Xe[:, :3].mean(1)
    out = []
    for p in np.atleast_2d(points):
        order = np.argsort(((cen - p) ** 2).sum(1))[:12]
        best = None
        for e in order:
            xi = np.array([[1 / 3, 1 / 3]])
            for _ in range(30):
                N, dN = p2_shape(xi)
                x = N[0] @ Xe[e]
                jac = Xe[e].T @ dN[0]
                step = np.linalg.solve(jac, p - x)
                xi = xi + step
                if np.abs(step).max() < 1e-14:
                    break
            r, s = xi[0]
            outside = max(-r, -s, r + s - 1, 0.0)
            if best is None or outside < best[0]:
                best = (outside, e, xi[0].copy())
            if outside <= 1e-9:
                break
        out.append(best[1:])
    return out


def marker_map(model: Model, markers: np.ndarray):
    """Sparse (n, N) interpolation of nodal values at material points of the reference mesh."""
    import scipy.sparse as sp

    if len(markers) == 0:
        return None
    rows, cols, vals = [], [], []
    for k, (e, xi) in enumerate(locate(model, markers)):
        N, _ = p2_shape(xi[None])
        rows += [k] * 6
        cols += list(model.enodes[e])
        vals += list(N[0])
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(markers), model.nn))


def run(problem: dict, writer) -> dict:
    started = time.perf_counter()
    check(problem)
    p = settings(problem)
    load = problem["loading"]
    h0, target, vc = load["h0"], load["reduction"], load["closing_speed"]
    t_build = time.perf_counter()
    model = build_model(problem)
    t_build = time.perf_counter() - t_build
    material = problem["workpiece"]["material"]
    h_c = contact_size(problem)
    velocity = {d["name"]: np.asarray(d["velocity"], float) for d in problem["dies"]}
    sides = {d["name"]: d["side"] for d in problem["dies"]}
    force_die = load["force_die"]
    probe = marker_map(model, np.asarray(load["markers"], float).reshape(-1, 2))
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
               die_disp={k: np.zeros(2) for k in velocity}, min_angle=180.0, pen=0.0)

    def record(r, out):
        """One history row (and marker row) for the committed state at reduction r."""
        t = time_at(r)
        x = model.positions()
        b = x[model.boundary_nodes]
        info = out.get("contact") if out else None
        fdie = info["die_force"] if info else {k: np.zeros(2) for k in velocity}
        ddisp = info["die_disp"] if info else {k: np.zeros(2) for k in velocity}
        for k in velocity:
            acc["external"] += float(-0.5 * (fdie[k] + acc["die_force"][k])
                                     @ (ddisp[k] - acc["die_disp"][k]))
            acc["die_force"][k], acc["die_disp"][k] = fdie[k].copy(), ddisp[k].copy()
        fy = fdie[force_die][1]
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
        force = fy if sides[force_die] == "above" else -fy
        internal = float((model.w * mat.elastic_energy(material, model.state.be)).sum())
        penalty = info["penalty_energy"] if info else 0.0
        quality = model.quality()
        F = model.deformation_gradient(model.u)
        J = F[..., 0, 0] * F[..., 1, 1] - F[..., 0, 1] * F[..., 1, 0]
        jmin = float((J.min(1) / J.mean(1)).min())
        row = dict(time=t, stroke=r * h0, reduction=r, force=force,
                   width=float(b[:, 0].max() - b[:, 0].min()),
                   height=float(b[:, 1].max() - b[:, 1].min()), area=model.area(),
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
                   contact_half_width=half_width, jacobian_ratio_min=jmin)
        acc["min_angle"] = min(acc["min_angle"], row["min_angle_deg"])
        acc["jratio"] = min(acc.get("jratio", 1.0), jmin)
        acc["pen"] = max(acc["pen"], row["penetration_ratio"])
        acc["pen_m"] = max(acc.get("pen_m", 0.0), info["penetration"] if info else 0.0)
        writer.history(row)
        if probe is not None:
            writer.markers(t, r, load["markers"] + (probe @ model.u.reshape(-1, 2)))
        return row

    def snapshot(r):
        sig = model.cauchy()
        nodal_s = model.nodal_average(sig)
        nodal_e = model.nodal_average(model.state.eqps[..., None])[:, 0]
        data = dict(eqps=np.maximum(nodal_e, 0.0), stress_xx=nodal_s[:, 0],
                    stress_yy=nodal_s[:, 1], stress_xy=nodal_s[:, 2], stress_zz=nodal_s[:, 3],
                    stress_mises=mat.mises(nodal_s), displacement=model.u.reshape(-1, 2))
        writer.snapshot(r, time_at(r), model.positions(), data, cells=("triangle6", model.enodes))

    def on_converged(r, out, it):
        info = out.get("contact")
        q = model.quality()
        e = int(np.argmin(q))
        if q[e] < p["min_angle"]:
            raise PhysicalFailure(
                f"fem: increment {stats.increments}, reduction {r:.4f}: element {e} has a "
                f"smallest angle of {q[e]:.2f} deg < fem.min_angle = {p['min_angle']:g} deg "
                "(mesh too distorted: remeshing needed)")
        F = model.deformation_gradient(model.u)
        J = F[..., 0, 0] * F[..., 1, 1] - F[..., 0, 1] * F[..., 1, 0]
        ratio = J.min(1) / J.mean(1)
        e = int(np.argmin(ratio))
        if ratio[e] < p["min_jacobian_ratio"]:
            c = model.positions()[model.enodes[e, :3]].mean(0)
            raise PhysicalFailure(
                f"fem: increment {stats.increments}, reduction {r:.4f}: element {e} at "
                f"({c[0]:.4g}, {c[1]:.4g}) m has a Jacobian ratio min/mean J = {ratio[e]:.3g} < "
                f"fem.min_jacobian_ratio = {p['min_jacobian_ratio']:g} (element folding: "
                "remeshing needed)")
        if info is not None and info["penetration"] > p["max_penetration"] * h_c:
            k = int(np.argmax(np.where(info["active"], -info["gap"], 0.0)))
            raise PhysicalFailure(
                f"fem: increment {stats.increments}, reduction {r:.4f}: node "
                f"{model.contact.nodes[k]} penetrates a die by {info['penetration']:.3g} m = "
                f"{info['penetration'] / h_c:.3g} element sizes > fem.max_penetration")
        # plastic dissipation of this increment: trapezoidal sigma_y * d eqps
        if model.plastic:
            sy1, _ = mat.yield_stress(material, out["eqps"])
            sy0, _ = mat.yield_stress(material, out["eqps"] - out["dgamma"])
            acc["plastic"] += float((model.w * 0.5 * (sy0 + sy1) * out["dgamma"]).sum())
        if info is not None and model.contact.mu > 0:
            slip = info.get("slip_work", 0.0)
            acc["friction"] += slip
        record(r, out)
        writer.log(f"fem: increment {stats.increments} reduction {r:.5f}: {it} Newton "
                   "iterations, relative residuals "
                   + " ".join(f"{h:.2e}" for h in stats.residuals[-1]))
        writer.progress(r, f"inc {stats.increments} it {it} cut {stats.cutbacks}")
        if any(abs(r - s) < 1e-9 for s in snaps):
            snapshot(r)

    controller = {}
    start = 0.0

    def save_checkpoint(r):
        c = model.contact
        st = model.state
        state = dict(reduction=r, X=model.X, u=model.u, be=st.be, eqps=st.eqps,
                     fbar_inv=st.fbar_inv, tau=st.tau, jbar=st.jbar,
                     step=controller["step"], last_step=controller["last_step"],
                     last_du=controller["last_du"], increments=stats.increments,
                     iterations=np.asarray(stats.iterations, dtype=np.int64),
                     cutbacks=stats.cutbacks, external=acc["external"],
                     plastic=acc["plastic"], friction=acc["friction"],
                     min_angle=acc["min_angle"], pen=acc["pen"], pen_m=acc.get("pen_m", 0.0),
                     jratio=acc.get("jratio", 1.0))
        for k in velocity:
            state[f"die_force_{k}"] = acc["die_force"][k]
            state[f"die_disp_{k}"] = acc["die_disp"][k]
        if c is not None:
            state.update(contact_ft=c.ft, contact_die_of=c.die_of)
            for k, v in c.die_disp.items():
                state[f"contact_die_disp_{k}"] = v
        writer.save_checkpoint(state)

    def restore(state):
        if not np.array_equal(np.asarray(state["X"]), model.X):
            raise RuntimeError("fem: the checkpoint's mesh differs from the regenerated mesh")
        st = model.state
        model.u = np.array(state["u"], float)
        st.be, st.eqps = np.array(state["be"]), np.array(state["eqps"])
        st.fbar_inv, st.tau = np.array(state["fbar_inv"]), np.array(state["tau"])
        st.jbar = np.array(state["jbar"])
        controller.update(step=float(state["step"]), last_step=float(state["last_step"]),
                          last_du=np.array(state["last_du"], float))
        stats.increments = int(state["increments"])
        stats.iterations = [int(i) for i in np.asarray(state["iterations"])]
        stats.cutbacks = int(state["cutbacks"])
        for k in ("external", "plastic", "friction", "min_angle", "pen", "pen_m", "jratio"):
            acc[k] = float(state[k])
        for k in velocity:
            acc["die_force"][k] = np.array(state[f"die_force_{k}"], float)
            acc["die_disp"][k] = np.array(state[f"die_disp_{k}"], float)
        c = model.contact
        if c is not None:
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
    on_step = on_converged

    def on_converged_and_checkpoint(r, out, it):
        on_step(r, out, it)
        if hasattr(writer, "checkpoint_due") and writer.checkpoint_due() and r < target:
            save_checkpoint(r)

    try:
        advance(model, start, target, load_at, p, stats, on_converged_and_checkpoint,
                stops=snaps, controller=controller)
    except NotConverged as exc:
        el = f", element {exc.element}" if exc.element is not None else ""
        raise PhysicalFailure(f"fem: {exc.args[0]}{el} (reduction {getattr(exc, 'lam', 0):.5f})"
                              ) from None
    wall = time.perf_counter() - started
    tm = stats.timers
    writer.log(f"fem: {stats.increments} increments, {sum(stats.iterations)} Newton "
               f"iterations, {stats.cutbacks} cutbacks, {wall:.1f} s")
    contact = model.contact_time
    other = max(wall - tm.assembly - tm.solve - t_build, 0.0)
    return dict(
        n_nodes=model.nn, n_elements=model.ne, steps=stats.increments,
        increments=stats.increments,
        newton_iterations_mean=float(np.mean(stats.iterations)) if stats.iterations else 0.0,
        cutbacks=stats.cutbacks, remeshes=0, max_penetration_ratio=acc["pen"],
        max_penetration=acc.get("pen_m", 0.0),
        min_angle_deg=acc["min_angle"], jacobian_ratio_min=acc.get("jratio", 1.0),
        physics_steps=dict(mesh=t_build / wall, assembly=max(tm.assembly - contact, 0) / wall,
                           contact=contact / wall, linear_solve=tm.solve / wall,
                           line_search_and_output=other / wall),
        formulation="TL P2 + element-mean dilatation (F-bar), Hencky J2 exponential map, "
                    "penalty rigid contact",
    )
