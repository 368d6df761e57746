"""Writing an export: the target directory's checks, the ``.casadi`` files and manifest, and C code generation.

Everything is built in one temporary directory beside the target and renamed into place once, so a failed
or interrupted export leaves the earlier one (or nothing) as it was.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Iterable
from pathlib import Path

from .._errors import ConfigError
from .._io import check_parent
from ._codegen import DEFAULT_CFLAGS, CodegenConfig, find_compiler, generate_c
from ._config import MANIFEST_SCHEMA, ExportedModel

__all__ = ["check_export_target", "write_export"]


_MANIFEST = "manifest.json"
_CODEGEN_FILE_KEYS = ("source", "header", "library")
# Temporary directories are named `.NAME.piml-export-PID.XXXX` beside the target, so that a later export
# can tell the leftovers of a killed run from anything else and remove only those.
_TEMP_TAG = "piml-export"


def check_export_target(directory: str | os.PathLike[str], *, inputs: Iterable[str | os.PathLike[str] | None] = (),
                        compiler: str | None = None) -> Path:
    """Check, before any work is done, that an export may write ``directory``; return the directory it replaces.

    An export replaces its whole directory, so the directory must be new, empty, or an earlier export:
    one whose ``manifest.json`` says ``"schema": "piml-casadi/export"`` and that holds only files that
    manifest lists (the ``.casadi`` files, the manifest, the generated C and library). It may not be or
    contain the working directory or one of ``inputs``. A symbolic link is followed: the directory it
    points at is checked (and later replaced), the link stays.

    Parameters
    ----------
    directory : path-like
        The output directory.
    inputs : iterable of path-like
        Files the export reads (the model file; ``None`` entries are skipped).
    compiler : str, optional
        The C compiler of ``codegen``; when given, it must be found on PATH.

    Returns
    -------
    Path
        ``directory`` with symbolic links resolved.

    Raises
    ------
    ConfigError
        If the parent directory does not exist or is not writable, ``directory`` is a file, is or contains
        the working directory or an input, holds anything an earlier export did not write, or the
        compiler is not found.
    """
    given = check_parent(directory)
    target = check_parent(os.path.realpath(given))  # a link may point into a missing or read-only directory
    if target.exists() and not target.is_dir():
        raise ConfigError(f"Cannot write `{given}`: it is a file; give a directory.")
    try:
        cwd = Path(os.path.realpath(os.getcwd()))
    except OSError:  # the working directory was deleted: nothing to protect
        cwd = None
    if cwd is not None and cwd.is_relative_to(target):
        raise ConfigError(f"Cannot export to `{given}`: an export replaces its whole directory and this one is or "
                          f"contains the working directory; choose a new directory.")
    for inp in inputs:
        if inp is not None and Path(os.path.realpath(inp)).is_relative_to(target):
            raise ConfigError(f"Cannot export to `{given}`: an export replaces its whole directory and this one "
                              f"contains the input `{inp}`; choose a new directory.")
    if target.is_dir():
        _check_replaceable(target, given)
    if compiler is not None:
        find_compiler(compiler)
    return target


def _check_replaceable(target: Path, given: Path) -> None:
    """Refuse a non-empty directory unless every entry is a regular file its export manifest lists."""
    try:
        names = os.listdir(target)
    except OSError as exc:
        raise ConfigError(f"Cannot export to `{given}`: it cannot be listed ({exc.strerror}); "
                          f"choose a new directory.") from None
    if not names:
        return
    listed = _export_files(target / _MANIFEST)
    if listed is None:
        raise ConfigError(f"Cannot export to `{given}`: it holds files and is not an earlier export (no "
                          f"{MANIFEST_SCHEMA} {_MANIFEST}), so replacing it would delete them; choose a new or "
                          f"empty directory.")
    foreign = sorted(n for n in names if n not in listed or not _is_regular_file(target / n))
    if foreign:
        shown = ", ".join(f"`{n}`" for n in foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        raise ConfigError(f"Cannot export to `{given}`: it holds {shown}, which the earlier export did not write "
                          f"and replacing the directory would delete; move them away or choose a new directory.")


def _is_regular_file(path: Path) -> bool:
    try:
        return stat.S_ISREG(os.lstat(path).st_mode)
    except OSError:  # gone since the listing: not something to replace unseen
        return False


def _export_files(manifest_path: Path) -> set[str] | None:
    """Names an export manifest lists (itself included), or None if the file is not an export manifest."""
    try:
        man = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):  # missing, unreadable, not UTF-8 or not JSON
        return None
    if not isinstance(man, dict) or man.get("schema") != MANIFEST_SCHEMA:
        return None
    names = {_MANIFEST}
    files, cg = man.get("files"), man.get("codegen")
    if isinstance(files, dict):
        names.update(v for v in files.values() if isinstance(v, str))
    if isinstance(cg, dict):  # only its file entries: "compiler" names no file of the directory
        names.update(v for k, v in cg.items() if k in _CODEGEN_FILE_KEYS and isinstance(v, str))
        sources = cg.get("sources")
        if isinstance(sources, list):  # the C sources of a build split into several
            names.update(v for v in sources if isinstance(v, str))
    return names


def _temp_dir(target: Path) -> Path:
    return Path(tempfile.mkdtemp(prefix=f".{target.name}.{_TEMP_TAG}-{os.getpid()}.", dir=target.parent))


def _remove_stale(target: Path) -> None:
    """Remove temporary directories of earlier exports to ``target`` whose process no longer exists."""
    own = re.compile(rf"\.{re.escape(target.name)}\.{_TEMP_TAG}-(\d+)\.\w+")
    for entry in os.scandir(target.parent):
        m = own.fullmatch(entry.name)
        if m is None or not entry.is_dir(follow_symlinks=False):
            continue
        try:
            os.kill(int(m.group(1)), 0)
        except ProcessLookupError:
            shutil.rmtree(entry.path, ignore_errors=True)
        except (OSError, OverflowError):  # alive under another user, or no valid PID: not provably stale
            pass


def write_export(exported: ExportedModel, directory: str | os.PathLike[str], *,
                 codegen: bool | CodegenConfig = False, compiler: str = "gcc", cflags: tuple[str, ...] = DEFAULT_CFLAGS,
                 inputs: Iterable[str | os.PathLike[str] | None] = ()) -> Path:
    """Write ``DIR/NAME.casadi`` for every function and ``DIR/manifest.json``; return the manifest path.

    ``directory`` must be new, empty, or an earlier export (see :func:`check_export_target`). Everything
    -- the ``.casadi`` files, the manifest and, with ``codegen``, the C sources ``DIR/PREFIX.c`` (and
    ``PREFIX_1.c``, ... when the build is split, :class:`CodegenConfig`'s ``jobs``), the header
    ``DIR/PREFIX.h`` and the shared library ``DIR/libPREFIX.so`` built with ``compiler`` -- is written into one
    temporary directory ``.DIR.piml-export-PID.XXXX`` beside ``directory``, which then takes its place
    by a rename. An error or interrupt at any point leaves ``directory`` as it was (or absent);
    temporary directories of a killed export are removed by the next export to the same directory.

    A ``.casadi`` file loads as the function ``NAME``; in the C library the same function is the symbol
    ``PREFIX_NAME``: load it with ``casadi.external("PREFIX_NAME", "DIR/libPREFIX.so")``. The manifest's
    ``codegen`` entry lists the prefix, the symbols and the derivative functions built.

    Parameters
    ----------
    exported : ExportedModel
        The functions and manifest from :func:`export_functions`.
    directory : path-like
        The output directory; a symbolic link is followed (the link stays).
    codegen : bool or CodegenConfig
        Also generate C and build the shared library: ``True`` with the default :class:`CodegenConfig`
        (every function but ``hamiltonian`` and ``hamiltonian_var``, no derivatives, a prefix from the
        manifest's hash), or
        a :class:`CodegenConfig` choosing the prefix, the functions and the derivatives.
    compiler : str
        C compiler for ``codegen``.
    cflags : tuple of str
        Compiler flags besides ``-fPIC -shared`` and the SONAME. The default ``-O3`` (no fast-math: the
        C evaluates the operations CasADi's virtual machine does) makes the compact forecast faster than
        ``-O2`` for about the same compile time. :data:`~piml_casadi.export.NATIVE_CFLAGS` adds ``-march=native``: vector
        instructions of this machine's processor, a faster library that runs only on processors with
        the same instruction set.
    inputs : iterable of path-like
        Files the export was made from (the model file); ``directory`` may not contain them.

    Returns
    -------
    Path
        ``directory / "manifest.json"``.

    Raises
    ------
    ConfigError
        If :func:`check_export_target` refuses ``directory``, the existing directory cannot be replaced,
        ``codegen`` names a function the export does not have, or the compiler is missing or fails;
        nothing is written then.
    """
    inputs = tuple(inputs)  # checked twice
    if codegen is True:
        codegen = CodegenConfig()
    elif codegen is not False and not isinstance(codegen, CodegenConfig):
        raise ConfigError(f"`codegen` must be True, False or a CodegenConfig; got {codegen!r}.")
    target = check_export_target(directory, inputs=inputs, compiler=compiler if codegen else None)
    if codegen:
        codegen.resolve(exported)  # an unknown function name is refused before any file is written
    _remove_stale(target)
    tmp = _temp_dir(target)
    try:
        manifest = dict(exported.manifest)
        for name, f in exported.functions.items():
            f.save(str(tmp / f"{name}.casadi"))
        manifest["files"] = {name: f"{name}.casadi" for name in exported.functions}
        for fname, text in exported.files.items():  # the bundle: listed by name without the suffix
            (tmp / fname).write_text(text, encoding="utf-8")
            manifest["files"][fname.rsplit(".", 1)[0]] = fname
        if codegen:
            manifest["codegen"] = generate_c(exported, tmp, codegen, compiler, cflags)
        # A plain write: the directory, not the file, is what is renamed into place.
        (tmp / _MANIFEST).write_text(json.dumps(manifest, indent=1), encoding="utf-8")
        _permissions(tmp)
        check_export_target(directory, inputs=inputs)  # again: files may have appeared during a long compile
        _swap(tmp, target, Path(directory))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return Path(directory) / _MANIFEST


def _swap(new: Path, target: Path, given: Path) -> None:
    """Rename ``new`` to ``target``; an existing ``target`` is moved aside first and put back on failure."""
    aside = old = None
    try:
        if target.exists():
            aside = _temp_dir(target)
            old = aside / "old"
            os.replace(target, old)
        os.replace(new, target)
    except BaseException as exc:
        if old is not None and old.exists() and not target.exists():
            os.replace(old, target)
        if aside is not None and not old.exists():
            os.rmdir(aside)
        if isinstance(exc, OSError):
            raise ConfigError(f"Cannot replace `{given}` ({exc.strerror or exc}); choose a new directory.") from None
        raise
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)


def _permissions(directory: Path) -> None:
    """Give the directory and its files the modes the umask allows (mkdtemp/mkstemp create them private)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(directory, 0o777 & ~umask)
    for f in directory.iterdir():
        os.chmod(f, (0o777 if f.suffix == ".so" else 0o666) & ~umask)
