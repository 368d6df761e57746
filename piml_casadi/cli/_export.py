"""``piml-casadi export MODEL.npz -o DIR``: write the CasADi functions of a fitted GP-dPHS."""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path
from typing import Any

from .._errors import ConfigError
from ..export import C_EXCLUDED_BY_DEFAULT, DEFAULT_CFLAGS, NATIVE_CFLAGS, ExportConfig
from ._common import CommandResult, add_json_flag, config_default, warnings_to_stderr

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add the ``export`` command."""
    p = subparsers.add_parser(
        "export",
        help="export a fitted GP-dPHS model as CasADi functions (.casadi files, manifest, optional C library)",
        description=(
            "Write DIR/NAME.casadi for NAME in hamiltonian, hamiltonian_var, energy, rhs, step, rollout, "
            "forecast, deflection_at, deflection_stage, estimate, DIR/acados_model.py and DIR/do_mpc_template.py (models "
            "for OCP tools built from the .casadi files), and DIR/manifest.json (inputs, outputs, shapes, units, grid, model hash, "
            "graph sizes, measured approximation errors). The files load with casadi.Function.load in a "
            "process without piml_casadi. With --codegen, also C sources and a shared library built with gcc, "
            "DIR/libPREFIX.so, whose functions are the symbols PREFIX_NAME (casadi.external('PREFIX_NAME', "
            "'DIR/libPREFIX.so')); --derivatives adds what NLP solvers need. A Chebyshev tolerance that is missed "
            "is reported on stderr and as approximation_met: false in --json."
        ),
    )
    p.add_argument("model", metavar="MODEL.npz", help="model file written by save_model / `piml-casadi fit`")
    p.add_argument("-o", "--output", required=True, metavar="DIR",
                   help="output directory: created, or replaced if it is empty or an earlier export holding only "
                        "the files its manifest lists (any other file, the model file or the working directory "
                        "in it is refused); a failed or interrupted export leaves it as it was")
    for name, typ, text in (
        ("horizon", int, "forecast/rollout steps N"),
        ("dt", float, "integrator step [s]"),
        ("grid", int, "grid nodes M, fixed ends included"),
        ("samples", int, "sample Hamiltonians in the forecast ensemble"),
        ("seed", int, "seed of the sample draw"),
        ("cheb_tol", float, "relative RMS gradient error the Chebyshev samples must meet"),
        ("cheb_max_degree", int, "highest degree of the Chebyshev samples"),
    ):  # each option is the ExportConfig field of the same name
        default = config_default(ExportConfig, name)
        p.add_argument(f"--{name.replace('_', '-')}", dest=name, type=typ, default=default,
                       help=f"{text} (default {default:g})")
    p.add_argument("--exact-samples", action="store_true",
                   help="integrate the exact closed-form samples instead of their Chebyshev fits (much slower)")
    p.add_argument("--parametric", action="store_true",
                   help="pass the mean's weights as an input `w` of hamiltonian/energy/rhs/step/rollout")
    _add_planner_flags(p)
    p.add_argument("--codegen", action="store_true", help="also generate C and build a shared library with gcc")
    p.add_argument("--compiler", default="gcc", help="C compiler for --codegen (default gcc)")
    p.add_argument("--name", metavar="PREFIX", default=None,
                   help="prefix of the C symbols (PREFIX_NAME) and files (PREFIX.c, PREFIX.h, libPREFIX.so, also its "
                        "SONAME) of --codegen (default: piml_ and 10 hex digits of the manifest's hash, so that two "
                        "different exports link into one program)")
    p.add_argument("--functions", metavar="LIST", default=None,
                   help="comma-separated functions to build in C with --codegen (default: all but "
                        f"{', '.join(C_EXCLUDED_BY_DEFAULT)})")
    p.add_argument("--derivatives", metavar="ORDER", type=int, nargs="?", const=1, default=0, choices=(0, 1, 2),
                   help="with --codegen, also the forward and adjoint derivatives CasADi needs for gradients and "
                        "Jacobians (1, the value without ORDER) or also for exact Hessians (2) (default 0: none)")
    p.add_argument("--jacobians", action="store_true",
                   help="with --codegen, also each function's full Jacobian as jac_PREFIX_NAME (large C; CasADi "
                        "does not need it)")
    p.add_argument("--native", action="store_true",
                   help="with --codegen, compile for this machine's processor (-march=native): the library is "
                        "faster but runs only on processors with the same instruction set; the C sources stay "
                        "portable")
    add_json_flag(p)
    p.set_defaults(func=run)


def _add_planner_flags(p: argparse.ArgumentParser) -> None:
    """The world pose of deflection_at/deflection_stage, the estimate's frames and the forecast's state std."""
    p.add_argument("--anchor", type=float, nargs="+", default=[0.0, 0.0, 0.0], metavar="X",
                   help="world coordinates [m] of the left fixed end: X Y or X Y Z (default 0 0 0)")
    p.add_argument("--angle", type=float, default=0.0,
                   help="direction [rad] of the chord about the world Z axis (default 0: along +X)")
    p.add_argument("--roll", type=float, default=0.0,
                   help="rotation [rad] of the deflection direction about the chord (default 0: in the XY plane)")
    p.add_argument("--window", type=int, default=config_default(ExportConfig, "window"),
                   help=f"frames the exported estimate reads (default {config_default(ExportConfig, 'window')})")
    p.add_argument("--frame-dt", type=float, default=None,
                   help="interval [s] between the frames given to estimate (default: --dt)")
    p.add_argument("--observed-z", type=float, nargs="+", default=None, metavar="Z",
                   help="positions [m] of the observed points in the frames given to estimate (default: the grid "
                        "nodes, offset by --z0)")
    p.add_argument("--z0", type=float, default=0.0,
                   help="position [m] of the left fixed end in the observations' coordinates (default 0)")
    p.add_argument("--linearised-std", action="store_true",
                   help="forecast carries x0_chol by the linearised flow (no sampling error) instead of sampled starts")


def _planner_options(args: argparse.Namespace) -> dict[str, Any]:
    return {"anchor": tuple(args.anchor), "angle": args.angle, "roll": args.roll, "window": args.window,
            "frame_dt": args.frame_dt, "observed_z": None if args.observed_z is None else tuple(args.observed_z),
            "z0": args.z0, "state_std": "linearised" if args.linearised_std else "sampled"}


def run(args: argparse.Namespace) -> CommandResult:
    """Check the options and the output, load the model, build the functions, write them; return the summary."""
    from ..export import ApproximationWarning, check_export_target, export_functions, write_export
    from ..gp import load_model

    cfg = ExportConfig(horizon=args.horizon, dt=args.dt, grid=args.grid, samples=args.samples, seed=args.seed,
                       sample_form="exact" if args.exact_samples else "chebyshev", parametric=args.parametric,
                       cheb_tol=args.cheb_tol, cheb_max_degree=args.cheb_max_degree, **_planner_options(args))
    codegen = _codegen_config(args)
    # Refuse an output the export may not replace, or a missing compiler, before the slow build.
    compiler = args.compiler if args.codegen else None
    check_export_target(args.output, inputs=[args.model], compiler=compiler)
    model = load_model(args.model)
    exported = warnings_to_stderr("export", ApproximationWarning, export_functions, model, cfg)
    exported.manifest["model_file"] = {"name": Path(args.model).name,
                                       "sha256": hashlib.sha256(Path(args.model).read_bytes()).hexdigest()}
    manifest_path = write_export(exported, args.output, codegen=codegen, compiler=args.compiler,
                                 cflags=NATIVE_CFLAGS if args.native else DEFAULT_CFLAGS, inputs=[args.model])
    manifest = json.loads(manifest_path.read_text())
    approx = manifest["forecast"]["approximation"]
    sizes = manifest["graph_sizes"]
    data = {
        "directory": str(Path(args.output)), "manifest": str(manifest_path),
        "files": sorted(manifest["files"].values()) + (
            [manifest["codegen"]["library"]] if "codegen" in manifest else []),
        "model_hash": manifest["model_hash"], "grid": cfg.grid, "horizon": cfg.horizon, "dt": cfg.dt,
        "samples": cfg.samples, "approximation": approx, "approximation_met": bool(approx.get("met", True)),
        "graph_sizes": sizes,
    }
    err = (f"Chebyshev degree {approx['degree']}, rel. RMS gradient error "
           f"{max(approx['rel_rms_grad_error_per_sample']):.1e}") if approx["form"] == "chebyshev" else "exact samples"
    n_functions = sum(v.endswith(".casadi") for v in manifest["files"].values())
    text = (f"wrote {n_functions} functions to {args.output} (grid {cfg.grid}, horizon {cfg.horizon} x "
            f"{cfg.dt} s, {cfg.samples} samples: {err}; rhs calls a {sizes['mean_grad_point (SX, called per point by rhs)']['n_instructions']}"
            f"-instruction SX gradient per point)" + (f"; C library {manifest['codegen']['library']}" if "codegen" in manifest else ""))
    return CommandResult(data=data, text=text, files=[str(manifest_path)])


def _codegen_config(args: argparse.Namespace):
    """The C build the options ask for (False without --codegen); C-build options without --codegen are refused."""
    from ..export import CodegenConfig

    given = [flag for flag, on in (("--name", args.name is not None), ("--functions", args.functions is not None),
                                   ("--derivatives", args.derivatives != 0), ("--jacobians", args.jacobians),
                                   ("--native", args.native)) if on]
    if not args.codegen:
        if given:
            raise ConfigError(f"{', '.join(given)} choose{'s' if len(given) == 1 else ''} what the C build holds, but "
                              f"there is no C build; add --codegen or drop {', '.join(given)}.")
        return False
    functions = None if args.functions is None else tuple(n.strip() for n in args.functions.split(",") if n.strip())
    try:
        return CodegenConfig(prefix=args.name, functions=functions, derivatives=args.derivatives,
                             jacobians=args.jacobians)
    except ConfigError as exc:
        msg = str(exc)
        for dest, flag in (("prefix", "--name"), ("functions", "--functions"), ("derivatives", "--derivatives")):
            msg = msg.replace(f"`{dest}`", f"`{flag}`")
        raise ConfigError(msg) from None
