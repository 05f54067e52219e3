"""Exceptions owned by saar-mj.

Every error that reaches the command line is one of these; the CLI prints ``str(err)`` in one or
two lines and exits with :attr:`SaarError.exit_status`.
"""

from __future__ import annotations

from pathlib import Path


class SaarError(Exception):
    """Base class of all saar-mj errors."""

    exit_status = 1


class InputError(SaarError):
    """Bad input: a scene file, a command-line option or an output location (exit status 2)."""

    exit_status = 2


class EngineError(SaarError):
    """The installed physics engine does not behave as the check needs (exit status 1)."""


class SceneError(InputError):
    """A scene file is malformed; names the file and the offending field."""

    def __init__(self, path: str | Path | None, field: str, message: str):
        self.path = None if path is None else Path(path)
        self.field = field
        self.message = message
        where = f"{self.path}: " if self.path is not None else ""
        super().__init__(f"{where}field '{field}': {message}")
