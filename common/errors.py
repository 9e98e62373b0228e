"""Errors a user can cause and fix; the CLI prints them without a traceback."""


class UserError(Exception):
    """A mistake in input (config, CLI, file) that the user can correct."""


class ConfigError(UserError):
    """An invalid configuration field: names the field and the reason."""

    def __init__(self, field: str, reason: str):
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")
