"""Errors a user can cause and fix; the CLI prints them without a traceback."""


class UserError(Exception):
    """A mistake in input (config, CLI, file) that the user can correct."""


class ConfigError(UserError):
    """An invalid configuration field: names the field and the reason."""

    def __init__(self, field: str, reason: str):
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


def positive(name: str, value: float, allow_zero: bool = False) -> None:
    """Raise ConfigError(name) unless ``value`` is finite and > 0 (>= 0 with ``allow_zero``)."""
    import math

    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(name, f"must be {'>= 0' if allow_zero else '> 0'}, got {value}")


def positive_all(name: str, values, allow_zero: bool = False) -> None:
    for i, v in enumerate(values):
        positive(f"{name}[{i}]", v, allow_zero)
