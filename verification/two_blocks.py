"""Reference force of two elastic blocks pressed together, for the elastic-die test.

A workpiece block stands on a rigid frictionless floor; a die block lies on it across a
frictionless interface, its back edge clamped (u_x = 0, as the SPH drives its back row in
both components) and moved down by the stroke. The 1D answer (uniaxial stress in both
blocks) misses the die's lateral clamping; the fully clamped die (eps_xx = 0) bounds it from
above. This solves the plane-strain linear elasticity of both blocks with scikit-fem (P2,
half model about x = 0), the floor, clamp, symmetry and interface ties as Lagrange
multipliers. It shares no code with either solver.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import bmat, coo_matrix
from scipy.sparse.linalg import spsolve
from skfem import Basis, ElementTriP2, ElementVector, MeshTri, asm
from skfem.models.elasticity import lame_parameters, linear_elasticity


def block_bases(half: float, heights, cells: int):
    """P2 vector bases of the two half blocks (floor at y = 0), sharing the interface's
    x-partition so that their interface dofs coincide."""
    xs = np.linspace(0.0, half, cells + 1)
    bases, y0 = [], 0.0
    for h in heights:
        ny = max(2, round(cells * h / half))
        mesh = MeshTri.init_tensor(xs, np.linspace(y0, y0 + h, ny + 1))
        bases.append(Basis(mesh, ElementVector(ElementTriP2())))
        y0 += h
    return bases


def component_dofs(basis, comp: int, where) -> np.ndarray:
    """The dofs of displacement component `comp` (0: x, 1: y) at the points `where` selects,
    sorted by x (ElementVector interleaves the two components)."""
    loc = basis.doflocs
    dofs = np.array([d for d in np.flatnonzero(where(loc)) if d % 2 == comp], dtype=int)
    return dofs[np.argsort(loc[0, dofs], kind="stable")]


def two_block_force(width: float, work: tuple, die: tuple, stroke: float,
                    cells: int = 20) -> float:
    """Die force per metre of full width (N/m) for the stroke (m).

    Parameters
    ----------
    width : float
        Width of both blocks, m.
    work, die : (height m, Young's modulus Pa, Poisson ratio)
        The workpiece block and the die block (floor to interface, interface to clamp).
    cells : int
        Elements across the half width (the force moves by under 1e-4 from 10 to 40).
    """
    hw, hd = work[0], die[0]
    bases = block_bases(0.5 * width, (hw, hd), cells)
    stiff = [asm(linear_elasticity(*lame_parameters(e, nu)), b)
             for b, (_, e, nu) in zip(bases, (work, die), strict=True)]
    off = (0, bases[0].N)
    rows, rhs, fixed = [], [], set()

    def fix(k, comp, where, value):
        first = len(rows)
        for d in component_dofs(bases[k], comp, where):
            if off[k] + d not in fixed:
                fixed.add(off[k] + d)
                rows.append({off[k] + d: 1.0})
                rhs.append(value)
        return slice(first, len(rows))

    fix(0, 1, lambda p: np.isclose(p[1], 0.0), 0.0)
    for k in (0, 1):
        fix(k, 0, lambda p: np.isclose(p[0], 0.0), 0.0)
    back = lambda p: np.isclose(p[1], hw + hd)  # noqa: E731
    fix(1, 0, back, 0.0)
    drive = fix(1, 1, back, -stroke)
    face = lambda p: np.isclose(p[1], hw)  # noqa: E731
    for a, s in zip(component_dofs(bases[0], 1, face), component_dofs(bases[1], 1, face),
                    strict=True):
        rows.append({off[1] + s: 1.0, a: -1.0})  # the normal displacement is continuous
        rhs.append(0.0)
    n = bases[0].N + bases[1].N
    r, c, v = zip(*((i, col, val) for i, row in enumerate(rows) for col, val in row.items()),
                  strict=True)
    tie = coo_matrix((v, (r, c)), shape=(len(rows), n)).tocsr()
    system = bmat([[bmat([[stiff[0], None], [None, stiff[1]]]), tie.T], [tie, None]]).tocsc()
    sol = spsolve(system, np.concatenate([np.zeros(n), rhs]))
    # the multipliers of the drive rows are the clamp's reaction on the half die block
    return 2.0 * float(sol[n:][drive].sum())
