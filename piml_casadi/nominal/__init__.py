"""The nominal data-driven predictor: a 10-frames-in, 5-frames-out LSTM trained on the stick data set D0.

Public names: :class:`NominalLSTM` (the predictor, a :class:`~piml_casadi.conformal.WindowPredictor`),
:class:`LSTMConfig`, :class:`TrainConfig` and :func:`train_nominal` (training), :func:`load_nominal` and
:func:`load_monitor` (the shipped model and its conformal monitor; :func:`default_model_dir` and
:func:`shipped_model_dir` say where they are), and the forecasting baselines
:class:`NominalLSTMForecaster` (``nominal-lstm``) and :class:`RetrainedLSTMForecaster` (``lstm-retrained``),
and :class:`CalibratedNominalForecaster`, the nominal forecast at a planner's nodes with a split-conformal
band calibrated on in-distribution stick forecasts.
"""

from __future__ import annotations

from ._baselines import (
    BASELINES as BASELINES,
    NominalLSTMForecaster as NominalLSTMForecaster,
    RetrainConfig as RetrainConfig,
    RetrainedLSTMForecaster as RetrainedLSTMForecaster,
    make_baseline as make_baseline,
)
from ._band import CalibratedNominalForecaster as CalibratedNominalForecaster
from ._model import LSTMConfig as LSTMConfig, NominalLSTM as NominalLSTM
from ._shipped import (
    default_model_dir as default_model_dir,
    load_monitor as load_monitor,
    load_nominal as load_nominal,
    shipped_model_dir as shipped_model_dir,
)
from ._train import TrainConfig as TrainConfig, TrainResult as TrainResult, heldout_error as heldout_error, train_nominal as train_nominal

__all__ = [
    "BASELINES",
    "CalibratedNominalForecaster",
    "LSTMConfig",
    "NominalLSTM",
    "NominalLSTMForecaster",
    "RetrainConfig",
    "RetrainedLSTMForecaster",
    "TrainConfig",
    "TrainResult",
    "default_model_dir",
    "heldout_error",
    "load_monitor",
    "load_nominal",
    "make_baseline",
    "shipped_model_dir",
    "train_nominal",
]
