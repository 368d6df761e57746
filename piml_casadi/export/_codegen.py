"""C code generation of an export: which functions, under which C names, with which derivatives.

Every function goes into the C build under the symbol ``PREFIX_NAME`` (the ``.casadi`` files keep the
plain ``NAME``), declared in ``PREFIX.h``, compiled to ``libPREFIX.so`` whose SONAME is the same file
name. The C is split into up to ``CodegenConfig.jobs`` sources of similar compile cost (``PREFIX.c``,
``PREFIX_1.c``, ...; functions that share a large called function stay in one source, so it is
generated once), compiled in parallel and linked into the one library. With derivatives, CasADi's directional derivatives of each function are generated beside
it under the names :func:`casadi.external` looks for (``fwd1_PREFIX_NAME``, ``adj1_PREFIX_NAME``), so
that an external function can be used inside Opti or ``nlpsol``: CasADi assembles Jacobians (and, at
order 2, Hessians) from them.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from .._errors import ConfigError
from .._validate import check_int
from ._config import ExportedModel

__all__ = ["CodegenConfig", "C_EXCLUDED_BY_DEFAULT", "DEFAULT_CFLAGS", "NATIVE_CFLAGS", "compile_function"]

#: Functions left out of the C build unless named in ``CodegenConfig.functions``: the point functions
#: of the density, which a planner does not call and whose straight-line C takes most of the compile
#: time (``hamiltonian_var`` carries a dense triangular factor over the kernel centres, most of the
#: generated C; ``hamiltonian``'s value and gradient over every centre take longer to compile than all
#: the grid functions together).
C_EXCLUDED_BY_DEFAULT = ("hamiltonian", "hamiltonian_var")

#: Compiler flags of the C build by default: a library that runs on any processor of the architecture.
DEFAULT_CFLAGS = ("-O3",)
#: The same for this machine's processor: its vector instructions (AVX2 and FMA on most current x86
#: processors) make the forecast markedly faster; the library then runs only on processors with the
#: same instruction set (the C sources stay portable).
NATIVE_CFLAGS = ("-O3", "-march=native")

_PREFIX = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,39}")


@dataclass(frozen=True, kw_only=True)
class CodegenConfig:
    """Options of the C build of :func:`write_export`.

    Parameters
    ----------
    prefix : str, optional
        Prefix of the C symbols (``PREFIX_NAME``) and of the files (``PREFIX.c``, ``PREFIX.h``,
        ``libPREFIX.so``): a letter, then up to 39 letters, digits or underscores, not starting with
        ``casadi``. ``None`` (default): ``piml_`` and the first 10 hex digits of the SHA-256 of the
        export's manifest, so two exports that differ in anything the manifest records get different
        names and link into one program. The plain function names are never used as C symbols: one of
        them, ``step``, is also a legacy symbol of glibc.
    functions : tuple of str, optional
        The functions to build, by their export names. ``None`` (default): every exported function but
        those in :data:`C_EXCLUDED_BY_DEFAULT`.
    derivatives : int
        0: the functions only. 1: also the first-order forward and adjoint derivatives
        ``fwd1_SYMBOL`` and ``adj1_SYMBOL``, enough for gradients and Jacobians (a quasi-Newton
        Hessian in IPOPT). 2: also the forward and adjoint derivatives of those, enough for exact
        Hessians.
    jacobians : bool
        Also generate ``jac_SYMBOL`` (the full Jacobian as one function). CasADi does not need it (it
        assembles Jacobians from the directional derivatives); for the horizon functions it is many
        times the size of everything else, so it is off by default.
    jobs : int
        Most C sources the build is split into, compiled by as many compiler processes at once (1: one
        source, ``PREFIX.c``). The compiler's time grows with the straight-line code of the density's
        point functions, which the grid functions of the posterior mean share; splitting lets two cores
        work on it.
    """

    prefix: str | None = None
    functions: tuple[str, ...] | None = None
    derivatives: int = 0
    jacobians: bool = False
    jobs: int = 2

    def __post_init__(self) -> None:
        if self.prefix is not None:
            if not isinstance(self.prefix, str) or not _PREFIX.fullmatch(self.prefix):
                raise ConfigError(f"`prefix` must be a letter followed by up to 39 letters, digits or underscores "
                                  f"(a C identifier); got {self.prefix!r}.")
            if self.prefix.lower().startswith("casadi"):
                raise ConfigError(f"`prefix` {self.prefix!r} starts with 'casadi', the prefix of CasADi's own "
                                  f"symbols; choose another.")
        if self.functions is not None:
            names = (self.functions,) if isinstance(self.functions, str) else tuple(self.functions)
            if not names or not all(isinstance(n, str) and n for n in names):
                raise ConfigError(f"`functions` must name at least one exported function; got {self.functions!r}.")
            if len(set(names)) != len(names):
                raise ConfigError(f"`functions` names a function twice: {list(names)}.")
            object.__setattr__(self, "functions", names)
        value = check_int(self.derivatives, "derivatives", minimum=0, maximum=2,
                          reason="(0: none, 1: first order, 2: second order)")
        object.__setattr__(self, "derivatives", value)
        object.__setattr__(self, "jobs", check_int(self.jobs, "jobs", minimum=1, maximum=64,
                                                   reason="(C sources compiled in parallel)"))
        if not isinstance(self.jacobians, bool):
            raise ConfigError(f"`jacobians` must be True or False; got {self.jacobians!r}.")

    def resolve(self, exported: ExportedModel) -> tuple[str, tuple[str, ...]]:
        """The prefix and the function names this configuration gives for ``exported``.

        Raises
        ------
        ConfigError
            If ``functions`` names a function the export does not have.
        """
        available = tuple(exported.functions)
        if self.functions is None:
            names = tuple(n for n in available if n not in C_EXCLUDED_BY_DEFAULT)
        else:
            unknown = [n for n in self.functions if n not in exported.functions]
            if unknown:
                raise ConfigError(f"`functions` names {', '.join(map(repr, unknown))}, which the export does not "
                                  f"have; choose from {', '.join(available)}.")
            names = self.functions
        return self.prefix or default_prefix(exported.manifest), names


def default_prefix(manifest: dict) -> str:
    """``piml_`` and the first 10 hex digits of the SHA-256 of ``manifest`` (as canonical JSON)."""
    digest = hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()
    return f"piml_{digest[:10]}"


def find_compiler(compiler: str) -> str:
    """The path of ``compiler`` on PATH.

    Raises
    ------
    ConfigError
        If it is not found.
    """
    cc = shutil.which(compiler)
    if cc is None:
        raise ConfigError(f"`codegen` needs a C compiler, but `{compiler}` was not found on PATH; install gcc or "
                          f"drop --codegen.")
    return cc


def _renamed(f: ca.Function, name: str) -> ca.Function:
    """``f`` under another name, same inputs, outputs and their names (an SX function stays flat)."""
    ins = f.sx_in() if f.is_a("SXFunction") else f.mx_in()
    return ca.Function(name, ins, f.call(ins), f.name_in(), f.name_out())


def _with_derivatives(f: ca.Function, order: int, jacobian: bool) -> list[ca.Function]:
    """``f``, its forward and adjoint derivatives up to ``order`` (each of the previous level), its Jacobian."""
    out, level = [f], [f]
    for _ in range(order):
        level = [d for g in level for d in (g.forward(1), g.reverse(1))]
        out += level
    if jacobian:
        out.append(f.jacobian())
    return out


#: A called function of at least this many instructions is generated once: the functions calling it share
#: a source. Smaller ones are cheap to generate in every source that needs them.
_SHARED_INSTRUCTIONS = 1000


def _n_instructions(f: ca.Function) -> int:
    """Instructions of an SX or MX function; 0 for the others (a map, a mapaccum: their body is counted apart)."""
    return int(f.n_instructions()) if f.is_a("SXFunction") or f.is_a("MXFunction") else 0


def _cost(f: ca.Function) -> dict[str, int]:
    """Instructions of ``f`` and of every function it calls, by name (the compiler's work, roughly)."""
    return {f.name(): _n_instructions(f), **{g.name(): _n_instructions(g) for g in f.find_functions()}}


def compile_units(functions: dict[str, ca.Function], jobs: int) -> list[list[str]]:
    """Split the names of ``functions`` into at most ``jobs`` groups of similar compile cost.

    Functions calling one large function (:data:`_SHARED_INSTRUCTIONS` or more) are kept in one group,
    which then generates it once; the groups are filled largest first into the cheapest group so far
    (longest-processing-time rule). Names keep their order within a group; empty groups are dropped.
    """
    names = list(functions)
    costs = {n: _cost(functions[n]) for n in names}
    parent = {n: n for n in names}

    def root(n: str) -> str:
        while parent[n] != n:
            n = parent[n]
        return n

    owner: dict[str, str] = {}
    for n in names:
        for dep, size in costs[n].items():
            if size >= _SHARED_INSTRUCTIONS and dep != n:
                if dep in owner:
                    parent[root(n)] = root(owner[dep])
                else:
                    owner[dep] = n
    clusters: dict[str, list[str]] = {}
    for n in names:
        clusters.setdefault(root(n), []).append(n)
    weight = {r: sum({d: s for n in ms for d, s in costs[n].items()}.values()) for r, ms in clusters.items()}
    units: list[list[str]] = [[] for _ in range(min(jobs, len(clusters)))]
    load = [0] * len(units)
    for r in sorted(clusters, key=lambda r: -weight[r]):
        k = load.index(min(load))
        units[k] += clusters[r]
        load[k] += weight[r]
    return [sorted(u, key=names.index) for u in sorted(units, key=lambda u: names.index(u[0])) if u]


def generate_c(exported: ExportedModel, work: Path, config: CodegenConfig, compiler: str,
               cflags: tuple[str, ...]) -> dict:
    """Generate the C of ``config`` in ``work`` and compile it there; return the manifest's ``codegen`` entry.

    Raises
    ------
    ConfigError
        If a named function does not exist, or the compiler is missing or fails.
    """
    cc = find_compiler(compiler)
    prefix, names = config.resolve(exported)
    files = codegen_files(prefix)
    units = compile_units({n: exported.functions[n] for n in names}, config.jobs)
    sources = [files["source"]] + [f"{prefix}_{k}.c" for k in range(1, len(units))]
    symbols, derivative_names, headers = {}, [], []
    for unit, source in zip(units, sources):
        cg = ca.CodeGenerator(source, {"with_header": True})
        for name in unit:
            generated = _with_derivatives(_renamed(exported.functions[name], f"{prefix}_{name}"),
                                          config.derivatives, config.jacobians)
            for g in generated:
                cg.add(g)
            symbols[name] = generated[0].name()
            derivative_names += [g.name() for g in generated[1:]]
        cg.generate(str(work) + os.sep)
        header = work / (source[:-2] + ".h")
        headers.append(header.read_text())
        if source != files["source"]:
            header.unlink()
    (work / files["header"]).write_text("\n".join(headers))
    symbols = {n: symbols[n] for n in names}
    compile_library(work, sources, files["library"], cc, compiler, cflags)
    return {
        **files, "sources": sources, "prefix": prefix, "soname": files["library"], "compiler": compiler,
        "flags": list(cflags), "functions": symbols, "derivatives": config.derivatives, "jacobians": config.jacobians,
        "derivative_functions": derivative_names,
        "load": f"casadi.external('{prefix}_NAME', 'DIR/{files['library']}')",
    }


def compile_library(work: Path, sources: list[str], library: str, cc: str, compiler: str,
                    cflags: tuple[str, ...], *, failed: str = "nothing was written", remedy: str = "drop --codegen"
                    ) -> Path:
    """Compile the C ``sources`` in ``work`` in parallel and link them into ``work / library``.

    The objects are removed afterwards; the library's SONAME is its file name. ``failed`` and ``remedy``
    complete the error messages (what the failure means, the alternative to a working compiler).

    Raises
    ------
    ConfigError
        If the compiler cannot run, fails, or writes no library.
    """
    lib = work / library
    objects = [work / (s[:-2] + ".o") for s in sources]
    steps = [[[cc, "-fPIC", "-c", *cflags, str(work / s), "-o", str(o)] for s, o in zip(sources, objects)],
             [[cc, "-shared", f"-Wl,-soname,{library}", *map(str, objects), "-o", str(lib), "-lm"]]]
    for step in steps:
        # One thread per compiler process: each waits on its own subprocess.run, so the compiles overlap.
        with ThreadPoolExecutor(max_workers=len(step)) as pool:
            futures = [pool.submit(subprocess.run, cmd, capture_output=True, text=True, errors="replace")
                       for cmd in step]
            try:
                results = [fut.result() for fut in futures]
            except OSError as exc:
                raise ConfigError(f"Could not run the C compiler `{compiler}` ({exc.strerror or exc}), so {failed}; "
                                  f"give a working C compiler or {remedy}.") from None
        for res in results:
            if res.returncode != 0:
                # One line for the CLI: the compiler's output squeezed and cut.
                said = " ".join(res.stderr.split())[:400] or "no message"
                raise ConfigError(f"C compilation with `{compiler}` failed (exit {res.returncode}: {said}), so "
                                  f"{failed}; fix the compiler or {remedy}.")
    for o in objects:
        o.unlink(missing_ok=True)
    if not lib.is_file():
        raise ConfigError(f"C compilation with `{compiler}` wrote no library, so {failed}; fix the compiler "
                          f"or {remedy}.")
    return lib


def compile_function(function: ca.Function, *, cflags: tuple[str, ...] = DEFAULT_CFLAGS,
                     compiler: str = "gcc") -> ca.Function:
    """``function`` as generated C, compiled now and loaded: the same inputs and outputs, run as machine code.

    The C is written to a temporary directory this call creates and removes again; the loaded library
    stays mapped in the process. Its symbol is unique to the function's serialisation, so several compiled
    functions live side by side.

    Parameters
    ----------
    function : casadi.Function
        An SX or MX function (a forecaster's ``forecast``, say).
    cflags : tuple of str
        Compiler flags (:data:`DEFAULT_CFLAGS`, or :data:`NATIVE_CFLAGS` for this machine's processor).
    compiler : str
        The C compiler on PATH.

    Returns
    -------
    casadi.Function
        A :func:`casadi.external` of the compiled library, under ``function``'s name.

    Raises
    ------
    ConfigError
        If ``function`` is not a CasADi function, or the compiler is missing or fails.
    """
    if not isinstance(function, ca.Function):
        raise ConfigError(f"`function` must be a casadi.Function; got {type(function).__name__}.")
    cc = find_compiler(compiler)
    digest = hashlib.sha256(function.serialize().encode() + " ".join(cflags).encode()).hexdigest()
    symbol = f"piml_{digest[:16]}"
    with tempfile.TemporaryDirectory(prefix="piml_casadi_c_") as tmp:
        work = Path(tmp)
        cg = ca.CodeGenerator(f"{symbol}.c")
        cg.add(_renamed(function, symbol))
        cg.generate(str(work) + os.sep)
        lib = compile_library(work, [f"{symbol}.c"], f"lib{symbol}.so", cc, compiler, cflags,
                              failed="the function was not compiled", remedy="run it in CasADi's virtual machine")
        loaded = ca.external(symbol, str(lib))
    ins = loaded.mx_in()
    return ca.Function(function.name(), ins, loaded.call(ins), function.name_in(), function.name_out())


def codegen_files(prefix: str) -> dict[str, str]:
    """The names of the generated source, header and library for ``prefix``."""
    return {"source": f"{prefix}.c", "header": f"{prefix}.h", "library": f"lib{prefix}.so"}
