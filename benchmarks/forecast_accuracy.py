"""Forecast accuracy of GP-dPHS against its baselines: the paper's protocol, later windows, a longer horizon.

Run: ``.venv/bin/python benchmarks/forecast_accuracy.py`` (about half an hour on 2 cores; ``--quick`` runs
the paper windows and one simulator seed only).

Cases: both shared recordings, 159 training frames from frames 102 (the paper's window), 302, 502 and 702
(the swing decays, so the amplitude changes: the model is tested away from the window it was shown on),
each forecast over 40 frames (0.18 s, the paper's horizon) and over 113 frames (0.5 s); 20 points, frames
that repeat the previous one masked, imported as ``piml-casadi evaluate`` does, with ``ends="fit"`` (the
clamps where the fitted fundamental vanishes: the spring is clamped 70 to 160 px outside the image, and
the tracked ends at the border move with it). The simulated nonlinear string (20 points, 2 mm noise)
runs the same two horizons on three seeds and two release amplitudes (70 mm, the default, and 35 mm).
Two more cases import the paper windows with the tracked ends as the fixed ends (``ends="recording"``,
which makes every fixed-end model wrong near the ends) for comparison. Each method is fitted on the
training frames and forecasts the test frames causally; NMSE is against the raw observations, coverage is
the fraction of test observations inside the 2-sigma predictive band.

Targets per fixed-end case: GP-dPHS NMSE below the linear wave's and DMD's; at 40 frames <= 0.02 wherever
the linear wave reaches 0.02; 2-sigma coverage in [0.90, 0.99]; fit plus forecast <= 30 s. Per recording,
over its four windows: the same damping structure on at least three and every ``c`` within 30 % of their
median. Reported with them: the fitted model's fundamental frequency and decay rate per window
(:func:`piml_casadi.forecast.fundamental_mode`), which mean the same under either damping structure.

Writes ``benchmarks/results/forecast_accuracy.json`` and one PNG per case, and prints a table.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from piml_casadi.evaluate import evaluate
from piml_casadi.files import atomic_write_text
from piml_casadi.forecast import ForecastConfig
from piml_casadi.plots import plot_evaluation
from piml_casadi.recordings import import_points, shared_data_dir
from piml_casadi.sim import StringConfig, simulate_string

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("gp-dphs", "gp-dphs-mean", "linear-wave", "vanilla-gp", "dmd")
BASELINES = ("linear-wave", "vanilla-gp", "dmd")
#: The baselines GP-dPHS must beat on every case (the vanilla GP is no contender beyond a few frames).
RIVALS = ("linear-wave", "dmd")

#: First frames of the windows of each shared recording.
WINDOWS = (102, 302, 502, 702)
#: Training frames of every case (the paper's 80 % of 199).
TRAIN_FRAMES = 159
#: Test horizons [frames]: the paper's 0.18 s and 0.5 s.
HORIZONS = (40, 113)
#: Seeds and release amplitudes [m] of the simulated nonlinear string.
SIM_SEEDS = (0, 1, 2)
SIM_AMPLITUDES = (-0.07, -0.035)


def _key(base: str, horizon: int) -> str:
    return base if horizon == HORIZONS[0] else f"{base}-h{horizon}"


def cases(quick: bool = False) -> dict:
    """Name -> (field, horizon, group): the group names the recording whose windows are compared."""
    out = {}
    data = shared_data_dir()
    windows = WINDOWS[:1] if quick else WINDOWS
    horizons = HORIZONS[:1] if quick else HORIZONS
    for name in ("rightdown", "leftdown"):
        path = data / f"{name}.mat" if data else None
        if path is None or not path.is_file():
            print(f"skipping {name}: {path or name + '.mat'} not found (set PIML_SHARED_DIR)", file=sys.stderr)
            continue
        for first in windows:
            for h in horizons:
                field = import_points(path, frames=(first, first + TRAIN_FRAMES + h), n_points=20,
                                      mask_repeated=True, ends="fit")
                out[_key(name if first == WINDOWS[0] else f"{name}-{first}", h)] = (field, h, name)
        out[f"{name}-recording-ends"] = (import_points(path, frames=(102, 102 + TRAIN_FRAMES + HORIZONS[0]),
                                                       n_points=20, mask_repeated=True, ends="recording"),
                                         HORIZONS[0], None)
    for seed in SIM_SEEDS[:1] if quick else SIM_SEEDS:
        for amp in SIM_AMPLITUDES[:1] if quick else SIM_AMPLITUDES:
            for h in horizons:
                base = "sim-string" + ("" if seed == 0 else f"-seed{seed}") + \
                    ("" if amp == SIM_AMPLITUDES[0] else f"-a{round(-1e3 * amp)}mm")
                cfg = StringConfig(n_points=20, duration=(TRAIN_FRAMES + h - 1) / 226, noise_std=0.002,
                                   seed=seed, amplitude=amp)
                out[_key(base, h)] = (simulate_string(cfg).field, h, None)
    return out


def _targets(js: dict, horizon: int, fixed_ends: bool) -> dict | None:
    g = js["methods"].get("gp-dphs")
    if g is None or not fixed_ends:
        return None
    m = js["methods"]
    out = {"gp_dphs_beats_linear_wave_and_dmd": all(g["nmse"] < m[b]["nmse"] for b in RIVALS if b in m),
           "coverage_in_0.90_0.99": g["coverage_2sigma"] is not None and 0.90 <= g["coverage_2sigma"] <= 0.99,
           "fit_plus_forecast_le_30s": g["fit_s"] + g["forecast_s"] <= 30}
    if horizon == HORIZONS[0] and "linear-wave" in m:
        out["gp_dphs_nmse_le_0.02_where_linear_wave_is"] = m["linear-wave"]["nmse"] > 0.02 or g["nmse"] <= 0.02
    return out


def _identification(report: dict, groups: dict) -> dict:
    """Per recording, over its windows (the 40-frame cases; the longer horizon has the same fit)."""
    out = {}
    for name, keys in groups.items():
        fits = [report["cases"][k]["methods"]["gp-dphs"] for k in keys]
        structures = Counter(f["damping"] for f in fits)
        top, n_top = structures.most_common(1)[0]
        c = np.array([f["c"] for f in fits if f["damping"] == top])
        # The fundamental's decay rate means the same under either structure: what the windows agree on.
        decay = np.array([f["fundamental"]["decay_rate"] if f.get("fundamental") else np.nan for f in fits])
        out[name] = {"windows": len(fits), "damping": [f["damping"] for f in fits], "c": [f["c"] for f in fits],
                     "evidence": [f["evidence"] for f in fits],
                     "fundamental_hz": [f["fundamental"]["frequency_hz"] if f.get("fundamental") else None
                                        for f in fits],
                     "fundamental_decay": [None if np.isnan(d) else float(d) for d in decay],
                     "damping_same_on_3_of_4": n_top >= min(3, len(fits)),
                     "c_within_30pct_of_median": bool(np.all(np.abs(c / np.median(c) - 1) <= 0.30)),
                     "fundamental_decay_within_30pct_of_median": bool(
                         np.all(np.abs(decay / np.nanmedian(decay) - 1) <= 0.30))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="the paper windows and one simulator case only")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"protocol": f"{TRAIN_FRAMES} training frames from {', '.join(map(str, WINDOWS))} of each recording, "
                          f"forecast {' and '.join(map(str, HORIZONS))} frames; 20 points, repeated frames masked, "
                          "ends fit (and recording at 102, for comparison); simulated string seeds "
                          f"{', '.join(map(str, SIM_SEEDS))} at release amplitudes "
                          f"{', '.join(f'{-1e3 * a:g} mm' for a in SIM_AMPLITUDES)}; NMSE vs raw observations",
              "cases": {}}
    rows, groups = [], {}
    for name, (field, horizon, group) in cases(args.quick).items():
        res = evaluate(field, horizon=horizon, methods=METHODS, seed=args.seed,
                       forecast_config=ForecastConfig(samples=args.samples, seed=args.seed),
                       progress=lambda m, name=name: print(f"{name}: {m} ...", file=sys.stderr, flush=True))
        js = res.to_json()
        js["horizon"] = horizon
        js["targets"] = _targets(js, horizon, not name.endswith("recording-ends"))
        png = plot_evaluation(res, args.out / f"forecast_accuracy_{name}.png")
        js["plot"] = str(png.relative_to(ROOT)) if png.is_relative_to(ROOT) else str(png)
        report["cases"][name] = js
        if group is not None and horizon == HORIZONS[0]:
            groups.setdefault(group, []).append(name)
        for m, r in js["methods"].items():
            rows.append((name, m, r))
    print(f"\n{'case':<30}{'method':<14}{'NMSE':>8}{'cov2sd':>8}{'fit s':>7}{'fc s':>7}  details")
    for name, m, r in rows:
        cov = "-" if r["coverage_2sigma"] is None else f"{r['coverage_2sigma']:.3f}"
        det = ", ".join(f"{k}={r[k]:.4g}" if isinstance(r[k], float) else f"{k}={r[k]}"
                        for k in ("damping", "c", "tension", "prior_tension") if k in r)
        print(f"{name:<30}{m:<14}{r['nmse']:>8.4f}{cov:>8}{r['fit_s']:>7.1f}{r['forecast_s']:>7.1f}  {det}")
    for name, js in report["cases"].items():
        if js["targets"] is not None:
            print(f"{name}: targets {js['targets']}")
    report["identification"] = _identification(report, {k: v for k, v in groups.items() if len(v) > 1})
    for name, ident in report["identification"].items():
        print(f"{name}: damping {ident['damping']}, c {[round(c, 4) for c in ident['c']]}, same on 3 of 4: "
              f"{ident['damping_same_on_3_of_4']}, c within 30 %: {ident['c_within_30pct_of_median']}; "
              f"fundamental decay [1/s] {[None if d is None else round(d, 3) for d in ident['fundamental_decay']]}, "
              f"within 30 %: {ident['fundamental_decay_within_30pct_of_median']}")
    # The spread over the fixed-end cases per horizon (the recording-ends ones are a comparison).
    report["gp_dphs_spread"] = {}
    for h in HORIZONS:
        main_cases = {k: v for k, v in report["cases"].items() if v["horizon"] == h and v["targets"] is not None}
        if not main_cases:
            continue
        g = [v["methods"]["gp-dphs"] for v in main_cases.values()]
        cov, err = [m["coverage_2sigma"] for m in g], [m["nmse"] for m in g]
        report["gp_dphs_spread"][str(h)] = {
            "cases": len(g), "coverage_2sigma_min": min(cov), "coverage_2sigma_max": max(cov),
            "nmse_min": min(err), "nmse_max": max(err),
            "coverage_in_0.90_0.99_every_case": all(0.90 <= c <= 0.99 for c in cov),
            "beats_linear_wave_and_dmd_on": sum(v["targets"]["gp_dphs_beats_linear_wave_and_dmd"]
                                                 for v in main_cases.values())}
        print(f"gp-dphs over the {h}-frame cases:", json.dumps(report["gp_dphs_spread"][str(h)]))
    path = args.out / "forecast_accuracy.json"
    atomic_write_text(path, json.dumps(report, indent=2, default=float))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
