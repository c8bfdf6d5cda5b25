"""gmsh meshing off the main thread (a harness may run the FEM reference in a worker thread)."""

import threading

import numpy as np

import fem_reference
from verification.case import load_case


def test_mesh_in_a_worker_thread_equals_the_main_thread_mesh():
    """gmsh is initialised without its SIGINT handler (signal.signal raises outside the main
    thread): meshing in a thread completes and gives the main thread's mesh (node positions
    equal to 0 in the max norm, same connectivity)."""
    problem = load_case("disk_compression", ["fem.mesh_size=4e-3"]).problem()
    main = fem_reference.mesh(problem)
    result, errors = {}, []

    def work():
        try:
            result["mesh"] = fem_reference.mesh(problem)
        except Exception as exc:  # reported below, with its type
            errors.append(repr(exc))

    t = threading.Thread(target=work)
    t.start()
    t.join(60)
    assert not errors, errors
    other = result["mesh"]
    assert np.array_equal(other.t, main.t)
    assert np.abs(other.doflocs - main.doflocs).max() == 0.0


def test_a_gmsh_generation_that_does_not_end_is_stopped_with_an_error():
    """gmsh has no interrupt: a generation that never returns (seen on a remesh of the
    1.5 mm forging) would hang the run. It runs in a child process that is killed after the
    limit, and the caller gets a RuntimeError (a remesh then tries its next algorithm)."""
    import time

    import pytest

    from fem_reference import meshing

    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])

    def stalling_size(x):
        time.sleep(0.05)  # gmsh asks for sizes thousands of times: never finishes in time
        return np.full(len(x), 0.01)

    boundary = meshing.resample_outline(square, lambda x: np.full(len(x), 0.25))
    started = time.perf_counter()
    with pytest.raises(RuntimeError, match="did not finish meshing"):
        meshing._generate_with_timeout(boundary, np.full(len(boundary), 0.25), stalling_size,
                                       6, timeout=1.0)
    assert time.perf_counter() - started < 10.0
    # the normal path still returns a mesh
    mesh = meshing.mesh_outline(square, lambda x: np.full(len(x), 0.25))
    assert mesh.t.shape[1] > 10
