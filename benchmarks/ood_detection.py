"""OOD detection benchmark of the nominal LSTM's conformal monitor.

Run: ``.venv/bin/python benchmarks/ood_detection.py`` (about 1-2 minutes on one core).

1. In distribution: ``--trajectories`` fresh stick trajectories (``stick_dataset(seed=--seed)``, seeds
   disjoint from training/validation/calibration/test, which use base seeds 0..3), monitored from their
   first frame. Per delta in {0.01, 0.05, 0.1}: the per-window false-alarm rate pooled over all windows
   (target <= delta + 0.02) and the fraction of streams whose persistent decision switched (bound:
   switch_delta = 0.01 within the calibrated horizon of 439 checks).
2. Out of distribution: both shared spring recordings monitored from frame 102 (the paper's window
   start), and a simulated string (``simulate_string(duration=2)``) from its frame 0. Target: the
   persistent decision declares OOD within 20 frames of the start and stays there (the decision latches;
   also reported: the fraction of later scored windows that are flagged).

Writes ``benchmarks/results/ood_detection.json`` and ``benchmarks/results/ood_detection.png`` and prints
a table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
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


def _ood_entry(name: str, res: MonitorResult, start_frame: int) -> dict:
    latency = None if res.first_ood_frame is None else int(res.first_ood_frame - start_frame)
    after = res.window_end_frames > (res.first_ood_frame if res.first_ood_frame is not None else np.inf)
    scored = after & ~np.isnan(res.scores)
    return {
        "name": name,
        "start_frame": start_frame,
        "windows": res.n_windows,
        "first_ood_frame": res.first_ood_frame,
        "latency_frames": latency,
        "stays_ood": bool(res.declared_ood and res.ood[np.argmax(res.ood):].all()),
        "flagged_after_switch": float(res.flags[scored].mean()) if scored.any() else None,
        "median_score": float(np.nanmedian(res.scores)),
        "pass": bool(latency is not None and latency <= MAX_LATENCY and res.ood[-1]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trajectories", type=int, default=200, help="fresh in-distribution stick trajectories")
    parser.add_argument("--seed", type=int, default=1000, help="base seed of the fresh trajectories")
    parser.add_argument("--model", default=None, help="model directory (default: shipped)")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="output directory")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    base = load_monitor(args.model, config=MonitorConfig(delta=0.05))
    monitors = {d: base.with_delta(d) for d in DELTAS}

    # ---- in distribution
    fresh = stick_dataset(n_trajectories=args.trajectories, seed=args.seed)
    scored = [base.score(f) for f in tqdm(fresh, desc="score fresh stick trajectories", unit="traj")]
    id_rows = []
    for d, mon in monitors.items():
        res = [mon.decide(*s) for s in scored]
        flags = np.concatenate([r.flags for r in res])
        id_rows.append(
            {
                "delta": d,
                "threshold": mon.threshold,
                "windows": int(flags.size),
                "false_alarm_rate": float(flags.mean()),
                "target": d + 0.02,
                "streams": len(res),
                "false_switch_rate": float(np.mean([r.declared_ood for r in res])),
                "switch_delta": mon.config.switch_delta,
                "pass": bool(flags.mean() <= d + 0.02),
            }
        )

    # ---- out of distribution
    ood_rows, curves = [], {}
    data = shared_data_dir()
    for name in ("rightdown", "leftdown"):
        path = data / f"{name}.mat" if data else None
        if path is None or not path.is_file():
            ood_rows.append({"name": name, "skipped": f"{path or name + '.mat'} not found (set PIML_SHARED_DIR)"})
            continue
        field = import_points(path, frames=(START, None), n_points=base.predictor.n_points)
        sc = base.score(field)
        for d, mon in monitors.items():
            ood_rows.append(dict(_ood_entry(name, mon.decide(*sc), START), delta=d))
        curves[name] = (sc, base.decide(*sc))
    string = simulate_string(duration=2.0, seed=0).field
    sc = base.score(string)
    for d, mon in monitors.items():
        ood_rows.append(dict(_ood_entry("simulated string", mon.decide(*sc), 0), delta=d))
    curves["simulated string"] = (sc, base.decide(*sc))
    curves["stick (in distribution)"] = (scored[0], base.decide(*scored[0]))
    seconds = time.perf_counter() - t0

    # ---- report
    print(f"In distribution: {args.trajectories} fresh stick trajectories (seed {args.seed}), calibration K = "
          f"{base.calibration.size}, run length {base.config.run_length}, switch_delta {base.config.switch_delta}")
    print(f"{'delta':>6} {'threshold':>10} {'windows':>8} {'FAR':>7} {'target':>7} {'false switch':>12}  pass")
    for r in id_rows:
        print(f"{r['delta']:>6g} {r['threshold']:>10.3g} {r['windows']:>8d} {r['false_alarm_rate']:>7.4f} "
              f"{r['target']:>7.3f} {r['false_switch_rate']:>12.3f}  {r['pass']}")
    print(f"\nOut of distribution (declare within {MAX_LATENCY} frames of the start and stay OOD)")
    print(f"{'input':<18} {'delta':>6} {'start':>6} {'first OOD':>9} {'latency':>7} {'stays':>6} {'flagged after':>13}  pass")
    for r in ood_rows:
        if "skipped" in r:
            print(f"{r['name']:<18} skipped: {r['skipped']}")
            continue
        fa = "-" if r["flagged_after_switch"] is None else f"{r['flagged_after_switch']:.3f}"
        print(f"{r['name']:<18} {r['delta']:>6g} {r['start_frame']:>6d} {str(r['first_ood_frame']):>9} "
              f"{str(r['latency_frames']):>7} {str(r['stays_ood']):>6} {fa:>13}  {r['pass']}")
    print(f"\ntotal {seconds:.1f} s")

    result = {
        "benchmark": "ood_detection",
        "command": "python benchmarks/ood_detection.py" + (f" --trajectories {args.trajectories}" if args.trajectories != 200 else ""),
        "model_sha256": base.predictor.meta["weights"]["sha256"],
        "calibration_size": base.calibration.size,
        "switch": {"run_length": base.config.run_length, "switch_delta": base.config.switch_delta,
                   "horizon_checks": base.switch.horizon, "switch_threshold": base.switch.threshold},
        "in_distribution": id_rows,
        "out_of_distribution": ood_rows,
        "seconds": round(seconds, 1),
        "all_pass": all(r["pass"] for r in id_rows) and all(r.get("pass", False) for r in ood_rows),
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
