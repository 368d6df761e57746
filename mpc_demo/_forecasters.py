"""Forecasters of the obstacle: what each compared planner believes the obstacle will do.

Every forecaster has the package's interface, :class:`piml_casadi.forecast.Forecaster`:
``forecast(history, times) -> Forecast`` with ``history`` the frames observed so far and ``times`` the
horizon times; ``mean`` and ``std`` have shape ``(len(times), grid)`` at the planner's nodes.

- ``oracle``: the true future (std 0), this module's, since only the demo knows the truth;
- ``gp-dphs``: :class:`piml_casadi.forecast.GPdPHSForecaster` learned from the observation window, kappa
  from the conformal calibration of its bands; ``gp-dphs-mean``: the same mean with kappa 0;
- ``nominal-lstm``: the shipped nominal LSTM (std 0);
- ``hold-last``: :class:`piml_casadi.baselines.HoldLast`, the last observed frame held (std 0).
"""

from __future__ import annotations

import numpy as np

from piml_casadi import DeflectionField
from piml_casadi.forecast import Forecast, at_positions
from piml_casadi.nominal import NominalLSTM, NominalLSTMForecaster, load_nominal

from ._scenario import ObstacleTruth

__all__ = ["OracleForecaster", "LSTMForecaster", "nominal_branch"]


class OracleForecaster:
    """The true future motion, std 0 (the best any forecaster can do)."""

    name = "oracle"

    def __init__(self, truth: ObstacleTruth, z_nodes: np.ndarray) -> None:
        self.truth = truth
        self.z_nodes = np.asarray(z_nodes, dtype=float)

    def forecast(self, history: DeflectionField, times: np.ndarray) -> Forecast:
        """True deflection at ``times`` (``history`` is not needed)."""
        times = np.asarray(times, dtype=float)
        mean = self.truth.at(times, self.z_nodes)
        return Forecast(t=times, z=self.z_nodes, mean=mean, std=np.zeros_like(mean), method=self.name)


class LSTMForecaster:
    """The nominal LSTM (:class:`piml_casadi.nominal.NominalLSTMForecaster`) at the planner's nodes; std 0.

    Parameters
    ----------
    z_nodes : array_like
        Planner nodes [m].
    model : NominalLSTM, optional
        Default: the shipped model.
    """

    name = "nominal-lstm"

    def __init__(self, z_nodes: np.ndarray, model: NominalLSTM | None = None) -> None:
        self.z_nodes = np.asarray(z_nodes, dtype=float)
        self.lstm = NominalLSTMForecaster(model if model is not None else load_nominal())

    def forecast(self, history: DeflectionField, times: np.ndarray) -> Forecast:
        """The LSTM's forecast of ``times`` (frames rolled out, linear in time between them) at the nodes."""
        f = self.lstm.fit(history).forecast(history, times)
        mean = at_positions(f.z, f.mean, self.z_nodes)
        return Forecast(t=f.t, z=self.z_nodes, mean=mean, std=np.zeros_like(mean), method=self.name)


def nominal_branch(z_nodes: np.ndarray, planner: object, *, delta: float = 0.05, model: NominalLSTM | None = None,
                   **options: object) -> object:
    """The ``pnp`` planner's nominal branch: the LSTM with its band calibrated in distribution.

    :class:`piml_casadi.nominal.CalibratedNominalForecaster` at the planner's nodes, horizon and step
    (``planner`` is a :class:`PlannerConfig`), calibrated; ``options`` go to it.
    """
    from piml_casadi.nominal import CalibratedNominalForecaster

    return CalibratedNominalForecaster(z_nodes, model, horizon=planner.horizon, dt=planner.dt, delta=delta,
                                       **options).calibrate()
