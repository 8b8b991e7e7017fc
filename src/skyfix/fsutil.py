"""Small file-system helpers shared by every stage: atomic writes and TOML loading."""

from __future__ import annotations

import os
import threading
import tomllib
from pathlib import Path

from skyfix.errors import ConfigError, DataError

__all__ = ["atomic_write_bytes", "fsync_dir", "load_toml", "ensure_output_dir",
           "ensure_output_file", "check_csv_rows", "blocking_file"]


def fsync_dir(path: Path) -> None:
    """fsync a folder, so that a rename inside it survives a power cut (no-op where the OS
    cannot open folders, e.g. Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: temporary name, fsync, rename, fsync folder.

    The temporary name is unique per process and thread, so concurrent writers of the same
    file never share one; the last rename wins and no reader ever sees a partial file.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def load_toml(path: str | Path) -> dict:
    """Parse a TOML file; a missing file or a syntax error is a ConfigError naming the file."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(path, None, "an existing TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, None, f"valid TOML ({exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, None, f"a UTF-8 text TOML file (byte {exc.start} is not "
                                      "UTF-8: is this a binary file?)") from None
    except OSError as exc:
        raise ConfigError(path, None, f"a readable file ({exc.strerror})") from None


def blocking_file(path: Path) -> Path | None:
    """The first existing non-folder among ``path`` and its parents, or None."""
    for p in (path, *path.parents):
        if p.exists():
            return None if p.is_dir() else p
    return None


def ensure_output_dir(path: str | Path, key: str = "-o") -> Path:
    """Create the output folder ``path`` (and its parents) or raise a ConfigError.

    The error names the option ``key`` (e.g. ``-o``), the path, and why it cannot be a
    folder (a file is in the way, permission denied), so that a run fails before any
    work instead of with a traceback at its first write.
    """
    path = Path(path)
    blocker = blocking_file(path)
    if blocker is not None:
        why = "it is a file" if blocker == path else f"{blocker} is a file"
        raise ConfigError(None, key, f"a folder ({why})", str(path))
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(None, key, f"a folder that can be created "
                                     f"({exc.strerror})", str(path)) from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(None, key, "a writable folder (permission denied)", str(path))
    return path


def ensure_output_file(path: str | Path, key: str = "-o") -> Path:
    """Check that ``path`` can be written as a file (creating its folder) or raise a
    ConfigError naming the option ``key`` and the path."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(None, key, "an output file path (it is a folder)", str(path))
    blocker = blocking_file(path.parent)
    if blocker is not None:
        raise ConfigError(None, key, f"an output file in a folder ({blocker} is a file)",
                          str(path))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(None, key, f"an output file whose folder can be created "
                                     f"({exc.strerror})", str(path)) from None
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(None, key, "a writable output file (permission denied)", str(path))
    return path


def check_csv_rows(path: str | Path) -> None:
    """Raise a DataError naming the line if a CSV row has a different number of fields
    than its header (pandas fills short rows with NaN silently). Blank lines are skipped."""
    import csv

    path = Path(path)
    try:
        with path.open("r", encoding="utf-8", newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                return
            n = len(header)
            for row in reader:
                if row and len(row) != n:
                    cols = ",".join(header) if n <= 6 else f"{header[0]},...,{header[-1]}"
                    text = ",".join(row)
                    text = text if len(text) <= 80 else text[:77] + "..."
                    raise DataError(path, f"expected {n} fields as in the header ({cols}), "
                                          f"got {len(row)}: {text!r}", line=reader.line_num)
    except UnicodeDecodeError as exc:
        raise DataError(path, f"not UTF-8 text (byte {exc.start}): expected a CSV table") from None
    except csv.Error as exc:
        raise DataError(path, f"not a readable CSV ({exc})") from None
