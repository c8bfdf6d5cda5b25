"""Test session setup: the tests that import `sph` or `fem_reference` directly share the
project's numba cache with `python -m verification` (NUMBA_CACHE_DIR is respected)."""

import verification  # noqa: F401  (sets NUMBA_CACHE_DIR before anything imports numba)
