"""The exact answers live in `verification.exact` (the reports use them too); re-exported so
tests can `from exact import homogeneous_compression`."""

from verification.exact import homogeneous_compression, radial_return, yield_stress  # noqa: F401
