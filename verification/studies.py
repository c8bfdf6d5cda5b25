"""Which runs `verify` makes for a case: the default pair, the coarse rung, the resolution
ladder, the stability matrix and the FEM's remesh-path perturbation. Each is a RunSpec: a
case plus `--set` overrides."""

from __future__ import annotations

from dataclasses import dataclass

from .case import Case, load_case
from .runner import RunSpec
from .schema import CaseError

SOLVERS = ("sph", "fem")


def resolution_sets(case: Case, solver: str, factor: float) -> tuple:
    if solver == "sph":
        return (f"sph.spacing={case.resolved['sph']['spacing'] * factor!r}",)
    return (f"fem.mesh_size={case.resolved['fem']['mesh_size'] * factor!r}",)


def reference_sets(case: Case, solver: str) -> tuple:
    """The FEM reference models rigid dies only (its scope): a case whose dies are
    elastic particle bodies in SPH is compared against the FEM with the same dies rigid, and
    the report says so."""
    if solver != "fem":
        return ()
    return tuple(f"dies.{d['name']}.model=rigid" for d in case.resolved["dies"]
                 if d.get("model") == "elastic")


def default_specs(name: str, sets=()) -> list[RunSpec]:
    case = load_case(name, list(sets))
    return [RunSpec(name, s, tuple(sets) + reference_sets(case, s), "default", "default",
                    (("scale", 1.0),)) for s in SOLVERS]


def coarse_specs(name: str, sets=()) -> list[RunSpec]:
    case = load_case(name, list(sets))
    f = case.resolved["compare"]["coarse_factor"]
    return [RunSpec(name, s, tuple(sets) + reference_sets(case, s) + resolution_sets(case, s, f),
                    "coarse", "coarse", (("scale", f),)) for s in SOLVERS]


def ladder_specs(name: str, sets=()) -> list[RunSpec]:
    case = load_case(name, list(sets))
    specs = []
    for s in SOLVERS:
        for f in case.resolved["compare"]["ladder"]:
            label = "default" if f == 1.0 else f"ladder{f:g}"
            study = "default" if f == 1.0 else "ladder"
            extra = () if f == 1.0 else resolution_sets(case, s, f)
            specs.append(RunSpec(name, s, tuple(sets) + reference_sets(case, s) + extra, label,
                                 study, (("scale", f),)))
    return specs


# The remesh trigger the perturbation study moves, and by how much either side of the case's
# own value: which remeshes the FEM takes must not decide the answer.
PERTURBED_KEY = "remesh_min_jacobian_ratio"
PERTURBATION_STEP = 0.05


def perturbation_values(case: Case) -> tuple[float, float, float]:
    """The trigger's values the study runs at: the case's own and PERTURBATION_STEP either side,
    each within what the FEM accepts (at least fem.min_jacobian_ratio, at most 1)."""
    fem = case.resolved["fem"]
    own = float(fem[PERTURBED_KEY])
    values = (round(own - PERTURBATION_STEP, 9), own, round(own + PERTURBATION_STEP, 9))
    low, high = float(fem["min_jacobian_ratio"]), 1.0
    if values[0] < low or values[-1] > high:
        raise CaseError(case.source, f"fem.{PERTURBED_KEY}", f"with [compare] "
                        f"fem_perturbation, {own:g} +- {PERTURBATION_STEP:g} must lie in "
                        f"[{low:g}, {high:g}] (fem.min_jacobian_ratio to 1)", own)
    return values


def perturbation_specs(name: str, sets=()) -> list[RunSpec]:
    """The FEM at the coarse rung with the remesh trigger at each perturbation value; the run
    at the case's own value resolves to the coarse rung's FEM run and shares its folder."""
    case = load_case(name, list(sets))
    f = case.resolved["compare"]["coarse_factor"]
    base = tuple(sets) + reference_sets(case, "fem") + resolution_sets(case, "fem", f)
    return [RunSpec(name, "fem", base + (f"fem.{PERTURBED_KEY}={v!r}",), f"perturb_jac{v:g}",
                    "perturbation", (("scale", f), (PERTURBED_KEY, v)))
            for v in perturbation_values(case)]


def unperturbed_sets(sets) -> list:
    """A perturbation run's overrides without the trigger perturbation_specs appended last
    (the case the study perturbs)."""
    sets = list(sets)
    return sets[:-1] if sets and sets[-1].startswith(f"fem.{PERTURBED_KEY}=") else sets


@dataclass(frozen=True)
class Variant:
    """A stability variant: overrides, which solvers it applies to, and its criterion."""

    name: str
    description: str
    criterion: str
    solvers: tuple
    expect: str  # "complete" | "refused" | "flagged"


def stability_variants(case: Case) -> list[tuple[Variant, tuple]]:
    """(variant, sets) pairs for a forming case, run at the coarse rung."""
    r = case.resolved
    material = r["workpiece"]["material"]
    h0 = case.h0
    dies = [d["name"] for d in r["dies"]]
    steel = next((d.get("material") for d in r["dies"] if d.get("material")), None)
    elastic_dies = tuple(f"dies.{d}.model=elastic" for d in dies)
    if steel:
        elastic_dies += tuple(f"dies.{d}.material={steel}" for d in dies)
    fast = tuple(f"dies.{d['name']}.velocity=[0.0, {25.0 if d['side'] == 'below' else -25.0}]"
                 for d in r["dies"])
    perfectly_plastic = (f"materials.{material}.hardening=none",
                         f"materials.{material}.swift_k=", f"materials.{material}.swift_n=")
    snaps = [s for s in r["loading"]["snapshots"]]
    return [
        (Variant("nu_0.49", "near-incompressible elasticity, nu = 0.49",
                 "completes; |energy error| <= 5 %", SOLVERS, "complete"),
         (f"materials.{material}.poisson_ratio=0.49",)),
        (Variant("elastic_dies", "steel dies as elastic particle bodies, dt at the stability "
                 "bound (cfl = 0.5, the largest the SPH accepts)",
                 "completes; no particle crosses into a die", ("sph",), "complete"),
         elastic_dies + ("sph.cfl=0.5",)),
        (Variant("dt_above_bound", "fixed time step 10x above the stability bound",
                 "refused at start with the bound named, no output", ("sph",), "refused"),
         ("sph.time_step=1e-5",)),
        (Variant("very_coarse", "5 particles / elements across h0",
                 "completes or stops with a diagnosis; no garbage", SOLVERS, "complete"),
         (f"sph.spacing={h0 / 5!r}", f"fem.mesh_size={h0 / 5!r}")),
        (Variant("reduction_0.8", "80 % reduction", "completes; |energy error| <= 5 %",
                 SOLVERS, "complete"),
         ("loading.reduction=0.8", f"loading.snapshots={snaps!r}")),
        (Variant("sticking_friction", "Coulomb mu = 0.6 (sticking)",
                 "completes; |energy error| <= 5 %", SOLVERS, "complete"),
         ("contact.friction=0.6",)),
        (Variant("perfectly_plastic", "no hardening", "completes; |energy error| <= 5 %",
                 SOLVERS, "complete"), perfectly_plastic),
        (Variant("fast_die_50", "non-quasi-static closing speed 50 m/s",
                 "completes and is flagged not quasi-static (kinetic/internal > 1 %)",
                 ("sph",), "flagged"), fast),
    ]


def stability_specs(name: str, sets=()) -> list[RunSpec]:
    case = load_case(name, list(sets))
    f = case.resolved["compare"]["coarse_factor"]
    specs = []
    for variant, extra in stability_variants(case):
        for s in variant.solvers:
            # very_coarse sets its own resolution; the others run at the coarse rung
            res = () if variant.name == "very_coarse" else resolution_sets(case, s, f)
            specs.append(RunSpec(name, s, tuple(sets) + reference_sets(case, s) + res + extra,
                                 f"stab_{variant.name}",
                                 "stability", (("scale", f), ("variant", variant.name))))
    return specs


def specs_for(name: str, quick: bool, sets=(), named: bool = False) -> list[RunSpec]:
    """The runs of one case: the coarse rung only when `quick` (nothing for a case whose
    `[compare] quick` is false, unless the user `named` it), else coarse rung, ladder, the
    stability matrix and the remesh perturbation where the case asks for them (nothing for a
    case whose `[compare] full` is false, unless named)."""
    case = load_case(name, list(sets))
    if not (named or case.resolved["compare"]["quick" if quick else "full"]):
        return []
    if quick:
        return coarse_specs(name, sets)
    specs = coarse_specs(name, sets) + ladder_specs(name, sets)
    if case.resolved["compare"]["stability"]:
        specs += stability_specs(name, sets)
    if case.resolved["compare"]["fem_perturbation"]:
        specs += perturbation_specs(name, sets)
    return specs
