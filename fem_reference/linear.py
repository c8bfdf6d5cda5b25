"""Sparse LU of the bordered Newton tangent, whose pattern is fixed for a mesh.

Two back ends behind one small interface (`factor(A)`, then `solve(b)`):

- SuperLU (SciPy): the matrix is ordered once by the caller (see model.Sparsity) and factored
  in that order with diagonal pivoting on every call;
- MKL PARDISO through pypardiso (x86-64, where the `mkl` wheel exists): the analysis (METIS
  ordering, symbolic factorisation) is done once for the pattern, each Newton iteration pays
  the numeric factorisation only, about half SuperLU's time (benchmarks/bench_fem.py).

PARDISO's default weighted matching and scaling solve the contact tangents here wrongly (a
residual of the order of |b|), so both are off; pivots below 1e-13 |A| are perturbed, and up
to REFINEMENT_STEPS of iterative refinement (where the residual asks for it) restore the
accuracy (tests/test_fem_linear.py).
"""

from __future__ import annotations

import ctypes
import functools
import os

import numpy as np

# Iterative refinement is done here, not by PARDISO, and only where the first solution's
# relative residual |A x - b| / |b| is above REFINE_ABOVE: PARDISO's own (iparm 8 = 4) refines
# every solve, also those already accurate to round-off, at several times the solve's cost.
# Some refinement is needed: a perturbed pivot leaves the re-equilibration after a remesh
# without convergence. With iparm 8 = 0 PARDISO still refines (2 steps) when it perturbed a
# pivot.
REFINEMENT_STEPS = 4
REFINE_ABOVE = 1e-12

# Largest relative residual |A x - b| / |b| (2-norm) of a PARDISO solution that is used; one
# above it (a perturbed pivot that refinement did not recover) is solved again by SuperLU
# (model.Sparsity.solve), and counted. Typical residuals here are ~1e-13.
PARDISO_RESIDUAL = 1e-9


@functools.cache
def pardiso_available() -> bool:
    """pypardiso imports and finds MKL's runtime library (looked up once: ctypes' library
    search runs a subprocess, and every model, one per remesh, asks)."""
    try:
        import pypardiso

        pypardiso.PyPardisoSolver()
    except (ImportError, OSError):
        return False
    return True


def resolve(name: str) -> str:
    """The back end a run uses for fem.linear_solver = name ("auto": PARDISO if available)."""
    if name == "auto":
        return "pardiso" if pardiso_available() else "superlu"
    return name


class PardisoLU:
    """Numeric LU of matrices of one fixed pattern (CSR or CSC, sorted indices) by MKL
    PARDISO."""

    def __init__(self, threads: int = 1):
        import pypardiso

        solver = pypardiso.PyPardisoSolver(mtype=11)  # real, nonsymmetric
        for iparm, value in ((1, 1),  # the values below, not PARDISO's defaults
                             (2, 2),  # METIS nested dissection
                             (8, 0),  # see REFINEMENT_STEPS
                             (10, 13),  # perturb pivots below 1e-13 |A|
                             (11, 0),  # no scaling
                             (13, 0)):  # no weighted matching (the module docstring says why)
            solver.set_iparm(iparm, value)
        if "MKL_NUM_THREADS" not in os.environ:
            # the model's thread count (model.choose_threads): MKL's idle threads spin, which
            # costs CPU where two solver processes share the cores. The factors' round-off
            # depends on the count, and on several threads it is not repeatable; one thread
            # repeats it exactly: FEM_NUM_THREADS=1 for runs equal to the last bit.
            # (PARDISO's two-level factorisation, iparm 24 = 10, is repeatable on several
            # threads, but its solve phase crashes once numba's OpenMP pool has started.)
            solver.libmkl.MKL_Set_Num_Threads(int(threads))
        self.threads = int(threads)
        self._solver = solver
        self._analysed = False
        self._matrix = None
        self._index = None  # PARDISO's one-based copies of the pattern, made once
        self._nnz = None
        self._no_rhs = None  # the factorisation phases' (unused) right-hand side

    def _call(self, phase: int, A, b):
        # pypardiso's _call_pardiso makes one-based copies of A's index arrays on every call
        # (twice per Newton iteration); the pattern is fixed, so they are made once
        s = self._solver
        ia, ja = self._index
        x = np.zeros_like(b)
        error = ctypes.c_int32(0)
        i32, f64 = ctypes.POINTER(ctypes.c_int32), ctypes.POINTER(ctypes.c_double)
        s._mkl_pardiso(s.pt.ctypes.data_as(ctypes.POINTER(s._pt_type[0])),
                       ctypes.byref(ctypes.c_int32(1)), ctypes.byref(ctypes.c_int32(1)),
                       ctypes.byref(ctypes.c_int32(s.mtype)), ctypes.byref(ctypes.c_int32(phase)),
                       ctypes.byref(ctypes.c_int32(A.shape[0])), A.data.ctypes.data_as(f64),
                       ia.ctypes.data_as(i32), ja.ctypes.data_as(i32),
                       s.perm.ctypes.data_as(i32), ctypes.byref(ctypes.c_int32(b.shape[1])),
                       s.iparm.ctypes.data_as(i32), ctypes.byref(ctypes.c_int32(s.msglvl)),
                       b.ctypes.data_as(f64), x.ctypes.data_as(f64), ctypes.byref(error))
        if error.value != 0:
            from pypardiso.pardiso_wrapper import PyPardisoError

            raise PyPardisoError(error.value)
        return x

    def factor(self, A):
        """Factor A (CSR or CSC, one pattern and format for the life of this object); the first
        call also analyses its pattern."""
        if self._index is None:
            self._solver._check_A(A)  # CSC: PARDISO reads it as A^T's CSR and solves transposed
            self._index = (A.indptr.astype(np.int32) + 1, A.indices.astype(np.int32) + 1)
            self._nnz = A.nnz
            self._no_rhs = np.zeros((A.shape[0], 1), order="F")
        elif A.nnz != self._nnz:
            raise ValueError("PardisoLU: the matrix pattern changed; make a new one")
        if A.dtype != np.float64 or not A.data.flags.c_contiguous:
            raise TypeError("PardisoLU: A.data must be contiguous float64")
        self._call(22 if self._analysed else 12, A, self._no_rhs)
        self._analysed = True
        self._matrix = A

    def __deepcopy__(self, memo):
        # PARDISO's handle addresses its internal memory: a copy sharing it would overwrite
        # the original's factors and free them twice. A copy analyses afresh
        return PardisoLU(self.threads)

    def __del__(self):
        try:
            self._solver.free_memory(everything=True)
        except Exception:  # interpreter shutdown: MKL may be gone already
            pass

    def solve(self, b):
        """Solution of A x = b for the last factored A."""
        b = np.asfortranarray(np.asarray(b, dtype=float).reshape(len(b), -1))
        return self._call(33, self._matrix, b).ravel(order="F")
