"""Ensembles of closed-form densities: one batched gradient, one fixed-step integrator, one set of statistics.

:class:`EnsembleGrad` evaluates the gradients of several densities of one fitted GP-dPHS in one vectorised
call; :func:`rk4_step` is the classical Runge-Kutta step (written once for numpy arrays and CasADi symbols:
the export builds its functions from it); :func:`rk4_ensemble` integrates a batch of states with it; and
:func:`ensemble_statistics` is the one definition of a forecast's mean and standard deviation.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np

from .._errors import ConfigError, DataError
from ..gp import rff_grads, se_expansion_moments, se_moment_weights
from ..pde import StringPDE

__all__ = ["EnsembleGrad", "ensemble_statistics", "ensemble_variance", "rk4_ensemble", "rk4_step"]

X = TypeVar("X")


def rk4_step(f: Callable[[X], X], x: X, h: float) -> X:
    """One classical Runge-Kutta step of ``dx/dt = f(x)`` from ``x`` over ``h``.

    Written with ``+`` and ``*`` only, so ``x`` may be a numpy array (any batch shape ``f`` accepts) or a
    CasADi symbol: the numpy integrator and the exported CasADi functions take the same steps.
    """
    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def ensemble_variance(samples: Sequence[X]) -> X:
    """Unbiased variance of ``K >= 2`` draws, each a numpy array or a CasADi expression of one shape.

    ``sum_k (s_k - avg)^2 / (K - 1)`` with ``avg`` the draws' average (two passes, as ``numpy.var``).
    Written with ``+``, ``-``, ``*`` and ``/`` only, so the exported ``forecast`` function computes its
    std with this same definition.
    """
    K = len(samples)
    if K < 2:
        raise DataError(f"An ensemble standard deviation needs at least 2 samples; got {K}.")
    avg = sum(samples[1:], samples[0]) / K
    return sum(((s - avg) * (s - avg) for s in samples[1:]), (samples[0] - avg) * (samples[0] - avg)) / (K - 1)


def ensemble_statistics(centre: np.ndarray, samples: np.ndarray, *, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The forecast's mean and standard deviation from an ensemble: the one definition the package uses.

    Parameters
    ----------
    centre : ndarray
        The trajectory of the posterior-mean model: the forecast mean (it carries no Monte Carlo noise).
    samples : ndarray
        Trajectories of the sample models, stacked along ``axis`` (at least two).
    axis : int
        The members' axis of ``samples``.

    Returns
    -------
    mean, std : ndarray
        ``centre`` itself, and the square root of :func:`ensemble_variance` of the samples.

    Raises
    ------
    DataError
        If fewer than two samples are given.
    """
    draws = list(np.moveaxis(np.asarray(samples, dtype=float), axis, 0))
    return np.asarray(centre, dtype=float), np.sqrt(ensemble_variance(draws))


class EnsembleGrad:
    """Gradients of several closed-form densities at once: member ``m`` acts on ``p[m], q[m]``.

    Parameters
    ----------
    densities : list
        The posterior-mean :class:`~piml_casadi.gp.SEGradientExpansion` and/or
        :class:`~piml_casadi.gp.SampleDensity` objects of one model; all expansions must share their
        centres, length scales and signal variance (they do for one fitted GP-dPHS).

    Notes
    -----
    Evaluating all members in one vectorised call replaces ``M`` small numpy calls per right-hand side by
    one batched pair of matrix products (:func:`~piml_casadi.gp.se_expansion_moments`,
    :func:`~piml_casadi.gp.rff_grads`), the forms the classes' own ``grad`` use; the test suite checks
    the result against each member's ``grad``.
    """

    def __init__(self, densities: list) -> None:
        exps, priors = [], []
        for d in densities:
            if hasattr(d, "correction"):
                exps.append(d.correction)
                priors.append(d.prior)
            else:
                exps.append(d)
                priors.append(None)
        ref = exps[0]
        for e in exps[1:]:
            if e.centres.shape != ref.centres.shape or not np.allclose(e.centres, ref.centres) or not np.allclose(
                e.lengthscales, ref.lengthscales
            ):
                raise ConfigError("EnsembleGrad needs densities of one model (shared centres and length scales).")
        self.n_members = len(densities)
        self.lengthscales = np.asarray(ref.lengthscales, dtype=float)
        self.centres = np.asarray(ref.centres, dtype=float) / self.lengthscales  # length-scale units
        self.sigma_f2 = float(ref.sigma_f2)
        w_scaled = np.stack([np.asarray(e.weights, dtype=float) for e in exps]) / self.lengthscales  # (M, C, 2)
        self.moments = se_moment_weights(self.centres, w_scaled)  # (M, C, 9)
        self.quadratic = np.stack([np.asarray(e.quadratic, dtype=float) for e in exps])  # (M, 2) prior means
        F = max((pr.omega.shape[0] for pr in priors if pr is not None), default=0)
        self.omega = np.zeros((self.n_members, F, 2))
        self.phase = np.zeros((self.n_members, F))
        self.coef = np.zeros((self.n_members, F))  # members without a prior keep zero coefficients
        for m, pr in enumerate(priors):
            if pr is not None:
                f = pr.omega.shape[0]
                self.omega[m, :f] = pr.omega
                self.phase[m, :f] = pr.phase
                self.coef[m, :f] = pr.amplitude * np.asarray(pr.coef, dtype=float)

    def __call__(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        if p.shape[0] != self.n_members:
            raise DataError(f"EnsembleGrad expects {self.n_members} members on axis 0; got shape {p.shape}.")
        shape = p.shape
        x = np.stack([p.reshape(self.n_members, -1), q.reshape(self.n_members, -1)], axis=-1)  # (M, P, 2)
        _, g0, g1 = se_expansion_moments(x / self.lengthscales, self.centres, self.moments, self.sigma_f2,
                                         self.lengthscales)  # (M, P)
        g = np.stack([g0, g1], axis=-1) + self.quadratic[:, None, :] * x
        if self.omega.shape[1]:
            g += rff_grads(x, self.omega, self.phase, self.coef)[1]
        return g[..., 0].reshape(shape), g[..., 1].reshape(shape)


def rk4_ensemble(pde: StringPDE, x0: np.ndarray, t0: float, times: np.ndarray, max_step: float) -> np.ndarray:
    """Integrate a batch of states with fixed-step RK4 and return the deflections at ``times``.

    Parameters
    ----------
    pde : StringPDE
        Method-of-lines model whose right-hand side accepts the batch (for an ensemble: a model driven by
        :class:`EnsembleGrad`, members on axis 0).
    x0 : ndarray (..., n_state)
        Initial states at ``t0``.
    times : ndarray (T,)
        Output times, each >= ``t0`` and increasing.
    max_step : float
        Largest RK4 step [s]; each interval between output times is split evenly.

    Returns
    -------
    ndarray (..., T, N)
        Deflections at the nodes.

    Notes
    -----
    Fixed-step RK4 is used instead of the adaptive solver because the same steps then serve a whole batch
    (ensemble members and calibration origins) at once. Its stability limit on the wave part is
    ``|lambda| dt < 2.8`` with ``|lambda| <= 2 c / dz``: 12 nodes on the 0.42 m, 4 Hz string give
    ``2 c / dz = 176 1/s``, so the default 10 ms step (1.76) is inside it; the relative phase error on the
    4 Hz mode over 0.2 s is about ``(omega dt)^4 omega t / 120 = 1.6e-4`` (the tests compare with the
    adaptive solver).
    """
    times = np.asarray(times, dtype=float)
    x = np.array(x0, dtype=float)
    out = np.empty(x.shape[:-1] + (times.size, pde.grid))
    t = float(t0)
    for i, t_next in enumerate(times):
        span = float(t_next) - t
        if span > 0:
            n = max(1, int(math.ceil(span / max_step - 1e-9)))
            h = span / n
            for _ in range(n):
                x = rk4_step(lambda y: pde.rhs(t, y), x, h)
            t = float(t_next)
        out[..., i, :] = pde.deflection(x)
    return out
