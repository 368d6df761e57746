"""``piml-casadi detect FIELD.npz|REC.mat``: conformal OOD monitoring of the nominal predictor."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

from .._errors import DataError
from .._io import check_output
from .._validate import check_int
from ..conformal import MonitorConfig, MonitorResult
from ..plots import save_figure
from ._common import CommandResult, add_ends_option, add_json_flag, add_monitor_options, load_input, parse_frames

__all__ = ["register", "plot_monitor"]


def register(subparsers: Any) -> None:
    """Add the ``detect`` command."""
    p = subparsers.add_parser(
        "detect",
        help="flag out-of-distribution motion with the nominal LSTM's conformal monitor",
        description=(
            "Forecast every window of 10 frames -> 5 frames with the nominal LSTM, score it (max over the 5 "
            "steps of the per-step RMS error, span-normalised), compare with the conformal threshold "
            "calibrated on held-out stick trajectories (k = ceil((K+1)(1-delta))-th smallest calibration "
            "score) and report per-window p-values and flags, and the persistent decision: OOD once RUN "
            "consecutive windows exceed both the threshold and the stream-calibrated switch level (false "
            "switch probability <= SWITCH_DELTA on in-distribution streams within the calibrated horizon). "
            "The calibration scores are read from the model directory (computed at training time)."
        ),
    )
    p.add_argument("input", metavar="FIELD.npz|REC.mat", help="deflection field (.npz) or tracked-points recording (.mat)")
    add_monitor_options(p, MonitorConfig)
    p.add_argument("--frames", default=None, metavar="A:B", help="half-open frame range in the input's own numbering")
    p.add_argument(
        "--points", type=int, default=None,
        help="points to import from a .mat recording (default: the model's count, 100)",
    )
    add_ends_option(p)
    p.add_argument("--model", default=None, metavar="DIR",
                   help="model directory (default: $PIML_MODEL_DIR, else the model shipped in the package)")
    p.add_argument(
        "--recompute-calibration", action="store_true",
        help="recompute the calibration scores from the recorded calibration trajectories (minutes)",
    )
    p.add_argument("--plot", default=None, metavar="OUT.png", help="write scores against threshold over time")
    add_json_flag(p)
    p.set_defaults(func=run)


def plot_monitor(result: MonitorResult, path: str | Path, *, title: str = "") -> Path:
    """Plot window scores against the threshold and decision level over time; write PNG atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    x = result.window_end_frames
    sc = np.asarray(result.scores, dtype=float)
    ax.semilogy(x, sc, ".-", lw=0.8, ms=3, label="window score")
    if np.isfinite(result.threshold):
        ax.axhline(result.threshold, color="tab:orange", ls="--", label=f"threshold (delta = {result.delta:g})")
    if np.isfinite(result.switch_threshold) and result.switch_threshold > result.threshold:
        ax.axhline(result.switch_threshold, color="tab:red", ls=":", label="switch level")
    fl = np.asarray(result.flags, dtype=bool)
    if fl.any():
        ax.plot(x[fl], sc[fl], "x", color="tab:red", ms=5, label="flagged")
    if result.first_ood_frame is not None:
        ax.axvspan(result.first_ood_frame, x[-1], color="tab:red", alpha=0.08, label="declared OOD")
        ax.axvline(result.first_ood_frame, color="tab:red", lw=1)
    ax.set_xlabel("frame (last observed frame of the window)")
    ax.set_ylabel("score (span-normalised RMS)")
    ax.set_title(title or "conformal OOD monitor")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    return Path(path)


def result_json(result: MonitorResult) -> dict[str, Any]:
    """The ``--json`` object (exactly the documented keys)."""
    windows = [
        {
            "start_frame": int(s),
            "end_frame": int(e),
            "score": None if not math.isfinite(sc) else float(sc),
            "p_value": None if not math.isfinite(p) else float(p),
            "flag": bool(f),
            "ood": bool(o),
        }
        for s, e, sc, p, f, o in zip(
            result.window_start_frames, result.window_end_frames, result.scores, result.p_values, result.flags, result.ood
        )
    ]
    return {
        "delta": result.delta,
        "threshold": result.threshold,
        "calibration_size": result.calibration_size,
        "windows": windows,
        "flags": int(np.sum(result.flags)),
        "ood": result.declared_ood,
        "first_ood_frame": result.first_ood_frame,
    }


def run(args: argparse.Namespace) -> CommandResult:
    """Run ``detect``."""
    from ..nominal import load_monitor, load_nominal

    cfg = MonitorConfig(delta=args.delta, switch_delta=args.switch_delta, run_length=args.run_length)
    if args.points is not None:
        check_int(args.points, "--points", minimum=3)
    if args.plot is not None:
        check_output(args.plot, inputs=[args.input], suffixes=(".png",), option="--plot")
    frames = parse_frames(args.frames)
    model_dir = args.model
    n_points = args.points or load_nominal(model_dir).n_points
    field = load_input(args.input, frames, n_points, ends=args.ends)
    monitor = load_monitor(model_dir, config=cfg, recompute=args.recompute_calibration, progress=True)
    span = monitor.predictor.n_history + monitor.predictor.n_horizon
    if field.n_frames < span:
        raise DataError(
            f"`{args.input}` has {field.n_frames} frames in the selected range; one window needs {span} "
            f"({monitor.predictor.n_history} history + {monitor.predictor.n_horizon} forecast)."
        )
    result = monitor.run(field)
    files: list[str] = []
    if args.plot is not None:
        files.append(str(plot_monitor(result, args.plot, title=f"detect: {Path(args.input).name}")))
    data = result_json(result)
    thr = "inf (calibration set too small)" if not math.isfinite(result.threshold) else f"{result.threshold:.4g}"
    lines = [
        f"{Path(args.input).name}: {result.n_windows} windows (frames {int(result.window_start_frames[0])}"
        f"..{int(result.window_end_frames[-1])}), threshold {thr} at delta {result.delta:g} "
        f"(K = {result.calibration_size} calibration windows)",
        f"flagged windows: {data['flags']} ({100 * data['flags'] / max(result.n_windows, 1):.1f}%), "
        f"median score {np.nanmedian(result.scores):.4g}",
        (
            f"OOD declared at frame {result.first_ood_frame} (run of {result.run_length} windows above "
            f"{monitor.decision_level:.4g}; false-switch bound {monitor.config.switch_delta:g})"
            if result.declared_ood
            else "no OOD declared (in distribution)"
        ),
    ]
    if files:
        lines.append(f"wrote {files[0]}")
    return CommandResult(data=data, text="\n".join(lines), files=files)
