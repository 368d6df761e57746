"""The forecaster interface the monitor works with."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..field import DeflectionField


@runtime_checkable
class WindowPredictor(Protocol):
    """What the monitor needs from a forecaster.

    Attributes
    ----------
    n_history : int
        Frames the predictor reads.
    n_horizon : int
        Frames it forecasts.
    """

    n_history: int
    n_horizon: int

    def prepare(self, field: DeflectionField) -> np.ndarray:  # pragma: no cover - protocol
        """Frames of ``field`` in the predictor's working units, shape (T, N'); NaN where masked."""

    def predict(self, history: np.ndarray) -> np.ndarray:  # pragma: no cover - protocol
        """Forecast (B, n_horizon, N') from prepared histories (B, n_history, N')."""
