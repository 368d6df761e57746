"""Train the shipped nominal LSTM: ``.venv/bin/python benchmarks/train_nominal.py [--out DIR]``.

Runs :func:`piml_casadi.nominal.train_nominal` with the default :class:`TrainConfig` (seed 0, 221
stick trajectories = 100,113 frames of 100 points, 20 epochs, 1 torch thread) and writes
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
    args = parser.parse_args()
    res = train_nominal(TrainConfig(n_trajectories=args.trajectories, epochs=args.epochs, seed=args.seed), out_dir=args.out)
    tr = res.model.meta["training"]
    print(json.dumps({k: tr[k] for k in ("frames", "windows", "epochs", "final_train_loss", "final_validation_loss", "seconds")}, indent=2))
    print(json.dumps({"heldout": res.model.meta["heldout"], "weights": res.model.meta["weights"]}, indent=2))


if __name__ == "__main__":
    main()
