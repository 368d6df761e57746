"""OOD detection benchmark of the nominal LSTM's conformal monitor, for the camera the model is built for.

Run: ``.venv/bin/python benchmarks/ood_detection.py`` (about 10 minutes on one core, most of it simulating
the 50 strings of the MPC demo).

1. In distribution: ``--trajectories`` fresh stick trajectories (``stick_dataset(seed=--seed)``, seeds
   disjoint from training/validation/calibration/test, which use base seeds 0..3), as long as the
   calibration trajectories (the switch's calibrated horizon), observed with white noise of 0, 0.5 mm and
   the camera's noise recorded in the model's metadata, monitored from their first frame. Per noise: the
   number of streams whose persistent decision switched, with a one-sided 95% Clopper-Pearson upper bound
   (target: consistent with switch_delta = 0.01, i.e. a one-sided binomial test at p = switch_delta does
   not reject at the 1% level). At the camera's noise, per delta in {0.01, 0.05, 0.1}: the per-window
   false-alarm rate pooled over all windows (target <= delta + 0.02).
2. Out of distribution, monitored from the first frame of each stream: the MPC demo's simulated strings
   (``mpc_demo._scenario.simulated_episode(seed).observed``, 1 mm noise, seeds 0..``--strings``-1), the
   string of ``simulate_string(duration=2)``, and windows of ``--window`` frames of both shared recordings
   starting every ``--stride`` frames from frame 102 (imported with ``ends="fit"`` at the import's
   default points). Target: declared OOD
   within 20 frames of the first frame of the stream (counted in the stream's frames) in every case, at
   the monitor's default delta 0.05; the delay's distribution is reported per source.

Writes ``benchmarks/results/ood_detection.json`` and ``benchmarks/results/ood_detection.png`` and prints
a table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.stats import beta, binom
from tqdm.auto import tqdm

from piml_casadi.conformal import MonitorConfig, MonitorResult
from piml_casadi.files import atomic_write_text
from piml_casadi.nominal import load_monitor
from piml_casadi.plots import save_figure
from piml_casadi.recordings import import_points, shared_data_dir
from piml_casadi.sim import simulate_string, stick_dataset

ROOT = Path(__file__).resolve().parents[1]
DELTAS = (0.01, 0.05, 0.1)
START = 102
MAX_LATENCY = 20


def _delay(field, res: MonitorResult) -> int | None:
    """Frames of the stream from its first frame to the declaration (None: never declared)."""
    if res.first_ood_frame is None:
        return None
    return int(np.searchsorted(field.frame_numbers, res.first_ood_frame))


def _delay_summary(name: str, delays: list[int | None], starts: list[int]) -> dict:
    d = np.array([np.inf if x is None else x for x in delays], dtype=float)
    late = [int(s) for s, x in zip(starts, d) if x > MAX_LATENCY]
    values, counts = np.unique(d[np.isfinite(d)], return_counts=True)
    return {
        "name": name,
        "streams": int(d.size),
        "never_declared": int(np.sum(~np.isfinite(d))),
        "delay_min": float(d.min()),
        "delay_median": float(np.median(d)),
        "delay_max": float(d.max()),
        "delay_histogram": {str(int(v)): int(c) for v, c in zip(values, counts)},
        "late": int(len(late)),
        "late_starts": late,
        "pass": not late,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trajectories", type=int, default=200, help="fresh in-distribution stick trajectories")
    parser.add_argument("--seed", type=int, default=1000, help="base seed of the fresh trajectories")
    parser.add_argument("--strings", type=int, default=50, help="simulated strings of the MPC demo (seeds 0..N-1)")
    parser.add_argument("--window", type=int, default=80, help="frames of each recording window")
    parser.add_argument("--stride", type=int, default=25, help="frames between recording window starts")
    parser.add_argument("--model", default=None, help="model directory (default: shipped)")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="output directory")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    base = load_monitor(args.model, config=MonitorConfig(delta=0.05))
    monitors = {d: base.with_delta(d) for d in DELTAS}
    meta = base.predictor.meta
    camera = float(meta["training"].get("camera_noise_m", 0.0))
    duration = float(meta["calibration"].get("stick_config", meta["training"]["stick_config"])["duration"])
    sd = base.config.switch_delta

    # ---- in distribution
    id_rows, far_rows, curves = [], [], {}
    for noise in sorted({0.0, 0.0005, camera}):
        fresh = stick_dataset(n_trajectories=args.trajectories, seed=args.seed, duration=duration, noise_std=noise)
        scored = [base.score(f) for f in tqdm(fresh, desc=f"stick, noise {noise * 1e3:g} mm", unit="traj")]
        res = [base.decide(*s) for s in scored]
        n = int(sum(r.declared_ood for r in res))
        id_rows.append({
            "noise_std_m": noise, "streams": len(res), "checks_per_stream": int(scored[0][0].size),
            "false_switches": n, "false_switch_rate": n / len(res),
            "upper_95": float(beta.ppf(0.95, n + 1, len(res) - n)) if n < len(res) else 1.0,
            "p_value_at_switch_delta": float(binom.sf(n - 1, len(res), sd)),
            "switch_delta": sd, "pass": bool(binom.sf(n - 1, len(res), sd) > 0.01),
        })
        if noise == camera:
            curves[f"stick, {noise * 1e3:g} mm noise (in distribution)"] = (scored[0], base.decide(*scored[0]))
            for d, mon in monitors.items():
                flags = np.concatenate([mon.decide(*s).flags for s in scored])
                far_rows.append({"delta": d, "threshold": mon.threshold, "windows": int(flags.size),
                                 "false_alarm_rate": float(flags.mean()), "target": d + 0.02,
                                 "pass": bool(flags.mean() <= d + 0.02)})

    # ---- out of distribution
    from mpc_demo._scenario import simulated_episode

    ood_rows = []
    strings = [simulated_episode(s).observed for s in tqdm(range(args.strings), desc="MPC demo strings", unit="sim")]
    ood_rows.append(_delay_summary("MPC demo string (1 mm)", [_delay(f, base.run(f)) for f in strings],
                                   list(range(args.strings))))
    curves["MPC demo string, seed 0"] = (base.score(strings[0]), base.run(strings[0]))
    string = simulate_string(duration=2.0, seed=0).field
    ood_rows.append(_delay_summary("simulate_string(duration=2)", [_delay(string, base.run(string))], [0]))
    data = shared_data_dir()
    for name in ("rightdown", "leftdown"):
        path = data / f"{name}.mat" if data else None
        if path is None or not path.is_file():
            ood_rows.append({"name": name, "skipped": f"{path or name + '.mat'} not found (set PIML_SHARED_DIR)"})
            continue
        n_frames = import_points(path).n_frames
        starts = list(range(START, n_frames - args.window + 1, args.stride))
        delays = []
        for st in tqdm(starts, desc=name, unit="window"):
            # the import's default points: at 100 the points near the clamps are masked in every frame
            f = import_points(path, frames=(st, st + args.window), ends="fit")
            delays.append(_delay(f, base.run(f)))
            if st == START:
                curves[f"{name} from frame {START}"] = (base.score(f), base.run(f))
        ood_rows.append(_delay_summary(name, delays, starts))
    seconds = time.perf_counter() - t0

    # ---- report
    print(f"Camera noise of the model {camera * 1e3:g} mm; calibration K = {base.calibration.size}, run length "
          f"{base.config.run_length}, switch_delta {sd}, horizon {base.switch.horizon} checks")
    print(f"{'stick noise':>11} {'streams':>7} {'false switches':>14} {'95% upper':>9} {'p at sd':>8}  pass")
    for r in id_rows:
        print(f"{r['noise_std_m'] * 1e3:>8g} mm {r['streams']:>7d} {r['false_switches']:>14d} {r['upper_95']:>9.4f} "
              f"{r['p_value_at_switch_delta']:>8.3f}  {r['pass']}")
    print(f"{'delta':>6} {'threshold':>10} {'windows':>8} {'FAR':>7} {'target':>7}  pass")
    for r in far_rows:
        print(f"{r['delta']:>6g} {r['threshold']:>10.3g} {r['windows']:>8d} {r['false_alarm_rate']:>7.4f} "
              f"{r['target']:>7.3f}  {r['pass']}")
    print(f"\nOut of distribution (declared within {MAX_LATENCY} frames of the stream's first frame, delta 0.05)")
    print(f"{'input':<28} {'streams':>7} {'min':>5} {'median':>6} {'max':>5} {'late':>5}  pass")
    for r in ood_rows:
        if "skipped" in r:
            print(f"{r['name']:<28} skipped: {r['skipped']}")
            continue
        print(f"{r['name']:<28} {r['streams']:>7d} {r['delay_min']:>5g} {r['delay_median']:>6g} {r['delay_max']:>5g} "
              f"{r['late']:>5d}  {r['pass']}")
    print(f"\ntotal {seconds:.1f} s")

    result = {
        "benchmark": "ood_detection",
        "command": "python benchmarks/ood_detection.py" + (f" --trajectories {args.trajectories}" if args.trajectories != 200 else ""),
        "model_sha256": meta["weights"]["sha256"],
        "camera_noise_m": camera,
        "calibration_size": base.calibration.size,
        "switch": {"run_length": base.config.run_length, "switch_delta": sd,
                   "horizon_checks": base.switch.horizon, "switch_threshold": base.switch.threshold},
        "in_distribution": id_rows,
        "false_alarms_at_camera_noise": far_rows,
        "out_of_distribution": ood_rows,
        "seconds": round(seconds, 1),
        "all_pass": all(r["pass"] for r in id_rows + far_rows) and all(r.get("pass", False) for r in ood_rows),
    }
    jpath = atomic_write_text(out / "ood_detection.json", json.dumps(result, indent=2, default=float) + "\n")
    _plot(curves, base, out / "ood_detection.png")
    print(f"wrote {jpath} and {out / 'ood_detection.png'}")


def _plot(curves: dict, mon, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(curves), 1, figsize=(8, 2.4 * len(curves)), sharey=True)
    for ax, (name, ((scores, _s, ends), res)) in zip(np.atleast_1d(axes), curves.items()):
        ax.semilogy(ends, scores, ".", ms=2, label="window score")
        ax.axhline(mon.threshold, color="tab:orange", ls="--", label="threshold (delta 0.05)")
        ax.axhline(mon.decision_level, color="tab:red", ls=":", label="switch level")
        if res.first_ood_frame is not None:
            ax.axvline(res.first_ood_frame, color="tab:red", lw=1, label=f"OOD at frame {res.first_ood_frame}")
        ax.set_title(name, fontsize=9)
        ax.legend(fontsize=7, loc="best")
    np.atleast_1d(axes)[-1].set_xlabel("frame (last observed frame of the window)")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


if __name__ == "__main__":
    main()
