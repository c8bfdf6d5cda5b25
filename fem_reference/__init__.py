"""FEM reference solver: quasi-static implicit J2 plane strain on P2 triangles (scikit-fem).

Entry points (docs/contracts.md): check, run, mesh, InputError, PhysicalFailure.
Python API for the tests: Model, Loads, material, solver.newton / solver.advance, problems.
"""

from .errors import InputError, PhysicalFailure
from .forming import check, mesh, run
from .model import Loads, Model

__all__ = ["InputError", "PhysicalFailure", "check", "run", "mesh", "Model", "Loads"]
