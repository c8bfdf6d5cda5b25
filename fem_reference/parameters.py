"""The `[fem]` section of a case file, as plain data.

The verification package turns these into validated keys (type, default, unit, range); this
module imports nothing so the solver owns its parameters without depending on the harness.
Each entry: name, kind ("float" | "int" | "bool" | "str" | "choice"), default ("required" for
none), unit, doc, and optionally min / max / min_exclusive / max_exclusive / choices.
"""

PARAMETERS = [
    dict(name="mesh_size", kind="float", default=1.0e-3, unit="m",
         doc="target element size", min=0.0, min_exclusive=True),
]
