"""Command-line interface: ``piml-casadi <command> [options]``.

Each command lives in its own module ``_<name>.py`` exposing ``register(subparsers)``, which adds a
parser whose ``func`` default takes the parsed arguments and returns a :class:`CommandResult`. This
module turns a result into text or ``--json`` on stdout and a package error into a one-line message on
stderr with exit code 1 (argparse's usage errors exit with 2).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from .._errors import PimlError
from ._common import CommandResult, closed_stdout, emit

__all__ = ["main", "build_parser"]

# Modules providing the subcommands, in the order `--help` lists them.
_COMMAND_MODULES = (
    "_simulate",
    "_import_points",
    "_train_nominal",
    "_detect",
    "_render",
    "_extract",
    "_export",
    "_evaluate",
    "_run_pnp",
)


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every subcommand."""
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="piml-casadi",
        description="Learn GP-dPHS models of flexible obstacles and export them to CasADi.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in _COMMAND_MODULES:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; return the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result: CommandResult = args.func(args)
    except PimlError as exc:
        print(f"piml-casadi {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"piml-casadi {args.command}: interrupted", file=sys.stderr)
        return 130
    try:
        emit(result, as_json=getattr(args, "json", False))
    except BrokenPipeError:
        return closed_stdout()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
