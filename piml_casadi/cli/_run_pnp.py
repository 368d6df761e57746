"""``piml-casadi run-pnp REC.mat|FIELD.npz``: the plug-and-play pipeline (nominal LSTM, conformal switch, GP-dPHS)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

from .._io import check_output
from .._validate import check_int
from ..pnp import BRANCHES, PlugAndPlay, PnPConfig, PnPResult
from ..plots import save_figure
from ._common import (
    CommandResult, add_ends_option, add_json_flag, add_monitor_options, config_default, load_input, parse_frames,
)

__all__ = ["register", "plot_pnp", "result_json"]

_COLOURS = {"nominal": "tab:blue", "physics": "tab:green", "none": "tab:gray"}


def register(subparsers: Any) -> None:
    """Add the ``run-pnp`` command."""
    p = subparsers.add_parser(
        "run-pnp",
        help="stream a recording through the nominal LSTM, its conformal monitor and, after OOD, GP-dPHS",
        description=(
            "Stream the frames one at a time: the conformal monitor scores every window of the nominal LSTM "
            "(as in `detect`); while it says in distribution, forecasts of the next HORIZON frames come from "
            "the LSTM. When it declares OOD, GP-dPHS is fitted once on the newest FIT_FRAMES frames (waiting for "
            "MIN_FIT_FRAMES) and every later forecast (mean and std, from the newest FIT_FRAMES frames) comes "
            "from the physics model, with evaluate's GP-dPHS and forecast options: at the fit frame it is "
            "evaluate's forecast with the fit frames as training frames. A .mat recording is imported with "
            "--ends (default fit, as evaluate) and its repeated frames masked for the physics branch. A "
            "forecast is made at every EVERY-th frame whose HORIZON following frames were observed, and "
            "scored against them (NMSE per branch)."
        ),
    )
    p.add_argument("input", metavar="REC.mat|FIELD.npz", help="tracked-points recording (.mat) or deflection field (.npz)")
    p.add_argument("--frames", default=None, metavar="A:B", help="half-open frame range in the input's own numbering")
    add_monitor_options(p, PnPConfig)
    for flag, name, text in (
        ("--every", "every", "forecast at every K-th frame"),
        ("--horizon", "horizon", "frames per forecast"),
        ("--fit-frames", "fit_frames", "newest frames GP-dPHS is fitted on"),
        ("--min-fit-frames", "min_fit_frames", "fewest frames to fit on"),
    ):
        default = config_default(PnPConfig, name)
        p.add_argument(flag, type=int, default=default, help=f"{text} (default {default})")
    samples = config_default(PnPConfig, "forecast").samples
    p.add_argument("--samples", type=int, default=samples,
                   help=f"sample Hamiltonians per physics forecast (default {samples})")
    p.add_argument("--points", type=int, default=20, help="points to import from a .mat recording (default 20)")
    add_ends_option(p)
    p.add_argument(
        "--keep-repeated", action="store_true",
        help=(".mat input: let GP-dPHS see frames that repeat the previous one (default: masked for the physics "
              "branch and the scoring; the LSTM always reads complete frames)"),
    )
    p.add_argument("--model", default=None, metavar="DIR",
                   help="nominal model directory (default: $PIML_MODEL_DIR, else the model shipped in the package)")
    p.add_argument("--plot", default=None, metavar="OUT.png", help="write scores and forecast errors over time")
    add_json_flag(p)
    p.set_defaults(func=run)


def plot_pnp(result: PnPResult, path: str | Path, *, title: str = "") -> Path:
    """Plot window scores against the threshold, and each forecast's NMSE coloured by branch; write PNG atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    sc = np.asarray(result.scores, dtype=float)
    ax0.semilogy(result.window_end_frames, sc, ".-", lw=0.8, ms=3, label="window score")
    if math.isfinite(result.threshold):
        ax0.axhline(result.threshold, color="tab:orange", ls="--", label=f"threshold (delta = {result.delta:g})")
    if math.isfinite(result.decision_level) and result.decision_level > result.threshold:
        ax0.axhline(result.decision_level, color="tab:red", ls=":", label="switch level")
    for ax in (ax0, ax1):
        if result.switch_frame is not None:
            ax.axvline(result.switch_frame, color="tab:red", lw=1, label="OOD declared" if ax is ax0 else None)
        if result.fit_frame is not None:
            ax.axvline(result.fit_frame, color="tab:green", lw=1, ls="--", label="GP-dPHS fitted" if ax is ax0 else None)
    ax0.set_ylabel("score (span-normalised RMS)")
    ax0.legend(loc="best", fontsize=8)
    for b in BRANCHES:
        sel = result.branches == b
        if sel.any():
            ax1.semilogy(result.origin_frames[sel], result.errors[sel], "o", ms=4, color=_COLOURS[b], label=b)
    ax1.set_xlabel("frame")
    ax1.set_ylabel("forecast NMSE (next frames)")
    ax1.legend(loc="best", fontsize=8)
    ax0.set_title(title or "plug-and-play pipeline")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    return Path(path)


def result_json(result: PnPResult) -> dict[str, Any]:
    """The ``--json`` object."""
    return {
        "switch_frame": result.switch_frame,
        "fit_frame": result.fit_frame,
        "fit_range": None if result.fit_range is None else list(result.fit_range),
        "fit_message": result.fit_message,
        "branches": result.branch_counts(),
        "nmse": dict(result.branch_nmse),
        "delta": result.delta,
        "threshold": result.threshold,
        "decision_level": result.decision_level,
        "calibration_size": result.calibration_size,
        "windows": int(result.scores.size),
        "flags": int(np.sum(result.flags)),
        "forecasts": [
            {"origin_frame": int(o), "branch": str(b), "nmse": None if not math.isfinite(e) else float(e)}
            for o, b, e in zip(result.origin_frames, result.branches, result.errors)
        ],
    }


def run(args: argparse.Namespace) -> CommandResult:
    """Run ``run-pnp``."""
    from ..forecast import ForecastConfig

    check_int(args.points, "--points", minimum=3)
    check_int(args.samples, "--samples", minimum=2, reason="(for a standard deviation)")
    if args.plot is not None:
        check_output(args.plot, inputs=[args.input], suffixes=(".png",), option="--plot")
    cfg = PnPConfig(
        delta=args.delta, switch_delta=args.switch_delta, run_length=args.run_length, fit_frames=args.fit_frames,
        min_fit_frames=args.min_fit_frames, horizon=args.horizon, every=args.every,
        forecast=ForecastConfig(samples=args.samples), model_dir=args.model, progress=True,
    )
    frames = parse_frames(args.frames)
    field = load_input(args.input, frames, args.points, ends=args.ends)
    physics = None
    if Path(args.input).suffix.lower() == ".mat" and not args.keep_repeated:
        physics = load_input(args.input, frames, args.points, mask_repeated=True, ends=args.ends)
    result = PlugAndPlay(cfg).run(field, physics_field=physics)
    files: list[str] = []
    if args.plot is not None:
        files.append(str(plot_pnp(result, args.plot, title=f"run-pnp: {Path(args.input).name}")))
    data = result_json(result)
    counts = data["branches"]
    nm = ", ".join(f"{b} {v:.4g}" for b, v in result.branch_nmse.items()) or "none"
    lines = [
        f"{Path(args.input).name}: {field.n_frames} frames ({int(field.frame_numbers[0])}.."
        f"{int(field.frame_numbers[-1])}), {data['windows']} windows, {data['flags']} flagged "
        f"(threshold {result.threshold:.4g} at delta {result.delta:g}, K = {result.calibration_size})",
        (
            f"OOD declared at frame {result.switch_frame}; GP-dPHS fitted on frames "
            f"{result.fit_range[0]}..{result.fit_range[1]} at frame {result.fit_frame}"
            if result.fit_range is not None
            else (f"OOD declared at frame {result.switch_frame}; no physics model ({result.fit_message or 'too few frames'})"
                  if result.switched else "no OOD declared: nominal forecasts throughout")
        ),
        f"forecasts: {counts['nominal']} nominal, {counts['physics']} physics, {counts['none']} none; NMSE: {nm}",
    ]
    if files:
        lines.append(f"wrote {files[0]}")
    return CommandResult(data=data, text="\n".join(lines), files=files)
