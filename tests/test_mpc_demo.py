"""Tests of the MPC demo: collision check, planner, forecasters, closed loop, CLI, bad input."""

from __future__ import annotations

import io
import json
import math
from contextlib import redirect_stdout
from dataclasses import replace

import numpy as np
import pytest

from mpc_demo import (
    ClosedLoopConfig,
    Episode,
    MPCPlanner,
    ObstacleTruth,
    PlannerConfig,
    RobotConfig,
    ScenarioConfig,
    band_coverage,
    details,
    path_clearance,
    recording_episode,
    recording_windows,
    run_episode,
    segment_distance,
    simulated_episode,
)
from mpc_demo._cli import main
from mpc_demo._plots import plot_episode
from mpc_demo._planner import double_integrator_step
from mpc_demo._scenario import _window_start
from piml_casadi import ConfigError, DataError, DeflectionField
from piml_casadi.baselines import HoldLast
from piml_casadi.forecast import GPdPHSForecastConfig, GPdPHSForecaster, calibrate_kappa, rk4_ensemble
from piml_casadi.gp import GPdPHSConfig
from piml_casadi.motion import denoised, observed_motion_bounds

# The tiny GP-dPHS fits stop at 30 optimiser iterations on purpose (speed), which the package reports.
pytestmark = pytest.mark.filterwarnings("ignore::piml_casadi.gp.ConvergenceWarning")

R = 0.03  # robot radius used in the hand-made cases


# ----------------------------------------------------------------------------- collision check
def _brute_distance(p0, p1, q0, q1, n=4001):
    """Minimum over points of the first segment (sampled) of the exact point-to-segment distance."""
    a = p0 + np.linspace(0.0, 1.0, n)[:, None] * (p1 - p0)
    d = q1 - q0
    dd = float(d @ d)
    t = np.clip((a - q0) @ d / dd, 0.0, 1.0) if dd > 0 else np.zeros(n)
    return float(np.min(np.linalg.norm(a - (q0 + t[:, None] * d), axis=1)))


def test_segment_distance_known_answers():
    o = np.zeros(3)
    ex, ey, ez = np.eye(3)
    # crossing segments (skew by 0.5 in z): distance 0.5
    assert segment_distance(-ex, ex, -ey + 0.5 * ez, ey + 0.5 * ez) == pytest.approx(0.5, abs=1e-15)
    # parallel, overlapping: distance 2
    assert segment_distance(o, ex, 2 * ey, 2 * ey + ex) == pytest.approx(2.0, abs=1e-15)
    # collinear, separated end to end: gap 1
    assert segment_distance(o, ex, 2 * ex, 3 * ex) == pytest.approx(1.0, abs=1e-15)
    # degenerate segments (points) on either side
    assert segment_distance(o, o, ey - ex, ey + ex) == pytest.approx(1.0, abs=1e-15)
    assert segment_distance(ey - ex, ey + ex, o, o) == pytest.approx(1.0, abs=1e-15)
    assert segment_distance(o, o, 3 * ez, 3 * ez) == pytest.approx(3.0, abs=1e-15)


def test_segment_distance_matches_brute_force_on_random_segments():
    rng = np.random.default_rng(0)
    for _ in range(200):
        p = rng.normal(size=(4, 3))
        if rng.random() < 0.15:
            p[1] = p[0]
        if rng.random() < 0.15:
            p[3] = p[2]
        d = segment_distance(*p)
        bf = _brute_distance(*p)
        # The brute force samples the first segment at spacing |p1 - p0| / 4000 and is exact along the
        # second, so it exceeds the exact distance by at most half a spacing and never falls below it.
        assert d <= bf + 1e-12
        assert bf - d <= 0.5 * np.linalg.norm(p[1] - p[0]) / 4000 + 1e-12


def _static_polyline(n_times: int, z_height: float = 0.0) -> np.ndarray:
    """A straight obstacle along x at height ``z_height``, the same at every time: (T, 5, 3)."""
    x = np.linspace(-0.2, 0.2, 5)
    line = np.stack([x, np.zeros(5), np.full(5, z_height)], axis=1)
    return np.broadcast_to(line, (n_times, 5, 3)).copy()


@pytest.mark.parametrize(
    ("height", "collided"),
    [(0.0, True), (R - 1e-6, True), (R + 1e-6, False), (0.2, False)],
    ids=["hit", "graze-inside", "graze-outside", "miss"],
)
def test_path_clearance_hit_graze_miss(height, collided):
    t = np.linspace(0.0, 1.0, 51)
    robot = np.stack([np.full(51, 0.05), np.linspace(-0.3, 0.3, 51), np.full(51, height)], axis=1)
    res = path_clearance(t, robot, _static_polyline(51), R)
    assert res.collided is collided
    # The path crosses the line's vertical plane at a sampled time, so the exact minimum is |height| - R.
    assert res.min_clearance == pytest.approx(abs(height) - R, abs=1e-12)
    assert (res.first_collision_time is not None) is collided


def test_path_clearance_catches_a_crossing_between_samples():
    # Two samples only, one on each side of the obstacle: a point-wise check would miss it.
    t = np.array([0.0, 0.01])
    robot = np.array([[0.0, -0.5, 0.0], [0.0, 0.5, 0.0]])
    res = path_clearance(t, robot, _static_polyline(2), R)
    assert res.collided and res.min_clearance == pytest.approx(-R, abs=1e-12)


def test_path_clearance_moving_obstacle():
    # Robot hovers at z = 0.05; the obstacle rises from 0 to 0.1 through it.
    t = np.linspace(0.0, 1.0, 101)
    robot = np.tile([0.0, 0.0, 0.05], (101, 1))
    obs = np.stack([_static_polyline(1, h)[0] for h in np.linspace(0.0, 0.1, 101)])
    res = path_clearance(t, robot, obs, R)
    assert res.collided
    assert res.first_collision_time == pytest.approx(0.2, abs=0.011)  # |0.05 - h| < 0.03 from h = 0.02


def test_path_clearance_bad_shapes():
    with pytest.raises(DataError, match="robot"):
        path_clearance(np.arange(3.0), np.zeros((2, 3)), _static_polyline(3), R)
    with pytest.raises(DataError, match="obstacle"):
        path_clearance(np.arange(3.0), np.zeros((3, 3)), np.zeros((3, 1, 3)), R)


# ----------------------------------------------------------------------------- scenario and planner
def test_scenario_rejects_bad_geometry():
    with pytest.raises(ConfigError, match="swept region"):
        ScenarioConfig(goal=(0.08, 0.02, 0.0))
    with pytest.raises(ConfigError, match="near side"):
        ScenarioConfig(start=(0.08, 0.01, 0.0))
    with pytest.raises(ConfigError, match="outside the corridor"):
        ScenarioConfig(goal=(0.5, 0.25, 0.0))
    with pytest.raises(ConfigError, match="v_max"):
        RobotConfig(v_max=0.0)
    with pytest.raises(ConfigError, match="a_max"):
        RobotConfig(a_max=-1.0)
    with pytest.raises(ConfigError, match="horizon"):
        PlannerConfig(horizon=0)


def _fly(planner: MPCPlanner, scenario: ScenarioConfig, mean_fn, n_steps: int = 120):
    """Closed loop of the bare planner against a given forecast; returns (states, results)."""
    cfg = planner.config
    x = np.concatenate([np.array(scenario.start), np.zeros(3)])
    states, results = [x], []
    for k in range(n_steps):
        t = (k + 1 + np.arange(cfg.horizon)) * cfg.dt
        mean = mean_fn(t)
        res = planner.solve(x, mean, np.zeros_like(mean), 0.0)
        results.append(res)
        x = double_integrator_step(x, res.u0, cfg.dt)
        states.append(x)
        if np.linalg.norm(x[:3] - np.array(scenario.goal)) <= scenario.goal_tolerance:
            break
    return np.array(states), results


def test_planner_reaches_goal_without_obstacle():
    sc = ScenarioConfig()
    planner = MPCPlanner(sc, PlannerConfig(horizon=15, grid=6))
    planner.set_obstacle_speed(0.0)
    # The string pulled 1 m up and held there: far outside the corridor, so no constraint is active.
    states, results = _fly(planner, sc, lambda t: np.ones((6, t.size)))
    assert np.linalg.norm(states[-1, :3] - np.array(sc.goal)) <= sc.goal_tolerance
    assert all(r.success for r in results)
    speeds = np.linalg.norm(states[:, 3:], axis=1)
    assert speeds.max() <= sc.robot.v_max * (1 + 1e-6)  # IPOPT's constraint tolerance is 1e-6 relative
    # The acceleration bounds are passed to IPOPT as variable bounds, which it keeps up to its relaxation of
    # 1e-8 relative; the start accelerates at the bound.
    accel = np.abs(np.array([r.u0 for r in results]))
    assert accel.max() <= sc.robot.a_max * (1 + 1e-7) and accel.max() >= 0.99 * sc.robot.a_max
    # Straight line: the 0.5 m trip takes at least 0.5 / v_max plus the time to accelerate.
    assert len(results) * planner.config.dt >= 0.5 / sc.robot.v_max


def test_planner_keeps_clearance_from_static_obstacle():
    sc = ScenarioConfig(box_lower=(0.0, -0.3, -0.1), box_upper=(0.16, 0.3, 0.1))
    planner = MPCPlanner(sc, PlannerConfig(horizon=15, grid=12))
    planner.set_obstacle_speed(0.0)
    z = planner.z_nodes
    shape = 0.01 * np.sin(np.pi * z / sc.length)
    states, results = _fly(planner, sc, lambda t: np.repeat(shape[:, None], t.size, axis=1))
    assert np.linalg.norm(states[-1, :3] - np.array(sc.goal)) <= sc.goal_tolerance
    # Check the flown path against the true (dense) curve at 1 ms.
    dt = planner.config.dt
    tf, pf = [], []
    for k in range(len(results)):
        for tau in np.linspace(0.0, dt, 10, endpoint=False):
            x = states[k]
            pf.append(x[:3] + x[3:] * tau + 0.5 * results[k].u0 * tau**2)
    pf.append(states[len(results), :3])
    tf = np.arange(len(pf)) * dt / 10
    zz = np.linspace(0.0, sc.length, 200)
    curve = np.stack([sc.end0[0] + zz, np.zeros_like(zz), 0.01 * np.sin(np.pi * zz / sc.length)], axis=1)
    res = path_clearance(tf, np.array(pf), np.broadcast_to(curve, (tf.size, 200, 3)), sc.robot.radius)
    assert not res.collided and res.min_clearance >= 0.0


def test_planner_reports_infeasible_and_falls_back():
    sc = ScenarioConfig()
    planner = MPCPlanner(sc, PlannerConfig(horizon=10, grid=6, max_iter=30))
    x = np.concatenate([np.array(sc.start), np.zeros(3)])
    ok = planner.solve(x, np.ones((6, 10)), np.zeros((6, 10)), 0.0)
    assert ok.success and ok.fallback == "none"
    # A band wider than the corridor around the whole string: no feasible point anywhere.
    bad = planner.solve(x, np.zeros((6, 10)), np.ones((6, 10)), 1.0)
    assert not bad.success and bad.fallback == "shifted"
    assert not bad.solved and bad.message.startswith("Infeasible")  # shown before any IPOPT iteration
    np.testing.assert_allclose(bad.u0, ok.controls[1])
    # The solved plan is flown while it lasts (9 more steps of 10), then the robot retreats.
    kinds = [planner.fallback(x, "test").fallback for _ in range(9)]
    assert kinds == ["shifted"] * 8 + ["retreat"]
    planner.reset()
    back = planner.solve(x + np.r_[0, 0, 0, 0.3, 0, 0], np.zeros((6, 10)), np.ones((6, 10)), 1.0)
    assert not back.success and back.fallback == "retreat"
    assert back.u0[0] < 0 and back.u0[1] < 0  # decelerating along the plane, backing away from it (y < 0 side)
    assert np.all(np.abs(back.controls) <= sc.robot.a_max + 1e-12)
    np.testing.assert_allclose(back.states[-1, 3:], [0.0, -planner.config.retreat_speed, 0.0], atol=1e-12)
    assert np.all(np.diff(back.states[:, 1]) < 0)  # always moving away from the plane y = 0
    with pytest.raises(ConfigError, match="retreat_speed"):
        MPCPlanner(sc, PlannerConfig(retreat_speed=2 * sc.robot.v_max))
    # Without a usable forecast the closed loop asks for the fallback directly: reported as a failure.
    none = planner.fallback(x, "forecast not finite")
    assert not none.success and none.message == "forecast not finite" and none.fallback in ("shifted", "retreat")


def test_planner_recovers_outside_the_corridor():
    """A fallback can fly the robot out of the (soft) corridor; the next solves must still converge."""
    sc = ScenarioConfig()
    planner = MPCPlanner(sc, PlannerConfig())
    planner.set_obstacle_speed(1.5, slope=0.5)
    x = np.array([0.044, 0.2, 0.076, 0.0, 0.2, 0.0])  # 36 mm above the corridor, past the obstacle's plane
    far = np.ones((12, 20))  # the string 1 m up: no collision constraint is active
    for _ in range(3):
        res = planner.solve(x, far, np.zeros_like(far), 0.0)
        assert res.success, res.message
        x = double_integrator_step(x, res.u0, planner.config.dt)
    assert x[2] < 0.076  # heading back into the corridor


def test_infeasibility_check_agrees_with_ipopt():
    """Where the check says no reachable position clears the band, IPOPT finds no plan either."""
    sc = ScenarioConfig()
    planner = MPCPlanner(sc, PlannerConfig(horizon=10))
    planner.set_obstacle_speed(1.0, slope=0.3)
    rng = np.random.default_rng(3)
    z = planner.z_nodes
    blocked = free = 0
    for _ in range(40):
        x = np.r_[rng.uniform(0.02, 0.14), rng.uniform(-0.09, -0.03), rng.uniform(-0.04, 0.04),
                  0.0, rng.uniform(0.0, 1.0), 0.0]
        mean = np.repeat((rng.uniform(-0.03, 0.03) * np.sin(np.pi * z / sc.length))[:, None], 10, axis=1)
        std = np.full_like(mean, 1e-3)
        kappa = float(rng.uniform(0.0, 10.0))
        step = planner._blocked_step(x, *planner._collision_points_at(mean, std, kappa))
        planner.reset()
        planner._blocked_step = lambda *a: None  # IPOPT's own verdict (an instance attribute, deleted below)
        try:
            res = planner.solve(x, mean, std, kappa)
        finally:
            del planner._blocked_step
        if step is not None:
            blocked += 1
            assert not res.success, f"IPOPT solved a problem shown infeasible at step {step}"
        else:
            free += 1
    assert blocked >= 5 and free >= 5  # both kinds drawn


def test_planner_rejects_bad_forecast_shapes():
    sc = ScenarioConfig()
    planner = MPCPlanner(sc, PlannerConfig(horizon=5, grid=4))
    x = np.zeros(6)
    with pytest.raises(DataError, match="shape"):
        planner.solve(x, np.zeros((5, 4)), np.zeros((5, 4)), 0.0)
    with pytest.raises(DataError, match="non-negative"):
        planner.solve(x, np.zeros((4, 5)), -np.ones((4, 5)), 0.0)
    with pytest.raises(DataError, match="kappa"):
        planner.solve(x, np.zeros((4, 5)), np.zeros((4, 5)), math.inf)


# ----------------------------------------------------------------------------- forecasters
TINY_GP = GPdPHSForecastConfig(
    model=GPdPHSConfig(damping="structural", n_slices=8, n_opt_slices=4, n_nodes=10, max_iter=30, n_features=50),
    samples=3,
)


@pytest.fixture(scope="module")
def sim_episode():
    return simulated_episode(3, t_obs=0.6, t_run=0.5, horizon_s=0.1)


@pytest.fixture(scope="module")
def gp_forecaster(sim_episode):
    z = np.linspace(0.0, sim_episode.observed.length, 8)
    return GPdPHSForecaster(z, TINY_GP).fit(sim_episode.observed.select_frames(0, 68))


def test_ensemble_grad_matches_each_member(gp_forecaster):
    model = gp_forecaster.model_
    members = [model.mean_] + list(model.sample(3, seed=TINY_GP.seed))
    rng = np.random.default_rng(1)
    p = rng.normal(scale=0.3, size=(len(members), 2, 7))
    q = rng.normal(scale=0.3, size=(len(members), 2, 7))
    gp, gq = gp_forecaster.grad_(p, q)
    for m, d in enumerate(members):
        ep, eq = d.grad(p[m], q[m])
        # Same closed form, summed in another order: agreement to rounding relative to the gradient scale.
        scale = max(np.abs(ep).max(), np.abs(eq).max())
        np.testing.assert_allclose(gp[m], ep, rtol=0, atol=1e-10 * scale)
        np.testing.assert_allclose(gq[m], eq, rtol=0, atol=1e-10 * scale)


def test_rk4_matches_adaptive_solver(gp_forecaster, sim_episode):
    pde = gp_forecaster.model_.pde(8)
    s0 = sim_episode.truth.at([0.5], gp_forecaster.z_nodes)[0]
    x0 = pde.state_from_deflection(s0)
    times = 0.01 * np.arange(1, 21)
    ref = pde.solve(x0, np.r_[0.0, times], rtol=1e-10, atol=1e-12).s[1:]
    got = rk4_ensemble(pde, x0, 0.0, times, 0.01)
    # RK4 at 10 ms on a 4 Hz string: phase error ~ (omega dt)^4 omega t / 120 ~ 2e-4 relative over 0.2 s,
    # plus the faster, smaller modes; 1 % of the peak deflection bounds both with margin.
    np.testing.assert_allclose(got, ref, rtol=0, atol=0.01 * np.abs(ref).max())


def test_gp_forecast_shapes_and_band(gp_forecaster, sim_episode):
    hist = sim_episode.observed.select_frames(0, 120)
    times = hist.t[-1] + 0.01 * np.arange(1, 11)
    fc = gp_forecaster.forecast(hist, times)
    assert fc.mean.shape == fc.std.shape == (10, 8) and fc.backend == "numpy" and "fallback" not in fc.info
    # Interior nodes carry the state estimate's uncertainty; the fixed ends only the 1 um floor.
    assert np.all(fc.std[:, 1:-1] > 1e-6) and np.all(fc.std[:, [0, -1]] <= 1e-6)
    truth = sim_episode.truth.at(times, gp_forecaster.z_nodes)
    # Learned from 0.3 s of noisy frames with tiny settings: the forecast must still beat holding the last
    # frame, the trivial forecast, over the next 0.1 s.
    hold = HoldLast(gp_forecaster.z_nodes).forecast(hist, times).mean
    assert np.sqrt(np.mean((fc.mean - truth) ** 2)) < np.sqrt(np.mean((hold - truth) ** 2))


def test_gp_forecast_through_exported_function(sim_episode, gp_forecaster):
    fc = GPdPHSForecaster(gp_forecaster.z_nodes, TINY_GP, horizon=10, dt=0.01)
    fc.fit(sim_episode.observed.select_frames(0, 68))
    assert fc.export_ is not None
    hist = sim_episode.observed.select_frames(0, 120)
    t0 = hist.t[-1] + 0.002  # between frames: the state estimate is carried to t0 by the model's flow
    times = t0 + 0.01 * np.arange(1, 11)
    f = fc.forecast(hist, times)
    assert f.backend == "casadi" and f.mean.shape == f.std.shape == (10, 8)
    assert np.all(f.std[:, 1:-1] > 0) and np.all(f.std[:, [0, -1]] <= 1e-6)
    truth = sim_episode.truth.at(times, fc.z_nodes)
    hold = HoldLast(fc.z_nodes).forecast(hist, times).mean
    assert np.sqrt(np.mean((f.mean - truth) ** 2)) < np.sqrt(np.mean((hold - truth) ** 2))
    # Off the export's time grid the numpy ensemble answers, and the result says so.
    off = fc.forecast(hist, times[:5])
    assert off.backend == "numpy" and "grid" in off.info["fallback"]


# ----------------------------------------------------------------------------- closed loop
def test_closed_loop_gp_dphs_episode_end_to_end(sim_episode, tmp_path):
    sc = ScenarioConfig(start=(0.08, -0.12, 0.0), goal=(0.08, 0.12, 0.0))  # a 0.3 s trip: short test
    cfg = ClosedLoopConfig(planners=("gp-dphs", "gp-dphs-mean", "hold-last"), t_run=0.5,
                           planner=PlannerConfig(horizon=10, grid=12), forecast=TINY_GP)
    res = run_episode(sim_episode, sc, cfg)
    assert res.kappa is not None and 0 < res.kappa < math.inf and res.n_calibration >= 19
    gp = res.runs["gp-dphs"]
    assert gp.kappa == res.kappa and res.runs["gp-dphs-mean"].kappa == 0.0
    # With the calibrated band the seeded episode is flown without touching the true string (the tiny
    # model's wide band may make it wait instead of crossing within the 0.5 s).
    assert not gp.collided and gp.min_clearance >= 0
    assert gp.states[-1, 1] > gp.states[0, 1] + 0.05  # it made progress towards the goal
    assert gp.failed == sum(gp.fallbacks.values())
    assert gp.solve_ms.size == gp.controls.shape[0] == gp.times.size - 1
    # One forecast per control step, shared by the two GP-dPHS planners.
    assert len(res.forecasts["gp-dphs"]) == max(gp.solve_ms.size, res.runs["gp-dphs-mean"].solve_ms.size)
    assert res.forecasts["gp-dphs"] is res.forecasts["gp-dphs-mean"]
    # The band's coverage during the flight: every flown forecast is checked; with kappa just above the
    # largest score nothing is missed, with kappa 0 every forecast is (the interior never matches exactly).
    band = band_coverage([res])
    assert band["forecasts"] == len(gp.plans)
    assert band["max_score"] > 0
    with_kappa = lambda k: replace(res, runs={**res.runs, "gp-dphs": replace(gp, kappa=k, kappas=None)})  # noqa: E731
    wide = band_coverage([with_kappa(1.0001 * band["max_score"])])
    assert wide["missed"] == 0 and wide["entry_miss_rate"] == 0.0
    # With kappa 0 the band is the mean itself: every interior entry misses (10 of the 12 nodes; the
    # fixed ends may match exactly), so both rates are known independently of the flight.
    zero = band_coverage([with_kappa(0.0)])
    assert zero["missed"] == band["forecasts"] and zero["entry_miss_rate"] >= 10 / 12
    offline = band_coverage([with_kappa(gp.kappa)])
    assert (offline["missed"] == 0) == (gp.kappa >= offline["max_score"])
    # In flight the per-lead multipliers start at the offline per-lead ones and then follow the online
    # rule: each step's row is what that forecast was flown with, and the report reads those rows.
    assert gp.kappas.shape == (len(gp.plans), 10) and np.all(gp.kappas > 0)
    assert res.level is not None and 0 < res.level <= cfg.delta
    assert band["kappa_median"] == float(np.median(gp.kappas[: band["forecasts"]]))
    # The episode figure draws the band as flown (a PNG, written whole).
    png = plot_episode(res, sc, tmp_path / "episode.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The per-episode figures in details() are those of the flights.
    for name, run in res.runs.items():
        per = details([res])[name]["per_episode"]
        assert per["time_to_goal_s"] == [run.time_to_goal if run.reached else None]
        assert per["solves"] == [run.solve_ms.size] and per["failed_solves"] == [run.failed]
        assert per["min_clearance_m"] == [run.min_clearance]
        # Steps shown infeasible before solving are failed steps without an IPOPT solve.
        assert per["infeasible_unsolved"] == [run.infeasible] and run.infeasible <= run.failed
        assert run.solve_ms.size + run.infeasible <= len(run.controls)


def _static_string(duration: float) -> tuple[Episode, ScenarioConfig]:
    """A string at rest, sagging 5 mm in a sine, seen at 226 fps for ``duration`` s (the robot starts at
    0.3 s), and the corridor across it widened to +-0.1 m in z."""
    t = np.arange(0.0, duration, 1 / 226)
    z = np.linspace(0.0, 0.4191, 11)
    s = np.repeat((0.005 * np.sin(np.pi * z / 0.4191))[None], t.size, axis=0)
    field = DeflectionField(t=t, z=z, s=s, meta={"fps": 226.0})
    ep = Episode(observed=field, truth=ObstacleTruth(field), t_start=0.3, t_end=float(t[-1]), label="static")
    return ep, ScenarioConfig(box_lower=(0.0, -0.3, -0.1), box_upper=(0.16, 0.3, 0.1))


@pytest.mark.parametrize("solver", ["ipopt", "sqp-rti"])
def test_closed_loop_on_static_obstacle_keeps_clearance(solver):
    ep, sc = _static_string(1.3)
    cfg = ClosedLoopConfig(planners=("oracle", "hold-last"), t_run=0.8,
                           planner=PlannerConfig(horizon=10, grid=8, solver=solver))
    res = run_episode(ep, sc, cfg)
    # The denoised static field moves by the field GP's rounding only (2e-6 m/s measured; 1e-4 m/s would pad by
    # half a micrometre); the slope bound is that of the 5 mm sine times the speed factor.
    assert np.all(res.obstacle_speed <= 1e-4) and res.obstacle_slope <= 1.2 * 0.005 * np.pi / 0.4191 * 1.01
    for run in res.runs.values():
        assert run.reached and not run.collided and run.min_clearance >= 0.0
        # IPOPT converges at every step. The real-time iteration may end a step slightly over the speed
        # limit at full speed, and that iterate is not flown (measured: 0.13 % over, at 1 of 58 steps);
        # the fallback flies the rest of the previous plan instead.
        assert run.failed == 0 if solver == "ipopt" else run.failed <= 0.05 * run.controls.shape[0]


def test_the_garbage_collector_is_paused_in_flight_and_restored_after():
    # A full collection of the process's heap takes several control periods, so none runs at a control
    # step: the collector is off while a planner flies, back on after the flight, and left off after it if
    # the caller had turned it off.
    import gc

    ep, sc = _static_string(1.0)
    cfg = ClosedLoopConfig(planners=("oracle",), t_run=0.3, planner=PlannerConfig(horizon=10, grid=8))
    planner = MPCPlanner(sc, cfg.planner)
    solve, in_flight = planner.solve, []

    def watched(*args):
        in_flight.append(gc.isenabled())
        return solve(*args)

    planner.solve = watched
    assert gc.isenabled()
    run_episode(ep, sc, cfg, planner=planner)
    assert in_flight and not any(in_flight) and gc.isenabled()
    gc.disable()
    try:
        run_episode(ep, sc, cfg, planner=planner)
        assert not gc.isenabled()
    finally:
        gc.enable()


@pytest.mark.parametrize("subdivide", [1, 2])
def test_oracle_clears_a_swinging_string_between_samples(subdivide):
    """The continuous-motion padding holds between nodes and steps: 50 mm, 4 Hz standing wave, true future."""
    L, A, omega = 0.4191, 0.05, 2 * np.pi * 4.0
    t = np.arange(0.0, 1.6, 1 / 226)
    z = np.linspace(0.0, L, 11)
    s = A * np.sin(np.pi * z / L)[None] * np.cos(omega * t)[:, None]
    field = DeflectionField(t=t, z=z, s=s, meta={"fps": 226.0})
    ep = Episode(observed=field, truth=ObstacleTruth(field), t_start=0.3, t_end=float(t[-1]), label="swing")
    cfg = ClosedLoopConfig(planners=("oracle",), t_run=1.0, planner=PlannerConfig(subdivide=subdivide))
    run = run_episode(ep, ScenarioConfig(), cfg).runs["oracle"]
    # Checked against the true motion every 1 ms; the path passes within 20 mm of the string, so the
    # constraints were active and the clearance comes from the padding, not from a detour.
    assert run.reached and not run.collided
    assert 0.0 <= run.min_clearance <= 0.02


def test_planner_padding_of_subdivided_segments():
    # A corridor as wide as the string: every segment is within reach, so every one is subdivided.
    sc = ScenarioConfig(box_lower=(-0.25, -0.3, -0.04), box_upper=(0.25, 0.3, 0.04))
    J, S = 6, 3
    planner = MPCPlanner(sc, PlannerConfig(horizon=5, grid=J, subdivide=S))
    v = np.array([0.1, 0.5, 0.9, 0.9, 0.4, 0.2])
    planner.set_obstacle_speed(v, slope=0.75)
    h = sc.length / (J - 1) / S
    np.testing.assert_allclose(planner.z_points, np.linspace(0.0, sc.length, (J - 1) * S + 1), atol=1e-15)
    # A node keeps its own speed bound; a point between nodes j and j + 1 takes the smaller of theirs.
    v_pt = np.array([v[0]] + [x for j in range(J - 1) for x in [min(v[j], v[j + 1])] * (S - 1) + [v[j + 1]]])
    expected = 0.5 * ((sc.robot.v_max + v_pt) * planner.config.dt + h * np.sqrt(1 + 0.75**2))
    np.testing.assert_allclose(planner.half_diag, expected, rtol=1e-12)
    with pytest.raises(ConfigError, match="subdivide"):
        PlannerConfig(subdivide=0)


def test_planner_subdivides_only_near_the_corridor():
    sc = ScenarioConfig()  # corridor x in [0, 0.16]: the string's right part (x from -0.21 to 0.21)
    J, S = 12, 2
    planner = MPCPlanner(sc, PlannerConfig(horizon=5, grid=J, subdivide=S))
    H = sc.length / (J - 1)
    x = sc.end0[0] + planner.z_points
    assert set(np.round(planner.z_nodes, 12)) <= set(np.round(planner.z_points, 12))  # every node stays
    between = x[~np.isin(np.round(planner.z_points, 12), np.round(planner.z_nodes, 12))]
    # Segments that come within radius + margin + one spacing of the corridor get a midpoint (so a midpoint
    # lies at most half a spacing beyond that range); the three left of x = -0.095 keep their nodes alone.
    reach = sc.robot.radius + planner.config.shape_margin + H
    assert between.min() >= sc.box_lower[0] - reach - H / 2 and between.max() <= sc.box_upper[0] + reach + H / 2
    assert between.size == 8 and planner.z_points.size == J + 8
    # A node at the border of the refined region keeps the padding of the whole segment beside it.
    planner.set_obstacle_speed(0.0, slope=0.0)
    np.testing.assert_allclose(planner.half_diag.max(), 0.5 * (sc.robot.v_max * planner.config.dt + H), rtol=1e-12)
    np.testing.assert_allclose(planner.half_diag.min(), 0.5 * (sc.robot.v_max * planner.config.dt + H / S), rtol=1e-12)


def test_episode_too_short_is_reported():
    t = np.arange(0.0, 0.5, 1 / 226)
    z = np.linspace(0.0, 0.4191, 5)
    field = DeflectionField(t=t, z=z, s=np.zeros((t.size, 5)), meta={"fps": 226.0})
    with pytest.raises(DataError, match="spans"):
        recording_episode(field, 0, t_obs=0.3, t_run=0.5)
    ep = Episode(observed=field, truth=ObstacleTruth(field), t_start=0.3, t_end=float(t[-1]), label="short")
    with pytest.raises(DataError, match="ends at"):
        run_episode(ep, ScenarioConfig(), ClosedLoopConfig(planners=("hold-last",), t_run=0.5))


def test_closed_loop_config_rejects_unknown_planner():
    with pytest.raises(ConfigError, match="Unknown planners"):
        ClosedLoopConfig(planners=("oracle", "magic"))


@pytest.mark.parametrize("lag", [0, -1, 1.5, True])
def test_closed_loop_config_rejects_bad_online_lag(lag):
    with pytest.raises(ConfigError, match="online_lag"):
        ClosedLoopConfig(online_lag=lag)
    with pytest.raises(ConfigError, match="online_target_var"):
        ClosedLoopConfig(online_target_var=1)


def test_recording_episode_replays_shared_data(shared_data_dir):
    rec = recording_windows(shared_data_dir / "rightdown.mat")
    ep = recording_episode(rec, 0, t_obs=0.4, t_run=0.3, horizon_s=0.1)
    assert bool(ep.truth.field.mask.all())
    assert ep.observed.n_frames >= int(0.8 * 226)
    res = run_episode(ep, ScenarioConfig(), ClosedLoopConfig(planners=("oracle",), t_run=0.3,
                                                             planner=PlannerConfig(horizon=10, grid=8)))
    assert res.runs["oracle"].solve_ms.size >= 1


def test_recording_windows_of_consecutive_seeds_are_distinct_and_spread():
    # 401 possible starts: rightdown's with the benchmark's 3 s episodes. The golden-ratio steps give 20
    # distinct starts whose gaps take at most three values (the three-gap theorem), the largest below
    # 2.5 times the even spacing (401 / 20).
    starts = np.array([_window_start(s, 401) for s in range(20)])
    assert len(set(starts)) == 20 and starts.min() >= 0 and starts.max() <= 400
    gaps = np.diff(np.sort(np.r_[starts, 401]))
    assert gaps.max() < 2.5 * 401 / 20
    assert _window_start(5, 1) == 0  # a recording with one possible window
    field = DeflectionField(t=np.arange(0.0, 4.0, 0.01), z=np.linspace(0, 0.4, 5), s=np.zeros((400, 5)))
    with pytest.raises(ConfigError, match="seed"):
        recording_episode(field, -1)


# ----------------------------------------------------------------------------- command line
def test_cli_json_has_documented_keys(tmp_path):
    out = io.StringIO()
    argv = ["--episodes", "1", "--planners", "oracle,hold-last", "--t-obs", "0.4", "--t-run", "0.3", "--horizon",
            "8", "--nodes", "6", "--no-plot", "--json", "--no-progress", "--output", str(tmp_path / "s.json")]
    with redirect_stdout(out):
        code = main(argv)
    assert code == 0
    data = json.loads(out.getvalue())
    assert set(data) == {"episodes", "solver", "planner_build_s", "forecast_build_s_median", "planners"}
    assert data["episodes"] == 1 and data["solver"] == PlannerConfig().solver  # the default back end
    assert data["planner_build_s"] > 0 and data["forecast_build_s_median"] is None  # nothing compiled
    assert set(data["planners"]) == {"oracle", "hold-last"}
    keys = {"collisions", "min_clearance_m", "time_to_goal_s", "solve_ms_median", "solve_ms_p95", "solve_ms_max",
            "step_ms_median", "step_ms_p95", "step_ms_max", "failed_solves"}
    for m in data["planners"].values():
        assert set(m) == keys
        # The whole control step contains the solve.
        assert m["step_ms_max"] >= m["solve_ms_max"] >= m["solve_ms_p95"] >= m["solve_ms_median"] > 0
        assert m["step_ms_max"] >= m["step_ms_p95"] >= m["step_ms_median"] > 0
    assert json.loads((tmp_path / "s.json").read_text()) == data


def test_cli_compile_builds_the_problem_as_c_and_reports_the_build_apart(tmp_path):
    # --compile: the MPC problem's functions as C, built once (seconds of gcc, not in any step); no
    # GP-dPHS planner is flown, so no forecast is compiled.
    argv = ["--episodes", "1", "--planners", "oracle", "--t-obs", "0.4", "--t-run", "0.3", "--horizon", "8",
            "--nodes", "6", "--no-plot", "--json", "--no-progress", "--compile"]
    out = io.StringIO()
    with redirect_stdout(out):
        assert main(argv) == 0
    data = json.loads(out.getvalue())
    assert data["planner_build_s"] > 0.1 and data["forecast_build_s_median"] is None
    assert data["planners"]["oracle"]["collisions"] == 0


def test_cli_bad_input_is_one_line_error(tmp_path, capsys):
    code = main(["--recording", str(tmp_path / "missing.mat"), "--no-plot", "--no-progress"])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("python -m mpc_demo: error:")
    assert main(["--episodes", "0", "--no-plot", "--no-progress"]) == 1
    with pytest.raises(SystemExit):
        main(["--planners", "magic"])


def test_denoised_truth_is_closer_to_the_motion_than_the_observations():
    from piml_casadi import StringConfig, simulate_string

    sim = simulate_string(StringConfig(n_points=21, duration=0.5, noise_std=0.003, seed=4))
    clean = sim.clean.s
    d = denoised(sim.field)
    assert d.mask.all() and np.all(d.s[:, [0, -1]] == 0.0)  # the fixed ends stay exactly fixed
    err = lambda s: float(np.sqrt(np.mean((s - clean) ** 2)))  # noqa: E731
    # 3 mm of white noise: the field GP's mean removes most of it (measured 0.7 mm left)
    assert err(d.s) < 0.5 * err(sim.field.s)


def test_calibrate_kappa_scores_against_the_given_targets(sim_episode, gp_forecaster):
    obs = sim_episode.observed.select_frames(0, 130)
    kw = dict(first_origin=70, last_target=130, horizon=5, dt=0.01, delta=0.2, stride=10)
    k_obs, n = calibrate_kappa(gp_forecaster, obs, **kw)
    # targets moved by 5 cm: every forecast misses by about that, far beyond its few-mm std
    shifted = obs.replace(s=np.where(obs.mask, obs.s + 0.05, np.nan))
    k_shift, n2 = calibrate_kappa(gp_forecaster, obs, targets=shifted, **kw)
    assert n == n2 >= 2 and k_shift > 5 * k_obs
    with pytest.raises(DataError, match="frames"):
        calibrate_kappa(gp_forecaster, obs, targets=obs.select_frames(0, 100), **kw)


def test_observed_motion_bounds_of_a_standing_wave():
    """Per-node speed and slope bounds of s = A sin(pi z / L) cos(omega t), sampled at 2 kHz on 41 points."""
    L, A, omega = 0.4191, 0.05, 2 * np.pi * 4.0
    t = np.arange(0.0, 0.5, 1 / 2000)
    z = np.linspace(0.0, L, 41)
    s = A * np.sin(np.pi * z / L)[None] * np.cos(omega * t)[:, None]
    nodes = np.linspace(0.0, L, 8)
    speed, slope = observed_motion_bounds(DeflectionField(t=t, z=z, s=s), nodes)
    # Node j's bound must cover the curve's speed anywhere between its neighbours, A omega sin(pi z / L) at
    # the position of that range nearest mid-span, and not exceed the peak speed A omega. Frame differences
    # at 2 kHz see 99.99 % of a 4 Hz peak speed (the sinc of 6 mrad), hence the 1e-4.
    lo, hi = np.r_[nodes[0], nodes[:-1]], np.r_[nodes[1:], nodes[-1]]
    best = np.clip(L / 2, lo, hi)
    assert np.all(speed >= A * omega * np.sin(np.pi * best / L) * (1 - 1e-4))
    assert np.all(speed <= A * omega * (1 + 1e-9))
    assert slope == pytest.approx(A * np.pi / L, rel=0.01)  # chord slopes of 10 mm cells: 0.02 % low
    masked = DeflectionField(t=t, z=z, s=s, mask=np.ones_like(s, dtype=bool) & (np.arange(z.size) != 3)[None])
    with pytest.raises(DataError, match="complete"):
        observed_motion_bounds(masked, nodes)
