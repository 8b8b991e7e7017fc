"""Small file-system helpers shared by every stage: atomic writes and TOML loading."""

from __future__ import annotations

import os
import threading
import tomllib
from pathlib import Path

from skyfix.errors import ConfigError

__all__ = ["atomic_write_bytes", "fsync_dir", "load_toml"]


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
    except OSError as exc:
        raise ConfigError(path, None, f"a readable file ({exc.strerror})") from None
