"""The two exceptions of the solver contract (docs/contracts.md)."""

from __future__ import annotations


class InputError(ValueError):
    """A `[sph]` (or die) value the solver cannot run; `key` names it, e.g. "sph.time_step"."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


class PhysicalFailure(RuntimeError):
    """The run went unstable or penetrated: the message names step, time, particle, quantity."""
