"""The `[fem]` section of a case file, as plain data.

The verification package turns these into validated keys (type, default, unit, range); this
module imports nothing so the solver owns its parameters without depending on the harness.
Each entry: name, kind ("float" | "int" | "bool" | "str" | "choice"), default ("required" for
none), unit, doc, and optionally min / max / min_exclusive / max_exclusive / choices.
"""

PARAMETERS = [
    dict(name="mesh_size", kind="float", default=1.0e-3, unit="m",
         doc="target element size", min=0.0, min_exclusive=True),
    dict(name="die_refinement", kind="float", default=1.0, unit="",
         doc="element size near the dies / mesh_size (1 = uniform mesh)", min=0.05, max=1.0),
    dict(name="refinement_band", kind="float", default=0.0, unit="m",
         doc="distance from the die surfaces over which the size grades back to mesh_size",
         min=0.0),
    dict(name="quadrature_order", kind="int", default=4, unit="",
         doc="triangle quadrature degree (4 = 6 points; 2 = 3 points is rank-deficient with "
             "the mean dilatation)", min=3, max=8),
    dict(name="volumetric", kind="choice", default="mean_dilatation", unit="",
         doc="locking treatment: element-mean dilatation (F-bar, P2/P0) or none (locks)",
         choices=["mean_dilatation", "none"]),
    dict(name="linear_solver", kind="choice", default="auto", unit="",
         doc="sparse LU of the Newton tangent: MKL PARDISO (pypardiso; pattern analysed once, "
             "~2x faster), SciPy's SuperLU, or auto (PARDISO where installed); the one used "
             "is in summary.json", choices=["auto", "pardiso", "superlu"]),
    dict(name="increment", kind="float", default=0.01, unit="",
         doc="first reduction increment (stroke / h0)", min=0.0, max=0.1, min_exclusive=True),
    dict(name="max_increment", kind="float", default=0.02, unit="",
         doc="largest reduction increment (steps grow x2 after increments that took at most "
             "6 Newton iterations, x1.5 after at most 12)",
         min=0.0, max=0.1, min_exclusive=True),
    dict(name="min_increment", kind="float", default=1.0e-6, unit="",
         doc="cutbacks stop below this reduction increment", min=0.0, min_exclusive=True),
    dict(name="max_cutbacks", kind="int", default=8, unit="",
         doc="consecutive halvings of the increment before the run fails", min=0, max=30),
    dict(name="newton_tol", kind="float", default=1.0e-8, unit="",
         doc="Newton converges when |residual| <= newton_tol * |internal force|",
         min=1e-14, max=1e-3),
    dict(name="newton_max_iter", kind="int", default=20, unit="",
         doc="Newton iterations per increment before a cutback (up to 4 more while the "
             "residual still falls quadratically)", min=2, max=100),
    dict(name="line_search", kind="bool", default=True, unit="",
         doc="line search on the energy slope du . R (accepts a step that cuts |slope| to 0.2 "
             "of its start, else regula falsi)"),
    dict(name="contact_penalty", kind="float", default=10.0, unit="",
         doc="normal penalty stiffness per unit length of contact, in units of E / h "
             "(penetration ~ pressure / (contact_penalty * E) * h)", min=0.0, min_exclusive=True),
    dict(name="friction_penalty", kind="float", default=1.0, unit="",
         doc="tangential (stick) penalty / normal penalty", min=0.0, min_exclusive=True),
    dict(name="max_penetration", kind="float", default=0.05, unit="",
         doc="the run fails when a node penetrates a die by more than this fraction of the "
             "element size", min=0.0, min_exclusive=True),
    dict(name="min_angle", kind="float", default=5.0, unit="deg",
         doc="element quality threshold: the run fails (PhysicalFailure) when an element's "
             "smallest interior angle drops below it and no remesh is left (max_remeshes)",
         min=0.0, max=60.0),
    dict(name="min_jacobian_ratio", kind="float", default=0.05, unit="",
         doc="element quality threshold: the run fails when min/mean of J over an element's "
             "quadrature points drops below it (a curved P2 element folding) and no remesh "
             "is left", min=0.0, max=1.0),
    dict(name="max_remeshes", kind="int", default=20, unit="",
         doc="remeshes allowed in a run (0 = never remesh: a distorted mesh or a Newton "
             "stall after the last cutback fails the run)", min=0, max=1000),
    dict(name="remesh_min_angle", kind="float", default=10.0, unit="deg",
         doc="remesh when an element's smallest interior angle (of its vertex triangle) "
             "drops below this and below 0.8 x its angle when its mesh was made (a sharp "
             "outline corner keeps a small angle in every new mesh; must be >= min_angle)",
         min=0.0, max=60.0),
    dict(name="remesh_min_jacobian_ratio", kind="float", default=0.3, unit="",
         doc="remesh when min/mean of J over an element's quadrature points (relative to "
             "the last mesh) drops below this (must be >= min_jacobian_ratio)",
         min=0.0, max=1.0),
    dict(name="remesh_at", kind="float", default=0.0, unit="",
         doc="also remesh once at this reduction whatever the mesh quality (0 = never; checks "
             "what a remesh alone changes)", min=0.0, max=1.0),
    dict(name="self_contact", kind="bool", default=True, unit="",
         doc="penalty contact of the workpiece's outline with itself (fold faces that meet; "
             "the contact penalty and friction of the dies), searched only while two parts of "
             "the outline more than 3 element sizes apart along it come within 1.5 element "
             "sizes of each other, so a body that does not fold pays nothing"),
    dict(name="gauge", kind="bool", default=True, unit="",
         doc="hold the mean horizontal translation and mean rotation of the workpiece at zero "
             "(they are free between frictionless dies)"),
]


def defaults() -> dict:
    """The default value of every key (for the Python API, without a case file)."""
    return {p["name"]: p["default"] for p in PARAMETERS}
