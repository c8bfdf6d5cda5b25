"""`verify`: run both solvers on each case and compare (filled in by the harness issue)."""

from __future__ import annotations

import sys


def verify(cases, quick: bool = False, sets=()) -> int:
    print("verify: the comparison harness is not built yet (issue 7); "
          "use `python -m verification run CASE --solver sph|fem`", file=sys.stderr)
    return 1
