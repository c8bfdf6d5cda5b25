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
