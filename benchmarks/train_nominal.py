"""Train the shipped nominal LSTM: ``.venv/bin/python benchmarks/train_nominal.py [--out DIR]``.

Runs :func:`piml_casadi.nominal.train_nominal` with the default :class:`TrainConfig` (seed 0, 221
stick trajectories = 100,113 frames of 100 points, 20 epochs, 1 torch thread; the camera's 1 mm white
noise on the training inputs and on the 5000 calibration trajectories of 3 s) and writes
``nominal_lstm.pt``, ``nominal_lstm.json`` and ``nominal_lstm_calibration.npz`` to ``--out`` (default:
the package's ``piml_casadi/models/``, which the editable install of the clone shares, so the result is
what the next wheel ships). Prints the training record. The same is available as
``piml-casadi train-nominal --out DIR``.
"""

from __future__ import annotations

import argparse
import json

from piml_casadi.nominal import TrainConfig, shipped_model_dir, train_nominal


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(shipped_model_dir()), help="output directory (default: %(default)s)")
    parser.add_argument("--trajectories", type=int, default=TrainConfig().n_trajectories)
    parser.add_argument("--epochs", type=int, default=TrainConfig().epochs)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--camera-noise", type=float, default=TrainConfig().camera_noise,
                        help="white observation noise [m] of the calibration and test trajectories (default %(default)s)")
    parser.add_argument("--train-noise", type=float, default=None,
                        help="observation noise [m] of the training inputs (default: the camera noise; 0: clean)")
    args = parser.parse_args()
    cfg = TrainConfig(n_trajectories=args.trajectories, epochs=args.epochs, seed=args.seed,
                      camera_noise=args.camera_noise, train_noise=args.train_noise)
    res = train_nominal(cfg, out_dir=args.out)
    tr = res.model.meta["training"]
    keys = ("frames", "windows", "epochs", "camera_noise_m", "input_noise_m", "final_train_loss", "final_validation_loss", "seconds")
    print(json.dumps({k: tr[k] for k in keys}, indent=2))
    print(json.dumps({"heldout": res.model.meta["heldout"], "weights": res.model.meta["weights"]}, indent=2))


if __name__ == "__main__":
    main()
