"""Typed exceptions. Library code raises these; only the CLI turns them into
a message and an exit code."""


class DrakeMfcError(Exception):
    """Base class of every error drake_mfc raises on purpose."""


class ConfigError(DrakeMfcError, ValueError):
    """A scenario or option has a bad value. The message names the field,
    the value given and what is allowed."""

    def __init__(self, field: str, value, allowed: str):
        self.field, self.value, self.allowed = field, value, allowed
        super().__init__(f"{field}: got {value!r}; allowed: {allowed}")


class PolicyError(DrakeMfcError, ValueError):
    """A policy or controller does not fit the scenario, or cannot be loaded."""


class ResamplingError(DrakeMfcError, RuntimeError):
    """Initial positions with the requested minimum distance could not be found."""
