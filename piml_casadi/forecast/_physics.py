"""Forecasts from energy densities or a fitted GP-dPHS with the package's adaptive integrator."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from scipy.interpolate import CubicSpline
from tqdm.auto import tqdm

from .._errors import ConfigError, DataError
from ..field import DeflectionField
from ..gp import GPdPHS, SampleDensity, SEGradientExpansion
from ..pde import StringPDE
from ._config import ForecastConfig
from ._ensemble import EnsembleGrad, ensemble_statistics
from ._estimate import ObservationNoise, estimate_state, estimate_state_mhe
from ._result import Forecast

__all__ = ["forecast_density", "forecast_model"]


def _check_times(history: DeflectionField, times: np.ndarray) -> np.ndarray:
    times = np.asarray(times, dtype=float)
    if times.ndim != 1 or times.size < 1 or np.any(np.diff(times) <= 0):
        raise DataError("Forecast `times` must be a non-empty, strictly increasing 1-D array.")
    if times[0] <= history.t[-1]:
        raise DataError("Forecast `times` must lie after the last observed frame (causal forecast).")
    return times


def _integrate(pde: StringPDE, s0: np.ndarray, v0: np.ndarray, t0: float, times: np.ndarray,
               cfg: ForecastConfig) -> tuple[np.ndarray, bool]:
    x0 = pde.state_from_deflection(s0, v0)
    sol = pde.solve(x0, np.concatenate([[t0], times]), rtol=cfg.rtol, atol=cfg.atol)
    return sol.s[..., 1:, :], sol.success


def _integrate_samples(densities: Sequence[object], s0s: np.ndarray, v0s: np.ndarray, t0: float, times: np.ndarray,
                       cfg: ForecastConfig, **pde_args: object) -> list[np.ndarray] | None:
    """The sample members of one GP-dPHS's ensemble as one system, or None where that does not apply.

    The centre (member 0) is integrated on its own, so the forecast mean is the posterior-mean model's
    trajectory whatever the samples do. One vectorised right-hand side for the samples
    (:class:`EnsembleGrad`) costs a fraction of their separate calls; the solver's error norm then spans
    all of them, so the steps are those of the hardest one. If any sample fails or leaves the finite
    numbers, None sends the caller to the member-by-member integration, which drops just that member.
    """
    samples = list(densities[1:])
    if len(samples) < 2 or not all(isinstance(d, (SEGradientExpansion, SampleDensity)) for d in samples):
        return None
    try:
        grad = EnsembleGrad(samples)
    except ConfigError:  # expansions of different models
        return None
    centre, ok = _integrate(StringPDE(densities[0], grid=cfg.grid, **pde_args), s0s[0], v0s[0], t0, times, cfg)
    if not (ok and np.all(np.isfinite(centre))):
        return None  # the member-by-member path reports it
    with np.errstate(over="ignore", invalid="ignore"):
        s, ok = _integrate(StringPDE(grad, grid=cfg.grid, **pde_args), s0s[1:], v0s[1:], t0, times, cfg)
    return [centre, *s] if ok and np.all(np.isfinite(s)) else None


def forecast_density(
    densities: Sequence[object],
    history: DeflectionField,
    times: np.ndarray,
    *,
    damping: str,
    c: float,
    force: float = 0.0,
    z_out: np.ndarray | None = None,
    config: ForecastConfig | None = None,
    method: str = "physics",
    noise: ObservationNoise | None = None,
) -> Forecast:
    """Forecast with one or more energy densities (an ensemble when several), from a causal state estimate.

    Parameters
    ----------
    densities : sequence
        Objects with ``grad(p, q)`` (and ``h``). One gives a point forecast (``std`` None). Several give an
        ensemble: the first is the centre, whose trajectory from the state estimate's mean is the forecast
        mean, and the others (at least two) are samples, each started from its own draw of the state
        (with ``state_uncertainty``), whose spread is the std (:func:`ensemble_statistics`).
    history : DeflectionField
        Observed frames up to the forecast start.
    times : array_like
        Absolute forecast times, after the last observed frame.
    damping, c, force :
        Damping structure, coefficient and body force of the dPHS.
    z_out : array_like, optional
        Output positions (default: the history's).
    config : ForecastConfig, optional
    method : str
        Name recorded in the result.
    noise : ObservationNoise, optional
        The camera's noise for the moving-horizon state estimate (default: white, from its residuals).
    """
    cfg = config or ForecastConfig()
    times = _check_times(history, times)
    length = history.span_length  # the string between its fixed ends, nodes from the first one
    z0 = history.span[0]
    nodes = np.linspace(0.0, length, cfg.grid)
    if cfg.estimator == "mhe":
        # The estimator linearises the model being evaluated: the ensemble's first member (the mean
        # density for a point forecast).
        pde0 = StringPDE(densities[0], grid=cfg.grid, length=length, damping=damping, c=c, force=force)
        state = estimate_state_mhe(history, pde0, window=cfg.state_window, n_modes=cfg.mhe_modes, z0=z0,
                                   noise=noise)
    else:
        state = estimate_state(history, nodes + z0, window=cfg.state_window)
    rng = np.random.default_rng(cfg.seed)
    n = len(densities)
    # The first density is the centre (its trajectory, from the estimate's mean, is the forecast mean);
    # the others are samples, each started from its own draw of the state when that is uncertain.
    s0s, v0s = np.repeat(state.s[None], n, 0), np.repeat(state.v[None], n, 0)
    if n > 1 and cfg.state_uncertainty:
        s0s[1:], v0s[1:] = state.draw(n - 1, rng)
    pde_args = dict(length=length, damping=damping, c=c, force=force)
    members, failed = _integrate_samples(densities, s0s, v0s, state.t, times, cfg, **pde_args), 0
    if members is None:
        members = []
        for i in tqdm(range(n), desc=f"forecast {method}", disable=not cfg.progress or n == 1, leave=False):
            s, ok = _integrate(StringPDE(densities[i], grid=cfg.grid, **pde_args), s0s[i], v0s[i], state.t, times,
                               cfg)
            if ok and np.all(np.isfinite(s)):
                members.append(s)
            elif i == 0:
                raise DataError("The forecast's centre (the first density) failed to integrate; the model is "
                                "unstable here.")
            else:
                failed += 1
    if n > 1 and len(members) < 3:
        raise DataError(f"{failed} of the {n - 1} forecast samples failed to integrate, leaving too few for a "
                        "standard deviation; the model is unstable here.")
    z_out = history.z if z_out is None else np.asarray(z_out, dtype=float)
    S = CubicSpline(nodes + z0, np.stack(members), axis=2)(z_out)  # (members, T, N)
    mean, std = ensemble_statistics(S[0], S[1:]) if n > 1 else (S[0], None)
    return Forecast(t=times, z=z_out, mean=mean, std=std, noise_var=state.noise_var, method=method,
                    backend="adaptive",
                    info={"members": len(members), "failed_members": failed, "state_t": state.t})


def forecast_model(
    model: GPdPHS,
    history: DeflectionField,
    times: np.ndarray,
    *,
    z_out: np.ndarray | None = None,
    config: ForecastConfig | None = None,
    mean_only: bool = False,
) -> Forecast:
    """Forecast a fitted :class:`GPdPHS` with the adaptive integrator: the posterior-mean model's trajectory
    and the spread of ``samples`` sample Hamiltonians, or the posterior mean only.

    With ``config.process_noise`` (and not ``mean_only``) the std also carries the model error that
    grows with lead time, learned from forecasts the model makes within ``history``
    (:meth:`GPdPHSForecaster.learn_process_noise`, numpy back end, at lead times up to the last of
    ``times``); ``info["process_noise"]`` reports it, and ``noise_var`` is the noise of a new observation
    about the forecast learned with it (:attr:`ProcessNoise.observation_var`).

    Returns
    -------
    Forecast
        ``mean`` and ``std`` of the deflection per time and point (``std`` None with ``mean_only``);
        ``backend`` is ``"adaptive"``.
    """
    cfg = config or ForecastConfig()
    model._check_fitted()
    if abs(history.span_length - model.length_) > 1e-6 * model.length_:
        raise DataError(
            f"The history's fixed ends are {history.span_length:.6g} m apart but the model was fitted on "
            f"{model.length_:.6g} m; forecast a recording of the same obstacle, imported with the same ends."
        )
    densities = [model.mean_] if mean_only else [model.mean_, *model.sample(cfg.samples, seed=cfg.seed)]
    noise = ObservationNoise.from_model(model) if cfg.observation_noise else None
    fc = forecast_density(densities, history, times, damping=model.damping_, c=model.c_, force=model.force_,
                          z_out=z_out, config=cfg, method="gp-dphs-mean" if mean_only else "gp-dphs", noise=noise)
    if mean_only or not cfg.process_noise:
        return fc
    from ._gpdphs import GPdPHSForecastConfig, GPdPHSForecaster  # the one learner of the model error

    # The intensity is one number: 8 forecasts of 2 samples each give thousands of residuals, at a
    # third of the cost of the planner forecaster's default (16 forecasts, 4 samples).
    learner = GPdPHSForecaster(np.linspace(0.0, model.length_, cfg.grid), GPdPHSForecastConfig(
        model=model.config, samples=2, process_origins=8, state_window=cfg.state_window, mhe_modes=cfg.mhe_modes,
        backend="numpy", seed=cfg.seed, observation_noise=cfg.observation_noise, process_noise=False))
    learner.from_model(model, z0=history.span[0])
    pn = learner.learn_process_noise(history, max_lead=float(fc.t[-1] - fc.info["state_t"]))
    var_nodes = learner.process_var(fc.t - fc.info["state_t"])  # (T, grid)
    var = CubicSpline(learner.mhe_.nodes, var_nodes, axis=1)(fc.z)
    std = np.sqrt(fc.std**2 + np.maximum(var, 0.0))
    noise_var = fc.noise_var if pn.observation_var is None else pn.observation_var
    return dataclasses.replace(fc, std=std, noise_var=noise_var, info={**fc.info, "process_noise": pn.to_dict()})
