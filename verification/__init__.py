"""Verification harness of the SPH / FEM workbench: case files, runs, metrics and reports."""

import os
from pathlib import Path


def default_numba_cache() -> Path:
    """The project's numba cache under the user's cache folder, shared by every entry point
    (`python -m verification`, make, pytest) so kernels compile once per machine."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "sph-fem-workbench" / "numba"


def use_project_numba_cache() -> None:
    """Point numba at the project's cache unless NUMBA_CACHE_DIR is set; numba reads it once,
    when first imported, so this runs before any solver module loads."""
    if not os.environ.get("NUMBA_CACHE_DIR"):
        os.environ["NUMBA_CACHE_DIR"] = str(default_numba_cache())


use_project_numba_cache()
