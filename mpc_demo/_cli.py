"""``python -m mpc_demo``: closed-loop comparison of the planners, a table, JSON and figures."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from tqdm.auto import tqdm

from piml_casadi import ConfigError, PimlError
from piml_casadi.files import atomic_path, check_output

from piml_casadi.forecast import GPdPHSForecastConfig

from ._closed_loop import PLANNERS, ClosedLoopConfig, EpisodeResult, run_episode
from ._forecasters import nominal_branch
from ._backends import SOLVERS
from ._planner import MPCPlanner, PlannerConfig
from ._report import details, summarise
from ._scenario import OBSTACLES, ScenarioConfig, recording_episode, recording_windows, simulated_episode, stick_episode

__all__ = ["build_parser", "main", "run_demo", "format_table"]

DEFAULT_PLOT_DIR = Path("out") / "demo"
# Planners whose forecasts come from the nominal model's world (its monitor decides when GP-dPHS is the
# branch the product would use); with none of them chosen the monitor is not loaded.
_MONITORED = ("pnp", "gp-dphs", "gp-dphs-mean", "nominal-lstm")


def _planner_list(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.replace(",", " ").split() if n.strip())
    bad = [n for n in names if n not in PLANNERS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown planners {bad}; choose from {', '.join(PLANNERS)}")
    return names


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m mpc_demo``."""
    p = argparse.ArgumentParser(
        prog="python -m mpc_demo",
        description=(
            "MPC of a point robot past a swinging obstacle (a drone past a cable). Every planner flies the same "
            "episodes against the true motion (simulated nonlinear string with fresh noise, a replayed "
            "recording, or the swinging stick of the nominal model's data set seen through the same camera "
            "noise); collisions are checked against the truth at 1 ms. The pnp planner is the product: the "
            "nominal LSTM with its calibrated band while its conformal monitor says in distribution, a safe "
            "hold from the monitor's declaration until GP-dPHS is fitted and calibrated, GP-dPHS after that. "
            "Prints a table, writes JSON "
            '{"episodes", "solver", "planner_build_s", "forecast_build_s_median", "planners": {NAME: {"collisions", '
            '"min_clearance_m", "time_to_goal_s", '
            '"solve_ms_median", "solve_ms_p95", "solve_ms_max", "step_ms_median", "step_ms_p95", "step_ms_max", '
            '"failed_solves"}}} (gp-dphs and pnp also "band": {"delta", '
            '"forecasts", "forecast_miss_rate", "entry_miss_rate", "kappa_median", "longest_miss_run", ...}; pnp '
            'also "switched", "switch_frame_median", "switch_latency_s_median") and figures of the first episode.'
        ),
    )
    p.add_argument("--episodes", type=int, default=3, help="number of episodes (default 3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode; episode i uses seed + i (default 0)")
    p.add_argument("--obstacle", choices=OBSTACLES, default="string",
                   help="simulated obstacle: the nonlinear string (default) or the nominal model's swinging stick")
    p.add_argument("--recording", type=Path, default=None,
                   help="replay a tracked-points recording (.mat) instead of the simulator; each episode starts at "
                        "a seeded frame after frame 102")
    p.add_argument("--planners", type=_planner_list, default=PLANNERS,
                   help=f"comma-separated planners to compare (default all: {','.join(PLANNERS)})")
    p.add_argument("--plot", type=Path, default=DEFAULT_PLOT_DIR, metavar="DIR",
                   help=f"directory for episode.png and the animation (default {DEFAULT_PLOT_DIR}; created)")
    p.add_argument("--no-plot", action="store_true", help="write no figures")
    p.add_argument("--output", type=Path, default=None,
                   help="JSON summary file (default DIR/mpc_demo.json; with --no-plot none unless given)")
    p.add_argument("--json", action="store_true", help="print the JSON summary instead of the table")
    p.add_argument("--t-obs", type=float, default=0.8, help="observation window before the robot starts [s] (default 0.8)")
    p.add_argument("--t-run", type=float, default=2.0, help="longest flight [s] (default 2.0)")
    p.add_argument("--horizon", type=int, default=20, help="MPC horizon steps (default 20)")
    p.add_argument("--dt", type=float, default=0.01, help="MPC and control step [s] (default 0.01)")
    p.add_argument("--grid", "--nodes", dest="grid", type=int, default=PlannerConfig().grid,
                   help=f"grid nodes of the obstacle forecast, fixed ends included (default {PlannerConfig().grid}; "
                        "--nodes is the same option)")
    p.add_argument("--solver", choices=SOLVERS, default=PlannerConfig().solver,
                   help=f"back end of the MPC solves (default {PlannerConfig().solver}): IPOPT, fatrop (structure-"
                        "exploiting interior point) or sqp-rti (one SQP iteration per control step on HPIPM)")
    p.add_argument("--compile", action="store_true",
                   help="generate C of the MPC problem's functions (once) and of the GP-dPHS forecast (once per "
                        "episode) and compile it with gcc; the build's seconds are reported apart from the steps")
    p.add_argument("--subdivide", type=int, default=2,
                   help="collision points per segment near the corridor (default 2; 1: the nodes alone)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return p


def format_table(summary: dict, extra: dict | None = None) -> str:
    """The summary as a fixed-width text table."""
    head = f"{'planner':14s} {'collisions':>10s} {'min clr [mm]':>12s} {'t goal [s]':>10s} {'reached':>7s} " \
           f"{'path [m]':>8s} {'solve med [ms]':>14s} {'p95 [ms]':>8s} {'failed':>6s}"
    lines = [f"{summary['episodes']} episodes", head, "-" * len(head)]
    for name, m in summary["planners"].items():
        ttg = "-" if m["time_to_goal_s"] is None else f"{m['time_to_goal_s']:.3f}"
        ex = (extra or {}).get(name, {})
        med, p95 = ("-" if m[k] is None else f"{m[k]:.1f}" for k in ("solve_ms_median", "solve_ms_p95"))
        lines.append(
            f"{name:14s} {m['collisions']:>10d} {1e3 * m['min_clearance_m']:>12.1f} {ttg:>10s} "
            f"{ex.get('reached', '-'):>7} {ex.get('path_length_m_median', math.nan):>8.3f} "
            f"{med:>14s} {p95:>8s} {m['failed_solves']:>6d}"
        )
    return "\n".join(lines)


def format_switch(pnp: dict, episodes: int) -> str:
    """One line on the ``pnp`` planner's switch (:func:`mpc_demo.switch_summary`)."""
    if not pnp["switched"]:
        return f"pnp: the monitor declared no episode out of distribution ({episodes} flown on the nominal LSTM)"

    def fmt(v: float | None, unit: str) -> str:
        return "-" if v is None else f"{v:.3g}{unit}"

    return (f"pnp: switched to GP-dPHS in {pnp['switched']} of {episodes} episodes, {fmt(pnp['switch_frame_median'], '')} "
            f"frames after monitoring started (median); declaration to planner-ready model "
            f"{fmt(pnp['switch_latency_s_median'], ' s')} (fit {fmt(pnp['fit_s_median'], ' s')}, band "
            f"{fmt(pnp['calibration_s_median'], ' s')} of wall clock); no model in time in {pnp['not_ready']}; "
            f"held a safe state for {fmt(pnp['held_s_median'], ' s')} of the flight (median)")


def format_band(band: dict, delta: float, name: str = "gp-dphs") -> str:
    """One line on a planner's band's coverage of the true motion during the flights (:func:`band_coverage`)."""
    rolling = band.get("rolling_coverage_min")
    return (f"{name} band during the flights: the truth left it in {band['missed']} of {band['forecasts']} "
            f"forecasts ({band['forecast_miss_rate']:.1%}, conformal level delta {delta}) and at "
            f"{band['entry_miss_rate']:.2%} of their entries; longest run of missed forecasts "
            f"{band['longest_miss_run']}, lowest coverage over 50 forecasts "
            f"{'-' if rolling is None else f'{rolling:.0%}'}, median kappa flown {band['kappa_median']:.2f}")


def run_demo(args: argparse.Namespace) -> tuple[dict, list[EpisodeResult], str]:
    """Run the episodes described by parsed ``args``; returns (summary, results, table text)."""
    if args.episodes < 1:
        raise ConfigError(f"`--episodes` must be >= 1; got {args.episodes}.")
    if args.seed < 0:
        raise ConfigError(f"`--seed` must be >= 0; got {args.seed}.")
    for name in ("t_obs", "t_run", "dt"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"`--{name.replace('_', '-')}` must be a positive number; got {v}.")
    if args.recording is not None and args.obstacle != "string":
        raise ConfigError("`--recording` replays a string; it cannot be combined with `--obstacle stick`.")
    scenario = ScenarioConfig(obstacle=args.obstacle)
    pc = PlannerConfig(horizon=args.horizon, dt=args.dt, grid=args.grid, subdivide=args.subdivide, solver=args.solver,
                       jit=args.compile)
    cfg = ClosedLoopConfig(planners=tuple(args.planners), t_run=args.t_run, planner=pc, forecast=GPdPHSForecastConfig(),
                           compile_forecast=args.compile)
    planner = MPCPlanner(scenario, pc)  # built once for all episodes
    horizon_s = pc.horizon * pc.dt
    rec = recording_windows(args.recording) if args.recording is not None else None
    results = []
    bar = tqdm(total=args.episodes * len(cfg.planners), desc="episodes x planners", unit="flight",
               disable=args.no_progress, file=sys.stderr)
    from piml_casadi.nominal import load_monitor, load_nominal

    lstm = load_nominal() if "nominal-lstm" in cfg.planners or "pnp" in cfg.planners else None
    monitor = load_monitor() if any(name in cfg.planners for name in _MONITORED) else None
    nominal = nominal_branch(planner.z_nodes, pc, delta=cfg.delta, model=lstm) if "pnp" in cfg.planners else None
    try:
        for i in range(args.episodes):
            seed = args.seed + i
            if rec is None:
                make = stick_episode if args.obstacle == "stick" else simulated_episode
                ep = make(seed, t_obs=args.t_obs, t_run=args.t_run, horizon_s=horizon_s)
            else:
                ep = recording_episode(rec, seed, t_obs=args.t_obs, t_run=args.t_run, horizon_s=horizon_s)
            results.append(run_episode(ep, scenario, cfg, planner=planner, lstm_model=lstm, monitor=monitor,
                                       nominal=nominal, progress=lambda _name: bar.update(1)))
    finally:
        bar.close()
    summary = summarise(results, cfg.planners)
    summary["planner_build_s"] = planner.build_s
    extra = details(results, cfg.planners)
    kappas = ", ".join(f"{k:.2f}" for k in extra["kappa"] if k is not None)
    notes = []
    if monitor is not None:
        n_ood = sum(bool(r.ood) for r in results)
        notes.append(f"nominal monitor declared OOD (physics branch) in {n_ood} of {len(results)} observation windows")
    if kappas:
        notes.append(f"GP-dPHS kappa per episode: {kappas}")
    if args.compile:
        build = summary["forecast_build_s_median"]
        notes.append(f"C builds (not in the step times): the MPC problem's functions {planner.build_s:.1f} s once"
                     + ("" if build is None else f", the GP-dPHS forecast {build:.1f} s per episode (median)"))
    text = format_table(summary, extra) + ("\n" + "; ".join(notes) if notes else "")
    for name in ("gp-dphs", "pnp"):
        if extra.get(name, {}).get("band"):
            text += "\n" + format_band(extra[name]["band"], cfg.delta, name)
    if "pnp" in summary["planners"]:
        text += "\n" + format_switch(summary["planners"]["pnp"], len(results))
    return summary, results, text


def _missing_dirs(directory: Path) -> list[Path]:
    """The directories ``mkdir(parents=True)`` would create for ``directory``, outermost first.

    Raises
    ------
    ConfigError
        If a file stands where a directory is needed, or the nearest existing one is not writable.
    """
    missing = []
    d = directory
    while not d.exists():
        missing.append(d)
        if d.is_symlink():  # a dangling link: mkdir would fail on it
            raise ConfigError(f"`--plot {directory}`: `{d}` is a broken symbolic link; remove it or choose another directory.")
        d = d.parent if str(d.parent) else Path(".")
    if not d.is_dir():
        raise ConfigError(f"`--plot {directory}`: `{d}` is a file, not a directory; choose another directory.")
    if missing and not os.access(d, os.W_OK):
        raise ConfigError(f"`--plot {directory}`: directory `{d}` is not writable.")
    return missing[::-1]


def output_plan(args: argparse.Namespace) -> tuple[dict[str, Path], list[Path]]:
    """Check every output of a run before any episode is flown.

    Returns the files to write (``"png"``, ``"animation"``, ``"json"``) and the directories that will be
    created for them (outermost first).

    Raises
    ------
    ConfigError
        If an output is a directory, has the wrong extension, would overwrite the replayed recording,
        or lies in a directory that cannot be created or written.
    """
    inputs = [args.recording]
    files: dict[str, Path] = {}
    created: list[Path] = []
    if not args.no_plot:
        created = _missing_dirs(args.plot)
        from ._plots import animation_suffix

        files["png"] = args.plot / "episode.png"
        files["animation"] = args.plot / f"episode{animation_suffix()}"
        if args.output is None:
            files["json"] = args.plot / "mpc_demo.json"
    if args.output is not None:
        files["json"] = args.output
    for key, path in files.items():
        option = "--output" if key == "json" and args.output is not None else "--plot"
        if any(path.parent == d for d in created):
            continue  # its directory is created at the end, so nothing can stand in the way
        check_output(path, inputs=inputs, suffixes=(".json",) if key == "json" else None, option=option)
    return files, created


def write_outputs(files: dict[str, Path], created: list[Path], results: list[EpisodeResult], summary: dict,
                  scenario: ScenarioConfig | None = None) -> list[Path]:
    """Write the figures and the JSON summary all or nothing: each to a temporary file, renamed at the end.

    On failure the temporary files and the directories this call created are removed again.
    """
    made = []
    try:
        for d in created:
            d.mkdir()
            made.append(d)
        with contextlib.ExitStack() as stack:
            staged = {key: stack.enter_context(atomic_path(path)) for key, path in files.items()}
            if "png" in files:
                from ._plots import animate_episode, plot_episode

                scenario = scenario or ScenarioConfig()
                plot_episode(results[0], scenario, staged["png"])
                animate_episode(results[0], scenario, staged["animation"])
            if "json" in files:
                staged["json"].write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    except BaseException:
        for d in reversed(made):
            with contextlib.suppress(OSError):
                d.rmdir()  # only if still empty: never remove what someone else put there
        raise
    return list(files.values())


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (1 with a one-line message on bad input, 130 if interrupted).

    Every output path is checked before the first episode runs, and the outputs are written all or
    nothing at the end, so a failed or interrupted run leaves no file behind.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        files, created = output_plan(args)
        summary, results, table = run_demo(args)
        written = write_outputs(files, created, results, summary, ScenarioConfig(obstacle=args.obstacle))
    except PimlError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted; nothing was written", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(table)
        for path in written:
            print(f"wrote {path}")
    return 0
