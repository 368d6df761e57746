"""Safe file output: checked before any work, written to a temporary file in the target directory, then renamed.

A failed or interrupted run therefore never leaves a half-written file behind, and an existing file is
replaced only by a complete new one. Replacing keeps what the user set up: an output that is a symbolic
link is written through to the file it points at (the link stays a link), and an existing file keeps its
permission bits. :func:`check_output` refuses an output that is one of the command's inputs (the same
file by resolved path or inode) or that has the wrong extension, so a command fails before it writes.
"""

from __future__ import annotations

import contextlib
import io
import os
import stat
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO

from ._errors import ConfigError

__all__ = [
    "atomic_path", "atomic_write_bytes", "atomic_write_text", "atomic_write_with", "check_output", "check_parent",
    "check_writable", "same_file",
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


def same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """True if ``a`` and ``b`` both exist and are the same file (resolved path, or same device and inode)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_output(
    path: str | os.PathLike[str],
    *,
    inputs: Iterable[str | os.PathLike[str] | None] = (),
    suffixes: Iterable[str] | None = None,
    option: str = "-o",
) -> Path:
    """Check an output file before any work is done; return it as a Path.

    Parameters
    ----------
    path
        The output file.
    inputs
        The files the command reads (``None`` entries are skipped); the output may be none of them.
    suffixes
        Accepted extensions, lower case with the dot (``(".npz",)``); ``None`` accepts any.
    option
        The option that named ``path``, for the message.

    Raises
    ------
    ConfigError
        If the directory does not exist or is not writable, ``path`` is a directory, has another
        extension, or is one of ``inputs``.
    """
    path = check_writable(path)
    if suffixes is not None:
        allowed = tuple(suffixes)
        if path.suffix.lower() not in allowed:
            raise ConfigError(f"`{option} {path}`: the output must end in {' or '.join(allowed)}; "
                              f"got {path.suffix or 'no extension'}.")
    for inp in inputs:
        if inp is not None and same_file(path, inp):
            raise ConfigError(f"`{option} {path}` is the input `{inp}`; writing it would destroy the input. "
                              f"Give another output name.")
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it to ``path``, on error delete it.

    ``suffix`` is kept on the temporary name for writers that look at the extension (numpy adds
    ``.npz`` otherwise, OpenCV picks the codec by it).
    """
    path = check_writable(path)
    # Write through a symbolic link: the link stays, the file it points at is replaced.
    target = Path(os.path.realpath(path)) if path.is_symlink() else path
    check_writable(target)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix or target.suffix, dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp creates the file private (0600); a replaced file keeps its mode, a new one gets the
        # permissions a plain open() would.
        try:
            mode = stat.S_IMODE(target.stat().st_mode)
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(tmp_path, mode)
        os.replace(tmp_path, target)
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
