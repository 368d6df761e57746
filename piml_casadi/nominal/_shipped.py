"""Locating and loading the shipped nominal model and its stored conformal calibration.

Where the shipped model lives: in the package, ``piml_casadi/models/`` (``nominal_lstm.pt``,
``nominal_lstm.json``, ``nominal_lstm_calibration.npz``), installed with it as package data. It is found
with :mod:`importlib.resources`, which gives the same directory in an installed wheel and in the
editable install of a clone. The environment variable ``PIML_MODEL_DIR`` points elsewhere (for example at
a model trained with ``piml-casadi train-nominal --out DIR``); every loader also takes an explicit
``directory``, which wins over both.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import numpy as np

from .._errors import ConfigError, ModelFileError
from ..conformal import ConformalCalibration, ConformalMonitor, MonitorConfig, SwitchCalibration, calibration_scores
from ._model import MODEL_DIR_ENV, NominalLSTM, _file_error, sha256_file
from ._train import _dataset

__all__ = ["default_model_dir", "shipped_model_dir", "load_nominal", "load_monitor", "DEFAULT_NAME", "MODEL_DIR_ENV"]

DEFAULT_NAME = "nominal_lstm"


def shipped_model_dir() -> Path:
    """The directory of the model shipped in the package, ``piml_casadi/models/``.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ModelFileError
        If the package is imported from a zip archive, whose members are not files that torch and numpy
        can open.
    """
    # The top-level package, since the models sit beside the subpackages rather than in this one.
    found = resources.files(__name__.partition(".")[0]).joinpath("models")
    if not isinstance(found, Path):
        raise _file_error(f"The shipped model `{found}` is inside an archive, not a directory")
    return found


def default_model_dir() -> Path:
    """``$PIML_MODEL_DIR`` if set (and not empty), else :func:`shipped_model_dir`."""
    env = os.environ.get(MODEL_DIR_ENV)
    if env:
        return Path(env)
    return shipped_model_dir()


def load_nominal(directory: str | os.PathLike[str] | None = None, name: str = DEFAULT_NAME) -> NominalLSTM:
    """Load the nominal LSTM (default: the shipped one, see :func:`default_model_dir`).

    Raises
    ------
    ModelFileError
        If the files are missing, damaged, or do not match their recorded hash or architecture.
    """
    return NominalLSTM.load(default_model_dir() if directory is None else directory, name)


def _stored_scores(model: NominalLSTM, directory: Path, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cal = model.meta.get("calibration")
    if not isinstance(cal, dict) or "file" not in cal or "sha256" not in cal:
        raise ModelFileError(f"The metadata of `{directory / name}` has no calibration record; pass recompute=True.")
    path = directory / str(cal["file"])
    if not path.is_file():
        raise ModelFileError(f"Calibration file `{path}` does not exist; restore it or pass recompute=True.")
    if sha256_file(path) != cal["sha256"]:
        raise ModelFileError(f"Calibration file `{path}` does not match the SHA-256 in its metadata; it is damaged.")
    try:
        with np.load(path, allow_pickle=False) as data:
            per_window = np.asarray(data["window_scores"], dtype=float)
            run_lengths = np.asarray(data["run_lengths"], dtype=int)
            stats = np.asarray(data["run_statistics"], dtype=float)
    except (OSError, ValueError, KeyError) as exc:
        raise ModelFileError(f"Calibration file `{path}` cannot be read ({exc}).") from None
    if per_window.ndim != 1 or stats.shape != (run_lengths.size, per_window.size):
        raise ModelFileError(f"Calibration file `{path}` has inconsistent shapes {per_window.shape}, {stats.shape}.")
    return per_window, run_lengths, stats


def load_monitor(
    directory: str | os.PathLike[str] | None = None,
    *,
    config: MonitorConfig | None = None,
    name: str = DEFAULT_NAME,
    recompute: bool = False,
    progress: bool = False,
) -> ConformalMonitor:
    """The conformal monitor of the nominal LSTM, calibrated from the stored calibration scores.

    Parameters
    ----------
    directory : path-like, optional
        Model directory (default :func:`default_model_dir`).
    config : MonitorConfig, optional
        Levels and run length (default ``MonitorConfig()``: delta 0.05, switch_delta 0.01, run of 3).
    name : str
        File stem.
    recompute : bool
        Recompute the calibration scores by simulating the calibration trajectories recorded in the
        metadata (same seeds, duration and camera noise) instead of reading the stored ones (minutes for
        the shipped 5000).
    progress : bool
        Progress bar while recomputing.

    Returns
    -------
    ConformalMonitor

    Raises
    ------
    ModelFileError
        If the model or the calibration file is missing or damaged.
    """
    d = default_model_dir() if directory is None else Path(directory)
    model = load_nominal(d, name)
    cfg = config or MonitorConfig()
    cal_meta = model.meta.get("calibration", {})
    if cfg.reduce != cal_meta.get("reduce", "max"):
        raise ConfigError(
            f"The stored calibration uses reduce={cal_meta.get('reduce')!r}; `config.reduce` must match or recompute."
        )
    if recompute:
        from tqdm.auto import tqdm

        tr = model.meta.get("training", {})
        try:
            # Calibration trajectories as recorded (camera noise, duration); older files: the training ones.
            stick = dict(cal_meta["stick_config"] if "stick_config" in cal_meta else tr["stick_config"])
            n_cal, seed, wseed = int(cal_meta["n_trajectories"]), int(cal_meta["dataset_seed"]), int(cal_meta["window_seed"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"The metadata lacks what is needed to recompute the calibration ({exc}).") from None
        stick.pop("n_points", None)
        fields = _dataset(n_cal, seed, model.n_points, stick)
        per_window, streams = calibration_scores(
            model, tqdm(fields, desc="calibration scores", disable=not progress), reduce=cfg.reduce, seed=wseed
        )
        sw = SwitchCalibration.from_streams(streams, run_length=cfg.run_length, delta=cfg.switch_delta)
    else:
        per_window, run_lengths, stats = _stored_scores(model, d, name)
        hit = np.flatnonzero(run_lengths == cfg.run_length)
        if hit.size == 0:
            raise ConfigError(
                f"The stored switch calibration covers run lengths {run_lengths.tolist()}; for run_length = "
                f"{cfg.run_length} recompute the calibration (recompute=True, `detect --recompute-calibration`)."
            )
        try:
            horizon = int(cal_meta["switch_horizon"])
        except (KeyError, TypeError, ValueError):
            raise ModelFileError("The calibration metadata lacks `switch_horizon`.") from None
        sw = SwitchCalibration.from_statistics(
            stats[hit[0]], run_length=cfg.run_length, horizon=horizon, delta=cfg.switch_delta
        )
    cal = ConformalCalibration.from_scores(per_window, cfg.delta)
    return ConformalMonitor(model, cal, sw, cfg)
