"""The testbed's exception types.

Everything the user can cause (a bad file, a bad flag, a bad value) raises a
:class:`TestbedError` subclass whose message is one self-contained line; the CLI prints
that line and exits with code 2, without a traceback.
"""

from __future__ import annotations

from typing import Any


class TestbedError(Exception):
    """Base class for errors caused by user input; ``str(err)`` is a one-line message."""

    __test__ = False  # not a pytest test class despite the name


class ConfigError(TestbedError, ValueError):
    """A configuration or scenario value is missing, malformed or out of range.

    Args:
        source: the file (or other origin) the value came from.
        field: dotted path of the offending field, e.g. ``world.speed_bumps[0].height_m``.
        message: what is wrong, e.g. ``"must be > 0"``.
        value: the offending value (omitted from the message when ``_MISSING``).
    """

    def __init__(self, source: str, field: str, message: str, value: Any = ...) -> None:
        self.source = source
        self.field = field
        self.value = value
        self.reason = message
        where = f"{source}: " if source else ""
        what = f"{field}" if field else "(file)"
        shown = "" if value is ... else f" (got {value!r})"
        super().__init__(f"{where}{what}: {message}{shown}")


class SimulationError(TestbedError):
    """The physics produced an invalid state (NaN or inf), or was driven out of its contract."""


class LogError(TestbedError):
    """A log file cannot be written, read or decoded."""
