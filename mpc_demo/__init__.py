"""MPC demo: a point robot planned past a swinging string with forecasts from piml_casadi.

do-mpc-like templates, each usable on its own: the scenario (:class:`ScenarioConfig`, the true motion
in :class:`Episode`), the model and MPC (:class:`MPCPlanner`, configured by :class:`PlannerConfig` and
built once), the forecasters only the demo has (the oracle, the LSTM rolled out to the horizon times;
the GP-dPHS forecaster and the baselines are the package's, all with the interface
:class:`piml_casadi.forecast.Forecaster`), the plug-and-play planner's forecaster (:class:`PnPForecaster`:
the nominal LSTM with its band while its monitor holds, a safe hold, then GP-dPHS), the closed-loop runner
(:func:`run_episode`, :func:`summarise`) and the plots (:mod:`mpc_demo._plots`). Run
``python -m mpc_demo --help``.
"""

from __future__ import annotations

from ._closed_loop import (
    PLANNERS as PLANNERS,
    ClosedLoopConfig as ClosedLoopConfig,
    EpisodeResult as EpisodeResult,
    PlannerRun as PlannerRun,
    run_episode as run_episode,
)
from ._collision import ClearanceResult as ClearanceResult, path_clearance as path_clearance, segment_distance as segment_distance
from ._forecasters import (
    LSTMForecaster as LSTMForecaster,
    OracleForecaster as OracleForecaster,
    nominal_branch as nominal_branch,
)
from ._backends import SOLVERS as SOLVERS
from ._planner import MPCPlanner as MPCPlanner, PlannerConfig as PlannerConfig, PlanResult as PlanResult
from ._report import (
    band_coverage as band_coverage,
    details as details,
    summarise as summarise,
    switch_summary as switch_summary,
)
from ._pnp import (
    MODES as MODES,
    PnPForecaster as PnPForecaster,
    PnPPlannerConfig as PnPPlannerConfig,
    SwitchRecord as SwitchRecord,
)
from ._scenario import (
    OBSTACLES as OBSTACLES,
    Episode as Episode,
    ObstacleTruth as ObstacleTruth,
    RobotConfig as RobotConfig,
    ScenarioConfig as ScenarioConfig,
    obstacle_world_points as obstacle_world_points,
    recording_episode as recording_episode,
    recording_windows as recording_windows,
    simulated_episode as simulated_episode,
    stick_episode as stick_episode,
)

__all__ = [
    "MODES",
    "OBSTACLES",
    "PLANNERS",
    "SOLVERS",
    "ClearanceResult",
    "ClosedLoopConfig",
    "Episode",
    "EpisodeResult",
    "LSTMForecaster",
    "MPCPlanner",
    "ObstacleTruth",
    "OracleForecaster",
    "PlanResult",
    "PlannerConfig",
    "PlannerRun",
    "PnPForecaster",
    "PnPPlannerConfig",
    "RobotConfig",
    "ScenarioConfig",
    "SwitchRecord",
    "band_coverage",
    "details",
    "obstacle_world_points",
    "path_clearance",
    "recording_episode",
    "recording_windows",
    "run_episode",
    "segment_distance",
    "nominal_branch",
    "simulated_episode",
    "stick_episode",
    "summarise",
    "switch_summary",
]
