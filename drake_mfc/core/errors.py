"""Typed exceptions. Library code raises these; only the CLI turns them into
a message and an exit code."""
import contextlib


class DrakeMfcError(Exception):
    """Base class of every error drake_mfc raises on purpose."""


class ConfigError(DrakeMfcError, ValueError):
    """A scenario or option has a bad value. The message names the field,
    the value given and what is allowed."""

    def __init__(self, field: str, value, allowed: str, file: str | None = None):
        self.field, self.value, self.allowed, self.file = field, value, allowed, file
        super().__init__(f"{file + ': ' if file else ''}{field}: got {value!r}; allowed: {allowed}")


@contextlib.contextmanager
def naming_file(path):
    """A :class:`ConfigError` raised inside names ``path`` too (the file and the key)."""
    try:
        yield
    except ConfigError as e:
        if e.file is not None:
            raise
        raise ConfigError(e.field, e.value, e.allowed, file=str(path)) from None


class PolicyError(DrakeMfcError, ValueError):
    """A policy or controller does not fit the scenario, or cannot be loaded."""


class ResamplingError(DrakeMfcError, RuntimeError):
    """Initial positions with the requested minimum distance could not be found."""


class PlanError(DrakeMfcError, ValueError):
    """A flight plan failed its checks or cannot be made; ``report`` lists every
    violation (which drone or pair, when, by how much)."""

    def __init__(self, message: str, report: list[str] | None = None):
        self.report = list(report or [])
        super().__init__(message + ("".join(f"\n  - {r}" for r in self.report) if self.report else ""))


class UploadError(DrakeMfcError, RuntimeError):
    """An upload failed for one or more drones; ``failures`` maps each failed
    drone to why. No drone was told to take off."""

    def __init__(self, message: str, failures: dict[str, str] | None = None):
        self.failures = dict(failures or {})
        super().__init__(message + "".join(f"\n  - {k}: {v}" for k, v in self.failures.items()))
