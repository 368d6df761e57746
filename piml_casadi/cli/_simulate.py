"""``piml-casadi simulate string|stick -o FIELD.npz``: write a ground-truth deflection field."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from .._errors import ConfigError
from .._io import check_output
from ..pde import DAMPING_STRUCTURES
from ..sim import DEFAULT_HALF_LIFE, DEFAULT_LENGTH, DEFAULT_TENSION, StickConfig, StringConfig, StringDensity
from ._common import CommandResult, add_json_flag, config_default

__all__ = ["register"]

# (flag, config field, type, help, kinds it applies to). The help's default is the configs' (see _help).
_OPTIONS: tuple[tuple[str, str, type, str, tuple[str, ...]], ...] = (
    ("--points", "n_points", int, "observed points, ends included", ("string", "stick")),
    ("--fps", "fps", float, "frame rate [1/s]", ("string", "stick")),
    ("--duration", "duration", float, "time of the last frame [s]", ("string", "stick")),
    ("--length", "length", float, "length between the ends / of the stick [m]", ("string", "stick")),
    ("--seed", "seed", int, "random seed", ("string", "stick")),
    ("--tension", "tension", float, "tension per unit density [m^2/s^2]", ("string",)),
    ("--stiffening", "stiffening", float, "quartic stiffening b of the density", ("string",)),
    ("--c", "c", float, "damping coefficient", ("string",)),
    ("--pluck-at", "pluck_at", float, "pluck point as a fraction of the length", ("string",)),
    ("--amplitude", "amplitude", float, "signed peak initial deflection [m] (negative: pulled down)", ("string",)),
    ("--pluck-width", "pluck_width", float, "kink smoothing, fraction of the length", ("string",)),
    ("--noise", "noise_std", float, "observation noise std [m]", ("string", "stick")),
    ("--fine-points", "fine_points", int, "nodes of the fine simulation grid", ("string",)),
    ("--rtol", "rtol", float, "integrator relative tolerance", ("string",)),
    ("--atol", "atol", float, "integrator absolute tolerance", ("string",)),
    ("--gravity", "gravity", float, "gravitational acceleration [m/s^2]", ("stick",)),
    ("--pendulum-length", "pendulum_length", float, "equivalent pendulum length [m]", ("stick",)),
    ("--max-angle", "max_angle", float, "largest initial angle [rad]", ("stick",)),
    ("--omega-noise", "angular_velocity_noise", float, "white-noise intensity on the angular velocity [rad s^-1.5]",
     ("stick",)),
    ("--substeps", "substeps", int, "integrator steps per frame", ("stick",)),
)

_CONFIGS = {"string": StringConfig, "stick": StickConfig}

# Fields whose default is computed from the others, and what it is, in words.
_DERIVED = {
    "tension": f"{StringDensity(tension=DEFAULT_TENSION).linear_frequency(DEFAULT_LENGTH):.1f} Hz fundamental",
    "c": f"first mode halves in {DEFAULT_HALF_LIFE:g} s",
    "pendulum_length": "2/3 length",
}


def _help(dest: str, text: str, kinds: tuple[str, ...]) -> str:
    """``text`` with the kinds it applies to and the configs' default, such as ``(string default 20, stick 100)``."""
    if dest in _DERIVED:
        default = f"default: {_DERIVED[dest]}"
    else:
        values = [config_default(_CONFIGS[kind], dest) for kind in kinds]
        if len(set(values)) == 1:
            default = f"default {values[0]:g}"
        else:
            others = "".join(f", {kind} {value:g}" for kind, value in zip(kinds[1:], values[1:]))
            default = f"{kinds[0]} default {values[0]:g}{others}"
    return f"[{'/'.join(kinds)}] {text} ({default})"


def register(subparsers: Any) -> None:
    """Add the ``simulate`` command."""
    p = subparsers.add_parser(
        "simulate",
        help="simulate a ground-truth deflection field (nonlinear damped string, or the pendulum stick of D0)",
        description=(
            "Simulate a deflection field and write it as .npz. `string`: the nonlinear damped string with "
            "energy density p^2/2 + T(sqrt(1+q^2)-1) + b q^4/4, pulled down at a point and released. "
            "`stick`: a rigid stick swinging as a pendulum with white noise on its angular velocity, "
            "deflection z sin(theta) along the stick (the nominal predictor's data set D0). "
            "Options apply to the kind named in their help."
        ),
    )
    p.add_argument("kind", choices=("string", "stick"), help="what to simulate")
    p.add_argument("-o", "--output", required=True, metavar="FIELD.npz", help="output deflection field")
    p.add_argument("--damping", choices=DAMPING_STRUCTURES, default=None,
                   help=f"string damping structure (default {config_default(StringConfig, 'damping')})")
    for flag, dest, typ, text, kinds in _OPTIONS:  # None: the option was not given (see _overrides)
        p.add_argument(flag, dest=dest, type=typ, default=None, help=_help(dest, text, kinds))
    add_json_flag(p)
    p.set_defaults(func=run)


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for flag, dest, _typ, _text, kinds in _OPTIONS:
        value = getattr(args, dest)
        if value is None:
            continue
        if args.kind not in kinds:
            raise ConfigError(f"`{flag}` applies to `simulate {'/'.join(kinds)}`, not `simulate {args.kind}`.")
        out[dest] = value
    if args.damping is not None:
        if args.kind != "string":
            raise ConfigError(f"`--damping` applies to `simulate string`, not `simulate {args.kind}`.")
        out["damping"] = args.damping
    return out


def run(args: argparse.Namespace) -> CommandResult:
    """Simulate, write the field and summarise it."""
    from ..sim import simulate_stick, simulate_string

    overrides = _overrides(args)
    # Validate the output path and the configuration before any work, so bad input writes nothing.
    out = check_output(args.output, suffixes=(".npz",))
    try:
        config = StringConfig(**overrides) if args.kind == "string" else StickConfig(**overrides)
    except ConfigError as exc:
        msg = str(exc)
        for flag, dest, *_ in _OPTIONS:  # name the option the user typed, not the config field
            msg = msg.replace(f"`{dest}`", f"`{flag}`")
        raise ConfigError(msg) from None
    extra: dict[str, Any] = {}
    if args.kind == "string":
        sim = simulate_string(config)
        field = sim.field
        extra = {
            "energy_initial": float(sim.energy[0]),
            "energy_final": float(sim.energy[-1]),
            "damping": config.damping,
            "c": float(config.c),
            "tension": float(config.tension),
            "stiffening": float(config.stiffening),
            "noise_std_m": float(config.noise_std),
            "linear_f1_hz": config.density.linear_frequency(config.length),
        }
    else:
        field = simulate_stick(config)
        prov = field.meta["provenance"]
        extra = {
            "initial_angle_rad": prov["initial_angle_rad"],
            "pendulum_length_m": float(config.pendulum_length),
            "angular_velocity_noise": float(config.angular_velocity_noise),
            "noise_std_m": float(config.noise_std),
            "linear_f_hz": config.angular_frequency / (2 * np.pi),
        }
    field.save(out)
    data = {
        "kind": args.kind,
        "output": str(out),
        "frames": field.n_frames,
        "points": field.n_points,
        "fps": field.fps,
        "duration_s": field.duration,
        "length_m": field.length,
        "max_abs_deflection_m": float(np.nanmax(np.abs(field.s))),
        "seed": int(config.seed),
        **extra,
    }
    text = (
        f"wrote {out}: {args.kind}, {data['frames']} frames x {data['points']} points at {data['fps']:g} fps "
        f"({data['duration_s']:.3g} s), max |s| = {1000 * data['max_abs_deflection_m']:.1f} mm"
    )
    if args.kind == "string":
        text += f", energy {extra['energy_initial']:.4g} -> {extra['energy_final']:.4g}"
    return CommandResult(data=data, text=text, files=[str(out)])
