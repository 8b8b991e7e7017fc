"""Error hierarchy for skyfix.

Every error a user can cause (bad config, bad file, bad argument) is a :class:`SkyfixError`.
The CLI prints its message and exits non-zero without a traceback. Messages name the file,
the key or line, what was expected and what was found.
"""

from __future__ import annotations

from pathlib import Path


class SkyfixError(Exception):
    """Base class of errors caused by user input or data (not by bugs)."""


class ConfigError(SkyfixError, ValueError):
    """A configuration file (TOML) is missing a key or has a bad value.

    Parameters
    ----------
    file : path of the file, or None
    key : the key (dotted path, e.g. ``sites[1].lat_deg``), or None
    expected : what was expected, in words
    got : what was found (repr'd in the message)
    """

    def __init__(self, file: str | Path | None, key: str | None, expected: str, got: object = ...):
        self.file = str(file) if file is not None else None
        self.key = key
        self.expected = expected
        self.got = got
        if self.file is None:
            where = f"'{key}'" if key else "configuration"
        else:
            where = self.file + (f": key '{key}'" if key else "")
        msg = f"{where}: expected {expected}"
        if got is not ...:
            msg += f", got {got!r}"
        super().__init__(msg)


class DataError(SkyfixError, ValueError):
    """A data file (CSV, video, Parquet) is malformed.

    Parameters
    ----------
    file : path of the file, or None
    message : what is wrong, including what was expected
    line : 1-based line (or frame) number where it went wrong, or None
    """

    def __init__(self, file: str | Path | None, message: str, line: int | None = None):
        self.file = str(file) if file is not None else None
        self.line = line
        where = self.file or "<data>"
        if line is not None:
            where += f", line {line}"
        super().__init__(f"{where}: {message}")


class VideoError(DataError):
    """A video cannot be opened or decoded; ``line`` is the frame index where it failed."""

    def __init__(self, file: str | Path | None, message: str, frame: int | None = None):
        self.frame = frame
        DataError.__init__(self, file, message if frame is None else f"frame {frame}: {message}")


class GeometryError(SkyfixError, ValueError):
    """Inputs to a geometric function have the wrong shape or are not finite."""
