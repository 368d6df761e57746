"""Forecasters of the obstacle: what each compared planner believes the obstacle will do.

Every forecaster follows one protocol, :class:`Forecaster`: ``forecast(history, times) -> (mean, std)``
with ``history`` the frames observed so far (a :class:`~piml_casadi.DeflectionField`) and ``times`` the
horizon times; ``mean`` and ``std`` have shape ``(n_nodes, len(times))`` at the planner's nodes (the shape
of the exported ``forecast`` function's outputs).

- ``oracle``: the true future (std 0);
- ``gp-dphs``: the GP-dPHS learned from the observation window, mean and ensemble std, kappa from the
  conformal calibration of its bands; ``gp-dphs-mean``: the same mean with kappa 0;
- ``nominal-lstm``: the shipped nominal LSTM (std 0);
- ``hold-last``: the last observed frame held constant (std 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from scipy.interpolate import CubicSpline

from piml_casadi import ConfigError, DataError, DeflectionField, calibrate_band
from piml_casadi.gp import GPdPHS, GPdPHSConfig
from piml_casadi.nominal import NominalLSTM, NominalLSTMForecaster, load_nominal
from piml_casadi.export import ExportConfig, export_functions
from piml_casadi.forecast import MovingHorizonEstimator, StateEstimate
from piml_casadi.pde import StringPDE

from ._scenario import ObstacleTruth

__all__ = [
    "Forecaster",
    "OracleForecaster",
    "HoldLastForecaster",
    "LSTMForecaster",
    "GPdPHSForecastConfig",
    "GPdPHSForecaster",
    "calibrate_kappa",
    "rk4_ensemble",
    "EnsembleGrad",
]


@runtime_checkable
class Forecaster(Protocol):
    """Forecast the obstacle's deflection at the planner's nodes."""

    z_nodes: np.ndarray

    def forecast(self, history: DeflectionField, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(mean, std)`` of shape ``(n_nodes, len(times))`` [m] from the frames in ``history``."""
        ...  # pragma: no cover - protocol


def _at_nodes(z: np.ndarray, s: np.ndarray, z_nodes: np.ndarray) -> np.ndarray:
    """Frames ``s[..., len(z)]`` resampled at ``z_nodes`` (cubic spline; exact at shared positions)."""
    if z.size == z_nodes.size and np.allclose(z, z_nodes, rtol=0, atol=1e-12):
        return np.asarray(s, dtype=float)
    return CubicSpline(z, s, axis=-1)(z_nodes)


def _last_complete_frame(history: DeflectionField) -> np.ndarray:
    ok = np.nonzero(history.mask.all(axis=1))[0]
    if ok.size == 0:
        raise DataError("No complete frame observed yet; the forecaster needs one unmasked frame.")
    return np.asarray(history.s[ok[-1]], dtype=float)


class OracleForecaster:
    """The true future motion, std 0 (the best any forecaster can do)."""

    name = "oracle"

    def __init__(self, truth: ObstacleTruth, z_nodes: np.ndarray) -> None:
        self.truth = truth
        self.z_nodes = np.asarray(z_nodes, dtype=float)

    def forecast(self, history: DeflectionField, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True deflection at ``times`` (``history`` is not needed)."""
        mean = self.truth.at(times, self.z_nodes).T
        return mean, np.zeros_like(mean)


class HoldLastForecaster:
    """The last observed frame held constant, std 0."""

    name = "hold-last"

    def __init__(self, z_nodes: np.ndarray) -> None:
        self.z_nodes = np.asarray(z_nodes, dtype=float)

    def forecast(self, history: DeflectionField, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The last complete frame at every time."""
        s = _at_nodes(history.z, _last_complete_frame(history), self.z_nodes)
        mean = np.repeat(s[:, None], np.size(times), axis=1)
        return mean, np.zeros_like(mean)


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

    def forecast(self, history: DeflectionField, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
        all_frames = np.vstack([_last_complete_frame(history)[None], frames])
        s = np.stack([np.interp(times, t_frames, all_frames[:, j]) for j in range(history.n_points)], axis=1)
        mean = _at_nodes(history.z, s, self.z_nodes).T
        return mean, np.zeros_like(mean)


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
    Evaluating all members in one vectorised call replaces ``2 M`` small numpy calls per right-hand side
    by one: for a 7-member ensemble on 12 nodes it is about ten times faster. The formulas are those of the
    classes themselves (``grad`` of ``sum_i k(x, c_i) r_i^T L^-1 w_i`` and of the RFF cosine sum), and
    the test suite checks them against each member's own ``grad``.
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
        self.centres = np.asarray(ref.centres, dtype=float)
        self.inv_l2 = 1.0 / np.asarray(ref.lengthscales, dtype=float) ** 2
        self.sigma_f2 = float(ref.sigma_f2)
        self.w_scaled = np.stack([np.asarray(e.weights, dtype=float) for e in exps]) * self.inv_l2  # (M, C, 2)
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
        M = self.n_members
        x0 = p.reshape(M, -1, 1)
        x1 = q.reshape(M, -1, 1)
        c, il, w = self.centres, self.inv_l2, self.w_scaled
        r0 = x0 - c[None, None, :, 0]  # (M, P, C)
        r1 = x1 - c[None, None, :, 1]
        k = self.sigma_f2 * np.exp(-0.5 * (r0 * r0 * il[0] + r1 * r1 * il[1]))
        w0, w1 = w[:, None, :, 0], w[:, None, :, 1]
        krw = k * (r0 * w0 + r1 * w1)
        g0 = np.sum(k * w0 - il[0] * krw * r0, axis=-1)
        g1 = np.sum(k * w1 - il[1] * krw * r1, axis=-1)
        g0 = g0 + self.quadratic[:, None, 0] * x0[..., 0]
        g1 = g1 + self.quadratic[:, None, 1] * x1[..., 0]
        if self.omega.shape[1]:
            om0, om1 = self.omega[:, None, :, 0], self.omega[:, None, :, 1]
            sn = np.sin(x0 * om0 + x1 * om1 + self.phase[:, None, :]) * self.coef[:, None, :]
            g0 = g0 - np.sum(sn * om0, axis=-1)
            g1 = g1 - np.sum(sn * om1, axis=-1)
        return g0.reshape(shape), g1.reshape(shape)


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
    out = np.empty(x.shape[:-1] + (times.size, pde.n_points))
    t = float(t0)
    for i, t_next in enumerate(times):
        span = float(t_next) - t
        if span > 0:
            n = max(1, int(math.ceil(span / max_step - 1e-9)))
            h = span / n
            for _ in range(n):
                k1 = pde.rhs(t, x)
                k2 = pde.rhs(t, x + 0.5 * h * k1)
                k3 = pde.rhs(t, x + 0.5 * h * k2)
                k4 = pde.rhs(t, x + h * k3)
                x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            t = float(t_next)
        out[..., i, :] = pde.deflection(x)
    return out


@dataclass(frozen=True, kw_only=True)
class GPdPHSForecastConfig:
    """Options of :class:`GPdPHSForecaster`.

    Parameters
    ----------
    model : GPdPHSConfig
        Options of the GP-dPHS fit. The default keeps the library's 30 time slices, 15 of them for the
        evidence, and 20 nodes, and trims the random features and optimiser iterations (which changed
        nothing measured): about 6 s on the demo's 0.4 s of frames. Fewer slices fit in a second but
        doubled the forecast error on the recordings (scratch runs, rms 1.5 -> 3 mm at 40 ms lead).
    n_samples : int
        Pathwise sample Hamiltonians in the ensemble (std).
    state_window : int
        Most recent frames the moving-horizon state estimate fits.
    mhe_modes : int
        Sine modes of deflection and of velocity the state estimate fits.
    max_step : float
        RK4 step [s] of the numpy back end.
    seed : int
        Seed of the samples.
    backend : {"export", "numpy"}
        ``"export"``: the ``forecast`` CasADi function of :func:`piml_casadi.export.export_functions`
        (ensemble of compact sample densities, a few ms per call) whenever the forecast times are the
        export's grid ``t0 + dt * (1 .. horizon)``; ``"numpy"``: the batched RK4 of this module.
    """

    model: GPdPHSConfig = GPdPHSConfig(damping="structural", n_slices=30, n_opt_slices=15, n_nodes=20,
                                       max_iter=60, n_features=100)
    n_samples: int = 4
    state_window: int = 30
    mhe_modes: int = 6
    max_step: float = 0.01
    seed: int = 0
    backend: str = "export"

    def __post_init__(self) -> None:
        if not isinstance(self.model, GPdPHSConfig):
            raise ConfigError(f"`model` must be a GPdPHSConfig; got {type(self.model).__name__}.")
        if self.n_samples < 2:
            raise ConfigError(f"`n_samples` must be >= 2 for a standard deviation; got {self.n_samples}.")
        if self.state_window < 5:
            raise ConfigError(f"`state_window` must be >= 5 frames; got {self.state_window}.")
        if self.mhe_modes < 1:
            raise ConfigError(f"`mhe_modes` must be >= 1; got {self.mhe_modes}.")
        if not (math.isfinite(self.max_step) and self.max_step > 0):
            raise ConfigError(f"`max_step` must be a positive number of seconds; got {self.max_step}.")
        if self.backend not in ("export", "numpy"):
            raise ConfigError(f"`backend` must be 'export' or 'numpy'; got {self.backend!r}.")


class GPdPHSForecaster:
    """GP-dPHS forecast: posterior-mean model for the mean, sample-Hamiltonian ensemble for the std.

    Parameters
    ----------
    z_nodes : array_like
        Planner nodes [m]; the method-of-lines grid uses them, so they must be evenly spaced from 0 to the
        obstacle's length.
    config : GPdPHSForecastConfig, optional

    Attributes
    ----------
    model_ : GPdPHS
        The fitted model (set by :meth:`fit`).

    Notes
    -----
    State estimate at each forecast: the moving-horizon estimate of the posterior-mean model linearised
    about its equilibrium (:class:`piml_casadi.forecast.MovingHorizonEstimator`, built once per fit):
    the sine-mode state that best explains the last ``state_window`` frames through the model's own
    dynamics, a millisecond per call. The std at horizon time ``t`` is the ensemble's spread plus the
    estimate's uncertainty carried to ``t`` by the same linear flow (its shape in time and along the
    obstacle follows the dynamics); no observation noise (the band is for the motion, which is what the
    flight must clear). The fixed ends have std 0 (floored at 1 um). Its scale is then set by the
    conformal ``kappa``.
    """

    name = "gp-dphs"

    def __init__(self, z_nodes: np.ndarray, config: GPdPHSForecastConfig | None = None, *,
                 horizon: int | None = None, dt: float | None = None) -> None:
        self.z_nodes = np.asarray(z_nodes, dtype=float)
        self.config = config or GPdPHSForecastConfig()
        if (horizon is None) != (dt is None):
            raise ConfigError("Give both `horizon` and `dt` (the exported forecast's grid) or neither.")
        self.horizon, self.dt = horizon, dt

    def fit(self, train: DeflectionField) -> GPdPHSForecaster:
        """Learn the GP-dPHS from ``train`` (frames observed before the robot starts); returns self."""
        n = self.z_nodes.size
        if not np.allclose(self.z_nodes, np.linspace(0.0, train.length, n), rtol=0, atol=1e-9):
            raise ConfigError(
                "The planner's nodes must be evenly spaced from 0 to the obstacle's length "
                f"({train.length:.4g} m) for the GP-dPHS grid; set `n_nodes` instead of custom positions."
            )
        cfg = self.config
        self.model_ = GPdPHS(cfg.model).fit(train)
        # The estimator linearises the posterior-mean model: the ensemble's first member.
        self.mhe_ = MovingHorizonEstimator(self.model_.pde(n), window=cfg.state_window, n_modes=cfg.mhe_modes,
                                           z0=float(train.z[0]))
        members = [self.model_.mean_] + list(self.model_.sample(cfg.n_samples, seed=cfg.seed))
        self.grad_ = EnsembleGrad(members)
        self.pde_ = self.model_.pde(n, density=self.grad_)
        self.export_ = None
        if cfg.backend == "export" and self.horizon is not None:
            ex = export_functions(self.model_, ExportConfig(horizon=int(self.horizon), dt=float(self.dt), grid=n,
                                                            samples=max(2, cfg.n_samples), seed=cfg.seed))
            self.export_ = ex["forecast"]
        return self

    def _state(self, history: DeflectionField, at: float | None = None) -> StateEstimate:
        if not hasattr(self, "model_"):
            raise ConfigError("Call fit(train_field) before forecast() on GPdPHSForecaster.")
        return self.mhe_.estimate(history, at=at, initial="zero")

    def _with_state_var(self, var_ensemble: np.ndarray, state: StateEstimate, lead: np.ndarray) -> np.ndarray:
        """Std from the ensemble's variance (n_nodes, T) plus the state estimate's, ends held at zero."""
        var = var_ensemble + self.mhe_.deflection_std(state, lead) ** 2
        var[[0, -1], :] = 0.0  # the fixed ends do not move
        return np.sqrt(np.maximum(var, 1e-12))

    def forecast_batch(self, histories: list[DeflectionField], lead_times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forecasts from several histories at the same lead times after each one's last frame.

        Returns ``(mean, std)`` of shape ``(len(histories), n_nodes, len(lead_times))``; integrating all
        histories as one batch is what makes a calibration run cheap.
        """
        lead = np.asarray(lead_times, dtype=float)
        if np.any(lead < 0):
            raise DataError("Lead times must be >= 0 (after the last observed frame).")
        states = [self._state(h) for h in histories]
        M = self.grad_.n_members
        x0m = np.repeat(np.stack([st.x for st in states])[None], M, axis=0)  # (M, B, n_state)
        traj = rk4_ensemble(self.pde_, x0m, 0.0, lead, self.config.max_step)  # (M, B, T, N)
        mean = np.transpose(traj[0], (0, 2, 1))
        var_ens = np.transpose(traj[1:].var(axis=0, ddof=1), (0, 2, 1))
        std = np.stack([self._with_state_var(v, st, lead) for v, st in zip(var_ens, states)])
        return mean, std

    def forecast(self, history: DeflectionField, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(mean, std)`` at the planner's nodes and ``times`` (each after the last observed frame).

        With the export back end and ``times = t0 + dt * (1 .. horizon)`` the state is estimated at
        ``t0`` (at most one frame after the last one: a short extrapolation of the field GP) and the
        exported ``forecast`` function gives the ensemble mean and spread.
        """
        times = np.asarray(times, dtype=float)
        t_last = float(history.t[-1])
        if self.export_ is not None and times.size == self.horizon:
            t0 = float(times[0]) - self.dt
            if t0 >= t_last - 1e-12 and np.allclose(times, t0 + self.dt * np.arange(1, self.horizon + 1), rtol=0,
                                                    atol=1e-9):
                state = self._state(history, at=t0)
                mean, std_ens = (np.asarray(a, dtype=float) for a in self.export_(state.x, 0))
                if np.all(np.isfinite(mean)) and np.all(np.isfinite(std_ens)):
                    return mean, self._with_state_var(std_ens**2, state, times - t0)
                # A compact sample left its fitted region and diverged: use the exact ensemble instead.
                self.n_export_fallbacks_ = getattr(self, "n_export_fallbacks_", 0) + 1
        mean, std = self.forecast_batch([history], times - t_last)
        return mean[0], std[0]


def calibrate_kappa(
    forecaster: Forecaster,
    observed: DeflectionField,
    *,
    first_origin: int,
    last_target: int,
    horizon: int,
    dt: float,
    delta: float = 0.05,
    stride: int = 1,
    targets: DeflectionField | None = None,
) -> tuple[float, int]:
    """Conformal ``kappa`` of a forecaster's bands on frames observed before the robot starts.

    Each forecast origin ``i`` (every ``stride``-th frame from ``first_origin``) forecasts, from frames
    ``<= i``, the planner's horizon times ``t_i + dt * (1 .. horizon)``; the targets are ``targets``
    (default: the observed frames; the closed loop passes them denoised, see :func:`denoised`) up to
    frame ``last_target`` (exclusive), linearly interpolated to those times and resampled to the
    forecaster's nodes. Returns ``(kappa, K)``, K the number of origins.

    Raises
    ------
    DataError
        If fewer than 2 origins fit in the window.

    Notes
    -----
    The windows of one trajectory overlap, so they are not exchangeable as :func:`calibrate_band` assumes:
    the guarantee ``P(miss) <= delta`` is then approximate. Interpolating the targets between frames
    (4.4 ms apart) errs by at most ``|s_tt| dt^2 / 8 = 1e-4 m`` on a 70 mm, 4 Hz swing, a tenth of the
    observation noise; it also averages two noisy frames, so the noise part of the band is conservative.
    """
    span = horizon * dt
    t_stop = observed.t[last_target - 1]
    origins = [i for i in range(first_origin, last_target, stride) if observed.t[i] + span <= t_stop + 1e-12]
    if len(origins) < 2:
        raise DataError(
            f"Only {len(origins)} calibration origins fit between frame {first_origin} and {last_target} with a "
            f"{span:.3f} s horizon; lengthen the observation window."
        )
    tgt = observed if targets is None else targets
    if tgt.n_frames != observed.n_frames or not np.allclose(tgt.t, observed.t):
        raise DataError("`targets` must have the frames (times) of `observed`.")
    obs_nodes = _at_nodes(tgt.z, np.nan_to_num(tgt.s), forecaster.z_nodes)
    obs_nodes[~tgt.mask.all(axis=1)] = np.nan
    O, M, S = [], [], []
    for i in origins:
        times = observed.t[i] + dt * np.arange(1, horizon + 1)
        mean, std = forecaster.forecast(observed.select_frames(0, i + 1), times)
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std))):
            continue  # a diverged forecast cannot be scored; it lowers K (reported)
        O.append(np.stack([np.interp(times, tgt.t, obs_nodes[:, j]) for j in range(obs_nodes.shape[1])]))
        M.append(mean)
        S.append(std)
    if len(O) < 2:
        raise DataError(f"Only {len(O)} of {len(origins)} calibration forecasts are finite; the model diverges.")
    band = calibrate_band(np.array(O), np.array(M), np.array(S), delta=delta)
    return float(band.kappa), len(O)
