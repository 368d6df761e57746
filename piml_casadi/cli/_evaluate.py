"""``piml-casadi evaluate``, ``fit`` and ``predict``: GP-dPHS and its baselines on a recording or field."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .._errors import ConfigError
from .._io import check_output
from .._validate import check_fraction, check_int, check_positive
from ..evaluate import DEFAULT_METHODS, METHODS, evaluate
from ..field import DeflectionField
from ..forecast import ForecastConfig, forecast_model
from ..gp import GPdPHS, GPdPHSConfig, load_model, save_model
from ._common import CommandResult, add_ends_option, add_json_flag, config_default, load_input, parse_frames

__all__ = ["register"]

DEFAULT_POINTS = 20
# Every ensemble member is integrated over all forecast frames and kept as a (frames x points) array;
# 100000 frames (over seven minutes at 226 fps) is far beyond any horizon a forecast of a vibrating
# obstacle means anything for, and bounds what a mistyped --duration or --fps can allocate.
MAX_FORECAST_FRAMES = 100_000


def _add_input(p: argparse.ArgumentParser, *, default_frames: str | None) -> None:
    p.add_argument("--frames", metavar="A:B", default=default_frames,
                   help="half-open frame range in the input's own numbering" +
                   (f" (default: {default_frames})" if default_frames else " (default: all)"))
    p.add_argument("--points", type=int, default=None, metavar="N",
                   help=f"points along the obstacle a .mat recording is imported at (default: {DEFAULT_POINTS}); a "
                        ".npz field keeps the positions it holds (N, if given, must be their number)")
    p.add_argument("--keep-repeated", action="store_true",
                   help="keep recording frames that repeat the previous frame exactly (default: mask them, they "
                        "carry no new observation)")
    add_ends_option(p)


def _read(args: argparse.Namespace) -> DeflectionField:
    """The input field: a .npz at its own positions, a .mat imported at ``--points`` positions.

    A field is never resampled along z: spline values between its points would enter the fits as if
    they were observations.
    """
    if args.points is not None:
        check_int(args.points, "--points", minimum=3)
    n_points = DEFAULT_POINTS if args.points is None else args.points
    field = load_input(args.input, parse_frames(args.frames), n_points, mask_repeated=not args.keep_repeated,
                       ends=args.ends)
    if args.points is not None and field.n_points != args.points:
        raise ConfigError(
            f"`--points {args.points}`: `{args.input}` is a field of {field.n_points} points, which is used at the "
            f"positions it has; omit `--points`, or import the recording again with `import-points --points "
            f"{args.points}`."
        )
    return field


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``evaluate``, ``fit`` and ``predict``."""
    samples, seed = config_default(ForecastConfig, "samples"), config_default(ForecastConfig, "seed")
    p = sub.add_parser(
        "evaluate", help="fit GP-dPHS and baselines on the training frames and score their forecasts",
        description=("Fit each method on the first --train-frac of the frames (or all but the last --horizon), "
                     "forecast the rest causally "
                     "and report test NMSE (against the raw observations), 2-sigma coverage, fit and forecast "
                     f"times. Methods: {', '.join(METHODS)}."),
    )
    p.add_argument("input", metavar="REC.mat|FIELD.npz")
    _add_input(p, default_frames=None)
    p.add_argument("--train-frac", type=float, default=None,
                   help="training fraction in (0, 1) (default: 0.8; not with --horizon)")
    p.add_argument("--horizon", type=int, default=None, metavar="H",
                   help="test on the last H frames, forecast from all the frames before them (instead of "
                        "--train-frac)")
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help=f"comma-separated methods (default: {','.join(DEFAULT_METHODS)})")
    p.add_argument("--samples", type=int, default=samples, help=f"GP-dPHS ensemble size (default: {samples})")
    slices = config_default(GPdPHSConfig, "n_slices")
    p.add_argument("--slices", type=int, default=slices,
                   help=f"GP-dPHS derivative-data time slices (default: {slices}; fewer is faster and coarser)")
    p.add_argument("--seed", type=int, default=seed,
                   help=f"seed of the ensemble (samples and state draws) (default: {seed})")
    p.add_argument("--plot", metavar="OUT.png", help="write a figure of the forecasts and their errors")
    add_json_flag(p)
    p.set_defaults(func=run_evaluate)

    p = sub.add_parser("fit", help="fit a GP-dPHS model to a field or recording and write it (.npz)")
    p.add_argument("input", metavar="FIELD.npz|REC.mat")
    p.add_argument("-o", "--output", required=True, metavar="MODEL.npz")
    _add_input(p, default_frames=None)
    damping = config_default(GPdPHSConfig, "damping")
    p.add_argument("--damping", choices=("auto", "viscous", "structural"), default=damping,
                   help=f"damping structure; auto keeps the one whose linear string fits the trajectories better "
                        f"(default: {damping})")
    add_json_flag(p)
    p.set_defaults(func=run_fit)

    p = sub.add_parser("predict", help="forecast a field with a fitted GP-dPHS model")
    p.add_argument("model", metavar="MODEL.npz")
    p.add_argument("--from", dest="history", required=True, metavar="FIELD.npz",
                   help="observed frames; the forecast starts after its last frame")
    p.add_argument("--duration", "--horizon", dest="duration", type=float, required=True, metavar="SECONDS",
                   help="how far to forecast [s] (every other command's --horizon counts steps; --horizon is kept "
                        "here as another name of this option)")
    p.add_argument("-o", "--output", required=True, metavar="FORECAST.npz",
                   help="a deflection field holding the mean, plus an array `std`")
    p.add_argument("--samples", type=int, default=samples, help=f"ensemble size (default: {samples})")
    p.add_argument("--fps", type=float, default=None, help="forecast frame rate (default: the history's)")
    p.add_argument("--seed", type=int, default=seed, help=f"seed of the ensemble (default: {seed})")
    add_json_flag(p)
    p.set_defaults(func=run_predict)


def run_evaluate(args: argparse.Namespace) -> CommandResult:
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise ConfigError(f"`--methods` must be a comma-separated subset of {','.join(METHODS)}; got {args.methods!r}.")
    if args.horizon is not None:
        if args.train_frac is not None:
            raise ConfigError("Give `--train-frac` or `--horizon`, not both: each sets the split.")
        check_int(args.horizon, "--horizon", minimum=1)
    train_frac = 0.8 if args.train_frac is None else args.train_frac
    check_fraction(train_frac, "--train-frac")
    check_int(args.slices, "--slices", minimum=4)
    check_int(args.samples, "--samples", minimum=2)
    check_int(args.seed, "--seed", minimum=0)
    if args.plot:
        check_output(args.plot, inputs=[args.input], suffixes=(".png",), option="--plot")
    field = _read(args)
    gp_cfg = GPdPHSConfig(n_slices=args.slices, n_opt_slices=max(2, min(args.slices, GPdPHSConfig().n_opt_slices)))
    result = evaluate(field, train_frac=train_frac, horizon=args.horizon, methods=methods, seed=args.seed, gp_config=gp_cfg,
                      forecast_config=ForecastConfig(samples=args.samples, seed=args.seed),
                      progress=lambda name: print(f"evaluate: {name} ...", file=sys.stderr, flush=True))
    data = result.to_json()
    files = []
    if args.plot:
        from ..plots import plot_evaluation

        files.append(str(plot_evaluation(result, args.plot)))
        data["plot"] = files[0]
    lines = [f"{data['frames']} frames x {data['points']} points: {data['train_frames']} train, "
             f"{data['test_frames']} test", f"{'method':<15}{'NMSE':>9}{'cov 2sd':>9}{'fit s':>8}{'fc s':>8}  details"]
    for name, r in data["methods"].items():
        cov = "-" if r["coverage_2sigma"] is None else f"{r['coverage_2sigma']:.3f}"
        det = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()
                        if k in ("damping", "c", "tension"))
        lines.append(f"{name:<15}{r['nmse']:>9.4f}{cov:>9}{r['fit_s']:>8.1f}{r['forecast_s']:>8.1f}  {det}")
    return CommandResult(data=data, text="\n".join(lines), files=files)


def run_fit(args: argparse.Namespace) -> CommandResult:
    out = check_output(args.output, inputs=[args.input], suffixes=(".npz",))
    field = _read(args)
    model = GPdPHS(GPdPHSConfig(damping=args.damping)).fit(field)
    save_model(model, out, provenance={"source": str(args.input), "frames": field.frame_numbers.tolist(),
                                       "points": field.n_points, "meta": field.meta})
    data = {"output": str(out), "frames": field.n_frames, "points": field.n_points, "damping": model.damping_,
            "c": model.c_, "force": model.force_, "evidence": model.evidence_, "trajectory_fit": model.trajectory_fit_,
            "lengthscales": list(model.lengthscales_), "sigma_f2": model.sigma_f2_}
    return CommandResult(data=data, text=f"wrote {out}: damping {model.damping_}, c = {model.c_:.4g}", files=[str(out)])


def run_predict(args: argparse.Namespace) -> CommandResult:
    check_positive(args.duration, "--duration", unit="seconds")
    if args.fps is not None:
        check_positive(args.fps, "--fps", unit="frames per second")
    check_int(args.samples, "--samples", minimum=2)
    check_int(args.seed, "--seed", minimum=0)
    out = check_output(args.output, inputs=[args.model, args.history], suffixes=(".npz",))
    model = load_model(args.model)
    history = DeflectionField.load(args.history)
    fps = history.fps if args.fps is None else args.fps
    if fps is None:
        raise ConfigError(f"`--from {args.history}` records no fps; give `--fps`.")
    frames = args.duration * fps  # both finite, but the product may still overflow to inf
    if not frames < MAX_FORECAST_FRAMES + 0.5:
        raise ConfigError(f"`--duration {args.duration}` at {fps:g} fps is {frames:.3g} frames, more than the "
                          f"{MAX_FORECAST_FRAMES} a forecast may have; give a shorter duration or a lower `--fps`.")
    n = round(frames)
    if n < 1:
        raise ConfigError(f"`--duration {args.duration}` is shorter than one frame at {fps:g} fps "
                          f"({1 / fps:.3g} s); give a longer duration.")
    times = history.t[-1] + np.arange(1, n + 1) / fps
    fc = forecast_model(model, history, times, config=ForecastConfig(samples=args.samples, seed=args.seed))
    fc.save(out, meta={"fps": fps, "source": f"predict:{args.model}",
                       "provenance": {"history": str(args.history), "samples": args.samples}}, span=history.span)
    data = {"output": str(out), "frames": int(times.size), "points": int(fc.z.size), "horizon_s": float(n / fps),
            "max_std_m": float(np.max(fc.std))}
    return CommandResult(data=data, text=f"wrote {out}: {n} frames, max std {1e3 * data['max_std_m']:.2f} mm",
                         files=[str(out)])
