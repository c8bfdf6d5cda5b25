"""Test session setup: the tests that import `sph` or `fem_reference` directly share the
project's numba cache with `python -m verification` (NUMBA_CACHE_DIR is respected)."""

import os

from hypothesis import settings

import verification  # noqa: F401  (sets NUMBA_CACHE_DIR before anything imports numba)

# CI replays the same examples on every run, so a landing is not decided by the draw; a
# developer's run draws new ones and finds what the fixed set would miss.
settings.register_profile("ci", derandomize=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
