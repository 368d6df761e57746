"""Atomic file output: write to a temporary file in the target directory, then rename.

A failed or interrupted run therefore never leaves a half-written file behind, and an existing file is
replaced only by a complete new one.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

from ._errors import ConfigError

__all__ = [
    "atomic_path", "atomic_write_bytes", "atomic_write_text", "atomic_write_with", "check_parent", "check_writable",
]


def check_parent(path: str | os.PathLike[str]) -> Path:
    """Return ``path`` as a Path after checking that the directory it would be created in exists and is writable.

    Raises
    ------
    ConfigError
        If the parent directory does not exist or is not writable.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"Cannot write `{path}`: directory `{parent}` does not exist; create it first.")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"Cannot write `{path}`: directory `{parent}` is not writable.")
    return path


def check_writable(path: str | os.PathLike[str]) -> Path:
    """Return ``path`` as a Path after checking that its directory exists and is writable.

    Raises
    ------
    ConfigError
        If the parent directory does not exist, is not a directory, or is not writable.
    """
    path = check_parent(path)
    if path.is_dir():
        raise ConfigError(f"Cannot write `{path}`: it is a directory; give a file name.")
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it to ``path``, on error delete it.

    ``suffix`` is kept on the temporary name for writers that look at the extension (numpy adds
    ``.npz`` otherwise, OpenCV picks the codec by it).
    """
    path = check_writable(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp creates the file private (0600); give the result the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and return the path."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically and return the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_with(path: str | os.PathLike[str], writer: Callable[[IO[bytes]], None]) -> Path:
    """Call ``writer`` on an in-memory buffer and write its bytes to ``path`` atomically."""
    buf = io.BytesIO()
    writer(buf)
    return atomic_write_bytes(path, buf.getvalue())
