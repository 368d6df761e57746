"""The planner's back ends (``PlannerConfig.solver``): each flies the same problem.

Properties: every back end reaches the goal when nothing is in the way and keeps its clearance against
a static obstacle it must fly around; where two back ends converge they give the same first plan; a
real-time iteration whose iterate misses a collision constraint is not flown.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpc_demo import SOLVERS, MPCPlanner, PlannerConfig, ScenarioConfig, obstacle_world_points, path_clearance
from mpc_demo._planner import double_integrator_step
from piml_casadi import ConfigError

SCENARIO = ScenarioConfig()
SHORT = ScenarioConfig(start=(0.08, -0.12, 0.0), goal=(0.08, 0.12, 0.0))  # a 0.3 s trip: short flights
HORIZON, GRID = 12, 12


def _planner(solver: str, **kw) -> MPCPlanner:
    return MPCPlanner(SCENARIO, PlannerConfig(horizon=HORIZON, grid=GRID, solver=solver, **kw))


def _sag(depth: float) -> np.ndarray:
    """A string at rest sagging ``depth`` [m] at its middle (fixed ends), (grid, horizon)."""
    z = np.linspace(0.0, SCENARIO.length, GRID)
    return np.repeat((-depth * np.sin(np.pi * z / SCENARIO.length))[:, None], HORIZON, axis=1)


def _fly(planner: MPCPlanner, mean: np.ndarray, steps: int) -> tuple[np.ndarray, int]:
    x = np.concatenate([np.array(SCENARIO.start), np.zeros(3)])
    path, failed = [x.copy()], 0
    std = np.zeros_like(mean)
    for _ in range(steps):
        res = planner.solve(x, mean, std, 0.0)
        failed += not res.success
        x = double_integrator_step(x, res.u0, planner.config.dt)
        path.append(x.copy())
        if np.linalg.norm(x[:3] - np.array(SCENARIO.goal)) <= SCENARIO.goal_tolerance:
            break
    return np.array(path), failed


@pytest.mark.parametrize("solver", SOLVERS)
def test_every_back_end_reaches_the_goal_with_no_obstacle(solver):
    # The string hangs 0.2 m below the corridor: nothing constrains the flight. At v_max = 1 m/s the 0.5 m
    # take at least 0.5 s; 0.8 s allows for the acceleration and braking.
    path, failed = _fly(_planner(solver), _sag(0.2), steps=80)
    assert np.linalg.norm(path[-1, :3] - np.array(SCENARIO.goal)) <= SCENARIO.goal_tolerance
    assert failed == 0


@pytest.mark.parametrize("solver", SOLVERS)
def test_every_back_end_keeps_clear_of_a_static_obstacle(solver):
    # The string at rest sags 15 mm into the corridor's middle: the straight line through it collides,
    # so the robot must fly over it. The clearance is checked on the straight segments between steps
    # against the polyline of the string (the demo's collision check).
    planner = _planner(solver)
    mean = _sag(0.015)
    path, _ = _fly(planner, mean, steps=120)
    assert np.linalg.norm(path[-1, :3] - np.array(SCENARIO.goal)) <= SCENARIO.goal_tolerance
    z = np.linspace(0.0, SCENARIO.length, GRID)
    curve = obstacle_world_points(SCENARIO, z, mean[:, 0])  # (grid, 3)
    t = planner.config.dt * np.arange(path.shape[0])
    clr = path_clearance(t, path[:, :3], np.broadcast_to(curve, (t.size,) + curve.shape), SCENARIO.robot.radius)
    assert not clr.collided and clr.min_clearance >= 0.0
    straight = path_clearance(t, np.linspace(SCENARIO.start, SCENARIO.goal, t.size),
                              np.broadcast_to(curve, (t.size,) + curve.shape), SCENARIO.robot.radius)
    assert straight.collided  # the obstacle is in the way


def test_the_back_ends_first_plans_agree_where_they_converge():
    # One problem (a swinging string's forecast with a band) for IPOPT and fatrop, which both converge
    # (KKT error 1e-6): plans within 1e-4 m of each other (a tenth of a millimetre, against the robot's
    # 30 mm radius and the 3 mm shape margin) are the same plan. The real-time iteration is one SQP step
    # and does not converge by design (run to its limit with the exact Hessian clipped to convexity, it
    # stalls short of this optimum); what it flies is checked against the constraints instead.
    x0 = np.array([0.08, -0.2, 0.0, 0.0, 0.6, 0.0])
    z = np.linspace(0.0, SCENARIO.length, GRID)
    t = 0.01 * np.arange(1, HORIZON + 1)
    mean = -0.03 * np.sin(np.pi * z / SCENARIO.length)[:, None] * np.cos(2 * np.pi * 4.0 * t)[None, :]
    std = np.full_like(mean, 1e-3)
    std[[0, -1]] = 0.0
    plans = {}
    for solver in ("ipopt", "fatrop"):
        res = _planner(solver).solve(x0, mean, std, 2.0)
        assert res.success, (solver, res.message)
        plans[solver] = res.states
    np.testing.assert_allclose(plans["fatrop"][:, :3], plans["ipopt"][:, :3], atol=1e-4)
    rti = _planner("sqp-rti")
    res = rti.solve(x0, mean, std, 2.0)
    assert res.success  # accepted: it clears every collision constraint within 0.1 mm
    pts, need = rti._collision_points_at(mean, std, 2.0)
    assert np.min(np.linalg.norm(pts - res.states[1:, :3][None], axis=-1) - need) >= -1e-4


def test_a_real_time_iterate_over_the_speed_limit_is_not_flown_and_the_iteration_goes_on_from_it():
    # 0.12 m before a string sagging 20 mm into the corridor at 0.8 m/s, from a cold start: the first SQP
    # step climbs over the string and, the speed limit being linearised, exceeds it (measured: by 8.9 %).
    # The planner does not fly it; each later step on the same problem is a further SQP step from the
    # last iterate (measured: 0.9 %, then 0.1 %), and it is flown once it keeps the limit within 0.1 %.
    # Run to convergence (IPOPT) the same problem has a plan. With the retry (the default) a control step
    # takes the second of those steps at once.
    x0 = np.array([0.08, -0.12, 0.0, 0.0, 0.8, 0.0])
    mean, std = _sag(0.02), np.zeros((GRID, HORIZON))
    retried = _planner("sqp-rti").solve(x0, mean, std, 0.0)
    planner = _planner("sqp-rti", rti_retry=False)
    res = planner.solve(x0, mean, std, 0.0)
    assert not res.success and res.solved and res.message.startswith("rti_rejected: the speed limit")
    assert res.fallback in ("shifted", "retreat")
    excess = [float(res.message.split("by ")[1].split("%")[0])]
    for _ in range(6):
        res = planner.solve(x0, mean, std, 0.0)
        if res.success:
            break
        excess.append(float(res.message.split("by ")[1].split("%")[0]))
    assert res.success and res.message.startswith("rti_accepted")
    assert all(b < a for a, b in zip(excess, excess[1:]))  # each further step gets closer
    assert retried.message.startswith("rti_rejected: the speed limit")
    assert float(retried.message.split("by ")[1].split("%")[0]) < 0.2 * excess[0]  # measured: 0.99 % against 8.9 %
    assert np.linalg.norm(res.states[1:, 3:], axis=1).max() <= SCENARIO.robot.v_max * (1 + 1e-3)
    assert _planner("ipopt").solve(x0, mean, std, 0.0).success


def _position_gap(planner, positions, mean, std, kappa):
    """Smallest distance beyond the required one between planned positions (3, N) and the planner's collision
    points of the forecast at the same steps [m], computed apart from the solver's constraint values."""
    points, need = planner._collision_points_at(mean, std, kappa)
    return float(np.min(np.linalg.norm(points - positions.T[None], axis=-1) - need))


def test_a_real_time_step_on_hpipm_keeps_the_collision_constraints():
    # Each squared distance is convex in the robot's position, so its linearisation bounds it from below:
    # a QP step that keeps the linearised constraints keeps the nonlinear ones. Random strings (depth,
    # swing, band) and robot states 5-9 cm before the string; one cold-start step on each problem IPOPT
    # finds a plan for (on the others the linearised constraints may have no solution, and the planner
    # rejects the step: measured, by 9-11 mm). Every such step clears every collision point by at least
    # its required distance less 1e-6 m: HPIPM's tolerance on the QP's constraints is far below that, a
    # micrometre against the robot's 30 mm radius.
    rng = np.random.default_rng(7)
    z = np.linspace(0.0, SCENARIO.length, GRID)
    t = 0.01 * np.arange(1, HORIZON + 1)
    gaps, binding = [], 0
    for _ in range(16):
        depth, amp, freq = rng.uniform(0.0, 0.03), rng.uniform(0.0, 0.03), rng.uniform(2.0, 5.0)
        mean = -np.sin(np.pi * z / SCENARIO.length)[:, None] * (depth + amp * np.cos(2 * np.pi * freq * t))[None, :]
        std = np.full_like(mean, rng.uniform(0.0, 2e-3))
        x0 = np.array([0.08 + rng.uniform(-0.02, 0.02), rng.uniform(-0.09, -0.05), rng.uniform(0.0, 0.03),
                       0.0, rng.uniform(0.0, 0.8), 0.0])
        reference = _planner("ipopt")
        converged = reference.solve(x0, mean, std, 2.0)
        if not converged.success:
            continue
        binding += _position_gap(reference, converged.states[1:, :3].T, mean, std, 2.0) < 1e-4
        planner = _planner("sqp-rti")
        planner.solve(x0, mean, std, 2.0)
        states = planner._prev[0]  # the iterate, flown or not (the iteration goes on from it)
        gaps.append(_position_gap(planner, states[:3, 1:], mean, std, 2.0))
    assert len(gaps) >= 8 and min(gaps) >= -1e-6, gaps
    assert binding >= 3  # the optimum is held at a collision constraint: the obstacle is in the way


def test_the_real_time_verdict_reads_the_collision_gap_from_the_constraint_values():
    # The verdict reads each collision point's distance from the constraint rows the step returns
    # (d^2 - need^2) instead of recomputing the points: on the iterates of one SQP step from random
    # guesses about a swinging string it must give the distances computed from the positions. 1e-12 m:
    # the square root of a difference of squares of 0.05-0.5 m loses about 1e-16 / 0.05 relative.
    rng = np.random.default_rng(11)
    planner = _planner("sqp-rti")
    z = np.linspace(0.0, SCENARIO.length, GRID)
    t = 0.01 * np.arange(1, HORIZON + 1)
    gaps = []
    for _ in range(20):
        mean = -np.sin(np.pi * z / SCENARIO.length)[:, None] * (rng.uniform(0.0, 0.03) * np.cos(7.0 * t))[None, :]
        std = rng.uniform(0.0, 4e-3, mean.shape)  # every point and step its own, so a row read wrong shows
        kappa = float(rng.uniform(0.0, 3.0))
        x0 = np.array([0.08, rng.uniform(-0.1, -0.02), rng.uniform(-0.02, 0.02), 0.0, rng.uniform(0.0, 1.0), 0.0])
        guess = rng.normal(0.0, 0.02, planner._n_dec)
        guess[planner._ix[:3]] += x0[:3, None]
        iterate, g, _ = planner._step(guess, planner._parameters(planner._reach, x0, mean, std, kappa), 0.0)
        _, need = planner._collision_points_at(mean, std, kappa)
        positions = np.asarray(iterate).ravel()[planner._ix][:3, 1:]
        expected = _position_gap(planner, positions, mean, std, kappa)
        assert planner._collision_gap(np.asarray(g).ravel(), need) == pytest.approx(expected, abs=1e-12)
        gaps.append(expected)
    assert max(gaps) - min(gaps) > 0.01, gaps  # iterates at different distances


def test_an_unknown_back_end_is_a_config_error():
    with pytest.raises(ConfigError, match="solver"):
        PlannerConfig(solver="snopt")
    with pytest.raises(ConfigError, match="rti_iterations"):
        PlannerConfig(rti_iterations=0)
    with pytest.raises(ConfigError, match="rti_qp"):
        PlannerConfig(rti_qp="qpoases")


@pytest.mark.filterwarnings("ignore::piml_casadi.gp.ConvergenceWarning")  # the tiny fit stops early on purpose
def test_back_ends_fly_the_same_fit_and_band_when_they_share_it():
    # The benchmark compares back ends on the same forecasts: with a shared dict the second flight reuses
    # the first one's GP-dPHS fit and band calibration (the same objects, so bit-identical forecasts).
    from mpc_demo import ClosedLoopConfig, run_episode, simulated_episode
    from piml_casadi.forecast import GPdPHSForecastConfig
    from piml_casadi.gp import GPdPHSConfig

    tiny = GPdPHSForecastConfig(model=GPdPHSConfig(damping="structural", n_slices=8, n_opt_slices=4, n_nodes=10,
                                                   max_iter=30, n_features=50), samples=3, process_origins=4)
    ep = simulated_episode(1, t_obs=0.6, t_run=0.3, horizon_s=0.1)
    shared: dict = {}
    runs = {}
    for solver in ("ipopt", "sqp-rti"):
        pc = PlannerConfig(horizon=10, grid=GRID, solver=solver)
        cfg = ClosedLoopConfig(planners=("gp-dphs",), t_run=0.3, planner=pc, forecast=tiny)
        runs[solver] = run_episode(ep, SHORT, cfg, shared=shared)
    a, b = runs["ipopt"], runs["sqp-rti"]
    assert a.solver == "ipopt" and b.solver == "sqp-rti"
    assert a.kappa == b.kappa and a.n_calibration == b.n_calibration
    k = min(a.forecasts["gp-dphs"])
    np.testing.assert_array_equal(a.forecasts["gp-dphs"][k][0], b.forecasts["gp-dphs"][k][0])
    assert a.runs["gp-dphs"].step_ms.size == a.runs["gp-dphs"].times.size - 1


def test_a_compiled_problem_gives_the_same_plan():
    # jit: the problem's functions as C compiled with -O1 instead of CasADi's virtual machine. The same
    # arithmetic in another order: the same IPOPT iterations, the plans equal to 1e-9 m (a converged
    # solve's tolerance is 1e-6, so rounding alone separates them).
    x0 = np.array([0.08, -0.2, 0.0, 0.0, 0.6, 0.0])
    mean, std = _sag(0.015), np.full((GRID, HORIZON), 1e-3)
    vm, compiled = _planner("ipopt"), _planner("ipopt", jit=True)
    assert compiled.build_s > vm.build_s  # the compiler ran
    a, b = vm.solve(x0, mean, std, 2.0), compiled.solve(x0, mean, std, 2.0)
    assert a.success and b.success
    np.testing.assert_allclose(b.states, a.states, rtol=0, atol=1e-9)
    with pytest.raises(ConfigError, match="jit"):
        PlannerConfig(jit=1)
