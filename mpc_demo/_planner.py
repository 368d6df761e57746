"""Model and MPC templates: the robot's double integrator and the collision-constrained CasADi Opti.

The problem is built once (:meth:`MPCPlanner.__init__`); each control step only sets its parameters (the
robot's state, the obstacle forecast mean and std at the horizon steps, kappa) and solves with the
configured back end (:attr:`PlannerConfig.solver`: IPOPT, fatrop or a real-time SQP iteration),
warm-started from the previous solution shifted by one step. The problem is laid out stage by stage
(``x_0, u_0, x_1, ..., x_N``, the dynamics ``x_{k+1} == f(x_k, u_k)`` and every other constraint on one
stage's variables), which fatrop's structure detection needs and the others do not mind.

Collision constraint at horizon step ``k`` and collision point ``j`` (squared distances, smooth):

    |r_k - c_j(t_k)|^2 >= (kappa sigma_j(t_k) + sqrt((r + m)^2 + (D_j / 2)^2))^2

``c_j = end0 + z_j chord_dir + mean_j up``. The collision points are the forecast's nodes and
``subdivide - 1`` points between each pair, where mean and std are interpolated linearly: the band at a
point holds wherever the band at its two nodes does, up to the true curve's bow between the nodes.

The constraint makes one on sampled points and steps hold for the continuous motion of the curve between
them. Between points ``j, j+1`` and steps ``k, k+1`` the vector from the robot to the obstacle is, to
first order, a bilinear patch spanned by its four corners; the point of a parallelogram nearest the
origin is within half its longer diagonal ``D`` of a corner, and if it is interior, it is the origin's
orthogonal projection onto the patch's plane, so every corner at distance ``>= sqrt(R^2 + (D/2)^2)``
keeps the whole patch at ``>= R``. The diagonal is at most the relative motion in one step plus one
segment: ``D_j = (v_max + v_j) dt + h sqrt(1 + slope^2)``, with ``v_j`` a bound on the speed of the
obstacle near point ``j``, ``h`` the points' spacing and ``slope`` a bound on ``|ds/dz|``. Halving ``h``
(``subdivide = 2``) takes the padding of the robot's 30 mm radius from about 18 mm to 11 mm at the
recordings' speeds (1.6 m/s, slope 0.5). The margin ``m`` (:attr:`PlannerConfig.shape_margin`) covers the second-order terms:
the curve's bow between nodes, its acceleration between steps, the robot's, and the patch's twist. Where
the band holds (``|c_true - c_j| <= kappa sigma_j`` at the corners) the true corners then satisfy the
same bound with ``kappa = 0``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from piml_casadi import ConfigError, DataError

from ._backends import RTI_QPS, SOLVERS, jit_options, solver_options
from ._scenario import ScenarioConfig, obstacle_world_points

__all__ = ["PlannerConfig", "PlanResult", "MPCPlanner", "double_integrator_step"]


@dataclass(frozen=True, kw_only=True)
class PlannerConfig:
    """Options of :class:`MPCPlanner`.

    Parameters
    ----------
    horizon : int
        Number of horizon steps N.
    dt : float
        Step length of the horizon and of the control loop [s].
    grid : int
        Grid nodes of the obstacle forecast (evenly spaced, ends included; the GP-dPHS forecast's grid).
    subdivide : int
        Collision points per segment between nodes: the constraints hold at the nodes and at
        ``subdivide - 1`` evenly spaced points between each pair, where the forecast is interpolated
        linearly, on the segments within reach of the corridor. Shorter segments shrink the
        continuous-motion padding (module notes); 1 constrains the nodes alone. 2 by default: it halves
        the segment term of the padding near the corridor, which lets the planner through openings of the
        swing that the nodes alone close, at a few more constraints per step.
    obstacle_speed : float
        Initial bound on the obstacle's speed used for the temporal padding [m/s]; the closed loop sets
        per-node bounds from each observation window with :meth:`MPCPlanner.set_obstacle_speed`.
    shape_margin : float
        Distance added to the robot radius for the second-order terms of the continuous-motion bound
        (module notes) [m]. At the largest swing the scenarios hold (70 mm, 4 Hz, 12 nodes 38 mm apart,
        10 ms steps) they are: the curve's bow between nodes ``|s_zz| h^2 / 8 = 0.7 mm``, its acceleration
        between steps ``|s_tt| dt^2 / 8 = 0.55 mm``, the robot's ``a_max dt^2 / 8 = 0.1 mm`` and the patch's
        twist ``|s_zt| h dt / 4 = 1.2 mm``: 2.6 mm, so 3 mm by default. With ``subdivide = S`` the bow enters
        twice (at the interpolated points, then ``1 / S^2`` of it between them) and the twist shrinks by
        ``1 / S``: 2.1 mm for ``S = 2``.
    w_goal, w_terminal, w_control : float
        Weights of the squared distance to the goal per step, at the last step, and of the squared
        acceleration.
    w_box : float
        Weight of the (L1 + L2) penalty on leaving the corridor (a soft constraint) [1/m].
    retreat_speed : float
        Speed at which a robot with no plan left backs away from the obstacle's plane (the fallback after
        the shifted previous plan runs out) [m/s]; at most ``v_max``. 0 brakes to rest in place.
    solver : {"ipopt", "fatrop", "sqp-rti"}
        Back end of every solve, built once and warm-started from the previous plan shifted by a step:
        IPOPT (general sparse interior point), fatrop (CasADi's structure-exploiting interior point for
        optimal control, which finds the stages of the problem's layout) or a real-time iteration
        (``sqp-rti``: ``rti_iterations`` full steps of CasADi's ``sqpmethod``, each one QP on
        ``rti_qp``, its iterate accepted when it clears every collision constraint within 0.1 mm and keeps
        the speed limit within 0.1 %, the fallback flown otherwise). ``sqp-rti`` by default: on the
        closed-loop benchmark it is the fastest back end (a solve median under 2 ms, the whole control
        step's 95th percentile under 10 ms with the problem and the forecast compiled) with no collision
        and the same times to goal as IPOPT.
    rti_iterations : int
        SQP iterations per control step of ``sqp-rti``.
    rti_retry : bool
        When ``sqp-rti``'s iterate exceeds the speed limit, take one more SQP step from it in the same
        control step before falling back (about twice the solve in those steps).
    rti_qp : {"hpipm", "osqp", "qrqp"}
        QP solver of ``sqp-rti``. HPIPM (default): a structure-exploiting interior point for optimal
        control QPs, which finds the stages of the problem's layout; it solves each QP to its tolerance,
        so the step keeps the linearised collision constraints, and since each squared distance is convex
        in the robot's position its linearisation bounds it from below: the step keeps the nonlinear
        constraints too. OSQP (first-order, warm-started, at most 1000 iterations) and qrqp (an active
        set) are the general sparse alternatives.
    jit : bool
        Generate C of the problem's functions (cost, constraints, their Jacobians and the Lagrangian's
        Hessian) and compile it when the planner is built (:attr:`MPCPlanner.build_s`, seconds of a
        C compiler; needs ``gcc`` on PATH); the back end then evaluates them as machine code instead of
        CasADi's virtual machine. The same numbers to rounding.
    max_iter : int
        Iteration limit per solve of ``ipopt`` and ``fatrop``. 30 by default: on the rightdown replays the solves that converge take
        a median 6-9 iterations and 99 % of them about 30 or fewer, while the ones that cannot (a band that
        closes the corridor) run to the limit, at about 1 ms per iteration. Measured on 20 rightdown windows
        side by side (two runs sharing the machine's two cores): the limit of 50 gave 417 failed solves and a
        95th-percentile solve time of 56 ms, the limit of 30 gave 425 and 36 ms.
    """

    horizon: int = 20
    dt: float = 0.01
    grid: int = 12
    subdivide: int = 2
    obstacle_speed: float = 1.5
    shape_margin: float = 0.003
    w_goal: float = 1.0
    w_terminal: float = 10.0
    w_control: float = 1e-4
    w_box: float = 1e3
    retreat_speed: float = 0.2
    solver: str = "sqp-rti"
    rti_iterations: int = 1
    rti_qp: str = "hpipm"
    rti_retry: bool = True
    jit: bool = False
    max_iter: int = 30

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ConfigError(f"`horizon` must be an integer >= 1; got {self.horizon!r}.")
        if isinstance(self.grid, bool) or not isinstance(self.grid, int) or self.grid < 2:
            raise ConfigError(f"`grid` must be an integer >= 2 (the two ends); got {self.grid!r}.")
        if isinstance(self.subdivide, bool) or not isinstance(self.subdivide, int) or self.subdivide < 1:
            raise ConfigError(f"`subdivide` must be an integer >= 1 (1: the nodes alone); got {self.subdivide!r}.")
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ConfigError(f"`dt` must be a positive number of seconds; got {self.dt!r}.")
        for name in ("obstacle_speed", "shape_margin", "w_goal", "w_terminal", "w_control", "w_box",
                     "retreat_speed"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"`{name}` must be a non-negative number; got {v!r}.")
        for name in ("max_iter", "rti_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"`{name}` must be an integer >= 1; got {v!r}.")
        if self.rti_qp not in RTI_QPS:
            raise ConfigError(f"`rti_qp` must be one of {', '.join(RTI_QPS)}; got {self.rti_qp!r}.")
        for name in ("jit", "rti_retry"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"`{name}` must be True or False; got {getattr(self, name)!r}.")
        if self.solver not in SOLVERS:
            raise ConfigError(f"`solver` must be one of {', '.join(SOLVERS)}; got {self.solver!r}.")


def double_integrator_step(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Exact step of the 3D double integrator ``x = (position, velocity)`` under constant acceleration."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    p, v = x[:3], x[3:]
    return np.concatenate([p + v * dt + 0.5 * u * dt * dt, v + u * dt])


@dataclass(frozen=True, eq=False)
class PlanResult:
    """One MPC solve.

    Attributes
    ----------
    success : bool
        Whether the solver converged to a feasible point (``sqp-rti``: its iterate was accepted).
    message : str
        The solver's return status.
    u0 : numpy.ndarray (3,)
        Acceleration to apply now (from the plan, the shifted previous plan, or a retreat when the solve
        failed).
    states : numpy.ndarray (N + 1, 6)
        Planned states (after a failure: the fallback plan).
    controls : numpy.ndarray (N, 3)
        Planned accelerations.
    solve_ms : float
        Wall-clock time of the solve call [ms].
    fallback : str
        ``"none"``, ``"shifted"`` (previous plan shifted by one step), ``"retreat"`` (no plan left: stop
        along the obstacle's plane and back away from it, :attr:`PlannerConfig.retreat_speed`) or
        ``"hold"`` (:meth:`MPCPlanner.hold`: no forecast to plan with).
    solved : bool
        Whether the solver ran. False when the problem was shown infeasible before solving (``solve_ms`` is then
        the time of that check) or :meth:`MPCPlanner.fallback` was called.
    """

    success: bool
    message: str
    u0: np.ndarray
    states: np.ndarray
    controls: np.ndarray
    solve_ms: float
    fallback: str = "none"
    solved: bool = True


class MPCPlanner:
    """Collision-constrained MPC of a point robot past an obstacle forecast.

    Parameters
    ----------
    scenario : ScenarioConfig
        Geometry, corridor, goal and robot limits.
    config : PlannerConfig, optional
        Horizon and weights.

    Notes
    -----
    Decision variables, stage by stage: states ``x_k`` (position, velocity and the corridor slack of that
    state; k = 0..N) and controls ``u_k`` (acceleration and the next state's slack; k < N). Speed
    ``|v| <= v_max`` and acceleration ``|u_i| <= a_max`` are hard constraints. Parameters: the current
    state, the forecast ``mean`` and ``std`` (grid, N) at the horizon steps ``t_1 .. t_N``, and ``kappa``.
    The back ends print nothing; the symbolic problem is expanded to SX once.
    """

    def __init__(self, scenario: ScenarioConfig, config: PlannerConfig | None = None) -> None:
        if not isinstance(scenario, ScenarioConfig):
            raise ConfigError(f"`scenario` must be a ScenarioConfig; got {type(scenario).__name__}.")
        self.scenario = scenario
        self.config = config or PlannerConfig()
        cfg = self.config
        rob = scenario.robot
        if cfg.retreat_speed > rob.v_max:
            raise ConfigError(
                f"`retreat_speed` ({cfg.retreat_speed} m/s) must not exceed the robot's v_max ({rob.v_max} m/s)."
            )
        N, J, dt = cfg.horizon, cfg.grid, cfg.dt
        self.z_nodes = np.linspace(0.0, scenario.length, J)
        self._seg, frac, self._spacing = self._collision_points(scenario, cfg)
        P = self._seg.size
        # W interpolates node values to the collision points (linearly: the band at a point is the
        # interpolated band, which holds where the nodes' does).
        W = np.zeros((P, J))
        W[np.arange(P), self._seg] = 1.0 - frac
        W[np.arange(P), self._seg + 1] += frac
        self._interp = W
        self.z_points = W @ self.z_nodes
        opti = ca.Opti()
        # Distance each collision point needs with kappa = 0 (module notes): set per episode from the
        # obstacle's speed and slope bounds (:meth:`set_obstacle_speed`), without rebuilding.
        reach = opti.parameter(P)
        x0 = opti.parameter(6)
        mean = opti.parameter(J, N)
        std = opti.parameter(J, N)
        kappa = opti.parameter()
        goal = np.array(scenario.goal)
        lo, hi = self._box = np.array(scenario.box_lower), np.array(scenario.box_upper)
        base = scenario.end0[:, None] + scenario.chord_dir[:, None] * self.z_points[None, :]  # (3, P)
        up = scenario.up
        Wd = ca.DM(W)
        mean_p, std_p = (m if P == J else ca.mtimes(Wd, m) for m in (mean, std))  # (P, N)
        # Stage-wise layout, declared x_0, u_0, x_1, ..., x_N with x_{k+1} == f(x_k, u_k), so that fatrop
        # finds the stages, and every other constraint on one stage's variables. The state is position,
        # velocity and the corridor slack e of that state; the control is the acceleration and the next
        # state's slack (so the slack of x_N exists although the last stage has no control).
        X, U = [opti.variable(7)], []
        collision_rows = []  # rows of g of the collision constraints, one (P,) block per horizon step
        for _ in range(N):
            U.append(opti.variable(4))
            X.append(opti.variable(7))
        cost = 0
        for k in range(N + 1):  # stage k: the dynamics to stage k + 1, then its own constraints
            if k < N:
                p, v, u = X[k][:3], X[k][3:6], U[k][:3]
                opti.subject_to(X[k + 1] == ca.vertcat(p + v * dt + 0.5 * u * dt * dt, v + u * dt, U[k][3]))
                if k == 0:  # the initial state is one of stage 0's constraints, after its dynamics (HPIPM's layout)
                    opti.subject_to(X[0] == ca.vertcat(x0, 0))
                opti.subject_to(opti.bounded(-rob.a_max, u, rob.a_max))
                cost += cfg.w_control * ca.sumsqr(u)
            if k > 0:
                p, v, e = X[k][:3], X[k][3:6], X[k][6]
                if cfg.solver == "sqp-rti":
                    # The speed as a norm, smoothed at rest by 1 % of v_max (which takes 5e-5 of v_max off the
                    # limit): a norm's linearisation is its tangent plane wherever it is taken, while the
                    # squared speed's, about a slower guess, lets one SQP step far past the limit. The
                    # interior-point back ends keep the squared speed, a polynomial (measured: IPOPT's
                    # median solve about 1 ms slower with the norm).
                    opti.subject_to(ca.sqrt(ca.sumsqr(v) + (0.01 * rob.v_max) ** 2) <= rob.v_max)
                else:
                    opti.subject_to(ca.sumsqr(v) <= rob.v_max**2)
                # The corridor is a soft constraint (slack e >= 0, exact L1 penalty): leaving it is not a
                # collision, and a hard box made every later solve infeasible once a fallback had braked
                # the robot outside it.
                opti.subject_to(e >= 0)
                opti.subject_to(p >= lo - e)
                opti.subject_to(p <= hi + e)
                # (3, P) world positions of the collision points at step k from the forecast mean
                cx = ca.DM(base[0]) + up[0] * mean_p[:, k - 1]
                cy = ca.DM(base[1]) + up[1] * mean_p[:, k - 1]
                cz = ca.DM(base[2]) + up[2] * mean_p[:, k - 1]
                d2 = (p[0] - cx) ** 2 + (p[1] - cy) ** 2 + (p[2] - cz) ** 2
                need = (kappa * std_p[:, k - 1] + reach) ** 2
                first = opti.ng
                opti.subject_to(d2 - need >= 0)
                collision_rows.append(np.arange(first, opti.ng))
                cost += cfg.w_goal * ca.sumsqr(p - goal) + cfg.w_box * (e + e * e)
        cost += cfg.w_terminal * ca.sumsqr(X[N][:3] - goal) + cfg.w_terminal * 0.01 * ca.sumsqr(X[N][3:6])
        opti.minimize(cost)
        # Opti builds the problem; each step calls the solver itself (an nlpsol of Opti's x, p, f and g):
        # Opti's own solve adds its bookkeeping to every call, as much as a warm IPOPT solve takes.
        plugin, opts, plugin_opts = solver_options(cfg)
        # Opti moves parameters into the bounds (x_0 == x0 becomes x_0 in [x0, x0]). They depend on the
        # initial state alone, affinely, so the step function computes them as c + A x0 from the parameter
        # vector, which each step lays out in numpy (the parameters end to end).
        bounds = ca.vertcat(opti.lbg, opti.ubg)
        if ca.depends_on(bounds, ca.vertcat(reach, ca.vec(mean), ca.vec(std), kappa)):
            raise RuntimeError("The problem's constraint bounds depend on more than the initial state.")
        bounds_A = np.asarray(ca.evalf(ca.jacobian(bounds, x0)), dtype=float)
        bounds_c = np.asarray(ca.evalf(ca.substitute(bounds, x0, ca.DM.zeros(6))), dtype=float).ravel()
        layout = ca.Function("parameters", [reach, x0, mean, std, kappa], [opti.p])
        probe = [np.arange(P) + 0.5, np.arange(6) + 0.25, np.arange(J * N).reshape(N, J).T + 0.125,
                 -np.arange(J * N).reshape(N, J).T, 3.0]
        if not np.array_equal(np.asarray(layout(*probe)).ravel(), self._parameters(*probe)):
            raise RuntimeError("Opti's parameter vector is not laid out as MPCPlanner._parameters assumes.")
        # The parameters' multipliers are never read: not computing them takes 0.1 ms off each real-time step.
        opts = {**opts, "error_on_fail": False, "calc_lam_p": False, **({plugin: plugin_opts} if plugin_opts else {})}
        if cfg.jit:
            opts.update(jit_options())
        t_build = time.perf_counter()
        if plugin == "fatrop":
            n = bounds_c.size // 2  # a row is an equality if its bounds are equal for every x0
            equal = (bounds_c[:n] == bounds_c[n:]) & np.all(bounds_A[:n] == bounds_A[n:], axis=1)
            opts["equality"] = [bool(v) for v in equal]
        self._nlp = ca.nlpsol("planner", plugin, {"x": opti.x, "p": opti.p, "f": opti.f, "g": opti.g}, opts)
        # Each step calls one function of the guess, the parameters and the multipliers' guess, which
        # computes the bounds from the parameters' initial state and returns the iterate, the constraints at
        # it and its multipliers. Every number passed from numpy into CasADi is converted one at a time
        # (about 0.08 us each), and the bounds are twice as many numbers as there are constraints; the
        # multipliers stay CasADi's from one step to the next.
        guess_s, par_s, lam_s = (ca.MX.sym(name, self._nlp.size1_in(name)) for name in ("x0", "p", "lam_g0"))
        ng = self._nlp.size1_in("lbg")
        b = ca.DM(bounds_c) + ca.mtimes(ca.sparsify(ca.DM(bounds_A)), par_s[P:P + 6])
        sol = self._nlp(x0=guess_s, p=par_s, lbg=b[:ng], ubg=b[ng:], lam_g0=lam_s)
        self._step = ca.Function("planner_step", [guess_s, par_s, lam_s], [sol["x"], sol["g"], sol["lam_g"]])
        #: Seconds the back end took to build (with ``jit``: mostly the C compiler's).
        self.build_s = time.perf_counter() - t_build
        self._collision_rows = np.array(collision_rows)  # (N, P)
        # Where each state, acceleration and slack sits in the decision vector (declaration order: x_k at
        # 11 k, its slack at 11 k + 6, u_k at 11 k + 7, the next slack at 11 k + 10).
        self._ix = 11 * np.arange(N + 1)[None, :] + np.arange(6)[:, None]
        self._iu = 11 * np.arange(N)[None, :] + 7 + np.arange(3)[:, None]
        self._ie = 11 * np.arange(N + 1) + 6  # e_0 is held at 0
        self._iw = 11 * np.arange(N) + 10
        self._n_dec = 11 * N + 7
        self.set_obstacle_speed(cfg.obstacle_speed)
        self.reset()

    @staticmethod
    def _collision_points(scenario: ScenarioConfig, cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Collision points as (segment, fraction along it), and the longer spacing beside each point.

        Segments within reach of the corridor (its extent along the chord, widened by the robot's radius,
        the shape margin and one node spacing) get ``subdivide`` sub-segments; elsewhere the nodes alone,
        whose padding stays that of the whole segment, so a robot outside the corridor is still kept clear.
        """
        J, S = cfg.grid, cfg.subdivide
        H = scenario.length / (J - 1)
        corners = np.array(np.meshgrid(*zip(scenario.box_lower, scenario.box_upper))).reshape(3, -1).T
        along = (corners - scenario.end0) @ scenario.chord_dir
        widen = scenario.robot.radius + cfg.shape_margin + H
        lo, hi = along.min() - widen, along.max() + widen
        seg, frac, length = [], [], []
        for j in range(J - 1):
            n = S if (j + 1) * H >= lo and j * H <= hi else 1
            seg += [j] * n
            frac += list(np.arange(n) / n)
            length += [H / n] * n
        seg, frac = np.array(seg + [J - 2]), np.array(frac + [1.0])
        sub = np.array(length)
        spacing = np.maximum(np.r_[sub[:1], sub], np.r_[sub, sub[-1:]])  # patches on both sides of a point
        return seg, frac, spacing

    def set_obstacle_speed(self, speed: float | np.ndarray, *, slope: float = 0.0) -> None:
        """Set the obstacle's speed bound [m/s] and slope bound of the continuous-motion padding (no rebuild).

        Parameters
        ----------
        speed : float or array_like (grid,)
            Bound on the obstacle's speed, one for all nodes or one per node (for node ``j`` it must bound
            the speed of the curve between its neighbours ``j - 1`` and ``j + 1``).
        slope : float
            Bound on ``|ds/dz|`` of the curve (its segments are at most ``h sqrt(1 + slope^2)`` long).

        Raises
        ------
        ConfigError
            If a bound is negative or not finite, or ``speed`` has the wrong length.
        """
        J = self.config.grid
        v = np.asarray(speed, dtype=float)
        v = np.full(J, float(v)) if v.ndim == 0 else v
        if v.shape != (J,) or not (np.all(np.isfinite(v)) and np.all(v >= 0)):
            raise ConfigError(
                f"`speed` must be one finite number >= 0 m/s or {J} of them (one per node); got {speed!r}."
            )
        if not (math.isfinite(slope) and slope >= 0):
            raise ConfigError(f"`slope` must be a finite number >= 0; got {slope}.")
        self.obstacle_speed = v.copy()
        self.obstacle_slope = float(slope)
        # Node j's bound covers the curve from node j - 1 to j + 1, so a point between nodes j and j + 1
        # (where both patches beside it lie) may take the smaller of the two.
        W = self._interp
        on_node = np.isclose(W.max(axis=1), 1.0)
        v_pt = np.where(on_node, v[np.argmax(W, axis=1)], np.minimum(v[self._seg], v[self._seg + 1]))
        diag = (self.scenario.robot.v_max + v_pt) * self.config.dt + self._spacing * math.sqrt(1.0 + slope**2)
        self.half_diag = 0.5 * diag
        rob = self.scenario.robot
        self._reach = np.sqrt((rob.radius + self.config.shape_margin) ** 2 + self.half_diag**2)

    def reset(self) -> None:
        """Forget the previous plan (the next solve starts cold)."""
        # (X, U, multipliers) to warm-start from: the last solution, or after a failure the plan flown with
        # no multipliers (those of a failed solve mislead)
        self._prev: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None
        self._plan_left: np.ndarray | None = None

    def _initial_guess(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        N = self.config.horizon
        if self._prev is None:
            # A cold start: full acceleration towards the goal, the speed capped at v_max. A guess at rest
            # would leave the speed limit's linearisation without a direction, and one SQP step unbounded.
            rob, dt = self.scenario.robot, self.config.dt
            to_goal = np.array(self.scenario.goal) - x0[:3]
            heading = to_goal / max(float(np.linalg.norm(to_goal)), 1e-9)
            X, U = [x0.copy()], []
            for _ in range(N):
                v_next = X[-1][3:] + rob.a_max * dt * heading
                speed = float(np.linalg.norm(v_next))
                v_next = v_next * min(1.0, rob.v_max / speed) if speed > 0 else v_next
                U.append(np.clip((v_next - X[-1][3:]) / dt, -rob.a_max, rob.a_max))
                X.append(double_integrator_step(X[-1], U[-1], dt))
            return np.array(X).T, np.array(U).T
        Xp, Up, _ = self._prev
        Xg = np.concatenate([Xp[:, 1:], Xp[:, -1:]], axis=1)
        Xg[:, 0] = x0
        Ug = np.concatenate([Up[:, 1:], np.zeros((3, 1))], axis=1)
        return Xg, Ug

    def solve(self, x0: np.ndarray, mean: np.ndarray, std: np.ndarray, kappa: float) -> PlanResult:
        """Plan from state ``x0`` against the forecast; fall back when the solver fails.

        Before the solver runs, a cheap check looks for a horizon step at which no position the robot can reach
        clears the band (:meth:`_blocked_step`); such a problem has no solution, so the fallback is flown
        at once (``PlanResult.solved`` False) instead of the solver running to its iteration limit.

        Parameters
        ----------
        x0 : array_like (6,)
            Robot position and velocity.
        mean, std : array_like (grid, N)
            Forecast deflection mean and std [m] of the planner's nodes at the horizon steps.
        kappa : float
            Band multiplier (>= 0).

        Returns
        -------
        PlanResult

        Raises
        ------
        DataError
            On wrong shapes, non-finite values, negative std or kappa.
        """
        cfg = self.config
        x0 = np.asarray(x0, dtype=float)
        mean = np.asarray(mean, dtype=float)
        std = np.asarray(std, dtype=float)
        shape = (cfg.grid, cfg.horizon)
        if x0.shape != (6,) or not np.all(np.isfinite(x0)):
            raise DataError(f"`x0` must be 6 finite numbers (position, velocity); got shape {x0.shape}.")
        if mean.shape != shape or std.shape != shape:
            raise DataError(f"`mean` and `std` must have shape (grid, horizon) = {shape}; got {mean.shape}, {std.shape}.")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std >= 0)):
            raise DataError("`mean` and `std` must be finite and `std` non-negative.")
        if not (math.isfinite(kappa) and kappa >= 0):
            raise DataError(f"`kappa` must be a finite number >= 0; got {kappa}.")
        t0 = time.perf_counter()
        kappa = float(kappa)
        points, need = self._collision_points_at(mean, std, kappa)
        blocked = self._blocked_step(x0, points, need)
        check_ms = 1e3 * (time.perf_counter() - t0)
        if blocked is not None:  # provably infeasible: no solver run to its iteration limit
            return self._fallback(x0, f"Infeasible: no reachable position clears the band at step {blocked}",
                                  check_ms, solved=False)
        Xg, Ug = self._initial_guess(x0)
        # Slacks that make the guess meet the corridor: a guess outside it (after a fallback flew the robot
        # out) with zero slacks starts IPOPT infeasible, and it then ran every later solve to max_iter.
        lo, hi = (b[:, None] for b in self._box)
        guess = np.empty(self._n_dec)
        guess[self._ix], guess[self._iu] = Xg, Ug
        slack = np.maximum(0.0, np.maximum(lo - Xg[:3, 1:], Xg[:3, 1:] - hi).max(axis=0))
        guess[self._ie] = np.concatenate([[0.0], slack])
        guess[self._iw] = slack
        lam0 = 0.0 if self._prev is None or self._prev[2] is None else self._prev[2]
        rti = cfg.solver == "sqp-rti"
        t0 = time.perf_counter()
        try:
            par = ca.DM(self._parameters(self._reach, x0, mean, std, kappa))  # converted once for every call
            start, duals = guess, lam0
            for _ in range(1 + (rti and cfg.rti_retry)):
                z_dm, g_dm, lam = self._step(start, par, duals)
                z = np.asarray(z_dm, dtype=float).ravel()
                ok, message, finite, over_speed = self._verdict(z, g_dm, lam, need)
                if not over_speed:
                    break
                # One more SQP step from the rejected iterate, at once: linearised about it, the speed limit's
                # excess shrinks about quadratically (measured: 9 % -> 0.9 % -> 0.1 %).
                start, duals = z_dm, lam
        except RuntimeError as exc:  # a back end that failed before it returned an iterate
            msg = str(exc).strip().splitlines()
            return self._fallback(x0, msg[-1] if msg else "solver error", check_ms + 1e3 * (time.perf_counter() - t0))
        solve_ms = check_ms + 1e3 * (time.perf_counter() - t0)
        Xs, Us = z[self._ix], z[self._iu]
        if ok:
            self._prev = (Xs, Us, lam)
            self._plan_left = Us.T.copy()
            return PlanResult(True, message, Us[:, 0].copy(), Xs.T.copy(), Us.T.copy(), solve_ms)
        res = self._fallback(x0, message, solve_ms)
        if rti and finite:
            # The fallback is flown, but the iteration goes on from its iterate: linearised again about the
            # plan it left, the next step is a further SQP step instead of a first one from the same guess.
            self._prev = (Xs, Us, lam)
        return res

    def _verdict(self, z: np.ndarray, g: ca.DM, lam: ca.DM, need: np.ndarray) -> tuple[bool, str, bool, bool]:
        """Whether the back end's result ``z`` (constraints ``g`` at it, multipliers ``lam``) may be flown, the
        message, whether it is finite, and whether it was rejected for the speed limit alone.

        A real-time iteration stops at its iteration limit by design: its iterate is what it has, and it
        is flown if it clears every collision constraint within 0.1 mm and keeps the speed limit within
        0.1 % (the speed's linearisation, unlike the distances', bounds the convex speed from below, so a
        step may exceed it by a term second order in the step). The other back ends' results are flown
        when the solver reports success. ``need`` (P, N) is each collision point's required distance
        (:meth:`_collision_gap`).
        """
        stats = self._step.stats()  # the solver's, which the step function called
        message = str(stats.get("return_status", "unknown"))
        if self.config.solver != "sqp-rti":
            return bool(stats.get("success", False)), message, True, False
        g = np.asarray(g, dtype=float).ravel()  # read by the real-time iteration alone
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(g)) and lam.is_regular()):
            return False, f"rti_rejected: the iterate is not finite ({message})", False, False
        gap = self._collision_gap(g, need)
        over = float(np.max(np.linalg.norm(z[self._ix][3:6, 1:], axis=0))) / self.scenario.robot.v_max - 1.0
        if gap < -1e-4:
            return False, f"rti_rejected: a collision constraint is missed by {-gap:.2e} m ({message})", True, False
        if over > 1e-3:
            return False, f"rti_rejected: the speed limit is exceeded by {over:.2%} ({message})", True, True
        return True, f"rti_accepted ({message})", True, False

    def _collision_gap(self, g: np.ndarray, need: np.ndarray) -> float:
        """Smallest distance beyond the required one [m] (negative where a constraint is violated) from the
        problem's constraint values ``g``, whose collision rows hold ``d^2 - need^2`` (``need`` (P, N))."""
        need_t = need.T  # (N, P), the rows' order
        return float(np.min(np.sqrt(np.maximum(g[self._collision_rows] + need_t**2, 0.0)) - need_t))

    @staticmethod
    def _parameters(reach: np.ndarray, x0: np.ndarray, mean: np.ndarray, std: np.ndarray, kappa: float) -> np.ndarray:
        """The problem's parameter vector: the parameters in declaration order, matrices by column."""
        return np.concatenate([reach, x0, mean.ravel(order="F"), std.ravel(order="F"), [kappa]])

    def _collision_points_at(self, mean: np.ndarray, std: np.ndarray, kappa: float) -> tuple[np.ndarray, np.ndarray]:
        """World positions (P, N, 3) of the collision points from the forecast mean, and the distance each
        needs (P, N)."""
        W = self._interp
        s = W @ mean  # (P, N)
        pts = obstacle_world_points(self.scenario, np.broadcast_to(self.z_points[:, None], s.shape), s)
        return pts, kappa * (W @ std) + self._reach[:, None]

    def _blocked_step(self, x0: np.ndarray, points: np.ndarray, need: np.ndarray) -> int | None:
        """First horizon step at which every position the robot can reach violates a collision constraint.

        ``points`` (P, N, 3) and ``need`` (P, N) are the collision points and their required distances
        (:meth:`_collision_points_at`). At step ``k`` the robot is within ``sqrt(3) a_max t_k^2 / 2`` of
        ``p0 + v0 t_k`` (each acceleration component is bounded; the speed bound and the soft corridor only
        shrink or do not limit that set). If that ball lies inside a point's padded band, no plan exists: a
        solver would run to its iteration limit. 0.1 mm of slack keeps a problem a solver can still solve
        within its tolerance from being called infeasible. ``None`` if no step is blocked this way (the
        problem may still be infeasible).
        """
        cfg, sc = self.config, self.scenario
        t = cfg.dt * np.arange(1, cfg.horizon + 1)
        centre = x0[:3, None] + x0[3:, None] * t[None, :]  # (3, N)
        ball = math.sqrt(3.0) * sc.robot.a_max * t**2 / 2
        dist = np.linalg.norm(points - centre.T[None], axis=-1)  # (P, N)
        hit = np.any(dist + ball[None, :] < need - 1e-4, axis=0)
        return int(np.argmax(hit)) + 1 if hit.any() else None

    def fallback(self, x0: np.ndarray, message: str) -> PlanResult:
        """The fallback plan without solving (for example when no usable forecast exists): a failed result."""
        return self._fallback(np.asarray(x0, dtype=float), message, 0.0, solved=False)

    def hold(self, x0: np.ndarray, message: str = "hold") -> PlanResult:
        """A safe state while no forecast may be trusted (no solver run), ``fallback`` ``"hold"``.

        The obstacle lies in its plane, so the distance from that plane bounds the clearance from below
        whatever the obstacle does; the hold keeps the robot's whole path at least its radius plus the
        scenario's ``clear_of_plane`` (the stand-off) from the plane, trying in turn:

        1. the approach: towards the goal as fast as the robot may, its speed towards the plane capped
           by what braking at ``a_max`` can take off before the stand-off, so that the robot waits at
           the plane rather than at the start; taken if the rollout over the horizon, and braking to rest
           after it, keep the stand-off;
        2. braking to rest, if that keeps the stand-off;
        3. otherwise the robot can no longer stop short of the swept region, and stopping inside it is
           the worst choice: it goes on with the crossing it had planned (the rest of the last solved
           plan, from the last forecast it trusted) and then backs away from the plane on the side it
           reached, as the fallback does.
        """
        sc = self.scenario
        x0 = np.asarray(x0, dtype=float)
        normal = np.cross(sc.chord_dir, sc.up)
        side = normal if float((x0[:3] - sc.end0) @ normal) >= 0 else -normal  # away from the plane
        stand_off = sc.robot.radius + sc.clear_of_plane
        for law in (self._approach_control, self._brake_control):
            states, U = self._rollout(x0, lambda x, law=law: law(x, side, stand_off))
            tail, _ = self._rollout(states[-1], lambda x: self._brake_control(x, side, stand_off))
            if np.min(np.concatenate([states, tail])[:, :3] @ side - float(sc.end0 @ side)) >= stand_off:
                self._plan_left = None
                self._prev = (states.T.copy(), U.T.copy(), None)  # the plan flown: dynamically consistent
                return PlanResult(False, message, U[0].copy(), states, U, 0.0, "hold", False)
        return dataclasses.replace(self._fallback(x0, message, 0.0, solved=False), fallback="hold")

    def _rollout(self, x0: np.ndarray, control: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """States (N+1, 6) and controls (N, 3) of a feedback law over the horizon."""
        x, states, U = x0.copy(), [x0.copy()], []
        for _ in range(self.config.horizon):
            U.append(control(x))
            x = double_integrator_step(x, U[-1], self.config.dt)
            states.append(x.copy())
        return np.array(states), np.array(U)

    def _brake_control(self, x: np.ndarray, side: np.ndarray, stand_off: float) -> np.ndarray:
        """Brake towards rest at ``a_max`` per axis."""
        return np.clip(-x[3:] / self.config.dt, -self.scenario.robot.a_max, self.scenario.robot.a_max)

    def _approach_control(self, x: np.ndarray, side: np.ndarray, stand_off: float) -> np.ndarray:
        """Track a velocity towards the goal whose component towards the plane braking can still cancel
        before the stand-off. Two steps of travel are kept in reserve: the velocity reaches the cap a
        step after it is set, and braking starts a step after that."""
        rob, dt = self.scenario.robot, self.config.dt
        to_goal = np.asarray(self.scenario.goal, dtype=float) - x[:3]
        dist = float(np.linalg.norm(to_goal))
        speed = min(rob.v_max, math.sqrt(2.0 * rob.a_max * dist))
        v = speed * to_goal / dist if dist > 0 else np.zeros(3)
        room = float(x[:3] @ side - self.scenario.end0 @ side) - stand_off - 2.0 * rob.v_max * dt
        cap = math.sqrt(2.0 * rob.a_max * max(room, 0.0))
        v = v + max(0.0, -cap - float(v @ side)) * side  # towards the plane at most `cap`
        norm = float(np.linalg.norm(v))
        if norm > rob.v_max:
            v *= rob.v_max / norm
        return np.clip((v - x[3:]) / dt, -rob.a_max, rob.a_max)

    def _fallback(self, x0: np.ndarray, message: str, solve_ms: float, *, solved: bool = True) -> PlanResult:
        cfg, rob = self.config, self.scenario.robot
        # The rest of the last solved plan, while it lasts (its padding is recomputed from the current state).
        if self._plan_left is not None and self._plan_left.shape[0] > 1:
            controls = self._plan_left[1:]
            kind = "shifted"
        else:
            controls = np.zeros((0, 3))
            kind = "retreat"
        # Pad the rest of the horizon with a retreat: the obstacle lies in its plane, so the distance from the
        # plane bounds the clearance from below and grows as the robot backs away, whatever the obstacle does;
        # a robot braked next to the curve stays where a growing band closes in (and every later solve starts
        # there).
        sc = self.scenario
        normal = np.cross(sc.chord_dir, sc.up)
        side = 1.0 if float((x0[:3] - sc.end0) @ normal) >= 0 else -1.0
        v_away = side * cfg.retreat_speed * normal
        out = [c for c in controls]
        x = x0.copy()
        states = [x.copy()]
        for k in range(cfg.horizon):
            if k >= len(out):
                out.append(np.clip((v_away - x[3:]) / cfg.dt, -rob.a_max, rob.a_max))
            x = double_integrator_step(x, out[k], cfg.dt)
            states.append(x.copy())
        U = np.array(out[: cfg.horizon])
        self._plan_left = controls if kind == "shifted" else None
        self._prev = (np.array(states).T, U.T.copy(), None)  # the plan flown: dynamically consistent
        return PlanResult(False, message, U[0].copy(), np.array(states), U, solve_ms, kind, solved)
