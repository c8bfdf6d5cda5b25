"""Independent single-threaded runs of a slow test, side by side in processes of their own."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor


def side_by_side(calls: dict) -> dict:
    """{name: (function, args)} -> {name: function(*args)}, each call in its own process.
    Spawned, not forked: the parent may hold numba's thread pool. The functions must be
    importable (module level)."""
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=len(calls), mp_context=context) as pool:
        futures = {name: pool.submit(function, *args) for name, (function, args) in calls.items()}
        return {name: future.result() for name, future in futures.items()}
