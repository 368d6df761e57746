"""Closed-loop benchmark of the MPC demo: every planner in the same seeded episodes.

Simulated nonlinear string (``--episodes``, default 100) and replays of each shared recording
(``--recording-episodes`` per recording, default 20; skipped with a message when the shared folder is
absent). Prints a table per source, writes ``benchmarks/results/closed_loop.json`` and
``benchmarks/results/closed_loop.png`` (collisions, clearances, solve times) plus the figure of the first
episode run (simulated unless ``--episodes 0``), and checks the targets:

- zero collisions for ``gp-dphs`` and ``oracle``;
- ``gp-dphs`` median time to goal within 15 % of the oracle's, and window by window (the GP-dPHS/oracle
  ratio over the windows both reached, ``time_to_goal_paired``) a median ratio <= 1.05;
- MPC solve time median <= 20 ms and 95th percentile <= 50 ms (20-step horizon);
- the GP-dPHS band as flown (``planners["gp-dphs"]["band"]``): the truth outside it anywhere in the
  horizon in at most 7 % of the forecasts and at most 5 % of single entries for delta = 0.05, and the
  offline split-conformal kappa (before any online update) at most 4 in the median over the episodes.

Run: ``.venv/bin/python benchmarks/closed_loop.py [--episodes 100] [--recording-episodes 20]``.
"""

from __future__ import annotations

import argparse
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
    ClosedLoopConfig,
    MPCPlanner,
    PlannerConfig,
    ScenarioConfig,
    details,
    recording_episode,
    recording_windows,
    run_episode,
    simulated_episode,
    summarise,
)
from mpc_demo._cli import format_band, format_table  # noqa: E402
from mpc_demo._plots import plot_episode  # noqa: E402
from piml_casadi.files import atomic_write_text  # noqa: E402
from piml_casadi.nominal import load_monitor, load_nominal  # noqa: E402
from piml_casadi.plots import save_figure  # noqa: E402
from piml_casadi.recordings import shared_data_dir  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
RECORDINGS = ("rightdown.mat", "leftdown.mat")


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
    a = details[name]["per_episode"]["time_to_goal_s"]
    b = details[ref]["per_episode"]["time_to_goal_s"]
    r = np.array([x / y for x, y in zip(a, b) if x is not None and y is not None])
    if r.size == 0:
        return None
    return {"windows": int(r.size), "ratio_median": float(np.median(r)), "ratio_mean": float(np.mean(r)),
            "ratio_max": float(r.max()), "windows_over_1.15": int((r > 1.15).sum())}


def _run(source: str, episodes: list, scenario, cfg, planner, lstm, monitor, bar) -> list:
    results = []
    for ep in episodes:
        results.append(run_episode(ep(), scenario, cfg, planner=planner, lstm_model=lstm, monitor=monitor,
                                   progress=lambda _n: bar.update(1)))
    return results


def _figure(blocks: dict, path: Path) -> None:
    names = list(next(iter(blocks.values()))["summary"]["planners"])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    width = 0.8 / len(blocks)
    for b, (source, block) in enumerate(blocks.items()):
        s = block["summary"]
        x = np.arange(len(names)) + b * width
        coll = [s["planners"][n]["collisions"] / s["episodes"] for n in names]
        axes[0].bar(x, coll, width, label=source)
        axes[1].bar(x, [1e3 * s["planners"][n]["min_clearance_m"] for n in names], width, label=source)
        axes[2].bar(x, [s["planners"][n]["solve_ms_median"] for n in names], width, label=f"{source} median")
        axes[2].scatter(x, [s["planners"][n]["solve_ms_p95"] for n in names], marker="_", s=200, color="k")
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
    ap.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--planners", default=",".join(PLANNERS), help="comma-separated planners (default all)")
    ap.add_argument("--out", type=Path, default=RESULTS / "closed_loop.json", help="JSON output")
    args = ap.parse_args(argv)
    planners = tuple(p for p in args.planners.split(",") if p)
    scenario = ScenarioConfig()
    cfg = ClosedLoopConfig(planners=planners, planner=PlannerConfig(horizon=20))
    planner = MPCPlanner(scenario, cfg.planner)
    lstm = load_nominal() if "nominal-lstm" in planners else None
    monitor = load_monitor()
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
    if not sources:
        print("error: nothing to run; give --episodes or --recording-episodes above 0 (and the shared recordings)",
              file=sys.stderr)
        return 1
    total = sum(len(v) for v in sources.values()) * len(planners)
    bar = tqdm(total=total, desc="episodes x planners", unit="flight", file=sys.stderr)
    blocks = {}
    t0 = time.time()
    first = None
    for source, eps in sources.items():
        results = _run(source, eps, scenario, cfg, planner, lstm, monitor, bar)
        if first is None:
            first = results[0]
        summary = summarise(results, planners)
        extra = details(results, planners)
        paired = _paired_time(extra)
        blocks[source] = {"summary": summary, "details": extra, "targets": _targets(summary, paired),
                          "time_to_goal_paired": paired}
        print(f"\n== {source} ==")
        print(format_table(summary, blocks[source]["details"]))
        band = blocks[source]["details"].get("gp-dphs", {}).get("band")
        if band:
            print(format_band(band, cfg.delta))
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
                    "subdivide": cfg.planner.subdivide},
        "skipped_recordings": skipped,
        "sources": blocks,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    png = args.out.with_suffix(".png")
    _figure(blocks, png)
    ep_png = args.out.with_name(args.out.stem + "_episode.png")
    plot_episode(first, scenario, ep_png)
    print(f"\nwrote {args.out}, {png}, {ep_png} in {out['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
