"""Closed-loop runner: every planner flies the same episode against the obstacle's true motion.

Per episode: the frames before ``t_start`` are the observation window. The GP-dPHS is learned from its
first ``fit_fraction`` (with its model error, :meth:`GPdPHSForecaster.learn_process_noise`), and its band
multipliers calibrated (split conformal) on forecasts whose targets lie in the rest of the window: one
kappa for the whole horizon (:func:`calibrate_band`, reported) and, with ``online``, one per lead time
that then adapts in flight (:func:`online_band`): before each control step the robot scores the forecasts
made up to ``horizon`` steps earlier against the motion ``online_lag`` steps ago (:class:`RecentMotion`,
from the frames it has seen, so with frames on both sides of that time), the rule updates, and the new
forecast is flown with the updated kappas. Offline, a score allows for the target's own error (a
denoised frame inside the window): ``|target - mean| / sqrt(std^2 + target variance)``; online it does
not (``online_target_var``): the recent estimate and the state the forecast started from are estimated
from the same frames, their errors are not independent, and allowing for the estimate's variance hides
the misses at the first leads, where the band is narrowest. A step whose band is infinite flies the
fallback (the band is never lowered to regain feasibility) and counts as failed. The bounds on the obstacle's speed (per node) and
slope that the planner's continuous-motion padding needs come from the window too, denoised. Then, each
control step ``dt``, the frames observed so far go to the planner's forecaster, the MPC is solved and its
first acceleration applied for ``dt`` (exact double integrator). The path is checked against the true motion at ``fine_dt`` afterwards.

The obstacle does not react to the robot, so a forecast depends only on the time: it is computed once
per forecaster and control step and shared by the planners that use the same forecaster
(``gp-dphs`` and ``gp-dphs-mean``).
"""

from __future__ import annotations

import contextlib
import copy
import gc
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from piml_casadi import ConfigError, DataError
from piml_casadi.baselines import HoldLast
from piml_casadi.conformal import calibrate_band
from piml_casadi.forecast import GPdPHSForecastConfig, GPdPHSForecaster, calibration_forecasts, online_band
from piml_casadi.motion import RecentMotion, denoised, observed_motion_bounds

from ._collision import path_clearance
from ._forecasters import LSTMForecaster, OracleForecaster, nominal_branch
from ._planner import MPCPlanner, PlannerConfig, double_integrator_step
from ._pnp import PnPForecaster, PnPPlannerConfig, SwitchRecord
from ._scenario import Episode, ScenarioConfig, obstacle_world_points

__all__ = [
    "PLANNERS",
    "ClosedLoopConfig",
    "PlannerRun",
    "EpisodeResult",
    "run_episode",
]

#: Planner names, each fed by its own forecaster.
PLANNERS = ("oracle", "pnp", "gp-dphs", "gp-dphs-mean", "nominal-lstm", "hold-last")


@dataclass(frozen=True, kw_only=True)
class ClosedLoopConfig:
    """Options of :func:`run_episode`.

    Parameters
    ----------
    planners : tuple of str
        Which of :data:`PLANNERS` to run.
    t_run : float
        Longest flight [s]; a robot not at the goal by then has not reached it.
    fine_dt : float
        Time step of the collision check [s].
    fit_fraction : float
        Fraction of the observation window the GP-dPHS is fitted on; the rest calibrates kappa.
    delta : float
        Miscoverage level of the conformal band.
    calibration_stride : int
        Frames between calibration forecast origins.
    online : bool
        Adapt the GP-dPHS band's per-lead multipliers in flight (see the module notes); False flies the
        offline split-conformal kappa throughout.
    online_gamma : float
        Step of the online rule (:func:`piml_casadi.forecast.calibrate_online`).
    online_rule : {"quantile", "aci"}
        The online rule.
    online_form : {"forecast", "lead"}
        One multiplier for the whole horizon, adapted on missed forecasts, or one per lead time
        (:func:`piml_casadi.forecast.online_band`).
    online_lag : int
        Control steps between the time the online rule scores and now: the motion then is estimated from
        the frames on both sides of it (``lag * dt`` after), more accurately than at the newest frame;
        each forecast's outcome is known ``lag`` steps later (the rule's bound holds with the longer delay).
    online_target_var : bool
        Allow, in the online score, for the variance of the estimated motion (see the module notes for
        why the default does not).
    speed_factor : float
        Safety factor on the largest obstacle speeds and slope seen in the (denoised) observation window.
    planner : PlannerConfig
        MPC options (horizon, dt, nodes, weights).
    forecast : GPdPHSForecastConfig
        GP-dPHS options.
    pnp : PnPPlannerConfig
        Options of the plug-and-play planner (its switch to GP-dPHS).
    compile_forecast : bool
        Compile the GP-dPHS forecaster's ``forecast`` to C once per episode, after its fit
        (:meth:`piml_casadi.forecast.GPdPHSForecaster.compile`; needs ``gcc``): the same forecasts,
        computed in a fraction of the virtual machine's time at each control step. The build's seconds are
        :attr:`EpisodeResult.forecast_build_s`, not part of any step. The ``pnp`` planner's model, fitted
        in flight, is not compiled: the compiler's seconds would delay its switch.
    """

    planners: tuple[str, ...] = PLANNERS
    t_run: float = 2.0
    fine_dt: float = 0.001
    fit_fraction: float = 0.5
    delta: float = 0.05
    calibration_stride: int = 1
    online: bool = True
    online_gamma: float = 0.05
    online_rule: str = "quantile"
    online_form: str = "forecast"
    online_lag: int = 3
    online_target_var: bool = False
    speed_factor: float = 1.2
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    forecast: GPdPHSForecastConfig = field(default_factory=GPdPHSForecastConfig)
    pnp: PnPPlannerConfig = field(default_factory=PnPPlannerConfig)
    compile_forecast: bool = False

    def __post_init__(self) -> None:
        planners = tuple(self.planners)
        unknown = [p for p in planners if p not in PLANNERS]
        if unknown or not planners:
            raise ConfigError(f"Unknown planners {unknown}; choose from {', '.join(PLANNERS)}.")
        if len(set(planners)) != len(planners):
            raise ConfigError(f"`planners` lists a planner twice: {planners}.")
        object.__setattr__(self, "planners", planners)
        for name in ("t_run", "fine_dt", "speed_factor"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"`{name}` must be a positive number; got {v!r}.")
        if not (0.1 <= self.fit_fraction <= 0.9):
            raise ConfigError(f"`fit_fraction` must be in [0.1, 0.9]; got {self.fit_fraction}.")
        if not (0 < self.delta < 1):
            raise ConfigError(f"`delta` must be in (0, 1); got {self.delta}.")
        if not isinstance(self.online, bool):
            raise ConfigError(f"`online` must be True or False; got {self.online!r}.")
        if not (isinstance(self.online_gamma, (int, float)) and 0 < self.online_gamma <= 1):
            raise ConfigError(f"`online_gamma` must be in (0, 1]; got {self.online_gamma!r}.")
        if self.online_rule not in ("quantile", "aci"):
            raise ConfigError(f"`online_rule` must be 'quantile' or 'aci'; got {self.online_rule!r}.")
        if self.online_form not in ("forecast", "lead"):
            raise ConfigError(f"`online_form` must be 'forecast' or 'lead'; got {self.online_form!r}.")
        if isinstance(self.online_lag, bool) or not isinstance(self.online_lag, int) or self.online_lag < 1:
            raise ConfigError(f"`online_lag` must be an integer >= 1; got {self.online_lag!r}.")
        for name in ("online_target_var", "compile_forecast"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"`{name}` must be True or False; got {getattr(self, name)!r}.")
        if not (isinstance(self.calibration_stride, int) and self.calibration_stride >= 1):
            raise ConfigError(f"`calibration_stride` must be an integer >= 1; got {self.calibration_stride!r}.")
        if not isinstance(self.pnp, PnPPlannerConfig):
            raise ConfigError(f"`pnp` must be a PnPPlannerConfig; got {type(self.pnp).__name__}.")
        if self.pnp.calibration_forecasts + 1 < 1.0 / self.delta - 1e-9:  # else the conformal quantile is infinite
            raise ConfigError(
                f"`pnp.calibration_forecasts` ({self.pnp.calibration_forecasts}) must be at least "
                f"{math.ceil(1.0 / self.delta - 1 - 1e-9)} for a finite band at delta = {self.delta}."
            )
        if self.fine_dt > self.planner.dt:
            raise ConfigError(f"`fine_dt` ({self.fine_dt}) must not exceed the control step ({self.planner.dt}).")


@dataclass(frozen=True, eq=False)
class PlannerRun:
    """One planner's flight in one episode.

    Attributes
    ----------
    name : str
    times : ndarray (K + 1,)
        Control times [s] (episode clock).
    states : ndarray (K + 1, 6)
        Robot position and velocity at those times.
    controls : ndarray (K, 3)
        Applied accelerations.
    solve_ms : ndarray (<= K,)
        Wall-clock time of each MPC solve [ms]. Steps without an IPOPT run are not in it: a problem shown
        infeasible before solving (``infeasible``) or a non-finite forecast; both fly the fallback and
        count as failed.
    failed : int
        Steps whose plan failed (IPOPT did not finish successfully, the problem was shown infeasible, or
        the forecast was not finite): the fallback was applied.
    fallbacks : dict
        ``{"shifted": n, "retreat": n}``.
    reached : bool
        Whether the robot reached the goal within ``t_run``.
    time_to_goal : float
        Time from the start to the goal [s] (NaN if not reached).
    path_length : float
        Length of the flown path [m].
    min_clearance : float
        Smallest distance to the true obstacle minus the robot radius [m].
    collided : bool
    first_collision_time : float or None
    kappa : float
        Band multiplier before the flight (the offline one).
    plans : list of ndarray
        Planned positions (N + 1, 3) per control step.
    infeasible : int
        Failed steps whose problem was shown infeasible before solving (no reachable position clears the
        band; :meth:`MPCPlanner.solve`).
    kappas : ndarray (K, horizon) or None
        The per-lead band multipliers each step's forecast was flown with (None: ``kappa`` throughout;
        NaN at steps without a forecast).
    held : int
        Steps the robot held a safe state because no model was ready (:meth:`MPCPlanner.hold`; ``pnp``
        between its declaration and a planner-ready GP-dPHS); not failures.
    modes : tuple of str or None
        ``pnp``: what each step flew (:data:`mpc_demo._pnp.MODES`); None for the other planners.
    step_ms : ndarray (K,)
        Wall clock of each control step [ms]: the forecast with its state estimate, the band's update and
        the solve (or the fallback or hold). ``pnp``'s monitor and switch are not in it (the switch's
        record times them).
    """

    name: str
    times: np.ndarray
    states: np.ndarray
    controls: np.ndarray
    solve_ms: np.ndarray
    failed: int
    fallbacks: dict
    reached: bool
    time_to_goal: float
    path_length: float
    min_clearance: float
    collided: bool
    first_collision_time: float | None
    kappa: float
    plans: list
    infeasible: int = 0
    kappas: np.ndarray | None = None
    held: int = 0
    modes: tuple[str, ...] | None = None
    step_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def kappa_at(self, step: int, horizon: int) -> np.ndarray:
        """The per-lead multipliers (horizon,) the forecast of control step ``step`` was flown with."""
        return np.full(horizon, self.kappa) if self.kappas is None else self.kappas[step]


@dataclass(frozen=True, eq=False)
class EpisodeResult:
    """All planners' flights in one episode.

    Attributes
    ----------
    episode : Episode
    runs : dict of str to PlannerRun
    kappa : float or None
        Calibrated kappa of ``gp-dphs`` (None if not run).
    n_calibration : int
        Calibration forecasts kappa rests on.
    obstacle_speed : ndarray (grid,)
        Speed bounds per node used by the planners' padding [m/s].
    obstacle_slope : float
        Slope bound ``|ds/dz|`` used by the padding.
    forecasts : dict
        ``{forecaster name: {step: (mean, std)}}`` of the forecasts made (for plots).
    z_nodes : ndarray
        Planner nodes [m].
    ood : bool or None
        The plug-and-play decision on the observation window: whether the nominal LSTM's conformal
        monitor had declared the obstacle out of distribution when the robot started (the ``pnp``
        planner's stream when it is run, else the monitor run once on the window); None when no monitor
        was given.
    dt : float
        Control step [s] (the step between forecasts and between their horizon steps).
    delta : float
        Miscoverage level of the band.
    level : float or None
        Target miss rate of the online rules: ``delta`` for the forecast form, the per-lead level for the
        per-lead form (None without an online band).
    switch : SwitchRecord or None
        What the ``pnp`` planner's monitor and switch did (None if it was not run).
    solver : str
        The planner's back end (:attr:`PlannerConfig.solver`).
    forecast_build_s : float or None
        Seconds the GP-dPHS forecast's C build took (:attr:`ClosedLoopConfig.compile_forecast`; None: not
        compiled).
    """

    episode: Episode
    runs: dict
    kappa: float | None
    n_calibration: int
    obstacle_speed: np.ndarray
    obstacle_slope: float
    forecasts: dict
    z_nodes: np.ndarray
    ood: bool | None = None
    dt: float = math.nan
    delta: float = math.nan
    level: float | None = None
    switch: SwitchRecord | None = None
    solver: str = "sqp-rti"
    forecast_build_s: float | None = None

    def forecast_times(self, step: int, horizon: int) -> np.ndarray:
        """Times [s] of the horizon steps of the forecast made at control step ``step``."""
        t_now = self.episode.t_start + step * self.dt
        return t_now + self.dt * np.arange(1, horizon + 1)


def _fine_path(times: np.ndarray, states: np.ndarray, controls: np.ndarray, fine_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact robot positions at fine time steps under piecewise-constant accelerations."""
    t0, t1 = float(times[0]), float(times[-1])
    n = max(2, int(math.ceil((t1 - t0) / fine_dt - 1e-9)) + 1)
    tf = np.linspace(t0, t1, n)
    k = np.clip(np.searchsorted(times, tf, side="right") - 1, 0, controls.shape[0] - 1)
    tau = (tf - times[k])[:, None]
    p = states[k, :3] + states[k, 3:] * tau + 0.5 * controls[k] * tau**2
    return tf, p


def run_episode(
    episode: Episode,
    scenario: ScenarioConfig,
    config: ClosedLoopConfig | None = None,
    *,
    planner: MPCPlanner | None = None,
    lstm_model: object | None = None,
    monitor: object | None = None,
    nominal: object | None = None,
    progress: Callable[[str], None] | None = None,
    clock: Callable[[], float] | None = None,
    shared: dict | None = None,
) -> EpisodeResult:
    """Fly every configured planner through one episode and check the flights against the truth.

    Parameters
    ----------
    episode : Episode
        Observed frames and the true motion.
    scenario : ScenarioConfig
        Geometry, corridor, goal and robot.
    config : ClosedLoopConfig, optional
    planner : MPCPlanner, optional
        A planner built for ``scenario`` and ``config.planner`` (reused across episodes: built once).
    lstm_model : NominalLSTM, optional
        The nominal model (default: the shipped one, loaded when ``nominal-lstm`` is run).
    monitor : ConformalMonitor, optional
        The nominal model's conformal monitor (:func:`piml_casadi.nominal.load_monitor`); if given, its
        decision on the observation window is recorded as ``EpisodeResult.ood``. The ``pnp`` planner
        streams every frame through it (default: the shipped one).
    nominal : Forecaster, optional
        The ``pnp`` planner's nominal branch with its calibrated band (:func:`nominal_branch`, built for
        this planner's nodes, horizon and step; default: built here, which takes seconds).
    progress : callable, optional
        Called with the planner name after each flight (for a progress bar).
    clock : callable, optional
        The wall clock [s] that times the ``pnp`` planner's fit and calibration (default
        ``time.perf_counter``; a test passes a fake one to place the switch in simulated time).
    shared : dict, optional
        A dict the caller keeps for one episode: the first call stores the GP-dPHS fit and its band's
        calibration in it, later calls on the same episode fly those (for the same forecasts under
        another planner back end, :attr:`PlannerConfig.solver`). The forecast config must not change
        between the calls.

    Returns
    -------
    EpisodeResult

    Raises
    ------
    DataError
        If the episode is too short for the observation window, the run and one horizon, or its
        observation window too short to fit and calibrate.
    """
    with threadpool_limits(1):  # small matrices: BLAS threads only contend on shared cores
        return _run_episode(episode, scenario, config, planner, lstm_model, monitor, nominal, progress, clock,
                            {} if shared is None else shared)


@contextlib.contextmanager
def _cyclic_gc_paused() -> Iterator[None]:
    """Pause Python's cyclic garbage collector for the block (reference counting still frees memory).

    A full collection walks every tracked object of the process: with torch, CasADi and the fits loaded
    (measured: 200 000 objects after three episodes) it takes about 85 ms, eight control periods, at a
    step no one chose. A flight creates few reference cycles, and they are collected when it ends.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _run_episode(episode, scenario, config, planner, lstm_model, monitor, nominal, progress, clock,
                 shared) -> EpisodeResult:
    cfg = config or ClosedLoopConfig()
    pc = cfg.planner
    if planner is None:
        planner = MPCPlanner(scenario, pc)
    elif planner.config != pc or planner.scenario != scenario:
        raise ConfigError("`planner` was built for another scenario or planner config; build it from these.")
    obs = episode.observed
    horizon_s = pc.horizon * pc.dt
    if episode.t_end < episode.t_start + cfg.t_run + horizon_s - 1e-9:
        raise DataError(
            f"The episode's truth ends at {episode.t_end:.3f} s; the robot starts at {episode.t_start:.3f} s and "
            f"may fly {cfg.t_run} s with a {horizon_s:.3f} s horizon. Use a longer episode or a shorter `t_run`."
        )
    n_start = int(np.searchsorted(obs.t, episode.t_start, side="right"))
    n_fit = int(cfg.fit_fraction * n_start)
    if n_fit < 20:
        raise DataError(
            f"The observation window holds {n_start} frames; fitting needs at least 20 of them "
            f"({cfg.fit_fraction:.0%}). Lengthen the window (`t_start`)."
        )
    z_nodes = planner.z_nodes
    pre = obs.select_frames(0, n_start)
    pre_clean, pre_var = denoised(pre, return_var=True)  # the motion without the camera's noise: speed bounds, targets
    speeds, slope = observed_motion_bounds(pre_clean, z_nodes)
    planner.set_obstacle_speed(cfg.speed_factor * speeds, slope=cfg.speed_factor * slope)

    forecasters: dict[str, object] = {}
    kappas: dict[str, float] = {}
    kappa_gp, n_cal, gp = None, 0, None
    online = None  # the gp-dphs band's online rules
    names = cfg.planners
    if "oracle" in names:
        forecasters["oracle"] = OracleForecaster(episode.truth, z_nodes)
        kappas["oracle"] = 0.0
    if "gp-dphs" in names or "gp-dphs-mean" in names:
        if "gp" not in shared:
            shared["gp"] = GPdPHSForecaster(z_nodes, cfg.forecast, horizon=pc.horizon,
                                            dt=pc.dt).fit(obs.select_frames(0, n_fit))
            if cfg.compile_forecast:
                shared["gp"].compile()
        gp = shared["gp"]
        forecasters["gp-dphs"] = forecasters["gp-dphs-mean"] = gp
        if "gp-dphs" in names:
            if "gp_band" not in shared:
                cal = calibration_forecasts(gp, pre, first_origin=n_fit, last_target=n_start, horizon=pc.horizon,
                                            dt=pc.dt, stride=cfg.calibration_stride, targets=pre_clean,
                                            target_var=pre_var)
                shared["gp_band"] = (float(calibrate_band(*cal, delta=cfg.delta).kappa), cal[0].shape[0],
                                     online_band(*cal, delta=cfg.delta, gamma=cfg.online_gamma, rule=cfg.online_rule,
                                                 form=cfg.online_form) if cfg.online else None)
            kappa_gp, n_cal, online = shared["gp_band"]
            if not math.isfinite(kappa_gp):
                raise DataError(
                    f"{n_cal} calibration forecasts are too few for delta = {cfg.delta}; lengthen the observation "
                    "window or raise `delta`."
                )
            kappas["gp-dphs"] = kappa_gp
        kappas["gp-dphs-mean"] = 0.0
    if "nominal-lstm" in names:
        forecasters["nominal-lstm"] = LSTMForecaster(z_nodes, lstm_model)
        kappas["nominal-lstm"] = 0.0
    pnp = None
    if "pnp" in names:
        if monitor is None:
            from piml_casadi.nominal import load_monitor

            monitor = load_monitor()
        if nominal is None:
            nominal = nominal_branch(z_nodes, pc, delta=cfg.delta, model=lstm_model)
        online_opts = ({"gamma": cfg.online_gamma, "rule": cfg.online_rule, "form": cfg.online_form}
                       if cfg.online else None)
        pnp = PnPForecaster(obs, z_nodes, monitor, nominal, cfg.pnp, horizon=pc.horizon, dt=pc.dt, delta=cfg.delta,
                            online=online_opts, camera=episode.camera, **({} if clock is None else {"clock": clock}))
        forecasters["pnp"] = pnp
        kappas["pnp"] = float(nominal.kappa_)
    if "hold-last" in names:
        forecasters["hold-last"] = HoldLast(z_nodes)
        kappas["hold-last"] = 0.0

    cache: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = {}
    forecast_ms: dict[int, dict[int, float]] = {}

    def forecast(name: str, k: int, t_now: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(mean, std) in the planner's layout, (grid, horizon), and the milliseconds the forecast (state
        estimate included) took, computed once per forecaster and step."""
        fc = forecasters[name]
        per = cache.setdefault(id(fc), {})
        ms = forecast_ms.setdefault(id(fc), {})
        if k not in per:
            t0 = time.perf_counter()
            n_seen = int(np.searchsorted(obs.t, t_now + 1e-9, side="right"))
            f = fc.forecast(obs.select_frames(0, n_seen), t_now + pc.dt * np.arange(1, pc.horizon + 1))
            per[k], ms[k] = (f.mean.T, f.std.T), 1e3 * (time.perf_counter() - t0)
        return (*per[k], ms[k])

    goal = np.array(scenario.goal)
    n_steps = int(round(cfg.t_run / pc.dt))
    runs = {}
    for name in names:
        planner.reset()
        x = np.concatenate([np.array(scenario.start), np.zeros(3)])
        times, states, controls, solve_ms, plans = [episode.t_start], [x.copy()], [], [], []
        failed, infeasible, fallbacks, reached_at = 0, 0, {"shifted": 0, "retreat": 0}, math.nan
        adapt = online if name == "gp-dphs" else None
        rules = copy.deepcopy(adapt)  # every flight starts from the offline rules
        first_record = 0  # the first step the rules record a forecast at
        band_gp = gp if name == "gp-dphs" else None  # the GP-dPHS forecaster whose band the rules adapt
        motion_of = None  # the motion the rules score against, once band_gp is known
        flown, modes, held, step_ms = [], [], 0, []
        with _cyclic_gc_paused():  # the flight: a real-time loop
            for k in range(n_steps):
                t_now = episode.t_start + k * pc.dt
                if pnp is not None and name == "pnp":
                    mode = pnp.mode(t_now)  # the monitor and the switch: timed by the switch's record
                    modes.append(mode)
                    if mode == "hold":  # no model may be trusted: a safe state, no forecast
                        t_step = time.perf_counter()
                        res = planner.hold(x, "waiting for a planner-ready GP-dPHS")
                        step_ms.append(1e3 * (time.perf_counter() - t_step))
                        held += 1
                        flown.append(np.full(pc.horizon, np.nan))
                        plans.append(res.states[:, :3])
                        x = double_integrator_step(x, res.u0, pc.dt)
                        controls.append(res.u0)
                        times.append(t_now + pc.dt)
                        states.append(x.copy())
                        continue
                    if mode == "physics" and band_gp is None:
                        band_gp, kappas[name] = pnp.physics_, float(pnp.kappa_)
                        rules, first_record = copy.deepcopy(pnp.rules_), k
                # The control step: the forecast (its own time, once per forecaster even where two planners
                # share it), the band's update and the solve or fallback.
                t_step = time.perf_counter()
                mean, std, f_ms = forecast(name, k, t_now)
                t_step += time.perf_counter() - t_step - 1e-3 * f_ms  # counts the forecast's own time once
                finite = bool(np.all(np.isfinite(mean)) and np.all(np.isfinite(std)))
                band = np.full(pc.horizon, kappas[name])
                if rules is not None:
                    lag = cfg.online_lag
                    if k - lag >= first_record:  # the motion `lag` steps ago, from the frames seen: scores earlier forecasts
                        if motion_of is None:
                            motion_of = RecentMotion(band_gp.model_.field_gp_, z_nodes)
                        n_seen = int(np.searchsorted(obs.t, t_now + 1e-9, side="right"))
                        seen = obs.select_frames(max(0, n_seen - motion_of.window), n_seen)
                        motion, motion_var = motion_of(seen, t_now - lag * pc.dt, return_var=True)
                        rules.observe(k - lag, motion, motion_var if cfg.online_target_var else None)
                    band = rules.kappa
                    if finite:
                        rules.record(k, mean.T, std.T)
                flown.append(band)
                if finite and not np.all(np.isfinite(band)):
                    res = planner.fallback(x, "band infinite")
                elif finite:  # the per-lead multipliers scale the std; kappa 1 then is the same constraint
                    res = planner.solve(x, mean, std * band[None, :], 1.0)
                    if res.solved:
                        solve_ms.append(res.solve_ms)
                    else:
                        infeasible += 1
                else:  # a diverged forecast: no solve, the fallback plan is flown and the step counts as failed
                    res = planner.fallback(x, "forecast not finite")
                if not res.success:
                    failed += 1
                    fallbacks[res.fallback] += 1
                step_ms.append(1e3 * (time.perf_counter() - t_step))
                plans.append(res.states[:, :3])
                x = double_integrator_step(x, res.u0, pc.dt)
                controls.append(res.u0)
                times.append(t_now + pc.dt)
                states.append(x.copy())
                if np.linalg.norm(x[:3] - goal) <= scenario.goal_tolerance:
                    reached_at = t_now + pc.dt - episode.t_start
                    break
        times_a, states_a, controls_a = np.array(times), np.array(states), np.array(controls)
        tf, pf = _fine_path(times_a, states_a, controls_a, cfg.fine_dt)
        tz = episode.truth.field.z
        obstacle = obstacle_world_points(scenario, np.broadcast_to(tz, (tf.size, tz.size)), episode.truth.at(tf))
        clr = path_clearance(tf, pf, obstacle, scenario.robot.radius)
        runs[name] = PlannerRun(
            name=name, times=times_a, states=states_a, controls=controls_a, solve_ms=np.array(solve_ms),
            failed=failed, fallbacks=fallbacks, reached=bool(math.isfinite(reached_at)), time_to_goal=reached_at,
            path_length=float(np.linalg.norm(np.diff(pf, axis=0), axis=1).sum()),
            min_clearance=clr.min_clearance, collided=clr.collided, first_collision_time=clr.first_collision_time,
            kappa=kappas[name], plans=plans, infeasible=infeasible,
            kappas=np.array(flown) if rules is not None or name == "pnp" else None,
            held=held, modes=tuple(modes) if name == "pnp" else None, step_ms=np.array(step_ms),
        )
        if progress is not None:
            progress(name)
    named_cache = {name: cache.get(id(forecasters[name]), {}) for name in names}
    if pnp is not None:  # the monitor streamed the window in the loop: its verdict when the robot started
        sw = pnp.record()
        ood = bool(sw.switched and sw.t_declared <= episode.t_start)
    else:
        camera = obs if episode.camera is None else episode.camera
        ood = None if monitor is None else bool(monitor.run(camera.select_frames(0, n_start)).declared_ood)
    return EpisodeResult(episode=episode, runs=runs, kappa=kappa_gp, n_calibration=n_cal,
                         obstacle_speed=planner.obstacle_speed, obstacle_slope=planner.obstacle_slope,
                         forecasts=named_cache, z_nodes=z_nodes, ood=ood, dt=pc.dt, delta=cfg.delta,
                         level=None if online is None else float(np.max(online.alpha)),
                         switch=None if pnp is None else pnp.record(), solver=pc.solver,
                         forecast_build_s=None if gp is None else gp.compile_s_)
