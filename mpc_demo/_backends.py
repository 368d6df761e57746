"""The planner's back ends: which CasADi solver each is, with which options, and the C build of a problem.

:class:`~mpc_demo._planner.MPCPlanner` builds its problem once and hands it to ``nlpsol`` with the
plugin and options :func:`solver_options` gives for :attr:`PlannerConfig.solver`; with
:attr:`PlannerConfig.jit` the options of :func:`jit_options` are added.
"""

from __future__ import annotations

import shutil
from typing import TYPE_CHECKING

from piml_casadi import ConfigError

if TYPE_CHECKING:
    from ._planner import PlannerConfig

__all__ = ["SOLVERS", "RTI_QPS", "solver_options", "jit_options"]

#: The planner's back ends (:attr:`PlannerConfig.solver`).
SOLVERS = ("ipopt", "fatrop", "sqp-rti")
#: The QP solvers of the real-time iteration (:attr:`PlannerConfig.rti_qp`).
RTI_QPS = ("hpipm", "osqp", "qrqp")


def solver_options(cfg: PlannerConfig) -> tuple[str, dict, dict]:
    """The ``nlpsol`` plugin of a back end (:attr:`PlannerConfig.solver`), its options and the plugin's own."""
    if cfg.solver == "ipopt":
        # Bounds on single variables (the accelerations, the corridor slacks) go to IPOPT as bounds, not as
        # constraint rows (measured: median solve 14 -> 7 ms on a rightdown window). Warm start from the
        # shifted previous primal-dual point (measured: median 13 -> 9 iterations, 20 % less solve time on
        # the default scenario).
        return ("ipopt", {"expand": True, "print_time": False, "detect_simple_bounds": True},
                {"print_level": 0, "sb": "yes", "max_iter": cfg.max_iter, "tol": 1e-6,
                 "acceptable_tol": 1e-4, "mu_strategy": "adaptive", "warm_start_init_point": "yes",
                 "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6, "mu_init": 1e-3})
    if cfg.solver == "fatrop":
        return ("fatrop", {"expand": True, "print_time": False, "structure_detection": "auto",
                           "debug": False, "fatrop": {"print_level": 0, "max_iter": cfg.max_iter, "tol": 1e-6,
                                                      "mu_init": 1e-3}}, {})
    # The collision constraints make the Lagrangian's Hessian indefinite, and a convex QP solver needs it
    # convex: each Hessian block has its negative eigenvalues clipped. Bounds on single variables (the
    # accelerations, the slacks) go to the QP as bounds, not rows; no line search: a real-time iteration
    # takes the QP's step, which keeps the collision constraints (``PlannerConfig.rti_qp``).
    qp = {"hpipm": {"error_on_fail": False, "hpipm": {"mode": "speed_abs"}},
          "osqp": {"error_on_fail": False, "warm_start_primal": True,
                   "osqp": {"verbose": False, "max_iter": 1000, "eps_abs": 1e-5, "eps_rel": 1e-5, "polish": True}},
          "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False,
                   "max_iter": 100}}[cfg.rti_qp]
    return ("sqpmethod", {"expand": True, "print_time": False, "qpsol": cfg.rti_qp, "max_iter": cfg.rti_iterations,
                          "convexify_strategy": "eigen-clip", "print_header": False, "print_iteration": False,
                          "print_status": False, "detect_simple_bounds": True, "max_iter_ls": 0,
                          "qpsol_options": qp}, {})


def jit_options() -> dict:
    """``nlpsol`` options that generate C of the problem's functions and compile it with gcc when built.

    Raises
    ------
    ConfigError
        If gcc is not on PATH.
    """
    cc = shutil.which("gcc")
    if cc is None:
        raise ConfigError("`jit` compiles the problem's functions with gcc, which is not on PATH; install it "
                          "or set jit=False.")
    # -O1: the functions are small and straight-line; higher levels take several times as long to
    # compile for no measurable gain in the solve.
    return {"jit": True, "compiler": "shell", "jit_cleanup": True, "jit_temp_suffix": True,
            "jit_options": {"compiler": cc, "flags": ["-O1"], "verbose": False}}
