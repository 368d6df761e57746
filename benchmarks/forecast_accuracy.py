"""Forecast accuracy of GP-dPHS against its baselines on the paper's protocol.

Run: ``.venv/bin/python benchmarks/forecast_accuracy.py`` (a few minutes on 2 cores).

Cases: both shared recordings (199 frames from frame 102, the paper's window, and from frames 302 and 502,
where the swing has decayed; 20 points, frames that repeat the previous one masked) imported as
``piml-casadi evaluate`` does, with ``ends="fit"`` (the clamps where the fitted fundamental
vanishes: the spring is clamped 70 to 160 px outside the image, and the tracked ends at the border move
with it), and a simulated nonlinear string (199 frames at 226 fps, 20 points, 2 mm noise, seeds 0, 1 and 2). Two
more cases import the paper windows with the tracked ends as the fixed ends (``ends="recording"``, which
makes every fixed-end model wrong near the ends) for comparison. Each method is fitted on the first 80 %
of the frames and forecasts the remaining 20 % causally; NMSE is against the raw observations, coverage
is the fraction of test observations inside the 2-sigma predictive band.

Writes ``benchmarks/results/forecast_accuracy.json`` and one PNG per case, and prints a table with the
targets (GP-dPHS NMSE <= 0.02 and below every baseline, coverage in [0.90, 0.99], fit plus
forecast under 60 s).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from piml_casadi.evaluate import evaluate
from piml_casadi.files import atomic_write_text
from piml_casadi.forecast import ForecastConfig
from piml_casadi.plots import plot_evaluation
from piml_casadi.recordings import import_points, shared_data_dir
from piml_casadi.sim import StringConfig, simulate_string

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("gp-dphs", "gp-dphs-mean", "linear-wave", "vanilla-gp", "dmd")
BASELINES = ("linear-wave", "vanilla-gp", "dmd")


#: Windows of each shared recording: the paper's (frames 102 to 300) and two later ones, where the swing
#: has decayed (the amplitude changes, so the model is tested away from the window it was shown on).
WINDOWS = (102, 302, 502)
#: Seeds of the simulated nonlinear string.
SIM_SEEDS = (0, 1, 2)


def cases() -> dict:
    out = {}
    data = shared_data_dir()
    for name in ("rightdown", "leftdown"):
        path = data / f"{name}.mat" if data else None
        if path is not None and path.is_file():
            for first in WINDOWS:
                key = name if first == WINDOWS[0] else f"{name}-{first}"
                out[key] = import_points(path, frames=(first, first + 199), n_points=20, mask_repeated=True,
                                         ends="fit")
            out[f"{name}-recording-ends"] = import_points(path, frames=(102, 301), n_points=20,
                                                          mask_repeated=True, ends="recording")
        else:
            print(f"skipping {name}: {path or name + '.mat'} not found (set PIML_SHARED_DIR)", file=sys.stderr)
    for seed in SIM_SEEDS:
        key = "sim-string" if seed == 0 else f"sim-string-seed{seed}"
        out[key] = simulate_string(StringConfig(n_points=20, duration=199 / 226, noise_std=0.002, seed=seed)).field
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"protocol": "199 frames from 102, 302 and 502 of each recording, 20 points, train 0.8, repeated frames "
                          "masked, ends fit (and recording at 102, for comparison); simulated string seeds 0, 1, 2; "
                          "NMSE vs raw observations",
              "cases": {}}
    rows = []
    for name, field in cases().items():
        res = evaluate(field, train_frac=0.8, methods=METHODS, seed=args.seed,
                       forecast_config=ForecastConfig(samples=args.samples, seed=args.seed),
                       progress=lambda m, name=name: print(f"{name}: {m} ...", file=sys.stderr, flush=True))
        js = res.to_json()
        g = js["methods"].get("gp-dphs")
        js["targets"] = None if g is None else {
            "gp_dphs_nmse_le_0.02": g["nmse"] <= 0.02,
            "gp_dphs_beats_baselines": all(g["nmse"] < js["methods"][b]["nmse"] for b in BASELINES),
            "coverage_in_0.90_0.99": g["coverage_2sigma"] is not None and 0.90 <= g["coverage_2sigma"] <= 0.99,
            "fit_plus_forecast_lt_60s": g["fit_s"] + g["forecast_s"] < 60,
        }
        png = plot_evaluation(res, args.out / f"forecast_accuracy_{name}.png")
        js["plot"] = str(png.relative_to(ROOT)) if png.is_relative_to(ROOT) else str(png)
        report["cases"][name] = js
        for m, r in js["methods"].items():
            rows.append((name, m, r))
    print(f"\n{'case':<26}{'method':<14}{'NMSE':>8}{'cov2sd':>8}{'fit s':>7}{'fc s':>7}  details")
    for name, m, r in rows:
        cov = "-" if r["coverage_2sigma"] is None else f"{r['coverage_2sigma']:.3f}"
        det = ", ".join(f"{k}={r[k]:.4g}" if isinstance(r[k], float) else f"{k}={r[k]}"
                        for k in ("damping", "c", "tension") if k in r)
        print(f"{name:<26}{m:<14}{r['nmse']:>8.4f}{cov:>8}{r['fit_s']:>7.1f}{r['forecast_s']:>7.1f}  {det}")
    for name, js in report["cases"].items():
        if js["targets"] is not None:
            print(f"{name}: targets {js['targets']}")
    # The spread over the fixed-end cases (the recording-ends ones are a comparison, not the product's import).
    main_cases = {k: v["methods"]["gp-dphs"] for k, v in report["cases"].items()
                  if "gp-dphs" in v["methods"] and not k.endswith("recording-ends")}
    if main_cases:
        cov = [m["coverage_2sigma"] for m in main_cases.values()]
        err = [m["nmse"] for m in main_cases.values()]
        report["gp_dphs_spread"] = {"cases": len(main_cases), "coverage_2sigma_min": min(cov),
                                    "coverage_2sigma_max": max(cov), "nmse_min": min(err), "nmse_max": max(err),
                                    "coverage_in_0.90_0.99_every_case": all(0.90 <= c <= 0.99 for c in cov)}
        print("gp-dphs over the cases:", json.dumps(report["gp_dphs_spread"]))
    path = args.out / "forecast_accuracy.json"
    atomic_write_text(path, json.dumps(report, indent=2, default=float))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
