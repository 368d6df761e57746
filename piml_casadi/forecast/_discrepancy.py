"""Model error that grows with lead time: a white force on the string, its intensity learned from the
model's own k-step residuals on the frames it was fitted to.

A GP-dPHS's std covers the uncertainty of its Hamiltonian (the ensemble) and of the state (the estimate);
neither covers what the model class cannot express (an unmodelled force, the clamps' motion, a damping
law between the two it knows), and that error grows with the lead time. It is modelled as process noise:
a white force of intensity ``q`` on the momentum of every interior node, whose effect on the deflection
after ``tau`` comes from the linear flow about the equilibrium
(:meth:`MovingHorizonEstimator.process_response`, ``q * b(tau, z)``).

``q`` is the maximum of the composite likelihood of the residuals ``r`` of forecasts made from the
training frames at the lead times the forecasts will be used for: each entry ``r ~ N(0, a + q b)``,
``a`` the variance the forecast already carries (ensemble plus state) plus the target's own. Entries of
overlapping forecasts are not independent; the composite likelihood still estimates ``q`` consistently
but not its uncertainty, and none is claimed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from .._errors import DataError
from .._validate import check_nonnegative

__all__ = ["ProcessNoise", "fit_process_noise"]


@dataclass(frozen=True, kw_only=True)
class ProcessNoise:
    """A learned process-noise intensity and how it was learned.

    Attributes
    ----------
    intensity : float
        ``q`` (0: the residuals need no more variance than the forecast carries).
    n_origins : int
        Forecasts whose residuals it was learned from.
    max_lead : float
        Longest lead time among those residuals [s].
    variance_ratio : float
        Mean of ``r^2 / a`` before it (how much the residuals exceed the carried variance).
    calibrated_ratio : float
        Mean of ``r^2 / (a + q b)`` after it (about 1 when the growth law fits).
    observation_var : float or None
        Variance of a new observation about the forecast of the motion [m^2]: the maximum-likelihood
        ``v`` of the same forecasts' residuals against the raw frames, ``N(0, a + q b + v)`` (None: not
        learned). What a prediction band for the camera's points adds to the std.
    """

    intensity: float
    n_origins: int = 0
    max_lead: float = 0.0
    variance_ratio: float = math.nan
    calibrated_ratio: float = math.nan
    observation_var: float | None = None

    def __post_init__(self) -> None:
        check_nonnegative(self.intensity, "intensity")
        if self.observation_var is not None:
            check_nonnegative(self.observation_var, "observation_var")

    def to_dict(self) -> dict:
        """The fields as plain numbers (for JSON)."""
        return {"intensity": self.intensity, "n_origins": self.n_origins, "max_lead_s": self.max_lead,
                "variance_ratio": self.variance_ratio, "calibrated_ratio": self.calibrated_ratio,
                "observation_var": self.observation_var}


def fit_process_noise(residuals: np.ndarray, carried_var: np.ndarray, response: np.ndarray, *,
                      max_lead: float = 0.0) -> ProcessNoise:
    """Maximum-likelihood intensity ``q`` of ``r ~ N(0, a + q b)`` over every finite entry.

    Parameters
    ----------
    residuals : ndarray (B, T, N)
        Forecast minus target, ``B`` forecasts, ``T`` lead times, ``N`` points (NaN: not scored).
    carried_var : ndarray (B, T, N)
        ``a``: the variance each entry already carries, > 0.
    response : ndarray (T, N) or (B, T, N)
        ``b``: the variance per unit intensity (:meth:`MovingHorizonEstimator.process_response`).
    max_lead : float
        Longest lead time, recorded in the result [s].

    Raises
    ------
    DataError
        On mismatched shapes, no finite entry, or a non-positive carried variance.
    """
    r = np.asarray(residuals, dtype=float)
    a = np.asarray(carried_var, dtype=float)
    if r.ndim != 3 or a.shape != r.shape:
        raise DataError(f"`residuals` {r.shape} and `carried_var` {a.shape} must share a shape (B, T, N).")
    b = np.broadcast_to(np.asarray(response, dtype=float), r.shape)
    ok = np.isfinite(r) & np.isfinite(a) & np.isfinite(b)
    if not ok.any():
        raise DataError("No finite residual to learn the process noise from.")
    r2, a, b = r[ok] ** 2, a[ok], b[ok]
    if np.any(a <= 0):
        raise DataError("`carried_var` must be > 0 (add the target's variance).")

    def nll(q: float) -> float:
        v = a + q * b
        return float(np.sum(np.log(v) + r2 / v))

    # q = 0 is optimal when the derivative there is >= 0: sum b (1/a - r^2/a^2) >= 0.
    q = 0.0
    if float(np.sum(b * (r2 - a) / a**2)) > 0 and float(np.max(b)) > 0:
        # The optimum lies where q b is of the order of the excess r^2 - a: bracket it in log q.
        scale = float(np.sum(b * np.maximum(r2 - a, 0.0)) / np.sum(b * b))
        lo, hi = math.log(max(scale, 1e-300)) - 12, math.log(max(scale, 1e-300)) + 6
        res = minimize_scalar(lambda lq: nll(math.exp(lq)), bounds=(lo, hi), method="bounded",
                              options={"xatol": 1e-4})
        q = math.exp(float(res.x)) if nll(math.exp(float(res.x))) < nll(0.0) else 0.0
    n_b = int(np.any(np.isfinite(residuals), axis=(1, 2)).sum())
    return ProcessNoise(intensity=q, n_origins=n_b, max_lead=float(max_lead),
                        variance_ratio=float(np.mean(r2 / a)), calibrated_ratio=float(np.mean(r2 / (a + q * b))))
