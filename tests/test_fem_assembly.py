"""FEM reference, assembled: patch test and the tangent against finite differences."""

import copy
import os

import numpy as np
import pytest

from fem_reference import forming, solver
from fem_reference.model import Loads
from verification.case import load_case


def compression(overrides=(), friction=0.0, yield_stress=None):
    case = load_case("homogeneous_compression", ["fem.mesh_size=4e-3", *overrides])
    problem = case.problem()
    problem["contact"]["friction"] = friction
    if yield_stress is not None:
        problem["workpiece"]["material"]["yield_stress"] = yield_stress
        problem["workpiece"]["material"]["hardening"] = "none"
    return problem


def driven(problem):
    model = forming.build_model(problem)
    h0, vc = problem["loading"]["h0"], problem["loading"]["closing_speed"]
    vel = {d["name"]: np.asarray(d["velocity"]) for d in problem["dies"]}

    def load_at(r):
        return Loads(die_displacement={k: v * r * h0 / vc for k, v in vel.items()})

    return model, load_at


@pytest.mark.parametrize("fbar", [True, False])
def test_patch_uniform_strain_is_reproduced(fbar):
    """A homogeneous finite strain (elastic-plastic, with shear) on an unstructured curved-free
    P2 mesh: interior-node residual / max boundary-node force <= 1e-10 (max norm), and every
    quadrature point carries the same stress to 1e-10 relative."""
    model, _ = driven(compression())
    model.contact = None
    model.fbar = fbar
    Fh = np.array([[1.004, 0.0015], [0.0007, 0.993]])
    u = ((Fh - np.eye(2)) @ model.X.T).T.ravel()
    R, _, out = model.evaluate(u, Loads())
    r = np.abs(R.reshape(-1, 2))
    interior = np.setdiff1d(np.arange(model.nn), model.boundary_nodes)
    assert out["dgamma"].min() > 0  # plastic everywhere
    assert r[interior].max() <= 1e-10 * r[model.boundary_nodes].max()
    tau = out["tau"]
    assert np.abs(tau - tau[0, 0]).max() <= 1e-10 * np.abs(tau).max()


def fd_error(model, u, loads, rng, eps):
    R, K, _ = model.evaluate(u, loads)
    v = rng.standard_normal(model.ndof)
    v[model.fixed] = 0.0
    Rp, _, _ = model.evaluate(u + eps * v, loads, tangent=False)
    Rm, _, _ = model.evaluate(u - eps * v, loads, tangent=False)
    fd = (Rp - Rm) / (2 * eps)
    kv = K @ v
    return np.linalg.norm(fd - kv) / np.linalg.norm(kv)


def mid_increment_state(problem, r0, r1, fraction=0.6):
    """Committed at reduction r0, then a displacement part-way to the solution at r1: every
    plastic point is loading, contact is active, nothing sits on a kink."""
    model, load_at = driven(problem)
    stats = solver.Stats()
    params = forming.settings(problem)
    solver.advance(model, 0.0, r0, load_at, params, stats)
    ahead = copy.deepcopy(model)
    solver.advance(ahead, r0, r1, load_at, params, stats)
    u = model.u + fraction * (ahead.u - model.u)
    return model, u, load_at(r1)


@pytest.mark.parametrize("label, yield_stress, friction", [
    ("elastic", 1e12, 0.0), ("plastic", None, 0.0), ("plastic+friction", None, 0.3)])
def test_tangent_matches_finite_differences(label, yield_stress, friction):
    """|K v - (R(u + e v) - R(u - e v)) / 2e| / |K v| <= 1e-6 (2-norm), random v, at a state
    part-way through an increment (contact on, plastic loading, friction when asked)."""
    problem = compression(friction=friction, yield_stress=yield_stress)
    # with friction: the converged end of the increment, where points both stick and slip
    model, u, loads = mid_increment_state(problem, 0.02, 0.025, 1.0 if friction else 0.6)
    _, _, out = model.evaluate(u, loads)
    c = out["contact"]
    assert c["active"].sum() > 0
    if yield_stress is None:
        assert (out["dgamma"] > 0).mean() > 0.5
    else:
        assert out["dgamma"].max() == 0.0
    if friction:
        stick, slide = c["stick"].sum(), (c["active"] & ~c["stick"]).sum()
        assert stick > 0 and slide > 0, (stick, slide)
    err = fd_error(model, u, loads, np.random.default_rng(4), 1e-9 * problem["loading"]["h0"])
    assert err <= 1e-6, err


@pytest.mark.parametrize("law", ["swift", "linear", "none"])
@pytest.mark.parametrize("fbar", [True, False])
def test_chain_rule_tangent_equals_complex_steps_through_the_whole_chain(fbar, law):
    """dP/dF and dP/dJ_bar of first_piola_tangent (the compiled kernel: material derivative
    in closed form, kinematics by the chain rule) against complex steps through all of the
    vectorised first_piola, at random elastic-plastic states (each hardening law, rotated,
    sheared, committed F_bar and be): equal to 1e-10 of the largest entry; the stress and
    the updated state of the kernel equal first_piola's to 1e-12."""
    from fem_reference import model as fm

    rng = np.random.default_rng(7)
    material = dict(compression()["workpiece"]["material"])
    if law != "swift":
        material.update(hardening=law, hardening_modulus=5e8)
    ne, nq = 40, 6
    state = fm.State.initial(ne, nq)
    Fn = np.eye(2) + 0.05 * rng.standard_normal((ne, nq, 2, 2))
    state.fbar_inv = fm.inv2(Fn)[0]
    Fe = np.eye(2) + 3e-4 * rng.standard_normal((ne, nq, 2, 2))  # elastic strains ~ yield
    bn = Fe @ np.swapaxes(Fe, -1, -2)
    state.be = np.stack([bn[..., 0, 0], bn[..., 1, 1], bn[..., 0, 1],
                         rng.uniform(0.9995, 1.0005, (ne, nq))], axis=-1)
    state.eqps = rng.uniform(0.0, 0.05, (ne, nq))
    # increments from 1e-5 (elastic) to 3e-3 (plastic) of the committed F_bar
    scale = 10.0 ** rng.uniform(-5, -2.5, (ne, nq, 1, 1))
    F = (np.eye(2) + scale * rng.standard_normal((ne, nq, 2, 2))) @ Fn
    J = F[..., 0, 0] * F[..., 1, 1] - F[..., 0, 1] * F[..., 1, 0]
    jbar = J * rng.uniform(1 - 1e-4, 1 + 1e-4, J.shape)  # any J_bar: the function is pointwise
    P, L, Nj, out = fm.first_piola_tangent(material, F, jbar, state, fbar)
    assert 0.1 < (out["dgamma"] > 0).mean() < 0.9  # both plastic and elastic points
    Fc = np.broadcast_to(F, (5,) + F.shape).astype(complex)
    jc = np.broadcast_to(jbar, (5,) + J.shape).astype(complex)
    for d in range(4):
        Fc[d, ..., d // 2, d % 2] += 1j * fm.CSTEP
    jc[4] += 1j * fm.CSTEP
    Pc, _ = fm.first_piola(material, Fc, jc, state, fbar)
    L0 = np.moveaxis(Pc[:4].imag / fm.CSTEP, 0, -1).reshape(L.shape)
    N0 = Pc[4].imag / fm.CSTEP
    assert np.abs(P - Pc[0].real).max() <= 1e-10 * np.abs(P).max()
    P_r, out_r = fm.first_piola(material, F, jbar, state, fbar)
    assert np.abs(P - P_r).max() <= 1e-12 * np.abs(P).max()
    for key in ("tau", "be", "eqps", "dgamma"):
        assert np.abs(out[key] - out_r[key]).max() <= 1e-12 * max(np.abs(out_r[key]).max(),
                                                                 1e-300), key
    assert np.abs(L - L0).max() <= 1e-10 * np.abs(L0).max()
    assert np.abs(Nj - N0).max() <= 1e-10 * np.abs(L0).max()
    if fbar:
        assert np.abs(N0).max() > 1e-3 * np.abs(L0).max()  # the J_bar coupling is there


@pytest.mark.parametrize("tangent", [True, False])
def test_singular_trial_state_is_an_inverted_element_not_a_crash(tangent):
    """A trial configuration with J > 0 but stretches of 1e9 and 1e-9 (a far line-search
    point) makes the trial be singular to round-off, where its logarithm divides by zero:
    the kernel reports the element as inverted (what the line search halves on and Newton
    cuts back on) instead of raising ZeroDivisionError from the compiled code. The 1 mm
    forging run stopped at 51 % on that error."""
    from fem_reference import model as fm

    material = dict(compression()["workpiece"]["material"])
    ne, nq = 3, 6
    state = fm.State.initial(ne, nq)
    F = np.broadcast_to(np.eye(2), (ne, nq, 2, 2)).copy()
    F[1, 4] = [[1e9, 0.0], [0.0, 1e-9]]
    J = F[..., 0, 0] * F[..., 1, 1]
    with pytest.raises(fm.Inverted) as info:
        fm.piola_compiled(material, F, J, state, False, tangent)
    assert info.value.element == 1
    F[1, 4] = [[1.5, 0.2], [0.0, 0.8]]  # strongly strained but admissible: evaluated
    fm.piola_compiled(material, F, F[..., 0, 0] * F[..., 1, 1], state, False, tangent)


def test_residual_without_trial_state_is_the_same_residual():
    """A line-search trial asks for the residual alone (trial_state=False: no exponential map
    back to be, no state arrays): at a plastic, contacting state it is bitwise the residual
    of the full evaluation (max-norm difference 0), and its `out` carries no trial state
    that a commit could take for the real one."""
    model, u, loads = mid_increment_state(compression(), 0.02, 0.025)
    R, _, out = model.evaluate(u, loads, tangent=False)
    assert (out["dgamma"] > 0).any() and out["contact"]["active"].any()
    R_alone, _, out_alone = model.evaluate(u, loads, tangent=False, trial_state=False)
    assert np.array_equal(R, R_alone)
    assert not {"be", "eqps", "tau", "Fb", "dgamma"} & set(out_alone)


THREADED_CHECK = """
import numpy as np
from tests.test_fem_assembly import compression, mid_increment_state

model, u, loads = mid_increment_state(compression(["fem.mesh_size=2e-3"]), 0.02, 0.025)
results = []
for threads in (1, 2):
    model.threads = threads
    R, K, out = model.evaluate(u, loads)
    results.append((R, K.data, out["tau"], out["eqps"]))
assert (results[0][3] > 0).any()
for one, two in zip(*results):
    assert np.array_equal(one, two)
print("equal")
"""


def test_threaded_passes_give_the_same_numbers_as_one_thread():
    """The compiled element passes run on numba's threads, every point and element by one
    thread: residual, tangent and trial state at a plastic, contacting state of the
    compression are bitwise those of one thread (max-norm difference 0). Run in a process
    with NUMBA_NUM_THREADS=2, so that two threads exist on any machine."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, NUMBA_NUM_THREADS="2")
    env.pop("FEM_NUM_THREADS", None)
    done = subprocess.run([sys.executable, "-c", THREADED_CHECK], cwd=root, env=env,
                          capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == "equal", done.stderr[-2000:]


def test_kernel_status_names_the_first_inadmissible_point_across_chunks():
    """With points spread over several threaded chunks, the kernel still reports the first
    inadmissible point in point order (the element Newton's message names), whichever
    chunk finishes first."""
    from fem_reference import model as fm

    material = dict(compression()["workpiece"]["material"])
    ne, nq = 1000, 6  # 6000 points: 24 chunks
    state = fm.State.initial(ne, nq)
    F = np.broadcast_to(np.eye(2), (ne, nq, 2, 2)).copy()
    for e in (950, 400, 700):
        F[e, 2] = [[1e9, 0.0], [0.0, 1e-9]]
    J = F[..., 0, 0] * F[..., 1, 1]
    with pytest.raises(fm.Inverted) as info:
        fm.piola_compiled(material, F, J, state, False, True)
    assert info.value.element == 400


def test_fem_threads_follow_the_environment(monkeypatch):
    """FEM_NUM_THREADS sets the thread count (capped at numba's); unset, small meshes run on
    one thread and large ones on numba's count."""
    import numba

    from fem_reference.model import PARALLEL_FROM, choose_threads

    top = numba.config.NUMBA_NUM_THREADS
    monkeypatch.setenv("FEM_NUM_THREADS", "1")
    assert choose_threads(10 * PARALLEL_FROM) == 1
    monkeypatch.setenv("FEM_NUM_THREADS", str(top + 5))
    assert choose_threads(10) == top
    monkeypatch.delenv("FEM_NUM_THREADS")
    assert choose_threads(PARALLEL_FROM - 1) == 1
    assert choose_threads(PARALLEL_FROM) == top
