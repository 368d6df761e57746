"""Closed-loop benchmark of the MPC demo: every planner in the same seeded episodes.

Simulated nonlinear string (``--episodes``, default 100), replays of each shared recording
(``--recording-episodes`` per recording, default 20; skipped with a message when the shared folder is
absent) and the swinging stick of the nominal model's data set seen through the same 1 mm camera noise
(``--stick-episodes``, default 100; GP-dPHS models a string fixed at both ends, so its two planners are
not flown past the stick). Prints a table per source, writes ``benchmarks/results/closed_loop.json`` and
``benchmarks/results/closed_loop.png`` (collisions, clearances, solve times) plus the figure of the first
episode run (simulated unless ``--episodes 0``), and checks the targets:

- zero collisions for ``gp-dphs``, ``pnp`` and ``oracle``;
- ``pnp`` on the stick (the nominal model's own world): declared out of distribution in at most
  ``switch_delta`` (0.01) of the episodes, median time to goal within 5 % of the oracle's; on every string
  source: switched in every episode within 20 frames of the start of monitoring, the median time from the
  declaration to a planner-ready GP-dPHS at most 2 s, median time to goal (the hold included) within 15 %
  of the oracle's;
- ``gp-dphs`` median time to goal within 15 % of the oracle's, and window by window (the GP-dPHS/oracle
  ratio over the windows both reached, ``time_to_goal_paired``) a median ratio <= 1.05;
- MPC solve time median <= 20 ms and 95th percentile <= 50 ms (20-step horizon);
- the GP-dPHS band as flown (``planners["gp-dphs"]["band"]``): the truth outside it anywhere in the
  horizon in at most 7 % of the forecasts and at most 5 % of single entries for delta = 0.05, and the
  offline split-conformal kappa (before any online update) at most 4 in the median over the episodes.

``--solvers ipopt,fatrop,sqp-rti`` flies every episode with each planner back end
(:attr:`mpc_demo.PlannerConfig.solver`) on the same GP-dPHS fit and band; the first back end's results
stay at the top of each source's block, every back end's are under ``"solvers"``, and
``"solver_comparison"`` sets each against the first for the ``gp-dphs`` planner: collisions, time to
goal (window by window against the first's), solve and whole-control-step median / p95 / max, failed
steps, and the real-time targets (zero collisions, paired time ratio within 2 %, solve median <= 2 ms and
p95 <= 5 ms, control step p95 <= 10 ms and max <= 20 ms), with each back end's build seconds.
``--compile`` builds every back end's problem functions and each episode's GP-dPHS forecast as C
(:attr:`mpc_demo.PlannerConfig.jit`, :attr:`mpc_demo.ClosedLoopConfig.compile_forecast`); the builds are
reported apart from the control steps.

Run: ``.venv/bin/python benchmarks/closed_loop.py [--episodes 100] [--recording-episodes 20]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from mpc_demo import (  # noqa: E402
    PLANNERS,
    SOLVERS,
    ClosedLoopConfig,
    MPCPlanner,
    PlannerConfig,
    ScenarioConfig,
    details,
    nominal_branch,
    recording_episode,
    recording_windows,
    run_episode,
    simulated_episode,
    stick_episode,
    summarise,
)
from mpc_demo._cli import format_band, format_switch, format_table  # noqa: E402
from mpc_demo._plots import plot_episode  # noqa: E402
from piml_casadi.files import atomic_write_text  # noqa: E402
from piml_casadi.nominal import load_monitor, load_nominal  # noqa: E402
from piml_casadi.plots import save_figure  # noqa: E402
from piml_casadi.recordings import shared_data_dir  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
RECORDINGS = ("rightdown.mat", "leftdown.mat")


def _ratio(p: dict, name: str, ref: str = "oracle") -> float | None:
    """Median time to goal of ``name`` over ``ref``'s (None if either reached no goal)."""
    if name in p and ref in p and p[name]["time_to_goal_s"] and p[ref]["time_to_goal_s"]:
        return p[name]["time_to_goal_s"] / p[ref]["time_to_goal_s"]
    return None


def _pnp_targets(summary: dict, extra: dict, stick: bool, switch_delta: float) -> dict:
    p = summary["planners"].get("pnp")
    if p is None:
        return {}
    ratio = _ratio(summary["planners"], "pnp")
    out = {"pnp_zero_collisions": p["collisions"] == 0, "pnp_time_to_goal_over_oracle": ratio}
    if stick:
        out["pnp_switch_rate_le_switch_delta"] = p["switched"] <= switch_delta * summary["episodes"]
        out["pnp_time_to_goal_within_5pct"] = ratio is not None and ratio <= 1.05
        return out
    frames = [sw["switch_frame"] for sw in extra["switch"] if sw is not None and sw["switched"]]
    out["pnp_switched_every_episode"] = p["switched"] == summary["episodes"]
    out["pnp_switch_frame_max"] = max(frames) if frames else None
    out["pnp_switch_within_20_frames"] = bool(frames) and max(frames) <= 20
    lat = p["switch_latency_s_median"]
    out["pnp_switch_latency_median_le_2s"] = lat is not None and lat <= 2.0
    out["pnp_time_to_goal_within_15pct"] = ratio is not None and ratio <= 1.15
    return out


def _targets(summary: dict, paired: dict | None = None) -> dict:
    p = summary["planners"]
    out = {}
    for name in ("gp-dphs", "oracle"):
        if name in p:
            out[f"{name}_zero_collisions"] = p[name]["collisions"] == 0
    if "gp-dphs" in p and "oracle" in p and p["gp-dphs"]["time_to_goal_s"] and p["oracle"]["time_to_goal_s"]:
        ratio = p["gp-dphs"]["time_to_goal_s"] / p["oracle"]["time_to_goal_s"]
        out["gp_dphs_time_to_goal_over_oracle"] = ratio
        out["gp_dphs_time_to_goal_within_15pct"] = ratio <= 1.15
    if "gp-dphs" in p:
        out["gp_dphs_solve_median_le_20ms"] = p["gp-dphs"]["solve_ms_median"] <= 20.0
        out["gp_dphs_solve_p95_le_50ms"] = p["gp-dphs"]["solve_ms_p95"] <= 50.0
        band = p["gp-dphs"].get("band")
        if band:
            out["band_forecast_miss_le_0.07"] = band["forecast_miss_rate"] <= 0.07
            out["band_entry_miss_le_0.05"] = band["entry_miss_rate"] <= 0.05
            if band["kappa_offline_median"] is not None:
                out["kappa_offline_median_le_4"] = band["kappa_offline_median"] <= 4.0
    if paired:
        out["gp_dphs_paired_time_ratio_median_le_1.05"] = paired["ratio_median"] <= 1.05
    return out


def _paired_time(details: dict, name: str = "gp-dphs", ref: str = "oracle") -> dict | None:
    """Per-window ratio of a planner's time to goal to the oracle's, over the windows both reached.

    Not a target (the target compares the medians over each planner's own reached flights, as the table
    does); it separates "slower in every window" from "a period late in a few windows".
    """
    if name not in details or ref not in details:
        return None
    return _paired(details[name]["per_episode"]["time_to_goal_s"], details[ref]["per_episode"]["time_to_goal_s"])


def _paired(a: list, b: list) -> dict | None:
    """Ratios ``a / b`` of two per-episode lists of times to goal over the episodes both reached."""
    r = np.array([x / y for x, y in zip(a, b) if x is not None and y is not None])
    if r.size == 0:
        return None
    return {"windows": int(r.size), "ratio_median": float(np.median(r)), "ratio_mean": float(np.mean(r)),
            "ratio_max": float(r.max()), "windows_over_1.15": int((r > 1.15).sum())}


def _run(episodes: list, scenario, cfgs: dict, planners: dict, lstm, monitor, nominal, bar) -> dict:
    """Each episode flown with every back end (``cfgs``/``planners`` per solver), one GP-dPHS fit shared."""
    results: dict = {solver: [] for solver in cfgs}
    for make in episodes:
        ep, shared = make(), {}
        for solver, cfg in cfgs.items():
            results[solver].append(run_episode(ep, scenario, cfg, planner=planners[solver], lstm_model=lstm,
                                               monitor=monitor, nominal=nominal, progress=lambda _n: bar.update(1),
                                               shared=shared))
    return results


def _solver_comparison(per_solver: dict, reference: str, built: dict, name: str = "gp-dphs") -> dict:
    """Each back end against ``reference`` for planner ``name``: the targets of the real-time planner, and the
    seconds each back end's build took (``built``: the planners by back end) and the GP-dPHS forecast's C
    build per episode."""
    out = {}
    ref = per_solver[reference]
    for solver, block in per_solver.items():
        p = block["summary"]["planners"].get(name)
        if p is None:
            continue
        paired = _paired(block["details"][name]["per_episode"]["time_to_goal_s"],
                         ref["details"][name]["per_episode"]["time_to_goal_s"])
        r = ref["summary"]["planners"][name]
        row = {k: p[k] for k in ("collisions", "time_to_goal_s", "solve_ms_median", "solve_ms_p95", "solve_ms_max",
                                 "step_ms_median", "step_ms_p95", "step_ms_max", "failed_solves")}
        row["reached"] = block["details"][name]["reached"]
        row["planner_build_s"] = built[solver].build_s
        row["forecast_build_s_median"] = block["summary"]["forecast_build_s_median"]
        row["time_to_goal_paired"] = paired
        row["solve_median_over_reference"] = (p["solve_ms_median"] / r["solve_ms_median"]
                                              if p["solve_ms_median"] and r["solve_ms_median"] else None)
        row["targets"] = {
            "zero_collisions": p["collisions"] == 0,
            "paired_time_ratio_median_within_2pct": bool(paired and abs(paired["ratio_median"] - 1.0) <= 0.02),
            "solve_median_le_2ms": bool(p["solve_ms_median"] is not None and p["solve_ms_median"] <= 2.0),
            "solve_p95_le_5ms": bool(p["solve_ms_p95"] is not None and p["solve_ms_p95"] <= 5.0),
            "step_p95_le_10ms": bool(p["step_ms_p95"] is not None and p["step_ms_p95"] <= 10.0),
            "step_max_le_20ms": bool(p["step_ms_max"] is not None and p["step_ms_max"] <= 20.0),
        }
        out[solver] = row
    return out


def format_solvers(comparison: dict) -> str:
    """The back ends side by side: a fixed-width table."""
    def f(v: float | None, spec: str = ".1f") -> str:
        return "-" if v is None else format(v, spec)

    head = (f"{'solver':8s} {'coll':>4s} {'reached':>7s} {'t goal':>6s} {'paired':>6s} {'solve med/p95/max [ms]':>22s} "
            f"{'step med/p95/max [ms]':>22s} {'failed':>6s} {'solve/ref':>9s} {'build s':>7s}")
    lines = [head, "-" * len(head)]
    for sv, r in comparison.items():
        paired = r["time_to_goal_paired"]
        lines.append(
            f"{sv:8s} {r['collisions']:>4d} {r['reached']:>7} {f(r['time_to_goal_s'], '.3f'):>6s} "
            f"{f(paired['ratio_median'] if paired else None, '.3f'):>6s} "
            f"{f(r['solve_ms_median']) + ' / ' + f(r['solve_ms_p95']) + ' / ' + f(r['solve_ms_max']):>22s} "
            f"{f(r['step_ms_median']) + ' / ' + f(r['step_ms_p95']) + ' / ' + f(r['step_ms_max']):>22s} "
            f"{r['failed_solves']:>6d} {f(r['solve_median_over_reference'], '.2f'):>9s} {f(r['planner_build_s']):>7s}")
    return "\n".join(lines)


def _figure(blocks: dict, path: Path) -> None:
    names = list(next(iter(blocks.values()))["summary"]["planners"])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    width = 0.8 / len(blocks)
    for b, (source, block) in enumerate(blocks.items()):
        s = block["summary"]
        x = np.arange(len(names)) + b * width
        coll = [s["planners"][n]["collisions"] / s["episodes"] if n in s["planners"] else np.nan for n in names]
        axes[0].bar(x, coll, width, label=source)
        axes[1].bar(x, [1e3 * s["planners"][n]["min_clearance_m"] if n in s["planners"] else np.nan for n in names],
                    width, label=source)
        ms = {k: [np.nan if s["planners"].get(n, {}).get(k) is None else s["planners"][n][k] for n in names]
              for k in ("solve_ms_median", "solve_ms_p95")}
        axes[2].bar(x, ms["solve_ms_median"], width, label=f"{source} median")
        axes[2].scatter(x, ms["solve_ms_p95"], marker="_", s=200, color="k")
    for ax, title in zip(axes, ("collision rate", "min clearance [mm]", "solve time [ms] (median bar, p95 tick)")):
        ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names, rotation=20)
        ax.set_title(title)
        ax.legend(fontsize=7)
    axes[1].axhline(0, color="k", lw=0.8)
    axes[2].axhline(20, color="tab:red", ls="--", lw=0.8)
    axes[2].axhline(50, color="tab:red", ls=":", lw=0.8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100, help="simulated episodes (default 100; 0: recordings only)")
    ap.add_argument("--recording-episodes", type=int, default=20, help="episodes per shared recording (default 20)")
    ap.add_argument("--stick-episodes", type=int, default=100, help="episodes past the nominal model's stick (default 100)")
    ap.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--planners", default=",".join(PLANNERS), help="comma-separated planners (default all)")
    ap.add_argument("--solvers", default=PlannerConfig().solver,
                    help="comma-separated planner back ends (ipopt, fatrop, sqp-rti), each flying the same episodes "
                         f"and forecasts; the first is the reference (default {PlannerConfig().solver})")
    ap.add_argument("--compile", action="store_true",
                    help="every back end's problem functions and each episode's GP-dPHS forecast as compiled C "
                         "(PlannerConfig.jit, ClosedLoopConfig.compile_forecast); the builds' seconds are reported "
                         "apart from the steps")
    ap.add_argument("--out", type=Path, default=RESULTS / "closed_loop.json", help="JSON output")
    args = ap.parse_args(argv)
    planners = tuple(p for p in args.planners.split(",") if p)
    solvers = tuple(s for s in args.solvers.split(",") if s)
    bad = [s for s in solvers if s not in SOLVERS]
    if bad or not solvers:
        print(f"error: unknown solvers {bad}; choose from {', '.join(SOLVERS)}", file=sys.stderr)
        return 1
    scenario = ScenarioConfig()
    stick_scenario = ScenarioConfig(obstacle="stick")
    cfg = ClosedLoopConfig(planners=planners, planner=PlannerConfig(horizon=20, jit=args.compile),
                           compile_forecast=args.compile)
    # GP-dPHS models a string fixed at both ends: its planners are not flown past the stick.
    stick_planners = tuple(p for p in planners if p not in ("gp-dphs", "gp-dphs-mean"))
    stick_cfg = ClosedLoopConfig(planners=stick_planners, planner=cfg.planner, compile_forecast=args.compile)
    cfgs = {sv: dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, solver=sv)) for sv in solvers}
    stick_cfgs = {sv: dataclasses.replace(stick_cfg, planner=c.planner) for sv, c in cfgs.items()}
    built = {sv: MPCPlanner(scenario, c.planner) for sv, c in cfgs.items()}  # each back end built once
    planner = built[solvers[0]]
    lstm = load_nominal() if "nominal-lstm" in planners or "pnp" in planners else None
    monitor = load_monitor()
    nominal = nominal_branch(planner.z_nodes, cfg.planner, delta=cfg.delta, model=lstm) if "pnp" in planners else None
    horizon_s = cfg.planner.horizon * cfg.planner.dt

    sources: dict[str, list] = {}
    if args.episodes > 0:  # 0: the recordings alone
        sources["simulated"] = [
            (lambda s=s: simulated_episode(s, t_run=cfg.t_run, horizon_s=horizon_s))
            for s in range(args.seed, args.seed + args.episodes)
        ]
    data = shared_data_dir()
    skipped = []
    for name in RECORDINGS:
        if args.recording_episodes <= 0:
            break
        path = data / name if data else None
        if path is None or not path.is_file():
            skipped.append(str(path or name))
            print(f"skipping recording {path or name}: not found (set PIML_SHARED_DIR)", file=sys.stderr)
            continue
        rec = recording_windows(path)
        sources[name] = [
            (lambda s=s, rec=rec: recording_episode(rec, s, t_run=cfg.t_run, horizon_s=horizon_s))
            for s in range(args.seed, args.seed + args.recording_episodes)
        ]
    if args.stick_episodes > 0 and stick_planners:
        sources["stick"] = [(lambda s=s: stick_episode(s, t_run=cfg.t_run, horizon_s=horizon_s))
                            for s in range(args.seed, args.seed + args.stick_episodes)]
    if not sources:
        print("error: nothing to run; give --episodes, --recording-episodes or --stick-episodes above 0 (and the "
              "shared recordings)", file=sys.stderr)
        return 1
    total = len(solvers) * sum(len(v) * len(stick_planners if k == "stick" else planners) for k, v in sources.items())
    bar = tqdm(total=total, desc="episodes x planners", unit="flight", file=sys.stderr)
    blocks = {}
    t0 = time.time()
    first = None
    stick_built = ({sv: MPCPlanner(stick_scenario, c.planner) for sv, c in stick_cfgs.items()}
                   if "stick" in sources else None)
    for source, eps in sources.items():
        stick = source == "stick"
        names = stick_planners if stick else planners
        by_solver = _run(eps, stick_scenario if stick else scenario, stick_cfgs if stick else cfgs,
                         stick_built if stick else built, lstm, monitor, nominal, bar)
        per_solver = {}
        for sv, results in by_solver.items():
            summary = summarise(results, names)
            extra = details(results, names)
            paired = _paired_time(extra)
            targets = {**_targets(summary, paired), **_pnp_targets(summary, extra, stick, monitor.config.switch_delta)}
            per_solver[sv] = {"summary": summary, "details": extra, "targets": targets,
                              "time_to_goal_paired": paired, "pnp_time_to_goal_paired": _paired_time(extra, "pnp")}
        results = by_solver[solvers[0]]
        if first is None:
            first = (results[0], stick_scenario if stick else scenario)
        # The reference back end's block at the top, as a single-solver run writes it.
        blocks[source] = dict(per_solver[solvers[0]])
        summary = blocks[source]["summary"]
        if len(solvers) > 1:
            blocks[source]["solvers"] = per_solver
            blocks[source]["solver_comparison"] = _solver_comparison(per_solver, solvers[0],
                                                                     stick_built if stick else built)
            for sv in solvers[1:]:
                print(f"\n== {source}, solver {sv} ==")
                print(format_table(per_solver[sv]["summary"], per_solver[sv]["details"]))
            print(f"\n== {source}: back ends against {solvers[0]} (gp-dphs) ==")
            print(format_solvers(blocks[source]["solver_comparison"]))
        print(f"\n== {source}{', solver ' + solvers[0] if len(solvers) > 1 else ''} ==")
        print(format_table(summary, blocks[source]["details"]))
        for name in ("gp-dphs", "pnp"):
            band = blocks[source]["details"].get(name, {}).get("band")
            if band:
                print(format_band(band, cfg.delta, name))
        if "pnp" in summary["planners"]:
            print(format_switch(summary["planners"]["pnp"], summary["episodes"]))
        print("targets:", json.dumps(blocks[source]["targets"]))
        if blocks[source]["time_to_goal_paired"]:
            print("gp-dphs / oracle time to goal per window (both reached):",
                  json.dumps(blocks[source]["time_to_goal_paired"]))
    bar.close()
    out = {
        "command": "python benchmarks/closed_loop.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "wall_s": time.time() - t0,
        "machine": {"cpus": os.cpu_count(), "load_avg_at_end": os.getloadavg(), "python": platform.python_version()},
        "scenario": {"robot_radius_m": scenario.robot.radius, "v_max": scenario.robot.v_max,
                     "a_max": scenario.robot.a_max, "box_lower": scenario.box_lower, "box_upper": scenario.box_upper,
                     "start": scenario.start, "goal": scenario.goal},
        "planner": {"horizon": cfg.planner.horizon, "dt": cfg.planner.dt, "grid": cfg.planner.grid,
                    "subdivide": cfg.planner.subdivide, "compiled": args.compile},
        "planner_build_s": {sv: p.build_s for sv, p in built.items()},
        "solvers": list(solvers),
        "skipped_recordings": skipped,
        "sources": blocks,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    png = args.out.with_suffix(".png")
    _figure(blocks, png)
    ep_png = args.out.with_name(args.out.stem + "_episode.png")
    plot_episode(*first, ep_png)
    print(f"\nwrote {args.out}, {png}, {ep_png} in {out['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
