"""What a forecast returns: the state estimate it starts from and the forecast itself."""

from __future__ import annotations

import os
from dataclasses import dataclass, field as dc_field
from pathlib import Path

import numpy as np

from ..field import DeflectionField

__all__ = ["Forecast", "StateEstimate"]


@dataclass(frozen=True, eq=False)
class StateEstimate:
    """Causal estimate of the string's state at time ``t``.

    Attributes
    ----------
    t : float
        Time of the estimate [s] (the last frame of the history, unless asked for later).
    z : ndarray (M,)
        Positions of the estimate [m].
    s, v : ndarray (M,)
        Posterior means of deflection [m] and velocity [m/s].
    cov : ndarray (2M, 2M)
        Joint posterior covariance of ``(s, v)``.
    noise_var : float
        Observation noise variance the estimator learned [m^2].
    state_cov : ndarray (n_state, n_state) or None
        Covariance of the model's state (from :class:`MovingHorizonEstimator`).
    x : ndarray (n_state,) or None
        The model's state (from :class:`MovingHorizonEstimator`).
    """

    t: float
    z: np.ndarray
    s: np.ndarray
    v: np.ndarray
    cov: np.ndarray
    noise_var: float
    state_cov: np.ndarray | None = None
    x: np.ndarray | None = None

    def draw(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` joint draws of ``(s, v)``, each (n, M)."""
        m = self.z.size
        w, V = np.linalg.eigh(self.cov)
        root = V * np.sqrt(np.clip(w, 0.0, None))
        d = rng.standard_normal((n, 2 * m)) @ root.T
        return self.s + d[:, :m], self.v + d[:, m:]


@dataclass(frozen=True, eq=False)
class Forecast:
    """A forecast of deflection at times ``t`` and positions ``z``.

    Attributes
    ----------
    t : ndarray (T,)
    z : ndarray (N,)
    mean : ndarray (T, N)
        Forecast mean [m].
    std : ndarray (T, N) or None
        Standard deviation of the forecast of the true deflection [m]; None for point forecasts.
    noise_var : float
        Observation noise variance to add for a band around *observations* [m^2].
    method : str
        The forecaster (``"gp-dphs"``, ``"linear-wave"``, ...).
    backend : str
        What computed it, for methods with more than one way (``"numpy"``, ``"casadi"``, ``"adaptive"``
        for the package's adaptive integrator); empty otherwise.
    info : dict
        Method-specific details (for example the number of failed ensemble members, or why a forecast
        came from another back end than the one configured: ``"fallback"``).
    """

    t: np.ndarray
    z: np.ndarray
    mean: np.ndarray
    std: np.ndarray | None
    noise_var: float = 0.0
    method: str = ""
    backend: str = ""
    info: dict = dc_field(default_factory=dict)

    @property
    def predictive_std(self) -> np.ndarray | None:
        """Standard deviation of a new observation: ``sqrt(std^2 + noise_var)`` (None without std)."""
        return None if self.std is None else np.sqrt(self.std**2 + self.noise_var)

    def to_field(self, meta: dict | None = None, *, span: tuple[float, float] | None = None) -> DeflectionField:
        """The forecast mean as a :class:`DeflectionField`; ``span``: its fixed ends (default ``(z[0], z[-1])``),
        the history's ``span`` for a forecast at the history's positions."""
        return DeflectionField(t=self.t, z=self.z, s=self.mean, meta=meta or {"source": f"forecast:{self.method}"},
                               span=span)

    def save(self, path: str | os.PathLike[str], meta: dict | None = None, *,
             span: tuple[float, float] | None = None) -> Path:
        """Write the forecast as a deflection-field file (the mean, with ``span`` as in :meth:`to_field`) with
        extra arrays ``std`` and ``predictive_std`` (NaN for point forecasts); :meth:`DeflectionField.load`
        reads its mean."""
        f = self.to_field(meta, span=span)
        nan = np.full_like(self.mean, np.nan)
        extra = {"std": nan if self.std is None else self.std,
                 "predictive_std": nan if self.std is None else self.predictive_std}
        return f.save(path, extra_arrays=extra)
