"""An installed wheel works: built from this checkout and installed with its dependencies into a fresh venv.

This is the one test that sees what a user of ``pip install`` gets: the package data in the wheel (the
shipped nominal model), the dependency list, and the entry points. Everything runs from a directory
outside the checkout, with ``PIML_MODEL_DIR`` and ``PYTHONPATH`` unset, so that nothing is found in the
clone. It is slow (the install unpacks torch and the other dependencies; pip reuses its cache), hence
``slow``; ``make test`` still runs it.
"""

from __future__ import annotations

import ast
import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("piml_casadi", "mpc_demo")
MODEL_FILES = ("nominal_lstm.json", "nominal_lstm.pt", "nominal_lstm_calibration.npz")
# The CPU build that lies on this machine's disk; an unpinned torch would pull a multi-gigabyte CUDA build.
TORCH = "torch==2.13.0"
# Not part of a source tree that setuptools reads: version control, virtual environments, caches and the
# build output of earlier builds (a stale build/lib would put deleted modules into the wheel).
NOT_SOURCE = shutil.ignore_patterns(".*", "build", "dist", "*.egg-info", "__pycache__", "out")
PIP = ("-m", "pip", "--disable-pip-version-check")

# Imports every module of both packages (not the __main__ modules, which would run the programs).
IMPORT_ALL = """
import importlib, pkgutil, sys
for name in sys.argv[1:]:
    importlib.import_module(name)
for pkg in map(importlib.import_module, ("piml_casadi", "mpc_demo")):
    for mod in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        if not mod.name.endswith(".__main__"):
            importlib.import_module(mod.name)
"""


def _run(cmd: list[object], cwd: Path, env: dict[str, str], timeout: float = 600) -> str:
    """Run ``cmd``; fail with the tail of its output unless it exits 0. Returns its stdout."""
    proc = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, (
        f"{' '.join(map(str, cmd))} exited {proc.returncode}\nstdout: {proc.stdout[-3000:]}\nstderr: {proc.stderr[-3000:]}"
    )
    return proc.stdout


def _third_party_imports() -> list[str]:
    """Top-level names the two packages import anywhere (lazily too), less the standard library and themselves."""
    names: set[str] = set()
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Import):
                    names.update(alias.name.partition(".")[0] for alias in node.names)
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names.add(node.module.partition(".")[0])
    return sorted(names - set(sys.stdlib_module_names) - set(PACKAGES))


@pytest.mark.slow
def test_installed_wheel_finds_the_model_and_runs(tmp_path: Path) -> None:
    if importlib.util.find_spec("venv") is None or importlib.util.find_spec("ensurepip") is None:
        pytest.skip("`python -m venv` with pip (the venv and ensurepip modules) is unavailable in this Python")
    env = {k: v for k, v in os.environ.items() if k not in ("PIML_MODEL_DIR", "PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PYTHONNOUSERSITE"] = "1"

    # Built from a copy of the working tree, so that the build writes nothing into the checkout.
    src, dist = tmp_path / "src", tmp_path / "dist"
    shutil.copytree(ROOT, src, ignore=NOT_SOURCE)
    _run([sys.executable, *PIP, "wheel", "--quiet", "--no-deps", "-w", dist, src], tmp_path, env)
    (wheel,) = dist.glob("piml_casadi-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        missing = {f"piml_casadi/models/{f}" for f in MODEL_FILES} - set(zf.namelist())
    assert not missing, f"the wheel lacks {sorted(missing)}"

    venv = tmp_path / "venv"
    try:
        _run([sys.executable, "-m", "venv", venv], tmp_path, env)
        bindir = venv / ("Scripts" if os.name == "nt" else "bin")
        py = bindir / "python"
        # One resolver run for torch and the wheel's dependencies; byte-compiling them is most of the
        # install time otherwise and is not what is tested.
        _run([py, *PIP, "install", "--quiet", "--no-compile", TORCH, wheel], tmp_path, env, timeout=1800)

        work = tmp_path / "elsewhere"
        work.mkdir()
        _run([py, "-c", "from piml_casadi.nominal import load_nominal; load_nominal()"], work, env)
        where = _run([py, "-c", "from piml_casadi.nominal import default_model_dir; print(default_model_dir())"], work, env)
        assert Path(where.strip()).is_relative_to(venv), f"the model was found outside the venv: {where}"
        _run([py, "-c", IMPORT_ALL, *_third_party_imports()], work, env)

        _run([py, "-c", "from piml_casadi.sim import simulate_stick; simulate_stick(duration=0.5).save('stick.npz')"],
             work, env)
        _run([bindir / "piml-casadi", "detect", "stick.npz", "--json"], work, env)
        # nominal-lstm is the one planner that needs both the model and its monitor, and one of the fastest
        _run([py, "-m", "mpc_demo", "--episodes", "1", "--no-plot", "--no-progress", "--planners", "nominal-lstm"],
             work, env)
    finally:
        shutil.rmtree(venv, ignore_errors=True)  # about 2 GB; pytest keeps the last three tmp_path trees
