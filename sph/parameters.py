"""The `[sph]` section of a case file, as plain data.

The verification package turns these into validated keys (type, default, unit, range); this
module imports nothing so the solver owns its parameters without depending on the harness.
Each entry: name, kind ("float" | "int" | "bool" | "str" | "choice"), default ("required" for
none), unit, doc, and optionally min / max / min_exclusive / max_exclusive / choices.
"""

PARAMETERS = [
    dict(name="spacing", kind="float", default=1.14e-3, unit="m",
         doc="initial particle spacing", min=0.0, min_exclusive=True),
    dict(name="smoothing_ratio", kind="float", default=1.3, unit="",
         doc="smoothing length h / spacing", min=1.0, max=2.0),
    dict(name="kernel", kind="choice", default="cubic_spline", unit="",
         doc="smoothing kernel", choices=["cubic_spline", "wendland_c2"]),
    dict(name="cfl", kind="float", default=0.3, unit="",
         doc="time step dt = cfl * h / (c + |v|max)", min=0.0, max=1.0, min_exclusive=True),
    dict(name="time_step", kind="float", default=0.0, unit="s",
         doc="fixed time step; 0 = from cfl. Refused above the stability bound", min=0.0),
    dict(name="ramp_time", kind="float", default=2.0e-4, unit="s",
         doc="die velocity ramps in smoothly over this time", min=0.0),
]
