"""The FEM tangent's two sparse LU back ends (fem_reference/linear.py): MKL PARDISO, its
pattern analysed once on the first tangent, against SuperLU on the tangents that follow."""

import copy

import numpy as np
import pytest

import fem_reference
from fem_reference import forming, linear, solver
from fem_reference.model import Loads
from verification.case import load_case
from verification.rundir import RunWriter

pytestmark = pytest.mark.skipif(not linear.pardiso_available(),
                                reason="pypardiso / MKL not installed (x86-64 only)")


def loaded(name, backend, size, friction=0.3):
    case = load_case(name, [f"fem.mesh_size={size}", f"fem.linear_solver={backend}"])
    problem = case.problem()
    problem["contact"]["friction"] = friction
    model = forming.build_model(problem)
    h0, vc = problem["loading"]["h0"], problem["loading"]["closing_speed"]
    vel = {d["name"]: np.asarray(d["velocity"]) for d in problem["dies"]}

    def load_at(r):
        return Loads(die_displacement={k: v * r * h0 / vc for k, v in vel.items()})

    return case, problem, model, load_at


def test_pardiso_solves_what_superlu_solves_on_later_tangents():
    """One PARDISO factorisation object, its pattern analysed on the first tangent (0.5 %),
    then tangents of plastic flow with sticking and sliding friction (values unlike the
    first: the end of the next increment seen from each converged state, as in
    test_fem_assembly), each with a random right-hand side: each solution within
    1e-9 of SuperLU's (max norm, relative to its largest entry), and the bordered system's
    residual |A x - b| within 1e-10 |b| (2-norm, gauge multipliers included). The disk on a
    3 mm mesh, friction 0.3, the gauge rows on. (With PARDISO's default settings the first
    of these residuals was 1.05 |b|.)"""
    _, problem, model, load_at = loaded("disk_compression", "pardiso", 3e-3)
    params = forming.settings(problem)
    errors, residuals = [], []
    rng = np.random.default_rng(7)
    done = 0.0
    for r in (0.0, 0.05, 0.1, 0.2):
        if r > done:
            solver.advance(model, done, r, load_at, params, solver.Stats())
            done = r
        ahead = copy.deepcopy(model)  # a fresh PARDISO object: analysed on its own
        solver.advance(ahead, r, r + 0.005, load_at, params, solver.Stats())
        _, K, out = model.evaluate(ahead.u, load_at(r + 0.005))
        rhs = rng.standard_normal(model.ndof)
        pattern = model._pattern
        assert pattern.backend == "pardiso"
        x_pardiso = pattern.solve(K.data, rhs)
        A, b = pattern.bordered(K.data), pattern.bordered_rhs(rhs)
        full = pattern._pardiso.solve(b)  # the same factors, multipliers included
        residuals.append(np.linalg.norm(A @ full - b) / np.linalg.norm(b))
        pattern.backend = "superlu"
        x_superlu = pattern.solve(K.data, rhs)
        pattern.backend = "pardiso"
        errors.append(np.abs(x_pardiso - x_superlu).max() / np.abs(x_superlu).max())
    contact = out["contact"]
    assert out["dgamma"].max() > 0
    assert contact["stick"].any() and (contact["active"] & ~contact["stick"]).any()
    assert pattern.ngauge > 0
    assert max(errors) <= 1e-9, errors
    assert max(residuals) <= 1e-10, residuals


def compression_with_each_back_end(tmp_path, reduction):
    """(rows, extras) by back end of the homogeneous compression (4 mm mesh, friction 0.3)
    to `reduction`."""
    rows, extras = {}, {}
    for backend in ("pardiso", "superlu"):
        case, problem, _, _ = loaded("homogeneous_compression", backend, 4e-3)
        problem["loading"]["reduction"] = reduction
        problem["loading"]["snapshots"] = [reduction]
        writer = RunWriter(tmp_path / backend, "fem", case.resolved_toml(), quiet=True)
        extras[backend] = fem_reference.run(problem, writer)
        rows[backend] = writer.rows
    return rows, extras


def force_difference(rows) -> float:
    """Largest |F_pardiso - F_superlu| over the rows / largest |F_superlu|."""
    force_p = np.array([r["force"] for r in rows["pardiso"]])
    force_s = np.array([r["force"] for r in rows["superlu"]])
    return float(np.abs(force_p - force_s).max() / np.abs(force_s).max())


def test_a_run_is_the_same_with_either_back_end(tmp_path):
    """The homogeneous compression (4 mm mesh, friction 0.3) to 10 %: the same increments and
    Newton iterations, and every row's force within 1e-9 of the other (relative); the summary
    names the back end."""
    rows, extras = compression_with_each_back_end(tmp_path, 0.1)
    assert extras["pardiso"]["linear_solver"] == "pardiso"
    assert extras["superlu"]["linear_solver"] == "superlu"
    assert [r["newton_iterations"] for r in rows["pardiso"]] == \
        [r["newton_iterations"] for r in rows["superlu"]]
    assert force_difference(rows) <= 1e-9


def test_pardiso_asked_for_where_it_is_missing_is_an_input_error(monkeypatch):
    """fem.linear_solver = "pardiso" without pypardiso: an InputError naming the key, before
    any output."""
    monkeypatch.setattr(linear, "pardiso_available", lambda: False)
    _, problem, _, _ = loaded("homogeneous_compression", "pardiso", 4e-3)
    with pytest.raises(fem_reference.InputError) as err:
        fem_reference.check(problem)
    assert err.value.key == "fem.linear_solver"


def test_a_pardiso_solution_above_the_residual_bound_is_solved_again_by_superlu(
        tmp_path, monkeypatch):
    """With the residual bound below any residual, every PARDISO solve is redone by SuperLU:
    the run counts them (linear_solver_fallbacks, one per linear solve at least) and its
    forces equal a SuperLU run's to 1e-12 (relative, max norm)."""
    monkeypatch.setattr(linear, "PARDISO_RESIDUAL", -1.0)
    rows, extras = compression_with_each_back_end(tmp_path, 0.05)
    solves = extras["pardiso"]["newton_iterations_mean"] * extras["pardiso"]["increments"]
    assert extras["pardiso"]["linear_solver_fallbacks"] >= solves > 0
    assert extras["superlu"]["linear_solver_fallbacks"] == 0
    assert force_difference(rows) <= 1e-12


def test_refinement_is_done_only_where_the_residual_asks_for_it(monkeypatch):
    """Sparsity.solve refines a PARDISO solution by hand (PARDISO's own refinement is off)
    while its relative residual is above linear.REFINE_ABOVE. On the 3 mm disk's tangent at
    5 %: with the default bound the first solution is used as it is (one solve phase; its
    residual is ~1e-14); with the bound at 0 every one of REFINEMENT_STEPS steps is taken,
    and the refined free-dof solution equals the unrefined one to 1e-10 (max norm, relative
    to its largest entry)."""
    _, problem, model, load_at = loaded("disk_compression", "pardiso", 3e-3)
    params = forming.settings(problem)
    solver.advance(model, 0.0, 0.05, load_at, params, solver.Stats())
    _, K, _ = model.evaluate(model.u, load_at(0.05))
    rhs = np.random.default_rng(3).standard_normal(model.ndof)
    pattern = model._pattern
    pattern.solve(K.data, rhs)  # the PARDISO object now exists
    calls = []
    plain_solve = pattern._pardiso.solve
    monkeypatch.setattr(pattern._pardiso, "solve", lambda b: calls.append(1) or plain_solve(b))
    x_default = pattern.solve(K.data, rhs)
    assert len(calls) == 1
    calls.clear()
    monkeypatch.setattr(linear, "REFINE_ABOVE", 0.0)
    x_refined = pattern.solve(K.data, rhs)
    assert len(calls) == 1 + linear.REFINEMENT_STEPS
    assert np.abs(x_refined - x_default).max() <= 1e-10 * np.abs(x_default).max()
