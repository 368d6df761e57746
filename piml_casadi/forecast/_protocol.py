"""The one forecaster interface: ``forecast(history, times) -> Forecast``.

Every forecaster of the package (GP-dPHS, the baselines, the nominal LSTM) and of a planner built on it
(an oracle, say) has this method: ``history`` is a :class:`~piml_casadi.DeflectionField` of the frames
observed so far, ``times`` the absolute times to forecast (after its last frame), and the result a
:class:`Forecast` with ``mean`` and ``std`` of shape ``(len(times), n_positions)`` at its ``z``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from scipy.interpolate import CubicSpline

from ..field import DeflectionField
from ._result import Forecast

__all__ = ["Forecaster", "at_positions"]


@runtime_checkable
class Forecaster(Protocol):
    """Anything that forecasts a deflection field from the frames observed so far."""

    def forecast(self, history: DeflectionField, times: np.ndarray) -> Forecast:
        """Forecast at ``times`` (after the last frame of ``history``); ``mean``/``std`` are (T, N)."""
        ...  # pragma: no cover - protocol


def at_positions(z: np.ndarray, s: np.ndarray, z_out: np.ndarray) -> np.ndarray:
    """Values ``s[..., len(z)]`` at ``z_out``: a cubic spline along the last axis, exact where ``z_out = z``."""
    z, z_out = np.asarray(z, dtype=float), np.asarray(z_out, dtype=float)
    if z.size == z_out.size and np.allclose(z, z_out, rtol=0, atol=1e-12):
        return np.asarray(s, dtype=float).copy()
    return CubicSpline(z, s, axis=-1)(z_out)
