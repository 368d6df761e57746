"""The plug-and-play pipeline: nominal LSTM while in distribution, GP-dPHS once the monitor declares OOD.

:class:`PlugAndPlay` streams the frames of a :class:`~piml_casadi.DeflectionField` one at a time, the way
a planner would receive them from the camera:

1. each new frame is pushed to the conformal monitor's stream (:meth:`ConformalMonitor.stream`); once a
   full window (10 history + 5 observed frames of the nominal LSTM) has been seen, every frame yields a
   window score, its conformal p-value, its per-window flag and the persistent (latched) OOD decision;
2. at every ``every``-th frame (the *forecast origin*) a forecast of the next ``horizon`` frames is made:
   from the nominal predictor (autoregressive LSTM, in metres at the field's points; no std) while no
   physics model exists, from the GP-dPHS ensemble (:func:`~piml_casadi.forecast.forecast_model`: mean and
   std, state re-estimated causally from the newest ``fit_frames`` frames seen so far) afterwards;
3. when the monitor declares OOD at frame ``i``, the physics model is fitted once on the newest
   ``fit_frames`` frames up to ``i`` (if fewer than ``min_fit_frames`` frames exist yet, the fit waits until
   that many have been observed and the nominal branch keeps forecasting meanwhile).

Only origins whose ``horizon`` following frames exist in the field are forecast, so every forecast is
scored against observations (per-forecast and per-branch NMSE). Everything is causal: a forecast from
origin ``i`` and the fit at frame ``i`` use frames ``<= i`` only.

A physics forecast is the one :func:`piml_casadi.evaluate.evaluate` makes with the same options: with
the default :class:`PnPConfig` (``gp = GPdPHSConfig()``, ``forecast = ForecastConfig()``, both
``evaluate``'s defaults) the forecast from the fit frame of a model fitted on frames ``a .. i`` equals
``evaluate``'s GP-dPHS forecast with ``a .. i`` as training frames; later origins read the newest
``fit_frames`` frames as their history, as a fit there would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ._errors import ConfigError, DataError, PimlError
from ._validate import check_int
from .conformal import ConformalMonitor, MonitorConfig
from .field import DeflectionField
from .forecast import ForecastConfig, forecast_model
from .gp import GPdPHS, GPdPHSConfig

__all__ = ["BRANCHES", "PnPConfig", "PnPResult", "PlugAndPlay", "run_pnp"]

#: Branch labels of a forecast: the nominal predictor, the physics model, or none (could not forecast).
BRANCHES = ("nominal", "physics", "none")


@dataclass(frozen=True, kw_only=True)
class PnPConfig:
    """Settings of the plug-and-play pipeline.

    Parameters
    ----------
    delta : float
        Per-window miscoverage level of the conformal monitor, in (0, 1).
    switch_delta : float
        Bound on the false-switch probability of the persistent decision, in (0, 1).
    run_length : int
        Consecutive flagged windows that declare OOD (a stored switch calibration must exist for it).
    fit_frames : int
        The newest frames GP-dPHS is fitted on when OOD is declared.
    min_fit_frames : int
        Fewest frames to fit on; if OOD is declared earlier, the fit waits until this many were observed.
        The default, 100 (``fit_frames``: the fit always has its full window), is about 1.8 periods of the
        recorded spring's 4 Hz fundamental at 226 fps. A fit on one period (60 frames) pins the frequency
        less well: over three windows of each shared recording its forecasts, scored from the same frames
        on, were about three times worse on the first window of ``rightdown`` and within a fifth of the
        100-frame fit's on the other five; the price is that the nominal branch forecasts 40 frames longer.
    horizon : int
        Frames forecast from each origin (default 5, the nominal LSTM's horizon).
    every : int
        Forecast at every ``every``-th frame (physics forecasts cost about a second each).
    gp : GPdPHSConfig
        Settings of the GP-dPHS fit (default: :func:`~piml_casadi.evaluate.evaluate`'s).
    forecast : ForecastConfig
        Settings of the physics forecasts (ensemble size, state-estimation window, ...; default:
        :func:`~piml_casadi.evaluate.evaluate`'s, so that the two forecast alike).
    model_dir : str, optional
        Directory of the nominal model and its calibration (default: ``$PIML_MODEL_DIR``, else the model
        shipped in the package; see :func:`piml_casadi.nominal.default_model_dir`).
    progress : bool
        Show a progress bar over frames on stderr.

    Raises
    ------
    ConfigError
        On a value out of range or ``min_fit_frames > fit_frames``.
    """

    delta: float = 0.05
    switch_delta: float = 0.01
    run_length: int = 3
    fit_frames: int = 100
    min_fit_frames: int = 100
    horizon: int = 5
    every: int = 5
    gp: GPdPHSConfig = GPdPHSConfig()
    forecast: ForecastConfig = ForecastConfig()
    model_dir: str | None = None
    progress: bool = False

    def __post_init__(self) -> None:
        MonitorConfig(delta=self.delta, switch_delta=self.switch_delta, run_length=self.run_length)  # validates
        check_int(self.min_fit_frames, "min_fit_frames", minimum=5)  # the causal state estimator needs 5 frames
        check_int(self.fit_frames, "fit_frames", minimum=5)
        if self.min_fit_frames > self.fit_frames:
            raise ConfigError(
                f"`min_fit_frames` ({self.min_fit_frames}) must not exceed `fit_frames` ({self.fit_frames})."
            )
        check_int(self.horizon, "horizon", minimum=1)
        check_int(self.every, "every", minimum=1)
        if not isinstance(self.gp, GPdPHSConfig):
            raise ConfigError(f"`gp` must be a GPdPHSConfig; got {type(self.gp).__name__}.")
        if not isinstance(self.forecast, ForecastConfig):
            raise ConfigError(f"`forecast` must be a ForecastConfig; got {type(self.forecast).__name__}.")

    @property
    def monitor_config(self) -> MonitorConfig:
        """The conformal monitor's settings."""
        return MonitorConfig(delta=self.delta, switch_delta=self.switch_delta, run_length=self.run_length)


@dataclass(frozen=True, eq=False)
class PnPResult:
    """What the pipeline did on one field.

    Attributes
    ----------
    window_end_frames : numpy.ndarray of int, shape (W,)
        Frame (the input's numbering) at which each monitor verdict became available.
    scores, p_values : numpy.ndarray, shape (W,)
        Window scores and conformal p-values (NaN where a window could not be scored).
    flags, ood : numpy.ndarray of bool, shape (W,)
        Per-window flags and the persistent decision after each window.
    switch_frame : int or None
        Frame at which OOD was declared (None: stayed in distribution).
    fit_frame : int or None
        Frame after which the physics model was fitted (None: no fit).
    fit_range : tuple of int or None
        First and last frame (input numbering) the physics model was fitted on.
    fit_message : str
        Empty, or why the fit failed (the nominal branch then continued).
    origin_frames : numpy.ndarray of int, shape (F,)
        Last observed frame of each forecast.
    branches : numpy.ndarray of str, shape (F,)
        ``"nominal"``, ``"physics"`` or ``"none"`` per forecast (see :data:`BRANCHES`).
    failures : dict
        Origin frame -> why the physics branch gave no forecast there (a ``"none"`` forecast after the
        switch); empty when every physics forecast succeeded.
    mean, std : numpy.ndarray, shape (F, horizon, N)
        Forecast mean [m] and std [m] at the field's points (std NaN for nominal forecasts; both NaN
        for ``"none"``).
    observed : numpy.ndarray, shape (F, horizon, N)
        The observed frames each forecast is scored against (NaN where masked; from ``physics_field``
        when one is given).
    errors : numpy.ndarray, shape (F,)
        NMSE of each forecast: its mean squared error over valid entries divided by the variance of all
        valid observations of the scored field (one normaliser, so that errors are comparable over time).
    branch_nmse : dict
        Per branch with forecasts: ``mean((forecast - observed)^2) / var(observed)`` pooled over that
        branch's forecasts.
    delta, threshold, decision_level : float
        Per-window level and threshold, and the level a run of scores must exceed to switch.
    calibration_size : int
    model : GPdPHS or None
        The fitted physics model.
    """

    window_end_frames: np.ndarray
    scores: np.ndarray
    p_values: np.ndarray
    flags: np.ndarray
    ood: np.ndarray
    switch_frame: int | None
    fit_frame: int | None
    fit_range: tuple[int, int] | None
    fit_message: str
    origin_frames: np.ndarray
    branches: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    observed: np.ndarray
    errors: np.ndarray
    branch_nmse: dict[str, float]
    delta: float
    threshold: float
    decision_level: float
    calibration_size: int
    model: GPdPHS | None = field(default=None, repr=False)
    failures: dict[int, str] = field(default_factory=dict)

    @property
    def switched(self) -> bool:
        """Whether OOD was declared."""
        return self.switch_frame is not None

    def branch_counts(self) -> dict[str, int]:
        """Number of forecasts per branch (every label of :data:`BRANCHES`)."""
        return {b: int(np.sum(self.branches == b)) for b in BRANCHES}


class PlugAndPlay:
    """Stream a field through the nominal predictor, its conformal monitor and, after OOD, GP-dPHS.

    Parameters
    ----------
    config : PnPConfig, optional
    monitor : ConformalMonitor, optional
        The monitor to use (its predictor must provide ``forecast(field, n)`` in metres, as
        :class:`~piml_casadi.nominal.NominalLSTM` does). Default: the nominal model of
        ``config.model_dir`` with ``config.monitor_config``; a given monitor is used with its own levels.

    Examples
    --------
    >>> from piml_casadi.sim import simulate_string
    >>> res = PlugAndPlay(PnPConfig(fit_frames=40)).run(simulate_string(duration=0.5).field)  # doctest: +SKIP
    >>> res.switch_frame, res.branch_counts(), res.branch_nmse  # doctest: +SKIP
    """

    def __init__(self, config: PnPConfig | None = None, *, monitor: ConformalMonitor | None = None) -> None:
        self.config = config or PnPConfig()
        if monitor is None:
            from .nominal import load_monitor

            monitor = load_monitor(self.config.model_dir, config=self.config.monitor_config)
        if not isinstance(monitor, ConformalMonitor):
            raise ConfigError(f"`monitor` must be a ConformalMonitor; got {type(monitor).__name__}.")
        if not callable(getattr(monitor.predictor, "forecast", None)):
            raise ConfigError("The monitor's predictor needs a `forecast(field, n_steps)` method (in metres).")
        self.monitor = monitor

    def _check_field(self, fld: Any) -> DeflectionField:
        if not isinstance(fld, DeflectionField):
            raise DataError(f"Expected a DeflectionField; got {type(fld).__name__}.")
        if fld.n_points < 3:
            raise DataError(
                f"The field has {fld.n_points} points along z; the pipeline needs at least 3. "
                "Import the recording with more points."
            )
        pred = self.monitor.predictor
        need = pred.n_history + pred.n_horizon
        if fld.n_frames < need:
            raise DataError(
                f"The field has {fld.n_frames} frames; the monitor needs at least {need} "
                f"({pred.n_history} history + {pred.n_horizon} observed) for one window. "
                "Give a longer recording or frame range."
            )
        return fld

    def _nominal(self, fld: DeflectionField, i: int) -> np.ndarray | None:
        h = self.monitor.predictor.n_history
        if i + 1 < h or not fld.mask[i + 1 - h : i + 1].all():
            return None  # the LSTM needs n_history complete frames
        return np.asarray(self.monitor.predictor.forecast(fld.select_frames(i + 1 - h, i + 1), self.config.horizon))

    def run(self, fld: DeflectionField, *, physics_field: DeflectionField | None = None) -> PnPResult:
        """Stream every frame of ``fld`` through the pipeline (see the module docstring).

        Parameters
        ----------
        fld : DeflectionField
            The observed frames, in time order (not modified); the monitor and the LSTM read them.
        physics_field : DeflectionField, optional
            The same frames and points with unreliable entries masked (for example a recording imported
            with ``mask_repeated=True``): the GP-dPHS fit, its state estimates and the scoring of every
            forecast use it. The LSTM needs complete frames, so it keeps reading ``fld``. On the shared
            recordings, where about 40 % of the frames repeat the previous one, fitting on the
            unmasked frames gave physics NMSE of 2 to 9 on ``leftdown`` against 0.01 to 0.04 masked.

        Returns
        -------
        PnPResult

        Raises
        ------
        DataError
            If ``fld`` is not a field, has fewer than 3 points or fewer frames than one monitor window, or
            ``physics_field`` has other times or positions.
        """
        from .nominal._baselines import one_torch_thread  # torch only when a stream is run

        cfg = self.config
        fld = self._check_field(fld)
        if physics_field is None:
            phys = fld
        elif not isinstance(physics_field, DeflectionField):
            raise DataError(f"`physics_field` must be a DeflectionField; got {type(physics_field).__name__}.")
        elif (physics_field.s.shape != fld.s.shape or not np.array_equal(physics_field.t, fld.t)
              or not np.array_equal(physics_field.z, fld.z) or physics_field.span != fld.span
              or not np.array_equal(physics_field.frame_numbers, fld.frame_numbers)):
            raise DataError(
                "`physics_field` must hold the same frames (times, frame numbers), points and span as the field; "
                "import both from one recording and frame range."
            )
        else:
            phys = physics_field
        mon = self.monitor
        nums = fld.frame_numbers
        prepared = mon.prepare(fld)
        stream = mon.stream()
        n, hz = fld.n_frames, cfg.horizon
        nan_block = np.full((hz, fld.n_points), np.nan)

        ends, scores, pvals, flags, oods = [], [], [], [], []
        origins, branches_list, means, stds = [], [], [], []
        switch_i: int | None = None
        fit_i: int | None = None
        fit_range: tuple[int, int] | None = None
        fit_message = ""
        model: GPdPHS | None = None
        failures: dict[int, str] = {}
        first_origin = mon.predictor.n_history - 1

        for i in tqdm(range(n), desc="run-pnp", unit="frame", disable=not cfg.progress):
            with one_torch_thread():
                step = stream.push(prepared[i])
            if step is not None:
                ends.append(int(nums[i]))
                scores.append(step.score)
                pvals.append(step.p_value)
                flags.append(step.flag)
                oods.append(step.ood)
                if step.switched:
                    switch_i = i
            if switch_i is not None and fit_i is None and not fit_message and i + 1 >= cfg.min_fit_frames:
                a = max(0, i + 1 - cfg.fit_frames)
                try:
                    model = GPdPHS(cfg.gp).fit(phys.select_frames(a, i + 1))
                    fit_i, fit_range = i, (int(nums[a]), int(nums[i]))
                except PimlError as exc:  # keep forecasting with the nominal branch and say why
                    fit_message = f"GP-dPHS fit on frames {int(nums[a])}..{int(nums[i])} failed: {exc}"
            if i < first_origin or (i - first_origin) % cfg.every or i + hz >= n:
                continue
            mean, std, branch = nan_block, nan_block, "none"
            if model is not None:
                # The newest fit_frames frames: at the fit frame exactly the frames the model was fitted
                # on, the history evaluate() forecasts from (its process noise is learned on it).
                hist = phys.select_frames(max(0, i + 1 - cfg.fit_frames), i + 1)
                try:
                    fc = forecast_model(model, hist, fld.t[i + 1 : i + 1 + hz], config=cfg.forecast)
                    mean, branch = fc.mean, "physics"
                    std = fc.std if fc.std is not None else nan_block
                except PimlError as exc:  # recorded as "none", with the reason
                    failures[int(nums[i])] = str(exc)
            else:
                with one_torch_thread():
                    nom = self._nominal(fld, i)
                if nom is not None:
                    mean, branch = nom, "nominal"
            origins.append(i)
            branches_list.append(branch)
            means.append(mean)
            stds.append(std)

        f = len(origins)
        shape = (f, hz, fld.n_points)
        mean = np.stack(means) if f else np.empty(shape)
        std = np.stack(stds) if f else np.empty(shape)
        obs = np.stack([phys.s[o + 1 : o + 1 + hz] for o in origins]) if f else np.empty(shape)
        valid_all = phys.s[np.isfinite(phys.s)]
        var_all = float(np.var(valid_all)) if valid_all.size else math.nan
        branch_arr = np.array(branches_list, dtype="<U8")
        err2 = (mean - obs) ** 2
        ok = np.isfinite(err2)
        errors = np.full(f, np.nan)
        for j in range(f):
            if ok[j].any() and var_all > 0:
                errors[j] = float(err2[j][ok[j]].mean() / var_all)
        branch_nmse: dict[str, float] = {}
        for b in ("nominal", "physics"):
            sel = branch_arr == b
            m = ok[sel]
            if m.any():
                o = obs[sel][m]
                var = float(np.var(o))
                branch_nmse[b] = float(err2[sel][m].mean() / var) if var > 0 else math.nan
        return PnPResult(
            window_end_frames=np.asarray(ends, dtype=int),
            scores=np.asarray(scores, dtype=float),
            p_values=np.asarray(pvals, dtype=float),
            flags=np.asarray(flags, dtype=bool),
            ood=np.asarray(oods, dtype=bool),
            switch_frame=None if switch_i is None else int(nums[switch_i]),
            fit_frame=None if fit_i is None else int(nums[fit_i]),
            fit_range=fit_range,
            fit_message=fit_message,
            origin_frames=nums[np.asarray(origins, dtype=int)],
            branches=branch_arr,
            mean=mean,
            std=std,
            observed=obs,
            errors=errors,
            branch_nmse=branch_nmse,
            failures=failures,
            delta=mon.calibration.delta,
            threshold=mon.threshold,
            decision_level=mon.decision_level,
            calibration_size=mon.calibration.size,
            model=model,
        )


def run_pnp(fld: DeflectionField, config: PnPConfig | None = None) -> PnPResult:
    """One call: ``PlugAndPlay(config).run(fld)`` with the shipped (or ``config.model_dir``) nominal model."""
    return PlugAndPlay(config).run(fld)
