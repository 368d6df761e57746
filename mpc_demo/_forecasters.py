"""Forecasters of the obstacle: what each compared planner believes the obstacle will do.

Every forecaster has the package's interface, :class:`piml_casadi.forecast.Forecaster`:
``forecast(history, times) -> Forecast`` with ``history`` the frames observed so far and ``times`` the
horizon times; ``mean`` and ``std`` have shape ``(len(times), n_nodes)`` at the planner's nodes.

- ``oracle``: the true future (std 0), this module's, since only the demo knows the truth;
- ``gp-dphs``: :class:`piml_casadi.forecast.GPdPHSForecaster` learned from the observation window, kappa
  from the conformal calibration of its bands; ``gp-dphs-mean``: the same mean with kappa 0;
- ``nominal-lstm``: the shipped nominal LSTM (std 0);
- ``hold-last``: :class:`piml_casadi.baselines.HoldLast`, the last observed frame held (std 0).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from piml_casadi import DeflectionField
from piml_casadi.forecast import Forecast, at_positions
from piml_casadi.nominal import NominalLSTM, NominalLSTMForecaster, load_nominal

from ._scenario import ObstacleTruth

__all__ = ["OracleForecaster", "LSTMForecaster"]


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
    """The nominal LSTM (10 frames in, 5 out, rolled out), interpolated to the horizon times; std 0.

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
        self.model = model if model is not None else load_nominal()

    def forecast(self, history: DeflectionField, times: np.ndarray) -> Forecast:
        """Forecast the frames up to the last horizon time, linear in time between frames."""
        times = np.asarray(times, dtype=float)
        fps = history.fps or 1.0 / float(np.median(np.diff(history.t)))
        t_last = float(history.t[-1])
        n_steps = max(1, int(math.ceil((times.max() - t_last) * fps - 1e-9)))
        window = history.select_frames(max(0, history.n_frames - self.model.n_history))
        threads = torch.get_num_threads()
        # One thread: these are tiny batches, and torch's thread pool spin-waits against the numpy work
        # of the other forecasters on shared cores (measured 45 ms per LSTM call instead of 0.7 ms).
        torch.set_num_threads(1)
        try:
            frames = NominalLSTMForecaster(self.model).fit(window).predict(n_steps)  # (n_steps, N)
        finally:
            torch.set_num_threads(threads)
        t_frames = t_last + np.arange(0, n_steps + 1) / fps
        all_frames = np.vstack([history.last_complete_frame()[None], frames])
        s = np.stack([np.interp(times, t_frames, all_frames[:, j]) for j in range(history.n_points)], axis=1)
        mean = at_positions(history.z, s, self.z_nodes)
        return Forecast(t=times, z=self.z_nodes, mean=mean, std=np.zeros_like(mean), method=self.name)
