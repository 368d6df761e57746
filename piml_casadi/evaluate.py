"""Forecast evaluation on the paper's protocol.

Each method is fitted on the first ``train_frac`` of the frames (or all but the last ``horizon``) and
forecasts the rest causally (only frames up to the last training frame are read). Reported per method: the test NMSE against the raw
observations, the fraction of valid test observations inside the 2-sigma predictive band (None for
point forecasts), the fit and forecast wall times, and method details (damping structure and ``c``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field as dc_field, replace
from typing import Any

import numpy as np

from ._errors import ConfigError, DataError
from .baselines import HankelDMDForecaster, LinearWave, VanillaGP
from .field import DeflectionField, nmse
from .forecast import Forecast, ForecastConfig, forecast_model, fundamental_mode
from .gp import GPdPHS, GPdPHSConfig
from .pde import StringPDE

__all__ = ["METHODS", "DEFAULT_METHODS", "MethodResult", "EvaluationResult", "evaluate", "coverage"]

DEFAULT_METHODS = ("gp-dphs", "linear-wave", "vanilla-gp", "dmd")
METHODS = DEFAULT_METHODS + ("gp-dphs-mean", "nominal-lstm", "lstm-retrained")


@dataclass(frozen=True, eq=False)
class MethodResult:
    """One method's scores.

    Attributes
    ----------
    name : str
    nmse : float
    coverage_2sigma : float or None
        Fraction of valid test observations within ``mean +- 2 predictive std``.
    fit_s, forecast_s : float
        Wall times [s].
    forecast : Forecast
    extra : dict
        Method details (``damping``, ``c`` for the physics methods, ...).
    """

    name: str
    nmse: float
    coverage_2sigma: float | None
    fit_s: float
    forecast_s: float
    forecast: Forecast
    extra: dict = dc_field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class EvaluationResult:
    """Scores of every method on one field; :meth:`to_json` gives the ``evaluate --json`` object."""

    train: DeflectionField
    test: DeflectionField
    methods: dict[str, MethodResult]

    def to_json(self) -> dict[str, Any]:
        return {
            "frames": self.train.n_frames + self.test.n_frames,
            "points": self.test.n_points,
            "train_frames": self.train.n_frames,
            "test_frames": self.test.n_frames,
            "methods": {
                name: {"nmse": r.nmse, "coverage_2sigma": r.coverage_2sigma, "fit_s": r.fit_s,
                       "forecast_s": r.forecast_s, **r.extra}
                for name, r in self.methods.items()
            },
        }


def coverage(forecast: Forecast, observed: DeflectionField, k: float = 2.0) -> float | None:
    """Fraction of valid observations inside ``mean +- k * predictive_std`` (None without a std)."""
    sd = forecast.predictive_std
    if sd is None:
        return None
    m = observed.mask
    return float(np.mean(np.abs(observed.s[m] - forecast.mean[m]) <= k * sd[m]))


def _fundamental(pde: StringPDE) -> dict[str, float] | None:
    """The slowest mode's frequency and decay rate, comparable across damping structures (None if none)."""
    try:
        f, sigma = fundamental_mode(pde)
    except DataError:
        return None
    return {"frequency_hz": f, "decay_rate": sigma}


def _gp_dphs(mean_only: bool, gp_config: GPdPHSConfig, fc_config: ForecastConfig, cache: dict) -> Callable:
    # gp-dphs and gp-dphs-mean forecast with one fitted model (fitted once, its fit time reported by both)
    def run(train: DeflectionField, test: DeflectionField) -> tuple[Forecast, float, float, dict]:
        if "model" not in cache:
            t0 = time.perf_counter()
            cache["model"] = GPdPHS(gp_config).fit(train)
            cache["fit_s"] = time.perf_counter() - t0
        model = cache["model"]
        t1 = time.perf_counter()
        fc = forecast_model(model, train, test.t, config=fc_config, mean_only=mean_only)
        extra = {"damping": model.damping_, "c": model.c_, "force": model.force_,
                 "prior_tension": model.prior_tension_, "fundamental": _fundamental(model.pde(fc_config.grid)),
                 "evidence": model.evidence_, "trajectory_fit": model.trajectory_fit_}
        if "process_noise" in fc.info:  # the model error learned on the training frames
            extra["process_noise"] = fc.info["process_noise"]
        return fc, cache["fit_s"], time.perf_counter() - t1, extra

    return run


def _fitted(make: Callable[[], Any], details: Callable[[Any], dict] = lambda m: {}) -> Callable:
    def run(train: DeflectionField, test: DeflectionField) -> tuple[Forecast, float, float, dict]:
        t0 = time.perf_counter()
        m = make().fit(train)
        t1 = time.perf_counter()
        fc = m.forecast(train, test.t)
        return fc, t1 - t0, time.perf_counter() - t1, details(m)

    return run


def _lstm(name: str) -> Any:
    from .nominal import make_baseline  # torch only when an LSTM method is asked for

    return make_baseline(name)


def evaluate(
    field: DeflectionField,
    *,
    train_frac: float = 0.8,
    horizon: int | None = None,
    methods: Sequence[str] = DEFAULT_METHODS,
    seed: int | None = None,
    gp_config: GPdPHSConfig | None = None,
    forecast_config: ForecastConfig | None = None,
    progress: Callable[[str], None] | None = None,
) -> EvaluationResult:
    """Fit each method on the training frames and score its causal forecast of the test frames.

    Parameters
    ----------
    field : DeflectionField
        Frames to split (first ``train_frac`` train, the rest test; or the last ``horizon`` test).
    train_frac : float
        Training fraction in (0, 1); ignored when ``horizon`` is given.
    horizon : int, optional
        Number of test frames: the last ``horizon`` frames are forecast from the ones before them. Longer
        horizons at the same training frames test what a short one cannot (an error in the frequency
        grows with lead time).
    methods : sequence of str
        Names from :data:`METHODS`.
    seed : int, optional
        Seed of the ensembles (samples and state draws) of every physics method; it replaces the seed of
        ``forecast_config`` when both are given (default: that seed, or 0).
    gp_config, forecast_config : optional
        Options of GP-dPHS and of the physics forecasts.
    progress : callable, optional
        Called with each method's name before it runs.

    Raises
    ------
    ConfigError
        On an unknown method.
    DataError
        If the split leaves too few frames or the test frames are all masked.
    """
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ConfigError(f"Unknown method(s) {unknown}; choose from {list(METHODS)}.")
    if not methods:
        raise ConfigError("Give at least one method.")
    if horizon is None:
        train, test = field.split(train_frac)
    else:
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ConfigError(f"`horizon` must be a whole number of frames >= 1; got {horizon!r}.")
        if field.n_frames - horizon < 2:
            raise DataError(f"A field of {field.n_frames} frames leaves fewer than 2 training frames before a "
                            f"horizon of {horizon}; use more frames or a shorter horizon.")
        train, test = field.select_frames(0, field.n_frames - horizon), field.select_frames(field.n_frames - horizon)
    if not test.mask.any():
        raise DataError("Every test observation is masked; nothing to score.")
    if not train.mask.any(axis=1).sum() >= 10:
        raise DataError("Fewer than 10 training frames have valid observations; use more frames.")
    gp_cfg = gp_config or GPdPHSConfig()
    fc_cfg = forecast_config or ForecastConfig()
    if seed is not None:
        fc_cfg = replace(fc_cfg, seed=seed)
    seed = fc_cfg.seed
    lw_cfg = ForecastConfig(grid=fc_cfg.grid, state_window=fc_cfg.state_window, estimator=fc_cfg.estimator,
                            mhe_modes=fc_cfg.mhe_modes, seed=seed)
    shared: dict = {}
    runners: dict[str, Callable] = {
        "gp-dphs": _gp_dphs(False, gp_cfg, fc_cfg, shared),
        "gp-dphs-mean": _gp_dphs(True, gp_cfg, fc_cfg, shared),
        "linear-wave": _fitted(lambda: LinearWave(grid=fc_cfg.grid, config=lw_cfg),
                               lambda m: {"damping": m.damping_, "c": m.c_, "tension": m.tension_,
                                          "force": m.force_, "fundamental": _fundamental(m.pde())}),
        "vanilla-gp": _fitted(VanillaGP),
        "dmd": _fitted(HankelDMDForecaster),
        "nominal-lstm": _fitted(lambda: _lstm("nominal-lstm")),
        "lstm-retrained": _fitted(lambda: _lstm("lstm-retrained")),
    }
    results = {}
    for name in methods:
        if progress is not None:
            progress(name)
        fc, fit_s, fc_s, extra = runners[name](train, test)
        results[name] = MethodResult(name=name, nmse=nmse(fc.mean, test), coverage_2sigma=coverage(fc, test),
                                     fit_s=fit_s, forecast_s=fc_s, forecast=fc, extra=extra)
    return EvaluationResult(train=train, test=test, methods=results)
