"""The one exception root of the project.

Every error meant for a user derives from :class:`FleetError` and says where it comes from
(file, field) and why, so that the CLI can print one line and exit with code 2.
"""

from __future__ import annotations


class FleetError(Exception):
    """Root of every error this project raises on purpose."""

    def __init__(self, reason: str, *, file: str | None = None, field: str | None = None) -> None:
        self.reason = reason
        self.file = file
        self.field = field
        super().__init__(self.one_line())

    def one_line(self) -> str:
        """``file: field: reason``, leaving out the parts that are unknown."""
        parts = [p for p in (self.file, self.field) if p]
        return ": ".join([*parts, self.reason])


class ConfigError(FleetError):
    """A configuration or scenario file (or a ``--set`` override) is invalid."""


class MapError(FleetError):
    """A map file is missing, malformed or inconsistent."""


class DecodeError(FleetError):
    """A wire message failed validation. Adapters count these and drop the message."""


class DesignError(FleetError):
    """The offline controller design is infeasible for the given parameters."""


class LogError(FleetError):
    """An MCAP log is unreadable, truncated or not a fleet log."""


class MissingExtraError(FleetError):
    """A command needs an optional part of the install (a pyproject extra) that is absent."""
