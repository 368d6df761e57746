"""The GP-dPHS forecaster a planner calls every control step: fitted once, a few milliseconds per forecast.

It holds a fitted :class:`~piml_casadi.gp.GPdPHS`, a moving-horizon state estimator linearised about the
posterior-mean model's equilibrium, and an ensemble (the posterior-mean density first, then pathwise
samples). Each forecast estimates the state from the frames seen so far, integrates the ensemble and
returns a :class:`Forecast` whose ``backend`` says which integrator produced it:

- ``"casadi"``: the ``forecast`` function of :func:`piml_casadi.export.export_functions` (the ensemble
  as compact Chebyshev densities, fixed-step RK4), when the forecast times are its grid
  ``t0 + dt * (1 .. horizon)``;
- ``"numpy"``: the same RK4 steps in numpy on the exact densities (:func:`rk4_ensemble`, all members
  and histories as one batch).

A forecast the CasADi back end cannot make (times off its grid, or a member that left the region its
Chebyshev fit covers and diverged) comes from the numpy back end and says so: ``backend`` is then
``"numpy"`` and ``info["fallback"]`` gives the reason.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from .._errors import ConfigError, DataError
from .._validate import check_int, check_positive
from ..field import DeflectionField
from ..gp import FieldGP, FieldGPConfig, GPdPHS, GPdPHSConfig
from ._ensemble import EnsembleGrad, ensemble_statistics, rk4_ensemble
from ._discrepancy import ProcessNoise, fit_process_noise
from ._estimate import MovingHorizonEstimator, ObservationNoise
from ._protocol import at_positions
from ._result import Forecast, StateEstimate

__all__ = ["BACKENDS", "GPdPHSForecastConfig", "GPdPHSForecaster"]

#: The integrators a :class:`GPdPHSForecaster` can use.
BACKENDS = ("casadi", "numpy")


@dataclass(frozen=True, kw_only=True)
class GPdPHSForecastConfig:
    """Options of :class:`GPdPHSForecaster`.

    Parameters
    ----------
    model : GPdPHSConfig
        Options of the GP-dPHS fit. The default keeps the library's 30 time slices, 15 of them for the
        evidence, and 20 nodes, fits the structural damping only and trims the random features: about 6 s
        on 0.4 s of frames. Its 100 optimiser iterations are above the 40 to 64 that fits of 90 to 1182
        frames of the shared recordings took (a fit that stops at the limit warns). :meth:`fast_switch`
        is the preset for a fit in flight, in a second or two.
    samples : int
        Pathwise sample Hamiltonians in the ensemble (the std).
    state_window : int
        Most recent frames the moving-horizon state estimate fits. Short on purpose: the estimate fits the
        model's trajectory over the window, so the model's own error (in frequency, say) biases the state
        at the window's end, and that bias is not in the estimate's covariance, which only shrinks as the
        window grows. 12 frames (53 ms at 226 fps) is about where the first lead's error and std are of
        one size on the simulated string and the replays; over 30 frames the std was a quarter of the error.
    mhe_modes : int
        Sine modes of deflection and of velocity the state estimate fits.
    max_step : float
        Largest RK4 step of the numpy back end [s].
    seed : int
        Seed of the samples.
    backend : {"casadi", "numpy"}
        Integrator of the forecasts (see the module's description).
    sample_form : {"chebyshev", "exact"}
        The CasADi back end's densities: compact Chebyshev fits (fast; their error is measured and in
        :attr:`export_info_`) or the exact closed forms, as the numpy back end integrates (slow: for checks).
    process_noise : bool
        Learn, in :meth:`GPdPHSForecaster.fit`, the model error that grows with lead time (a white force
        on the string, :mod:`piml_casadi.forecast` ``fit_process_noise``) from the model's own residuals
        on the training frames, and add it to the std.
    observation_noise : bool
        Estimate the state with the camera's noise the field GP found (white plus shared by each frame,
        :class:`ObservationNoise`) instead of white noise alone.
    process_origins : int
        Most forecasts within the training frames (evenly spread) the process noise is learned from: each
        integrates the whole ensemble, so this bounds the cost (about a second per 4 forecasts of 0.1 s).
    process_leads : {"frames", "grid"}
        Lead times of the forecasts the process noise is learned from: one frame apart, integrated by the
        numpy back end, or the CasADi back end's grid ``dt * (1 .. horizon)``, integrated by the exported
        ``forecast`` (a few milliseconds per origin instead of tens; the same members, to the Chebyshev
        fits' error). ``"grid"`` needs the CasADi back end with its grid; without them the frames are used.
    cheb_tol : float
        Target relative RMS gradient error of the CasADi back end's Chebyshev densities
        (``ExportConfig.cheb_tol``): a looser target picks a lower degree, which makes the export and
        every forecast cheaper; the error reached is in :attr:`GPdPHSForecaster.export_info_`.
    """

    model: GPdPHSConfig = GPdPHSConfig(damping="structural", n_slices=30, n_opt_slices=15, n_nodes=20,
                                       max_iter=100, n_features=100)
    samples: int = 4
    state_window: int = 12
    mhe_modes: int = 6
    max_step: float = 0.01
    seed: int = 0
    backend: str = "casadi"
    sample_form: str = "chebyshev"
    process_noise: bool = True
    observation_noise: bool = True
    process_origins: int = 16
    process_leads: str = "frames"
    cheb_tol: float = 1e-6

    def __post_init__(self) -> None:
        if not isinstance(self.model, GPdPHSConfig):
            raise ConfigError(f"`model` must be a GPdPHSConfig; got {type(self.model).__name__}.")
        check_int(self.samples, "samples", minimum=2, reason="(for a standard deviation)")
        check_int(self.state_window, "state_window", minimum=5, reason="frames")
        check_int(self.mhe_modes, "mhe_modes", minimum=1)
        check_positive(self.max_step, "max_step", unit="seconds")
        check_int(self.seed, "seed", minimum=0)
        if self.backend not in BACKENDS:
            raise ConfigError(f"`backend` must be one of {', '.join(BACKENDS)}; got {self.backend!r}.")
        if self.sample_form not in ("chebyshev", "exact"):
            raise ConfigError(f"`sample_form` must be 'chebyshev' or 'exact'; got {self.sample_form!r}.")
        for name in ("process_noise", "observation_noise"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"`{name}` must be True or False; got {getattr(self, name)!r}.")
        check_int(self.process_origins, "process_origins", minimum=3, reason="forecasts")
        if self.process_leads not in ("frames", "grid"):
            raise ConfigError(f"`process_leads` must be 'frames' or 'grid'; got {self.process_leads!r}.")
        if not (isinstance(self.cheb_tol, float) and 0.0 < self.cheb_tol < 1.0):
            raise ConfigError(f"`cheb_tol` must be a float in (0, 1); got {self.cheb_tol!r}.")

    @classmethod
    def fast_switch(cls, **overrides: object) -> GPdPHSForecastConfig:
        """The options for the switch to GP-dPHS in flight, when the robot holds a safe state until it is fitted.

        A smaller design (15 time slices, 8 of them for the evidence, 12 nodes: 180 kernel centres
        instead of 600), with the prior mean's tension and the body force held at the trajectory fit's
        (``GPdPHSConfig.trajectory_prior``: on 8 slices the evidence alone can settle on a string that
        swings too slowly or sags too far), the trajectory fit's field GP conditioned with the model's
        field-GP hyperparameters (``GPdPHSConfig.trajectory_field_gp``) on a 21-node string, the field GP's
        evidence optimised with its closed-form gradient (``FieldGPConfig.gradient``), the process
        noise learned from 4 forecasts on the CasADi grid (``process_leads="grid"``), and Chebyshev
        densities to a relative gradient error of 1e-4 (a fraction of a micrometre in the forecast,
        against millimetres of camera noise). The switch's calibration targets should be denoised the
        same way (:meth:`GPdPHSForecaster.denoised`).

        Parameters
        ----------
        **overrides
            Fields of this config that replace the preset's (``model=`` for the GP-dPHS options).

        Returns
        -------
        GPdPHSForecastConfig

        Raises
        ------
        ConfigError
            On an unknown or invalid option.

        Notes
        -----
        ``benchmarks/switch_latency.py`` measures its latency and forecast quality against the default's.
        """
        model = GPdPHSConfig(damping="structural", n_slices=15, n_opt_slices=8, n_nodes=12, max_iter=100,
                             n_features=100, trajectory_grid=21, trajectory_prior="held",
                             trajectory_field_gp="reuse", field_gp=FieldGPConfig(gradient="analytic"))
        try:
            return cls(**{"model": model, "process_origins": 4, "process_leads": "grid", "cheb_tol": 1e-4,
                          **overrides})
        except TypeError as exc:
            raise ConfigError(f"Unknown option of GPdPHSForecastConfig ({exc}).") from None


class GPdPHSForecaster:
    """GP-dPHS forecasts at a planner's nodes: posterior-mean model for the mean, samples for the std.

    Parameters
    ----------
    z_nodes : array_like
        Output nodes [m], evenly spaced from 0 to the obstacle's length (the method-of-lines grid).
    config : GPdPHSForecastConfig, optional
    horizon, dt : int and float, optional
        The grid ``t0 + dt * (1 .. horizon)`` of the CasADi back end (both or neither; without them every
        forecast comes from the numpy back end).

    Attributes
    ----------
    model_ : GPdPHS
        The fitted model (set by :meth:`fit` or :meth:`from_model`).
    mhe_ : MovingHorizonEstimator
        The state estimator, linearised about the posterior-mean model's equilibrium.
    export_info_ : dict or None
        The CasADi back end's approximation report (the manifest's ``forecast.approximation``).
    export_ : casadi.Function or None
        The CasADi back end's ``forecast`` (None with the numpy back end or without a horizon).
    compile_s_ : float or None
        Seconds :meth:`compile` took to make ``export_`` compiled C (None: not compiled, CasADi's
        virtual machine runs it).
    process_noise_ : ProcessNoise or None
        The model error learned by :meth:`learn_process_noise` (None: not learned, no such term).

    Notes
    -----
    The state at each forecast is the moving-horizon estimate of the posterior-mean model: the sine-mode
    state that best explains the last ``state_window`` frames through the model's own dynamics, a
    millisecond per call. The std at lead time ``tau`` adds, to the ensemble's spread
    (:func:`ensemble_statistics`), the estimate's uncertainty carried to ``tau`` by the same linear flow;
    it has no observation noise (the band is for the motion). With a learned :attr:`process_noise_` it
    also adds the model error that grows with the lead time, ``q b(tau, z)``. The fixed ends have std 0,
    floored at 1 um so that derivatives of a band stay finite.
    """

    name = "gp-dphs"

    def __init__(self, z_nodes: np.ndarray, config: GPdPHSForecastConfig | None = None, *,
                 horizon: int | None = None, dt: float | None = None) -> None:
        self.z_nodes = np.asarray(z_nodes, dtype=float)
        self.config = config or GPdPHSForecastConfig()
        if (horizon is None) != (dt is None):
            raise ConfigError("Give both `horizon` and `dt` (the CasADi back end's grid) or neither.")
        self.horizon, self.dt = horizon, dt

    def fit(self, train: DeflectionField, *, init: GPdPHS | dict | None = None) -> GPdPHSForecaster:
        """Learn the GP-dPHS from ``train`` (frames observed before the forecasts) and, with
        ``config.process_noise``, its model error on the same frames.

        Parameters
        ----------
        train : DeflectionField
            Training frames; their span must match the forecast nodes.
        init : GPdPHS or dict, optional
            Warm start of the hyperparameter fit (see :meth:`~piml_casadi.gp.GPdPHS.fit`).

        Returns
        -------
        GPdPHSForecaster
            ``self``.

        Notes
        -----
        The process noise is scored against ``train`` denoised with the model's own field-GP
        hyperparameters (:meth:`denoised`): for the default field-GP options that is the field GP
        :func:`piml_casadi.motion.denoised` would learn on the same frames, without learning it again.
        """
        self._check_nodes(train.span_length)
        self._prepare(GPdPHS(self.config.model).fit(train, init=init), z0=train.span[0])
        if self.config.process_noise:
            self.learn_process_noise(train, targets=self.denoised(train))
        return self

    def denoised(self, field: DeflectionField, *, return_var: bool = False
                 ) -> DeflectionField | tuple[DeflectionField, np.ndarray]:
        """``field`` without the camera's noise, by a field GP with the hyperparameters of the model's.

        What :func:`piml_casadi.motion.denoised` returns, except that the field GP is not learned again:
        it takes the hyperparameters of the field GP the model was fitted with (same obstacle, same
        camera) and only conditions on ``field``, a Kronecker solve instead of an optimisation. Fixed
        ends (identically zero columns) are held at zero, with variance zero.

        Raises
        ------
        ConfigError
            If the model was not fitted here (a loaded model has no field GP).
        """
        gp0 = getattr(getattr(self, "model_", None), "field_gp_", None)
        if gp0 is None:
            raise ConfigError("`denoised` needs a model fitted by `fit` (a loaded model has no field GP); use "
                              "piml_casadi.motion.denoised instead.")
        gp = FieldGP(gp0.config).fit(field.without_pinned(), hyperparameters=gp0.hyperparameters())
        s, var = gp.predict_grid(field.t, field.z, return_var=True)
        s[:, field.pinned] = 0.0
        var[:, field.pinned] = 0.0
        out = field.replace(s=s, mask=np.ones_like(field.mask))
        return (out, var) if return_var else out

    def from_model(self, model: GPdPHS, *, z0: float = 0.0) -> GPdPHSForecaster:
        """Use an already fitted model (``fit`` or :func:`~piml_casadi.gp.load_model`); returns self.

        ``z0`` is the position of the model's first node (the first fixed end, the histories'
        ``span[0]``) in the coordinates of the histories [m]. No
        process noise is learned here (there are no frames); call :meth:`learn_process_noise` with the
        frames the model was fitted on to add it.
        """
        if not isinstance(model, GPdPHS) or not hasattr(model, "mean_"):
            raise ConfigError("`model` must be a fitted GPdPHS (call `fit` or `load_model` first).")
        self._check_nodes(model.length_)
        return self._prepare(model, z0=float(z0))

    def _check_nodes(self, length: float) -> None:
        n = self.z_nodes.size
        if n < 3 or not np.allclose(self.z_nodes, np.linspace(0.0, length, n), rtol=0, atol=1e-9):
            raise ConfigError(
                "The forecast nodes must be at least 3, evenly spaced from 0 to the obstacle's length "
                f"({length:.4g} m), for the GP-dPHS grid; give their number instead of custom positions."
            )

    def _prepare(self, model: GPdPHS, *, z0: float) -> GPdPHSForecaster:
        cfg, n = self.config, self.z_nodes.size
        self.model_ = model
        self.process_noise_ = None
        noise = ObservationNoise.from_model(model) if cfg.observation_noise else None
        self.mhe_ = MovingHorizonEstimator(model.pde(n), window=cfg.state_window, n_modes=cfg.mhe_modes, z0=z0,
                                           noise=noise)
        members = [model.mean_] + list(model.sample(cfg.samples, seed=cfg.seed))
        self.grad_ = EnsembleGrad(members)
        self.pde_ = model.pde(n, density=self.grad_)
        self.export_, self.export_info_, self.compile_s_ = None, None, None
        if cfg.backend == "casadi" and self.horizon is not None:
            from ..export import ExportConfig, forecast_function

            self.export_, self.export_info_ = forecast_function(
                model, ExportConfig(horizon=int(self.horizon), dt=float(self.dt), grid=n, samples=cfg.samples,
                                    seed=cfg.seed, sample_form=cfg.sample_form, cheb_tol=cfg.cheb_tol))
        return self

    def compile(self, *, cflags: tuple[str, ...] | None = None, compiler: str = "gcc") -> GPdPHSForecaster:
        """Run the CasADi back end's ``forecast`` as compiled C from now on; returns self.

        The exported function is generated as C, compiled and loaded into this process
        (:func:`piml_casadi.export.compile_function`): the same forecasts to rounding, several times faster
        than CasADi's virtual machine. The seconds it took are in :attr:`compile_s_`.

        Parameters
        ----------
        cflags : tuple of str, optional
            Compiler flags; default :data:`piml_casadi.export.NATIVE_CFLAGS`, since the library never
            leaves this process and so may use this processor's vector instructions.
        compiler : str
            The C compiler on PATH.

        Raises
        ------
        ConfigError
            If the forecaster is not fitted, has no CasADi ``forecast`` (the numpy back end, or no
            ``horizon``), or the compiler is missing or fails.
        """
        if not hasattr(self, "model_"):
            raise ConfigError("Call fit(train_field) or from_model(model) before compile() on GPdPHSForecaster.")
        if self.export_ is None:
            raise ConfigError("compile() needs the CasADi back end's forecast: build the forecaster with "
                              "backend='casadi' and a horizon.")
        from ..export import NATIVE_CFLAGS, compile_function

        t0 = time.perf_counter()
        self.export_ = compile_function(self.export_, cflags=NATIVE_CFLAGS if cflags is None else tuple(cflags),
                                        compiler=compiler)
        self.compile_s_ = time.perf_counter() - t0
        return self

    def _state(self, history: DeflectionField, at: float | None = None) -> StateEstimate:
        if not hasattr(self, "model_"):
            raise ConfigError("Call fit(train_field) or from_model(model) before forecast() on GPdPHSForecaster.")
        return self.mhe_.estimate(history, at=at, initial="zero")

    def learn_process_noise(self, field: DeflectionField, *, max_lead: float | None = None,
                            targets: DeflectionField | None = None) -> ProcessNoise:
        """Learn the model error that grows with lead time from forecasts made within ``field``.

        Up to ``config.process_origins`` frames, evenly spread over those with a full state window behind
        them and ``max_lead`` of frames after them, are forecast origins; the forecasts (numpy back end, without process noise)
        are compared with ``targets`` (default: ``field`` denoised by its field GP,
        :func:`piml_casadi.motion.denoised`: the band is for the motion, not the camera's noise) at lead
        times one frame apart up to ``max_lead``, and the intensity ``q`` of a white force is the
        maximum-likelihood one (:func:`fit_process_noise`); the same forecasts against the raw frames then
        give the noise of a new observation about them (``observation_var``, the ``noise_var`` of later
        forecasts). Sets and returns :attr:`process_noise_`.

        Parameters
        ----------
        field : DeflectionField
            Frames the model was fitted on (or any earlier frames of the same obstacle).
        max_lead : float, optional
            Longest lead time [s]; default the CasADi grid's horizon ``horizon * dt``, or 0.12 s. It is
            shortened when the field is too short for 3 origins.
        targets : DeflectionField, optional
            What the forecasts are scored against (the frames of ``field``).

        Raises
        ------
        DataError
            If the field is too short for 3 forecasts of at least one frame.
        """
        if not hasattr(self, "model_"):
            raise ConfigError("Call fit(train_field) or from_model(model) before learn_process_noise().")
        from ..motion import denoised  # the field GP, only when learning

        tgt = denoised(field) if targets is None else targets
        if tgt.n_frames != field.n_frames or not np.allclose(tgt.t, field.t):
            raise DataError("`targets` must have the frames (times) of `field`.")
        frame_dt = float(np.median(np.diff(field.t)))
        lead_max = float(max_lead) if max_lead is not None else (self.horizon * self.dt if self.horizon else 0.12)
        first = min(self.config.state_window, max(5, field.n_frames // 3)) - 1
        on_grid = self.config.process_leads == "grid" and self.export_ is not None
        step = self.dt if on_grid else frame_dt
        n_lead = max(1, min(int(round(lead_max / step)), self.horizon if on_grid else field.n_frames))
        while n_lead > 1 and field.t[-1] - field.t[first] - step * n_lead < 2 * frame_dt - 1e-12:
            n_lead -= 1
        lead = step * np.arange(1, n_lead + 1)
        fits = [i for i in range(first, field.n_frames) if field.t[i] + lead[-1] <= field.t[-1] + 1e-12]
        pick = np.unique(np.linspace(0, len(fits) - 1, min(len(fits), self.config.process_origins)).round())
        origins = [fits[int(j)] for j in pick]
        if len(origins) < 3:
            raise DataError(f"{field.n_frames} frames leave {len(origins)} forecasts to learn the process noise "
                            "from; give more frames.")
        histories = [field.select_frames(0, i + 1) for i in origins]
        if on_grid:
            mean, std = self._grid_batch(histories, n_lead)
        else:
            mean, std, _ = self._batch(histories, lead, process=False)

        # With the ends' zeros the spline to the nodes interpolates, also where the field observes only
        # part of its span.
        tgt_ends = tgt.with_fixed_ends()
        obs = at_positions(tgt_ends.z, np.nan_to_num(tgt_ends.s), self.mhe_.nodes)
        obs[~tgt.mask.all(axis=1)] = np.nan
        target = np.stack([np.stack([np.interp(field.t[i] + lead, tgt.t, obs[:, j]) for j in range(obs.shape[1])],
                                    axis=1) for i in origins])
        resid = target - mean
        resid[:, :, [0, -1]] = np.nan  # the fixed ends carry no error to learn from
        response = self.mhe_.process_response(lead).T
        pn = fit_process_noise(resid, std**2, response, max_lead=float(lead[-1]))
        # The same forecasts against the raw frames, at the observed positions, give the noise of a new
        # observation about them. (The field GP's noise is larger: it counts as noise the fast motion its
        # smooth prior cannot follow, part of which the model forecasts.)
        later = np.minimum(np.add.outer(np.asarray(origins), np.rint(lead / frame_dt).astype(int)), field.n_frames - 1)
        on_frame = np.abs(field.t[later] - (field.t[origins][:, None] + lead)) < 0.25 * frame_dt
        inside = field.mask & ~field.pinned[None, :]
        if np.any(on_frame[:, :, None] & inside[later]):
            to_obs = lambda a: at_positions(self.mhe_.nodes, a, field.z)  # noqa: E731
            raw = np.where(on_frame[:, :, None] & inside[later], field.s[later] - to_obs(mean), np.nan)
            carried = np.maximum(to_obs(std**2 + pn.intensity * response[None]), 1e-12)
            v = fit_process_noise(raw, carried, np.ones_like(raw)).intensity
            pn = replace(pn, observation_var=v)
        self.process_noise_ = pn
        return self.process_noise_

    def _grid_batch(self, histories: list[DeflectionField], n_lead: int) -> tuple[np.ndarray, np.ndarray]:
        """Exported-``forecast`` means and stds (no process noise) from each history's last frame at the
        first ``n_lead`` steps of the CasADi grid, each ``(len(histories), n_lead, n_nodes)``; the numpy
        back end's if a Chebyshev member diverges."""
        lead = self.dt * np.arange(1, self.horizon + 1)
        means, stds = [], []
        for h in histories:
            state = self._state(h)
            mean, std_ens = (np.asarray(a, dtype=float).T for a in self.export_(state.x, 0))
            if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std_ens))):
                # A diverged Chebyshev member: the numpy back end integrates the exact densities.
                mean_np, std_np, _ = self._batch(histories, lead[:n_lead], process=False)
                return mean_np, std_np
            means.append(mean[:n_lead])
            stds.append(self._with_state_var(std_ens**2, state, lead, process=False)[:n_lead])
        return np.stack(means), np.stack(stds)

    def _noise_var(self, state: StateEstimate) -> float:
        """A new observation's noise about the forecast: learned with the model error, else the estimate's."""
        pn = self.process_noise_
        return state.noise_var if pn is None or pn.observation_var is None else pn.observation_var

    def process_var(self, lead: np.ndarray) -> np.ndarray:
        """Variance of the learned model error at the nodes, ``(len(lead), n_nodes)`` (zero if none)."""
        lead = np.asarray(lead, dtype=float)
        if self.process_noise_ is None or self.process_noise_.intensity == 0.0:
            return np.zeros((lead.size, self.z_nodes.size))
        return self.process_noise_.intensity * self.mhe_.process_response(lead).T

    def _with_state_var(self, var_ensemble: np.ndarray, state: StateEstimate, lead: np.ndarray,
                        process: bool = True) -> np.ndarray:
        """Std from the ensemble's variance (T, n_nodes) plus the state estimate's (and the learned model
        error's, with ``process``), ends held at zero."""
        var = var_ensemble + self.mhe_.deflection_std(state, lead).T ** 2
        if process:
            var = var + self.process_var(lead)
        var[:, [0, -1]] = 0.0  # the fixed ends do not move
        return np.sqrt(np.maximum(var, 1e-12))

    def forecast_batch(self, histories: list[DeflectionField], lead_times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Numpy-back-end forecasts from several histories at the same lead times after each one's last frame.

        Returns ``(mean, std)``, each of shape ``(len(histories), len(lead_times), n_nodes)``; integrating
        all histories as one batch is what makes a calibration run cheap.
        """
        mean, std, _ = self._batch(histories, lead_times)
        return mean, std

    def _batch(self, histories: list[DeflectionField], lead_times: np.ndarray, process: bool = True):
        lead = np.asarray(lead_times, dtype=float)
        if np.any(lead < 0):
            raise DataError("Lead times must be >= 0 (after the last observed frame).")
        states = [self._state(h) for h in histories]
        M = self.grad_.n_members
        x0m = np.repeat(np.stack([st.x for st in states])[None], M, axis=0)  # (M, B, n_state)
        traj = rk4_ensemble(self.pde_, x0m, 0.0, lead, self.config.max_step)  # (M, B, T, N)
        mean, std_ens = ensemble_statistics(traj[0], traj[1:])
        std = np.stack([self._with_state_var(s**2, st, lead, process) for s, st in zip(std_ens, states)])
        return mean, std, states

    def forecast(self, history: DeflectionField, times: np.ndarray) -> Forecast:
        """Forecast at the nodes and ``times`` (each after the last observed frame of ``history``).

        With the CasADi back end and ``times = t0 + dt * (1 .. horizon)`` the state is estimated at ``t0``
        (at most one frame after the last one: a short extrapolation by the linear flow) and the exported
        ``forecast`` function integrates the ensemble. ``noise_var`` of the result is the noise of a new observation about the
        forecast, learned with the model error (:attr:`ProcessNoise.observation_var`), or else the state
        estimate's noise variance.
        """
        if not hasattr(self, "model_"):
            raise ConfigError("Call fit(train_field) or from_model(model) before forecast() on GPdPHSForecaster.")
        times = np.asarray(times, dtype=float)
        t_last = float(history.t[-1])
        fallback = None
        if self.export_ is not None:
            t0 = float(times[0]) - self.dt if times.size else math.nan
            on_grid = (times.size == self.horizon and t0 >= t_last - 1e-12
                       and np.allclose(times, t0 + self.dt * np.arange(1, self.horizon + 1), rtol=0, atol=1e-9))
            if on_grid:
                state = self._state(history, at=t0)
                mean, std_ens = (np.asarray(a, dtype=float).T for a in self.export_(state.x, 0))
                if np.all(np.isfinite(mean)) and np.all(np.isfinite(std_ens)):
                    std = self._with_state_var(std_ens**2, state, times - t0)
                    return Forecast(t=times, z=self.mhe_.nodes, mean=mean, std=std, noise_var=self._noise_var(state),
                                    method=self.name, backend="casadi", info={"state_t": state.t})
                fallback = "a Chebyshev member of the CasADi ensemble diverged"
            else:
                fallback = "the forecast times are not the CasADi back end's grid"
        mean, std, (state,) = self._batch([history], times - t_last)
        info = {"state_t": state.t} if fallback is None else {"state_t": state.t, "fallback": fallback}
        return Forecast(t=times, z=self.mhe_.nodes, mean=mean[0], std=std[0], noise_var=self._noise_var(state),
                        method=self.name, backend="numpy", info=info)
