"""The project's exception types (imports nothing from the package, so every module can use it).

Every error the core raises on bad input is a :class:`CslposeError` whose message names the file,
the entry and what is wrong, so that the CLI can print it as one line and exit non-zero.
"""

from __future__ import annotations

from os import PathLike


class CslposeError(Exception):
    """Base class: ``str(err)`` is ``"<path>: <entry>: <message>"`` (parts omitted when unknown)."""

    def __init__(self, message: str, *, path: str | PathLike | None = None, entry: str | None = None):
        self.message = message
        self.path = None if path is None else str(path)
        self.entry = entry
        super().__init__(str(self))

    def __str__(self) -> str:
        parts = [p for p in (self.path, self.entry) if p]
        return ": ".join([*parts, self.message])


class FormatError(CslposeError):
    """A file is missing, unreadable, or does not follow its format (BOP JSON/CSV, PLY, NPZ, YAML)."""


class SymmetryError(CslposeError):
    """A symmetry annotation is invalid (not a rotation, not a group, inconsistent axis)."""


class GeometryError(CslposeError):
    """Geometric input is degenerate or invalid (too few points, collinear, NaN, bad K)."""


class ConfigError(CslposeError):
    """A configuration key or value is invalid."""


class WriteError(CslposeError):
    """An output could not be written (disk full, permissions, I/O error); outputs written before
    stay intact, so rerunning the same command resumes."""


class BusyError(CslposeError):
    """Another process holds the lock of the output this one would write."""
