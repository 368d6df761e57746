"""``piml-casadi train-nominal --out DIR``: train your own nominal LSTM on the stick data set D0."""

from __future__ import annotations

import argparse
from typing import Any

from .._errors import ConfigError
from ._common import CommandResult, add_json_flag

__all__ = ["register"]


# Defaults shown in --help; they are TrainConfig's (tests check that they agree). Kept literal so that
# building the parser does not import torch.
HELP_DEFAULTS = {"trajectories": 221, "epochs": 20, "calibration": 5000, "hidden": 64, "layers": 1, "seed": 0,
                 "camera_noise": 0.001}


def register(subparsers: Any) -> None:
    """Add the ``train-nominal`` command."""
    d = HELP_DEFAULTS
    p = subparsers.add_parser(
        "train-nominal",
        help="train the nominal 10-in-5-out LSTM on simulated stick trajectories (D0) and calibrate its monitor",
        description=(
            "Simulate seeded stick trajectories (training, validation, calibration and test sets, disjoint), "
            "train the LSTM with Adam, compute the conformal calibration scores on the held-out calibration "
            "trajectories, and write DIR/nominal_lstm.pt (state dict), DIR/nominal_lstm.json (metadata: "
            "architecture, normalisation, data, seed, time, losses, SHA-256, held-out error) and "
            "DIR/nominal_lstm_calibration.npz. Use the result with `detect --model DIR` or PIML_MODEL_DIR=DIR. "
            f"The defaults ({d['trajectories']} trajectories, {d['epochs']} epochs) take about 5 minutes on one core."
        ),
    )
    p.add_argument("--out", required=True, metavar="DIR", help="existing output directory")
    p.add_argument("--trajectories", type=int, default=None, help=f"training trajectories (default {d['trajectories']})")
    p.add_argument("--epochs", type=int, default=None, help=f"training epochs (default {d['epochs']})")
    p.add_argument("--calibration", type=int, default=None, help=f"calibration trajectories (default {d['calibration']})")
    p.add_argument("--hidden", type=int, default=None, help=f"LSTM hidden size (default {d['hidden']})")
    p.add_argument("--layers", type=int, default=None, help=f"LSTM layers (default {d['layers']})")
    p.add_argument("--seed", type=int, default=None, help=f"seed of data, initialisation and batches (default {d['seed']})")
    p.add_argument("--camera-noise", type=float, default=None, metavar="M",
                   help="white observation noise [m] of the camera: on the calibration and test trajectories and the "
                   f"training inputs (default {d['camera_noise']:g})")
    p.add_argument("--train-noise", type=float, default=None, metavar="M",
                   help="observation noise [m] of the training inputs instead (0: clean; default: the camera noise)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> CommandResult:
    """Run ``train-nominal``."""
    from ..nominal import LSTMConfig, TrainConfig, train_nominal

    given = {
        k: v
        for k, v in (
            ("n_trajectories", args.trajectories),
            ("epochs", args.epochs),
            ("n_calibration", args.calibration),
            ("seed", args.seed),
            ("camera_noise", args.camera_noise),
            ("train_noise", args.train_noise),
        )
        if v is not None
    }
    arch = {k: v for k, v in (("hidden", args.hidden), ("layers", args.layers)) if v is not None}
    try:
        cfg = TrainConfig(lstm=LSTMConfig(**arch), **given)
    except ConfigError as exc:
        raise ConfigError(f"{exc} (check the command-line options)") from None
    res = train_nominal(cfg, out_dir=args.out, progress=not args.no_progress)
    meta = res.model.meta
    data = {
        "weights": str(res.weights_path),
        "metadata": str(res.meta_path),
        "calibration": str(res.calibration_path),
        "sha256": meta["weights"]["sha256"],
        "frames": meta["training"]["frames"],
        "epochs": cfg.epochs,
        "final_train_loss": res.train_losses[-1],
        "final_validation_loss": res.validation_losses[-1],
        "heldout": res.heldout,
        "seconds": res.seconds,
    }
    text = (
        f"trained on {data['frames']} frames for {cfg.epochs} epochs in {sum(res.seconds.values()):.0f} s; "
        f"final losses train {data['final_train_loss']:.3g}, validation {data['final_validation_loss']:.3g}; "
        f"held-out RMSE {res.heldout['rmse']:.3g} (span-normalised), NMSE {res.heldout['nmse']:.3g}\n"
        f"wrote {res.weights_path}, {res.meta_path}, {res.calibration_path}"
    )
    return CommandResult(data=data, text=text, files=[str(res.weights_path), str(res.meta_path), str(res.calibration_path)])
