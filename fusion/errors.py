"""Errors that reach the user as one line and a non-zero exit code.

Every error about input data names the file, the line (1-based, the header is line 1) and the field, so a
user can open the file at the right place. The CLI turns these into ``path:line: field 'x': message`` and
exit code 1; it never shows a traceback for them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True, slots=True)
class Issue:
    """One problem found in an input file."""

    path: str
    line: int | None
    field: str | None
    message: str

    def __str__(self) -> str:
        where = self.path if self.line is None else f"{self.path}:{self.line}"
        what = f"field '{self.field}': " if self.field else ""
        return f"{where}: {what}{self.message}"


class FusionError(Exception):
    """Base class of the errors the CLI reports without a traceback."""


class DataError(FusionError):
    """Input data is malformed, missing or impossible. Holds one or more :class:`Issue`."""

    def __init__(self, issues: Issue | list[Issue]):
        self.issues: list[Issue] = [issues] if isinstance(issues, Issue) else list(issues)
        if not self.issues:
            raise ValueError("DataError needs at least one issue")
        super().__init__("\n".join(str(i) for i in self.issues))

    @classmethod
    def at(cls, path: str | Path, line: int | None, field: str | None, message: str) -> DataError:
        return cls(Issue(str(path), line, field, message))


class ConfigError(FusionError):
    """A configuration file or option is invalid."""


class EstimatorError(FusionError):
    """An estimator failed in a way it could not recover from."""
