"""The public surface: clients use public names only, each module lists its API once, the README names them all."""

from __future__ import annotations

import ast
import importlib
import pkgutil
import re
from pathlib import Path

import pytest

import piml_casadi

ROOT = Path(__file__).resolve().parents[1]


def _private_imports(path: Path) -> list[str]:
    """``piml_casadi`` imports in a file that reach a private module or name (a leading underscore)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            parts = node.module.split(".")
            if parts[0] != "piml_casadi":
                continue
            names = [a.name for a in node.names]
            if any(p.startswith("_") for p in parts[1:]) or any(n.startswith("_") for n in names):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}: from {node.module} import {', '.join(names)}")
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] == "piml_casadi" and any(p.startswith("_") for p in parts[1:]):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}: import {a.name}")
    return found


@pytest.mark.parametrize("client", ["mpc_demo", "benchmarks"])
def test_clients_import_public_names_only(client):
    found = [hit for path in sorted((ROOT / client).rglob("*.py")) for hit in _private_imports(path)]
    assert not found, "private piml_casadi names imported:\n" + "\n".join(found)


def _public_modules() -> list[str]:
    """Every public module and subpackage of piml_casadi (no underscore anywhere in its dotted name)."""
    names = []
    for info in pkgutil.walk_packages(piml_casadi.__path__, "piml_casadi."):
        if not any(p.startswith("_") for p in info.name.split(".")[1:]):
            names.append(info.name)
    return sorted(names)


# The command line is reached through `piml-casadi`, not imported, so its modules have no API to list.
@pytest.mark.parametrize("name", [n for n in _public_modules() if not n.startswith("piml_casadi.cli")])
def test_every_public_module_lists_its_api_and_it_exists(name):
    module = importlib.import_module(name)
    assert isinstance(getattr(module, "__all__", None), list), f"{name} has no __all__ list"
    missing = [n for n in module.__all__ if not hasattr(module, n)]
    assert not missing, f"{name}.__all__ names what it does not define: {missing}"
    assert len(set(module.__all__)) == len(module.__all__), f"{name}.__all__ repeats a name"


def test_readme_module_table_names_every_public_module():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    table = text[text.index("| module | what |"):]
    table = table[: table.index("\n\n")]
    listed = set(re.findall(r"`(piml_casadi(?:\.[a-z]+)*)`", table))
    top = {n for n in _public_modules() if n.count(".") == 1 and not n.startswith("piml_casadi.cli")}
    assert top - listed == set(), f"public modules missing from the README's table: {sorted(top - listed)}"
    assert listed - top - {"piml_casadi"} == set(), f"the README's table names modules that do not exist: {sorted(listed - top)}"
