"""SPH solver for plane-strain elastic-plastic forming between dies (Sakai & Kawashima).

Entry points (docs/contracts.md): `check`, `run`, `particles`, `InputError`,
`PhysicalFailure`. The package receives plain data only and never imports the harness or the
FEM reference.
"""

from __future__ import annotations

import numpy as np

from . import lattice as _lattice
from .errors import InputError, PhysicalFailure
from .runner import run
from .solver import check

__all__ = ["check", "run", "particles", "InputError", "PhysicalFailure"]


def particles(problem: dict) -> dict:
    """Initial particles per body name: {"workpiece": (N, 2) array, and each elastic die's
    name: its particle body} (rigid dies have none)."""
    wp = problem["workpiece"]
    dx = problem["sph"]["spacing"]
    out = {"workpiece": _lattice.lattice(np.asarray(wp["boundary"]), dx)}
    for d in problem["dies"]:
        if d.get("model") == "elastic" and d.get("body") is not None:
            out[d["name"]] = _lattice.lattice(np.asarray(d["body"], dtype=float), dx)
    return out
