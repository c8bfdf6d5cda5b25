"""The two exceptions the harness understands (docs/contracts.md)."""


class InputError(ValueError):
    """A bad [fem] (or unsupported case) value: ``.key`` names it, ``.message`` says why."""

    def __init__(self, key: str, message: str):
        self.key, self.message = key, message
        super().__init__(f"{key}: {message}")


class PhysicalFailure(RuntimeError):
    """The run cannot go on: Newton failed after the last cutback, an element inverted, or
    the die penetrated too far. The message names increment, reduction, element, quantity."""
