"""The project's own error types.

Every user-facing error raised by adaptdrive is an :class:`AdaptdriveError`. The CLI turns
:class:`UserError` (and its subclasses) into a one-paragraph message and exit code 2, never a
traceback. Internal bugs stay ordinary exceptions.
"""

from __future__ import annotations

from typing import Any


class AdaptdriveError(Exception):
    """Base class of every error adaptdrive raises on purpose."""


class UserError(AdaptdriveError):
    """Something the user can fix: bad input, a missing file, CLI misuse (exit code 2)."""


class ConfigError(UserError):
    """A config or task-file value is wrong.

    The message names the file, the key path, the value and what is allowed, e.g.::

        urban.yaml: tasks.seen[2].weather.preset = 'snowy': must be one of clear, rain, fog, night
    """

    def __init__(
        self,
        path: str,
        value: Any = None,
        allowed: str = "",
        *,
        file: str | None = None,
        message: str | None = None,
    ) -> None:
        self.file = file
        self.path = path
        self.value = value
        self.allowed = allowed
        self.message = message
        super().__init__(self._format())

    def _format(self) -> str:
        where = f"{self.file}: " if self.file else ""
        if self.message:
            return f"{where}{self.path}: {self.message}"
        return f"{where}{self.path} = {self.value!r}: {self.allowed}"

    def __reduce__(self) -> tuple:
        # Rebuild from the fields so the error survives pickling (worker processes, Ray actors).
        return (_rebuild_config_error, (self.path, self.value, self.allowed, self.file, self.message))

    def with_file(self, file: str) -> "ConfigError":
        """Return the same error with the file it came from filled in."""
        return ConfigError(self.path, self.value, self.allowed, file=file, message=self.message)


def _rebuild_config_error(path: str, value: Any, allowed: str, file: str | None, message: str | None) -> ConfigError:
    return ConfigError(path, value, allowed, file=file, message=message)


class BackendUnavailable(UserError):
    """A simulator backend cannot be used here (package missing, server not answering)."""


class WorkerError(AdaptdriveError):
    """A rollout worker crashed or hung more often than the configured number of retries."""


class NonFiniteError(UserError):
    """Losses or gradients stayed NaN/inf over several updates (each rejected, step sizes halved).

    A user-facing stop (exit code 2): the message names the step sizes to lower.
    """
