"""The forming run: a workpiece pressed between rigid dies, written through the run writer."""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import material as mat
from . import remesh
from .errors import InputError, PhysicalFailure
from .landing import Landing, Outline, landing
from .meshing import mesh_outline, size_function
from .model import Loads, Model
from .parameters import defaults
from .solver import Controller, NotConverged, Stats, advance, newton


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
    load = problem["loading"]
    found = landing(Outline.polygon(problem["workpiece"]["boundary"]), problem["dies"], h0,
                    load["closing_speed"], load["reduction"])
    if found is None:
        raise InputError("loading.reduction", f"the dies do not both reach the workpiece by "
                         f"reduction {load['reduction']:g}: nothing would be loaded")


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
                 gauge=p["gauge"], linear_solver=p["linear_solver"],
                 self_contact=p["self_contact"])


def marker_map(model: Model, markers: np.ndarray):
    """Sparse (n, N) interpolation of nodal values at material points of the reference mesh
    (a point just outside the meshed curve takes the nearest boundary point's value)."""
    if len(markers) == 0:
        return None
    return remesh.probes(model.X, model.enodes, model.mesh.t.T, markers, model.boundary_edges)[0]


# (gmsh algorithm, re-equilibration stages, element size factor) tried in turn at a
# remesh: other meshes of the same outline at the run's own size when the first one's
# re-equilibration fails (another mesher resolves the contact zone differently); a finer
# mesh only as the last resort, for this remesh only, counted in the summary
# (size_fallbacks): the run's resolution is then not one size along its path.
REMESH_ATTEMPTS = ((6, 8, 1.0), (5, 32, 1.0), (1, 32, 1.0), (6, 64, 0.75))
# A new mesh's smallest angle is asked to reach fem.min_angle, or this share of the smallest
# interior angle of its own outline where that is sharper: an element at a corner of the
# deformed outline cannot have a larger angle there than the corner itself.
CORNER_SHARE = 0.5
# The columns of remesh_log.csv, one row per remesh
REMESH_LOG_COLUMNS = ["remesh", "reduction", "elements", "min_angle", "force_before",
                      "force_after", "eqps_integral_before", "eqps_integral_after",
                      "eqps_max_before", "eqps_max_after", "area_before", "area_after",
                      "laps_closed"]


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


@dataclass
class RunState:
    """Everything a forming run carries from one increment to the next (and checkpoints):
    the current model and its mesh bookkeeping, the energy accounts, the extremes the
    summary reports, the remesh log and the increment controller."""

    model: Model
    probe: object  # sparse (markers, nodes) interpolation on the current mesh, or None
    marker_base: np.ndarray  # (n, 2) the markers' positions in the current reference mesh
    j0: np.ndarray  # (E, Q) volume ratio of the current reference mesh to the original body
    die_force: dict  # die name -> (2,) force on the die at the last row
    die_disp: dict  # die name -> (2,) the die's displacement at the last row
    stats: Stats = field(default_factory=Stats)
    controller: Controller = field(default_factory=Controller)
    remesh_log: list = field(default_factory=list)  # one dict per remesh (summary.json)
    reduction: float = 0.0  # of the last committed increment
    external: float = 0.0  # work done by the dies
    plastic: float = 0.0  # plastic dissipation
    friction: float = 0.0  # friction work
    exponent: dict = field(default_factory=dict)  # die name -> p of F ~ s^p (first_exponent)
    min_angle: float = 180.0  # smallest element angle of any row, deg
    max_penetration_ratio: float = 0.0  # largest penetration / contact size of any row
    max_penetration: float = 0.0  # largest penetration of any row, m
    jacobian_ratio_min: float = 1.0  # smallest element Jacobian ratio of any row
    last_remesh_increment: int = -1  # stats.increments at the last remesh
    contact_time: float = 0.0  # contact evaluation time of the models remeshes replaced
    fallbacks: int = 0  # SuperLU redos of PARDISO solves of the models remeshes replaced
    # the committed state one increment before the last one, on the current model (Previous):
    # a remesh transfers it and the new mesh carries the last increment itself
    previous: Previous | None = None
    pending: Previous | None = None  # the state an increment being screened started from


@dataclass
class Previous:
    """A committed state of the current model and the run's accounts there."""

    reduction: float
    u: np.ndarray
    state: object  # model.State
    contact: tuple  # (ft, die_of, die_disp) of the rigid contact
    accounts: dict  # external, plastic, friction, die_force, die_disp

    @classmethod
    def of(cls, s: RunState, model: Model | None = None, reduction=None) -> Previous:
        """The committed state of `model` (default the run's) at `reduction` (default the
        run's), with the run's accounts."""
        model = s.model if model is None else model
        c = model.contact
        return cls(s.reduction if reduction is None else reduction, model.u.copy(),
                   model.state.copy(),
                   (c.ft.copy(), c.die_of.copy(), {k: np.array(v, float)
                                                   for k, v in c.die_disp.items()}),
                   dict(external=s.external, plastic=s.plastic, friction=s.friction,
                        die_force={k: v.copy() for k, v in s.die_force.items()},
                        die_disp={k: v.copy() for k, v in s.die_disp.items()}))

    def arrays(self, prefix: str) -> dict:
        """The checkpoint's entries (plain arrays, keys starting with prefix)."""
        st, (ft, die_of, die_disp), a = self.state, self.contact, self.accounts
        out = {f"{prefix}{k}": v for k, v in dict(
            reduction=self.reduction, u=self.u, be=st.be, eqps=st.eqps, fbar_inv=st.fbar_inv,
            tau=st.tau, jbar=st.jbar, ft=ft, die_of=die_of, external=a["external"],
            plastic=a["plastic"], friction=a["friction"]).items()}
        for k in a["die_force"]:
            out[f"{prefix}die_force_{k}"] = a["die_force"][k]
            out[f"{prefix}die_disp_{k}"] = a["die_disp"][k]
        for k, v in die_disp.items():
            out[f"{prefix}contact_die_disp_{k}"] = v
        return out

    @classmethod
    def from_arrays(cls, state, prefix: str, dies, contact_dies) -> Previous | None:
        """Previous from a checkpoint's entries (arrays); None where it holds none."""
        if f"{prefix}reduction" not in state:
            return None
        from .model import State

        g = {k[len(prefix):]: state[k] for k in state if str(k).startswith(prefix)}
        arr = {k: np.array(v) for k, v in g.items()}
        st = State(arr["be"], arr["eqps"], arr["fbar_inv"], arr["tau"], arr["jbar"])
        contact = (arr["ft"].astype(float), arr["die_of"].astype(int),
                   {k: arr[f"contact_die_disp_{k}"].astype(float) for k in contact_dies})
        accounts = dict(external=float(arr["external"]), plastic=float(arr["plastic"]),
                        friction=float(arr["friction"]),
                        die_force={k: arr[f"die_force_{k}"].astype(float) for k in dies},
                        die_disp={k: arr[f"die_disp_{k}"].astype(float) for k in dies})
        return cls(float(arr["reduction"]), arr["u"].astype(float), st, contact, accounts)

    def model(self, model: Model) -> Model:
        """A shallow copy of `model` at this state (the mesh and its arrays shared)."""
        m = copy.copy(model)
        m.u, m.state = self.u.copy(), self.state.copy()
        m.contact = copy.copy(model.contact)
        m.self_contact = copy.deepcopy(model.self_contact)
        ft, die_of, die_disp = self.contact
        m.contact.ft, m.contact.die_of = ft.copy(), die_of.copy()
        m.contact.die_disp = {k: v.copy() for k, v in die_disp.items()}
        return m

    def restore_accounts(self, s: RunState) -> None:
        a = self.accounts
        s.external, s.plastic, s.friction = a["external"], a["plastic"], a["friction"]
        s.die_force = {k: v.copy() for k, v in a["die_force"].items()}
        s.die_disp = {k: v.copy() for k, v in a["die_disp"].items()}


class Transfer(NamedTuple):
    """A remesh attempt that re-equilibrated: the new model and what the log reports."""

    model: Model
    j0: np.ndarray
    area_change: float
    outside_share: float
    laps: list
    u: np.ndarray
    out: dict
    iterations: int
    jacobian_ratio: float
    min_angle: float
    transferred: dict  # state_integrals of the new mesh before its re-equilibration
    size_factor: float  # of the attempt taken (REMESH_ATTEMPTS)
    angle_floor: float  # the smallest angle the new mesh had to reach (check_handed_on)
    start: float  # the reduction of the state transferred (one increment back, or r)
    committed: bool  # the new model holds u and out already (it carried the last increment)


def angle_floor(model: Model, p: dict) -> float:
    """The hard limit on the model's smallest element angle: fem.min_angle, or, on a mesh
    whose own outline has a sharper corner, CORNER_SHARE of that corner (set at a remesh,
    check_handed_on)."""
    return min(p["min_angle"], getattr(model, "angle_floor", p["min_angle"]))


def set_angle_floor(model: Model, p: dict) -> float:
    """Give a remeshed model its angle_floor; returns its outline's sharpest corner (deg)."""
    corner = remesh.outline_corner_angle(model.mesh)
    model.angle_floor = min(p["min_angle"], CORNER_SHARE * corner)
    return corner


class FormingRun:
    """A workpiece pressed between rigid dies to the target reduction.

    The algorithm, step by step: solver.advance predicts each increment from the last one,
    solves it by Newton and cuts it back on failure; `screen` checks the quality of a
    converged increment before it is committed, `on_increment` checks it after the commit,
    accounts its energy and records it; a worn mesh (RemeshNeeded) or a Newton stall is
    `remesh`ed and the run goes on from the same reduction."""

    def __init__(self, problem: dict, writer):
        self.started = time.perf_counter()
        check(problem)
        self.problem, self.writer = problem, writer
        self.p = p = settings(problem)
        load = problem["loading"]
        self.h0, self.target, self.closing_speed = (load["h0"], load["reduction"],
                                                    load["closing_speed"])
        t_build = time.perf_counter()
        model = build_model(problem)
        self.t_build = time.perf_counter() - t_build
        self.initial = (model.u.copy(), model.state.copy())
        self.material = problem["workpiece"]["material"]
        self.h_c = contact_size(problem)
        self.velocity = {d["name"]: np.asarray(d["velocity"], float) for d in problem["dies"]}
        self.sides = {d["name"]: d["side"] for d in problem["dies"]}
        self.force_die = load["force_die"]
        self.snaps = [float(s) for s in load["snapshots"]] + [self.target]
        # markers are material points: their position in the current reference mesh, and the
        # interpolation of the displacement there
        markers = np.asarray(load["markers"], float).reshape(-1, 2)
        self.s = RunState(model=model, probe=marker_map(model, markers), marker_base=markers,
                          j0=np.ones((model.ne, model.nq)),
                          die_force={k: np.zeros(2) for k in self.velocity},
                          die_disp={k: np.zeros(2) for k in self.velocity})
        self.landing = self.model_landing(model)
        # committed increments with fold faces in contact, their deepest penetration (in
        # contact sizes) and most contact points
        self.self_contact = dict(increments=0, max_penetration_ratio=0.0, max_pairs=0)
        writer.log(f"fem: {model.ne} P2 elements, {model.nn} nodes, {model.nq} quadrature "
                   f"points per element, volumetric = {p['volumetric']}, contact penalty "
                   f"{model.contact.kn:.3g} N/m^3, mu = {model.contact.mu:g}")
        self.write_remesh_log()  # its header: every run folder has one

    # ------------------------------------------------------------------------ the run
    def run(self) -> dict:
        """Increments to the target, remeshing as the mesh wears; the summary's extras."""
        start = self.begin()
        while True:
            reason = self.advance(start)
            if reason is None:
                break
            start = self.s.reduction
            self.remesh(start, reason)
            self.checkpoint_if_due(start)
        return self.summary()

    def model_landing(self, model: Model) -> Landing:
        """Where both dies first touch the mesh's boundary nodes and contact points (the
        points the penalty contact sees). Dies touching the case's outline at t = 0 touch
        (the mesh's points on a sampled arc lie a sagitta inside it: the first increment
        closes that)."""
        args = (self.problem["dies"], self.h0, self.closing_speed, self.target)
        found = landing(Outline.polygon(self.problem["workpiece"]["boundary"]), *args)
        if found is not None and found.reduction == 0.0:
            return found
        none = np.zeros((0, 2))
        points = np.vstack([model.contact.points(model.X), model.X[model.boundary_nodes]])
        found = landing(Outline(points, none, none), *args)
        if found is None:
            raise InputError("loading.reduction", "the dies do not both reach the meshed "
                             f"workpiece by reduction {self.target:g}")
        return found

    def begin(self) -> float:
        """The reduction to start from: a checkpoint's, or the landing's with the rows up to
        it written."""
        writer = self.writer
        resumed = writer.resume_state() if hasattr(writer, "resume_state") else None
        if resumed is not None:
            start = self.restore(resumed)
            sc = self.s.model.self_contact
            if sc is not None:  # armed from the restored positions, not the mesh's own
                sc.armed = sc.near(self.s.model.positions())
            writer.log(f"fem: resumed at reduction {start:.5f}, increment "
                       f"{self.s.stats.increments}")
            return start
        self.record(0.0, None)
        self.snapshot(0.0)
        self.approach()
        return self.landing.reduction

    def approach(self):
        """The dies closing the start gap without load: rows at zero force in steps of at most
        fem.increment (and at the snapshots on the way), the body carried along by the
        rigid shift that lands it between both dies; the landed state is the start."""
        land, s = self.landing, self.s
        if land.reduction <= 0.0:
            return
        n = max(1, int(np.ceil(land.reduction / self.p["increment"] - 1e-9)))
        stops = [land.reduction * k / n for k in range(1, n + 1)]
        stops += [r for r in self.snaps if r < land.reduction - 1e-9
                  and min(abs(r - x) for x in stops) > 1e-9]
        shift = np.zeros(s.model.ndof)
        shift[1::2] = land.shift
        for r in sorted(stops):
            s.model.u = shift * (r / land.reduction)
            self.record(r, None)
            if any(abs(r - snap) < 1e-9 for snap in self.snaps):
                self.snapshot(r)
        s.model.u = shift
        s.reduction = land.reduction
        for k in self.velocity:
            # work and friction slip count from where the dies are at the landing
            s.die_disp[k] = land.die_disp[k].copy()
            s.model.contact.die_disp[k] = land.die_disp[k].copy()
        self.initial = (s.model.u.copy(), s.model.state.copy())
        self.writer.log(f"fem: the dies start apart; both touch at reduction "
                        f"{land.reduction:.6g} (stroke {land.reduction * self.h0:.4g} m), "
                        f"the body shifted by {land.shift:.4g} m: rows to there at zero force")

    def advance(self, start: float):
        """Increments from `start` to the target; None when it is reached, else the reason the
        committed state must be remeshed first."""
        s, p = self.s, self.p
        try:
            advance(s.model, start, self.target, self.load_at, p, s.stats, self.on_committed,
                    stops=self.snaps + ([p["remesh_at"]] if p["remesh_at"] > 0 else []),
                    controller=s.controller, screen=self.screen)
            return None
        except RemeshNeeded as exc:
            return exc.reason
        except NotConverged as exc:
            el = f", element {exc.element}" if exc.element is not None else ""
            r = s.reduction
            # a stall right after a remesh (no increment since) would loop: fail instead
            if not (self.can_remesh(r) and r > self.landing.reduction
                    and s.stats.increments > s.last_remesh_increment):
                raise PhysicalFailure(
                    f"fem: {exc.args[0]}{el} (reduction {getattr(exc, 'lam', 0):.5f}; "
                    f"{len(s.remesh_log)} of fem.max_remeshes = {p['max_remeshes']} remeshes "
                    "used)") from None
            return f"Newton stall after the last cutback: {exc.args[0]}{el}"

    def on_committed(self, r, out, it):
        """on_increment, after the self-contact of the committed increment is noted."""
        self.s.previous, self.s.pending = self.s.pending, None
        info = out.get("self_contact")
        if info is not None and info["pairs"]:
            sc = self.self_contact
            sc["increments"] += 1
            sc["max_penetration_ratio"] = max(sc["max_penetration_ratio"],
                                              info["penetration"] / self.h_c)
            sc["max_pairs"] = max(sc["max_pairs"], int(info["pairs"]))
        self.on_increment(r, out, it)

    def time_at(self, r):
        return r * self.h0 / self.closing_speed

    def load_at(self, r):
        t = self.time_at(r)
        return Loads(die_displacement={k: v * t for k, v in self.velocity.items()})

    def can_remesh(self, r):
        return len(self.s.remesh_log) < self.p["max_remeshes"] and r < self.target - 1e-12

    # --------------------------------------------------------------- one increment
    def screen(self, r, u, out):
        """A converged increment that leaves an element past the hard limits (fem.min_angle,
        fem.min_jacobian_ratio) is not committed while a remesh is possible: no row is
        written from a nearly folded element and no state is moved off it. The last committed
        state is remeshed instead, or, right after a remesh (remeshing it again changes
        nothing), the increment is cut back."""
        s, p = self.s, self.p
        s.pending = Previous.of(s)  # the start of this increment, if it is committed
        if s.reduction <= self.landing.reduction or not self.can_remesh(s.reduction):
            # nothing committed yet (a remesh of the undeformed mesh changes nothing), or no
            # remesh left: on_increment judges the increment
            return
        q = s.model.quality(u)
        ratio = jacobian_ratio(s.model, u)
        e, ej = int(np.argmin(q)), int(np.argmin(ratio))
        floor = angle_floor(s.model, p)
        if q[e] >= floor and ratio[ej] >= p["min_jacobian_ratio"]:
            return
        what = (f"element {e}: smallest angle {q[e]:.2f} deg < fem.min_angle = "
                f"{floor:.3g}" if q[e] < floor else
                f"element {ej}: Jacobian ratio {ratio[ej]:.3g} < fem.min_jacobian_ratio = "
                f"{p['min_jacobian_ratio']:g}")
        if s.stats.increments > s.last_remesh_increment:
            raise RemeshNeeded(f"the increment to {r:.5f} would leave {what}: the state at "
                               f"{s.reduction:.5f} remeshed instead")
        raise NotConverged(f"the increment to {r:.5f} would leave {what} (just remeshed)", ej)

    def on_increment(self, r, out, it):
        """After solver.advance committed an increment: its quality checked, its energy
        accounted, its row recorded; then a remesh (RemeshNeeded) or a checkpoint if due."""
        remesh_reason = self.check_quality(r, out)
        self.account(r, out)
        self.record(r, out)
        s = self.s
        self.writer.log(f"fem: increment {s.stats.increments} reduction {r:.5f}: {it} Newton "
                        "iterations, relative residuals "
                        + " ".join(f"{h:.2e}" for h in s.stats.residuals[-1]))
        self.writer.progress(r, f"inc {s.stats.increments} it {it} cut {s.stats.cutbacks}"
                             + (f" remesh {len(s.remesh_log)}" if s.remesh_log else ""))
        if any(abs(r - snap) < 1e-9 for snap in self.snaps):
            self.snapshot(r)
        if remesh_reason is not None:
            raise RemeshNeeded(remesh_reason)
        self.checkpoint_if_due(r)

    def check_quality(self, r, out):
        """The committed mesh against the limits: PhysicalFailure past a hard limit with no
        remesh to take, or a die penetrated too far; the reason to remesh when a remesh
        trigger is met, else None."""
        s, p = self.s, self.p
        q = s.model.quality()
        e = int(np.argmin(q))
        ratio = jacobian_ratio(s.model)
        ej = int(np.argmin(ratio))
        forced = p["remesh_at"] > 0 and abs(r - p["remesh_at"]) < 1e-9
        worn = angle_remesh_element(s.model, q, p["remesh_min_angle"])
        remesh_now = self.can_remesh(r) and (worn is not None or forced
                                             or ratio[ej] < p["remesh_min_jacobian_ratio"])
        if not remesh_now:
            self.fail_past_hard_limits(r, q, e, ratio, ej)
        self.fail_on_penetration(r, out.get("contact"))
        if not remesh_now:
            return None
        if forced:
            return f"forced at fem.remesh_at = {p['remesh_at']:g}"
        if worn is not None:
            return (f"element {worn[0]}: smallest angle {worn[1]:.2f} deg ({worn[2]:.2f} deg "
                    f"when meshed) < fem.remesh_min_angle = {p['remesh_min_angle']:g}")
        return (f"element {ej}: Jacobian ratio {ratio[ej]:.3g} < "
                f"fem.remesh_min_jacobian_ratio = {p['remesh_min_jacobian_ratio']:g}")

    def fail_past_hard_limits(self, r, q, e, ratio, ej):
        s, p = self.s, self.p
        used = f"{len(s.remesh_log)} of fem.max_remeshes = {p['max_remeshes']} remeshes used"
        if q[e] < angle_floor(s.model, p):
            raise PhysicalFailure(
                f"fem: increment {s.stats.increments}, reduction {r:.4f}: element {e} has a "
                f"smallest angle of {q[e]:.2f} deg < fem.min_angle = "
                f"{angle_floor(s.model, p):.3g} deg "
                f"(mesh too distorted; {used})")
        if ratio[ej] < p["min_jacobian_ratio"]:
            c = s.model.positions()[s.model.enodes[ej, :3]].mean(0)
            raise PhysicalFailure(
                f"fem: increment {s.stats.increments}, reduction {r:.4f}: element {ej} at "
                f"({c[0]:.4g}, {c[1]:.4g}) m has a Jacobian ratio min/mean J = "
                f"{ratio[ej]:.3g} < fem.min_jacobian_ratio = {p['min_jacobian_ratio']:g} "
                f"(element folding; {used})")

    def fail_on_penetration(self, r, info):
        if info is not None and info["penetration"] > self.p["max_penetration"] * self.h_c:
            k = int(np.argmax(np.where(info["active"], -info["gap"], 0.0)))
            raise PhysicalFailure(
                f"fem: increment {self.s.stats.increments}, reduction {r:.4f}: node "
                f"{self.s.model.contact.nodes[k]} penetrates a die by "
                f"{info['penetration']:.3g} m = {info['penetration'] / self.h_c:.3g} element "
                "sizes > fem.max_penetration")

    def account(self, r, out):
        """Dissipation and friction work of the committed increment; the die force exponent
        after the first one."""
        s = self.s
        info = out.get("contact")
        self.add_dissipation(out)
        if info is not None and s.model.contact.mu > 0:
            s.friction += info.get("slip_work", 0.0)
        s.reduction = r
        if s.stats.increments == 1 and info is not None:
            s.exponent = self.first_exponent(r, out)

    def add_dissipation(self, out, m=None):
        m = self.s.model if m is None else m
        if m.plastic:
            self.s.plastic += float((m.w * plastic_dissipation(
                self.material, out["eqps"] - out["dgamma"], out["eqps"])).sum())

    def first_exponent(self, r, out):
        """Exponent p of the die forces F ~ s^p over the first increment, from a second
        (uncommitted) solution at half its stroke from the initial state: the work of that
        increment is F1 s1 / (1 + p) (die_work)."""
        model = self.s.model
        c = model.contact
        saved = (model.u, model.state, c.ft, c.die_of, dict(c.die_disp))
        model.u, model.state = self.initial[0].copy(), self.initial[1].copy()
        c.ft, c.die_of = np.zeros_like(c.ft), np.full_like(c.die_of, -1)
        land = self.landing
        c.die_disp = {k: land.die_disp[k].copy() for k in c.die_disp}
        try:
            _, half, _, _ = newton(model, self.load_at(0.5 * (land.reduction + r)), self.p,
                                   Stats())
        except NotConverged:
            half = None
        finally:
            model.u, model.state, c.ft, c.die_of, c.die_disp = saved
        exponents = {}
        if half is not None:
            for k in self.velocity:
                step = self.load_at(r).die_displacement[k] - land.die_disp[k]
                e = step / max(float(np.hypot(*step)), 1e-300)
                f1 = -float(out["contact"]["die_force"][k] @ e)
                fh = -float(half["contact"]["die_force"][k] @ e)
                if f1 > 0 and fh > 0:
                    exponents[k] = float(np.log(f1 / fh) / np.log(2.0))
        return exponents

    # ---------------------------------------------------------------------- output
    def reaction(self, info):
        """Force on force_die (N/m, positive in compression) from a contact evaluation."""
        if info is None:
            return 0.0
        fy = info["die_force"][self.force_die][1]
        return float(fy if self.sides[self.force_die] == "above" else -fy)

    def add_die_work(self, info):
        """The dies' work from the last row to this one (die_work), and their new state."""
        s = self.s
        fdie = info["die_force"] if info else {k: np.zeros(2) for k in self.velocity}
        ddisp = info["die_disp"] if info else {k: np.zeros(2) for k in self.velocity}
        origin = self.landing.die_disp  # the force rises from the landing
        for k in self.velocity:
            s.external += die_work(s.die_force[k], fdie[k], s.die_disp[k] - origin[k],
                                   ddisp[k] - origin[k], s.exponent.get(k))
            s.die_force[k], s.die_disp[k] = fdie[k].copy(), ddisp[k].copy()

    def contact_half_width(self, info) -> float:
        """Half width of the force die's contact: 2 x the rms lever arm of its normal forces,
        exactly a for a Hertzian p0 sqrt(1 - x^2 / a^2)."""
        if info is None:
            return 0.0
        k = [d["name"] for d in self.s.model.contact.dies].index(self.force_die)
        sel = info["active"] & (info["which"] == k)
        fn = info["fn"][sel]
        if not fn.sum() > 0:
            return 0.0
        xs = info["x"][sel, 0]
        xc = (fn * xs).sum() / fn.sum()
        return 2.0 * float(np.sqrt((fn * (xs - xc) ** 2).sum() / fn.sum()))

    def record(self, r, out):
        """One history row (and marker row) for the committed state at reduction r."""
        s = self.s
        model, stats = s.model, s.stats
        t = self.time_at(r)
        b = model.positions()[model.boundary_nodes]
        info = out.get("contact") if out else None
        self.add_die_work(info)
        half_width = self.contact_half_width(info)
        internal = float((model.w * mat.elastic_energy(self.material, model.state.be)).sum())
        penalty = info["penalty_energy"] if info else 0.0
        quality = model.quality()
        jmin = float(jacobian_ratio(model).min())
        residual = s.external - internal - s.plastic - s.friction - penalty
        row = dict(time=t, stroke=r * self.h0, reduction=r, force=self.reaction(info),
                   width=float(b[:, 0].max() - b[:, 0].min()),
                   height=float(b[:, 1].max() - b[:, 1].min()),
                   area=model.area(),
                   eqps_max=float(model.state.eqps.max()), kinetic_energy=0.0,
                   internal_energy=internal, plastic_work=s.plastic, external_work=s.external,
                   # relative, dimensionless (the contract): (W_ext - stored - dissipated)
                   # / max(W_ext, tiny)
                   energy_error=residual / max(abs(s.external), 1e-300),
                   energy_residual=residual,
                   friction_work=s.friction, contact_energy=penalty,
                   increments=stats.increments, newton_iterations=(stats.iterations[-1]
                                                                   if stats.iterations else 0),
                   cutbacks=stats.cutbacks, min_angle_deg=float(quality.min()),
                   penetration_ratio=(info["penetration"] / self.h_c if info else 0.0),
                   contact_half_width=half_width, jacobian_ratio_min=jmin,
                   remeshes=len(s.remesh_log))
        s.min_angle = min(s.min_angle, row["min_angle_deg"])
        s.jacobian_ratio_min = min(s.jacobian_ratio_min, jmin)
        s.max_penetration_ratio = max(s.max_penetration_ratio, row["penetration_ratio"])
        s.max_penetration = max(s.max_penetration, info["penetration"] if info else 0.0)
        if s.remesh_log and "history_jump" not in s.remesh_log[-1]:
            self.note_history_jump(s.remesh_log[-1], r, row["force"])
        self.writer.history(row)
        if s.probe is not None:
            self.writer.markers(t, r, s.marker_base + (s.probe @ model.u.reshape(-1, 2)))
        return row

    @staticmethod
    def note_history_jump(entry, r, force):
        """The first row after a remesh against the force history before it, extrapolated:
        whether the force the history shows is continuous across the remesh."""
        expected = float(np.polyval(entry["force_fit_before"], r))
        entry["force_next_row"], entry["reduction_next_row"] = force, r
        entry["history_jump"] = (force - expected) / max(abs(expected), 1e-300)

    def snapshot(self, r):
        model = self.s.model
        # sigma = tau / (volume ratio to the original body); Model.cauchy divides by the
        # ratio to the current reference mesh only
        sig = model.cauchy() / self.s.j0[..., None]
        nodal_s = model.nodal_average(sig)
        nodal_e = model.nodal_average(model.state.eqps[..., None])[:, 0]
        data = dict(eqps=np.maximum(nodal_e, 0.0), stress_xx=nodal_s[:, 0],
                    stress_yy=nodal_s[:, 1], stress_xy=nodal_s[:, 2], stress_zz=nodal_s[:, 3],
                    stress_mises=mat.mises(nodal_s), displacement=model.u.reshape(-1, 2))
        self.writer.snapshot(r, self.time_at(r), model.positions(), data,
                             cells=("triangle6", model.enodes))

    def summary(self) -> dict:
        s = self.s
        model, stats = s.model, s.stats
        wall = time.perf_counter() - self.started
        tm = stats.timers
        self.writer.log(f"fem: {stats.increments} increments, {sum(stats.iterations)} Newton "
                        f"iterations, {stats.cutbacks} cutbacks, {len(s.remesh_log)} remeshes, "
                        f"{wall:.1f} s")
        contact = model.contact_time + s.contact_time
        other = max(wall - tm.assembly - tm.solve - self.t_build, 0.0)
        self.write_remesh_log()
        log = s.remesh_log
        jumps = [abs(e["force_jump"]) for e in log]
        return dict(
            # remeshes whose new mesh was finer than the run's size (REMESH_ATTEMPTS' last)
            size_fallbacks=sum(e.get("size_factor", 1.0) != 1.0 for e in log),
            # remeshes re-equilibrated at r itself: carrying the last increment failed on
            # every mesh, or there was none to carry (FormingRun.transfer)
            remeshes_at_fixed_dies=sum(e.get("transferred_at", e["reduction"])
                                       >= e["reduction"] for e in log),
            remesh_force_jump_max=max(jumps, default=0.0),
            remesh_eqps_integral_change_max=max(
                (e.get("eqps_integral_change", 0.0) for e in log), default=0.0),
            n_nodes=model.nn, n_elements=model.ne, steps=stats.increments,
            increments=stats.increments,
            newton_iterations_mean=(float(np.mean(stats.iterations)) if stats.iterations
                                    else 0.0),
            cutbacks=stats.cutbacks, remeshes=len(s.remesh_log), remesh_log=s.remesh_log,
            # where both dies first touched (0: in contact from t = 0), and the body's rigid
            # vertical shift to there
            landing_reduction=self.landing.reduction, landing_shift=self.landing.shift,
            self_contact=dict(self.self_contact, on=bool(self.p["self_contact"])),
            # folds closed at remeshes (remesh.resolve_laps), and of them those whose faces
            # had run into each other (material covered twice, dropped): what self-contact
            # did not keep apart
            laps_closed=int(sum(e["laps"] for e in s.remesh_log)),
            laps_crossing=int(sum(ev["kind"] == "crossing" for e in s.remesh_log
                                  for ev in e["lap_events"])),
            linear_solver=model.linear_solver,
            threads=model.threads,  # of the compiled element passes (model.choose_threads)
            # PARDISO solutions whose residual was above linear.PARDISO_RESIDUAL, redone by
            # SuperLU
            linear_solver_fallbacks=s.fallbacks + model.solve_fallbacks,
            max_penetration_ratio=s.max_penetration_ratio,
            max_penetration=s.max_penetration,
            min_angle_deg=s.min_angle, jacobian_ratio_min=s.jacobian_ratio_min,
            physics_steps=dict(mesh=self.t_build / wall,
                               assembly=max(tm.assembly - contact, 0) / wall,
                               contact=contact / wall, linear_solve=tm.solve / wall,
                               line_search_and_output=other / wall),
            formulation="TL P2 + element-mean dilatation (F-bar), Hencky J2 exponential map, "
                        "penalty rigid contact; remeshing with total Lagrangian from the last "
                        "mesh",
        )

    # ---------------------------------------------------------------------- remesh
    def remesh(self, r, reason):
        """New mesh of the outline, state moved onto it, equilibrium restored at the same die
        positions; one entry of the remesh log.

        The state moved is the old mesh's before its last increment (back_state), and the
        new mesh, made at r and pulled back with the material, carries that increment
        itself: releasing the map's out-of-balance force at fixed dies unloads the plastic
        zone elastically (a few per cent of the force at r itself), and only further
        plastic flow takes it back onto the yield surface."""
        s = self.s
        t0 = time.perf_counter()
        old = s.model
        last = self.writer.rows[-1]
        back = self.back_state(r)
        done = self.transfer(old, back, r, reason)
        u_base = back.u if done.committed else old.u
        markers = s.marker_base + (s.probe @ u_base.reshape(-1, 2) if s.probe is not None
                                   else 0.0)
        base = back.model(old) if done.committed else old
        s.contact_time += old.contact_time
        s.fallbacks += old.solve_fallbacks
        s.model, s.j0 = done.model, done.j0
        if not done.committed:
            self.add_dissipation(done.out)
            s.model.commit(done.u, done.out)
        s.marker_base = markers
        s.probe = marker_map(s.model, markers)
        info = done.out.get("contact")
        for k in self.velocity:
            # the dies stand at r: no external work from here, only the force the next
            # increment's work starts from
            s.die_force[k] = info["die_force"][k].copy()
        entry = self.remesh_entry(r, reason, old, base, done, last, self.reaction(info), t0)
        s.remesh_log.append(entry)
        s.last_remesh_increment = s.stats.increments
        s.previous = s.pending = None
        if not done.committed and s.controller.last_du is not None:
            # the last increment's displacement field, moved to the new nodes: the next
            # increment's predictor (without it Newton from the bare committed state on
            # penalty contact is slow, or fails)
            s.controller.last_du = self.moved_increment(old, s.model, s.controller.last_du)
        self.log_remesh(r, reason, old, entry, done.laps)

    def back_state(self, r) -> Previous | None:
        """The committed state before the last increment, where there is one on the current
        model past the landing (none right after a remesh, or from the first increment)."""
        prev = self.s.previous
        if prev is None or not self.landing.reduction + 1e-12 < prev.reduction < r - 1e-12:
            return None  # (an unloaded start has nothing to re-equilibrate)
        return prev

    @staticmethod
    def pulled_back(mesh, old, base):
        """`mesh` (made at old's positions) with its nodes moved with the material to base's
        positions (old's displacement from base interpolated, remesh.probes): the new mesh
        as it was one increment before, which the last increment brings back to its shape
        as made."""
        from skfem import MeshTri2

        x = np.asarray(mesh.doflocs, float)
        nodes, _ = remesh.probes(old.positions(), old.enodes, old.mesh.t.T, x.T,
                                 old.boundary_edges)
        back = nodes @ (base.u - old.u).reshape(-1, 2)
        return MeshTri2(x + back.T, np.asarray(mesh.t))

    @staticmethod
    def moved_increment(old, new, du):
        """A displacement increment of `old` (at its current positions) at the nodes of
        `new`."""
        nodes, _ = remesh.probes(old.positions(), old.enodes, old.mesh.t.T, new.X,
                                 old.boundary_edges)
        return (nodes @ du.reshape(-1, 2)).ravel()

    def transfer(self, old, back, r, reason) -> Transfer:
        """A new mesh of old's outline at r holding old's state at `back` (one increment
        before r, the new mesh pulled back there, then carried to r) or, where back is None
        or fails on every mesh, at r itself: the REMESH_ATTEMPTS in turn until one
        re-equilibrates; PhysicalFailure when none does."""
        s = self.s
        number = len(s.remesh_log) + 1
        at_r = Previous.of(s)
        failure = None
        for mode in ([back] if back is not None else []) + [None]:
            base = mode.model(old) if mode is not None else old
            for attempt, (algorithm, stages, factor) in enumerate(REMESH_ATTEMPTS):
                done, failure = self.attempt(old, base, mode, r, number, algorithm, stages,
                                             factor)
                if done is not None:
                    return done
                (mode or at_r).restore_accounts(s)
                if attempt + 1 < len(REMESH_ATTEMPTS):
                    a, _, f = REMESH_ATTEMPTS[attempt + 1]
                    self.writer.log(f"fem: remesh {number}: {failure}; meshing again with "
                                    f"gmsh algorithm {a}, {f:g} x the element size")
            if mode is not None:
                self.writer.log(f"fem: remesh {number}: carrying the last increment failed "
                                "on every mesh; re-equilibrating at the remesh instead")
                at_r.restore_accounts(s)
        raise PhysicalFailure(f"fem: remesh {number} at reduction {r:.4f} ({reason}): "
                              f"{failure}")

    def attempt(self, old, base, back, r, number, algorithm, stages, factor):
        """One remesh attempt (transfer); (Transfer, None), or (None, why it failed) with
        the run's counts as before it (the accounts are the caller's)."""
        s = self.s
        start = back.reduction if back is not None else r
        size = remesh_size(self.problem, self.load_at(r).die_displacement)
        try:
            mesh_new, darea, laps = remesh.remesh_mesh(
                old, (lambda x, f=factor: f * size(x)) if factor != 1.0 else size,
                algorithm=algorithm)
            if back is not None:
                mesh_new = self.pulled_back(mesh_new, old, base)
        except RuntimeError as exc:
            # e.g. an outline pinched into two bodies (resolve_laps refuses it)
            return None, f"the deformed outline could not be meshed: {exc}"
        new = build_model(self.problem, mesh_new)
        j0_new, outside = remesh.transfer_state(base, new)
        transferred = remesh.state_integrals(new)
        remesh.transfer_contact(base, new)
        if back is not None:
            back.restore_accounts(s)  # the old mesh's last increment is redone
        counts = (s.plastic, s.stats.increments, len(s.stats.iterations))
        try:
            u, out, _, it = self.re_equilibrate(new, self.load_at(start), stages, number)
            if back is not None:
                u, out, it = self.carry_last_increment(base, new, back, u, out, r)
            j_new, angle_new = self.check_handed_on(new, u)
        except NotConverged as exc:
            # the failed attempt's stages and increments do not count
            s.plastic, s.stats.increments, n = counts
            del s.stats.iterations[n:], s.stats.residuals[n:]
            return None, (f"the re-equilibration on the new mesh ({new.ne} elements) "
                          f"failed: {exc.args[0]}")
        return Transfer(new, j0_new, darea, outside, laps, u, out, it, j_new, angle_new,
                        transferred, factor, new.angle_floor, start, back is not None), None

    def carry_last_increment(self, base, new, back, u, out, r):
        """The re-equilibrated new mesh (at back.reduction) committed and taken on to r, its
        energy accounted from back's accounts along this path. Returns (u, out, Newton
        iterations) at r."""
        s = self.s
        self.add_dissipation(out, new)
        new.commit(u, out)
        info = out["contact"]
        for k in self.velocity:
            s.die_force[k] = info["die_force"][k].copy()
        ctl = s.controller
        du = self.moved_increment(base, new, ctl.last_du) if ctl.last_du is not None else None
        carry = Controller(step=r - back.reduction, last_du=du,
                           last_step=ctl.last_step if du is not None else None)
        last = {}

        def accounted(lam, o, it):
            self.add_dissipation(o, new)
            if new.contact.mu > 0:
                s.friction += o["contact"].get("slip_work", 0.0)
            self.add_die_work(o["contact"])
            last.update(out=o, it=it)

        advance(new, back.reduction, r, self.load_at, self.p, s.stats, accounted,
                controller=carry)
        # the run's step goes on; the predictor is the carried increment
        s.controller = Controller(step=ctl.step, last_du=carry.last_du,
                                  last_step=carry.last_step)
        # the wear a remesh trigger measures counts from the mesh as made (at r)
        new.meshed_angles = new.quality(new.u)
        return new.u, last["out"], last["it"]

    def check_handed_on(self, new, u):
        """(Jacobian ratio, smallest angle) of the re-equilibrated new mesh. A remesh must hand
        on a mesh that can go on: a re-equilibration that folds an element past the hard
        limits failed (NotConverged). The angle limit is the mesh's own (angle_floor): a
        sharp corner of the deformed outline is no fault of the new mesh. Past the remesh
        triggers only, the next increment remeshes again."""
        p = self.p
        corner = set_angle_floor(new, p)
        j_new = float(jacobian_ratio(new, u).min())
        angle_new = float(new.quality(u).min())
        if j_new < p["min_jacobian_ratio"] or angle_new < new.angle_floor:
            raise NotConverged(
                f"its equilibrium distorts the new mesh (Jacobian ratio {j_new:.3g},"
                f" fem.min_jacobian_ratio = {p['min_jacobian_ratio']:g}; smallest "
                f"angle {angle_new:.3g} deg, fem.min_angle = {p['min_angle']:g}, the "
                f"outline's sharpest corner {corner:.3g} deg)")
        return j_new, angle_new

    def re_equilibrate(self, new, loads, stages, number):
        """Equilibrium of the transferred state on the new mesh at fixed dies: Newton from
        it at once, else the out-of-balance force released in `stages` steps."""
        backup = new.state.copy()
        try:
            return newton(new, loads, self.p, self.s.stats)
        except NotConverged:
            self.writer.log(f"fem: remesh {number}: direct re-equilibration failed, releasing "
                            f"the out-of-balance force in {stages} steps")
            new.state = backup.copy()
            new.u = np.zeros(new.ndof)
            return remesh.relaxed_equilibrium(new, loads, self.p, self.s.stats, stages,
                                              on_commit=lambda o: self.add_dissipation(o, new))

    def remesh_entry(self, r, reason, old, base, done: Transfer, last, force_after,
                     t0) -> dict:
        """The remesh log's entry: the meshes, the area change and where it went, and the
        jumps of force, eqps and width across the remesh (started at perf_counter t0)."""
        model, p = self.s.model, self.p
        lap_share = sum(e["area_added"] for e in done.laps) / old.area()
        poly = remesh.outline(old)
        perimeter = float(np.hypot(*(np.roll(poly, -1, axis=0) - poly).T).sum())
        # the force history before the remesh: a quadratic fit over its last 10 % of
        # reduction (single rows scatter on coarse meshes, and a convex force curve is
        # missed by a straight line)
        recent = [w for w in self.writer.rows if w["reduction"] >= r - 0.1]
        degree = min(2, len(recent) - 1)
        fit = (np.polyfit([w["reduction"] for w in recent], [w["force"] for w in recent],
                          degree) if degree >= 1 else np.array([last["force"]]))
        darea = done.area_change
        entry = dict(reduction=r, increment=self.s.stats.increments, reason=reason,
                     force_fit_before=[float(c) for c in fit],
                     elements_old=old.ne, elements_new=model.ne, nodes_old=old.nn,
                     nodes_new=model.nn, area_change=darea, outside_share=done.outside_share,
                     # folds closed before meshing: their count, the area they changed
                     # (+ a void filled, - material covered twice) as a share of the area
                     laps=len(done.laps), lap_area_change=lap_share, lap_events=done.laps,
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
                     jacobian_ratio_after=done.jacobian_ratio,
                     min_angle_after=done.min_angle, newton_iterations=done.iterations,
                     wall_s=time.perf_counter() - t0)
        entry["eqps_max_jump"] = entry["eqps_max_after"] - entry["eqps_max_before"]
        entry["width_jump_over_h0"] = (entry["width_after"] - entry["width_before"]) / self.h0
        entry.update(self.integral_changes(old, base, model, done.transferred))
        entry["transferred_at"] = done.start
        entry.update(size_factor=done.size_factor, angle_floor=done.angle_floor)
        return entry

    @staticmethod
    def integral_changes(old, base, new, transferred) -> dict:
        """Area, int eqps dv and int sigma dv before the remesh (old), on the new mesh as
        transferred, and at the same die positions after it (new, committed), with the
        relative changes (remesh.relative_change; sigma: the norm over its components). The
        transfer's own change is against the state it moved (base)."""
        before, after = remesh.state_integrals(old), remesh.state_integrals(new)
        moved = remesh.state_integrals(base) if base is not old else before
        out = dict(area_before=before["area"], area_after=after["area"],
                   eqps_integral_before=before["eqps"],
                   eqps_integral_transferred=transferred["eqps"],
                   eqps_integral_after=after["eqps"],
                   sigma_integral_before=before["sigma"],
                   sigma_integral_transferred=transferred["sigma"],
                   sigma_integral_after=after["sigma"],
                   eqps_max_transferred=transferred["eqps_max"])
        for key in ("eqps", "sigma"):
            out[f"{key}_integral_change_transfer"] = remesh.relative_change(
                moved[key], transferred[key])
            out[f"{key}_integral_change"] = remesh.relative_change(before[key], after[key])
        return out

    def write_remesh_log(self):
        """remesh_log.csv in the run folder (through the writer): one row per remesh."""
        table = getattr(self.writer, "table", None)
        if table is None:
            return
        rows = [dict(remesh=k + 1, reduction=e["reduction"], elements=e["elements_new"],
                     min_angle=e["min_angle_after"], force_before=e["force_before"],
                     force_after=e["force_after"],
                     eqps_integral_before=e.get("eqps_integral_before", np.nan),
                     eqps_integral_after=e.get("eqps_integral_after", np.nan),
                     eqps_max_before=e["eqps_max_before"], eqps_max_after=e["eqps_max_after"],
                     area_before=e.get("area_before", np.nan),
                     area_after=e.get("area_after", np.nan), laps_closed=e["laps"])
                for k, e in enumerate(self.s.remesh_log)]
        table("remesh_log.csv", REMESH_LOG_COLUMNS, rows)

    def log_remesh(self, r, reason, old, entry, laps):
        number = len(self.s.remesh_log)
        self.write_remesh_log()
        for e in laps:
            self.writer.log(f"fem: remesh {number}: outline lap ({e['kind']}) closed at "
                            f"({e['x']:.4g}, {e['y']:.4g}) m, area {e['area_added']:+.3g} m^2")
        self.writer.log(
            f"fem: remesh {number} at reduction {r:.5f} ({reason}): {old.ne} -> "
            f"{self.s.model.ne} elements, area change {entry['area_change']:.3g}, force jump "
            f"{entry['force_jump']:.3g}, eqps_max {entry['eqps_max_before']:.4g} -> "
            f"{entry['eqps_max_after']:.4g}, width jump {entry['width_jump_over_h0']:.3g} h0, "
            f"int eqps dv change {entry['eqps_integral_change']:.3g} (transfer "
            f"{entry['eqps_integral_change_transfer']:.3g}), int sigma dv change "
            f"{entry['sigma_integral_change']:.3g} (transfer "
            f"{entry['sigma_integral_change_transfer']:.3g}), "
            f"{entry['newton_iterations']} Newton iterations"
            + (f", {entry['size_factor']:g} x the element size" if entry["size_factor"] != 1.0
               else ""))

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_if_due(self, r):
        writer = self.writer
        if hasattr(writer, "checkpoint_due") and writer.checkpoint_due() and r < self.target:
            self.save_checkpoint(r)

    def save_checkpoint(self, r):
        import json

        s = self.s
        model, stats, ctl = s.model, s.stats, s.controller
        st = model.state
        state = dict(reduction=r, X=model.X, u=model.u, be=st.be, eqps=st.eqps,
                     fbar_inv=st.fbar_inv, tau=st.tau, jbar=st.jbar, step=ctl.step,
                     last_step=ctl.last_step if ctl.last_step is not None else np.nan,
                     last_du=ctl.last_du if ctl.last_du is not None else np.zeros(0),
                     increments=stats.increments,
                     iterations=np.asarray(stats.iterations, dtype=np.int64),
                     cutbacks=stats.cutbacks, external=s.external, plastic=s.plastic,
                     friction=s.friction, min_angle=s.min_angle, pen=s.max_penetration_ratio,
                     pen_m=s.max_penetration, jratio=s.jacobian_ratio_min,
                     reduction_now=s.reduction, fallbacks=s.fallbacks + model.solve_fallbacks,
                     last_remesh_increment=s.last_remesh_increment,
                     remesh_log=json.dumps(s.remesh_log),
                     # the current mesh (a remesh replaces the generated one), its weights
                     # (original-body volumes) and the markers' reference positions
                     mesh_doflocs=model.mesh.doflocs, mesh_t=model.mesh.t, w=model.w, j0=s.j0,
                     marker_base=s.marker_base)
        for k in self.velocity:
            state[f"die_force_{k}"] = s.die_force[k]
            state[f"die_disp_{k}"] = s.die_disp[k]
        c = model.contact
        if c is not None:
            state.update(contact_ft=c.ft, contact_die_of=c.die_of, contact_weights=c.weights)
            for k, v in c.die_disp.items():
                state[f"contact_die_disp_{k}"] = v
        if s.previous is not None:
            state.update(s.previous.arrays("previous_"))
        self.writer.save_checkpoint(state)

    def restore(self, state) -> float:
        """The run state of a checkpoint (save_checkpoint); returns its reduction."""
        import json

        from skfem import MeshTri2

        s = self.s
        s.remesh_log[:] = json.loads(str(state["remesh_log"]))
        self.write_remesh_log()  # the checkpoint's remeshes (a later one is redone)
        if s.remesh_log:
            mesh_new = MeshTri2(np.array(state["mesh_doflocs"], float),
                                np.array(state["mesh_t"]))
            s.model = build_model(self.problem, mesh_new)
            set_angle_floor(s.model, self.p)
            s.model.w = np.array(state["w"], float)
            s.model.volume = s.model.w.sum(1)
            s.j0 = np.array(state["j0"], float)
            s.marker_base = np.array(state["marker_base"], float).reshape(-1, 2)
            s.probe = marker_map(s.model, s.marker_base)
        model = s.model
        if not np.array_equal(np.asarray(state["X"]), model.X):
            raise RuntimeError("fem: the checkpoint's mesh differs from the regenerated mesh")
        st = model.state
        model.u = np.array(state["u"], float)
        st.be, st.eqps = np.array(state["be"]), np.array(state["eqps"])
        st.fbar_inv, st.tau = np.array(state["fbar_inv"]), np.array(state["tau"])
        st.jbar = np.array(state["jbar"])
        last_du = np.array(state["last_du"], float)
        s.controller = Controller(step=float(state["step"]),
                                  last_step=(None if np.isnan(float(state["last_step"]))
                                             else float(state["last_step"])),
                                  last_du=last_du if last_du.size else None)
        s.stats.increments = int(state["increments"])
        s.stats.iterations = [int(i) for i in np.asarray(state["iterations"])]
        s.stats.cutbacks = int(state["cutbacks"])
        s.external, s.plastic = float(state["external"]), float(state["plastic"])
        s.friction, s.min_angle = float(state["friction"]), float(state["min_angle"])
        s.max_penetration_ratio, s.max_penetration = (float(state["pen"]),
                                                      float(state["pen_m"]))
        s.jacobian_ratio_min = float(state["jratio"])
        s.reduction = float(state["reduction_now"])
        s.last_remesh_increment = int(state["last_remesh_increment"])
        s.fallbacks = int(state["fallbacks"]) if "fallbacks" in state else 0
        for k in self.velocity:
            s.die_force[k] = np.array(state[f"die_force_{k}"], float)
            s.die_disp[k] = np.array(state[f"die_disp_{k}"], float)
        c = model.contact
        if c is not None:
            c.weights = np.array(state["contact_weights"], float)
            c.ft = np.array(state["contact_ft"], float)
            c.die_of = np.array(state["contact_die_of"], int)
            for k in c.die_disp:
                c.die_disp[k] = np.array(state[f"contact_die_disp_{k}"], float)
        s.previous = Previous.from_arrays(state, "previous_", self.velocity, c.die_disp)
        return float(state["reduction"])


def width_of(model: Model) -> float:
    b = model.positions()[model.boundary_nodes]
    return float(b[:, 0].max() - b[:, 0].min())


def run(problem: dict, writer) -> dict:
    """Run the forming problem (verification's resolved case) into the run writer; returns
    the summary's solver extras."""
    return FormingRun(problem, writer).run()
