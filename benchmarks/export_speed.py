"""Speed of the CasADi export: forecast as SX/MX function, as generated C, and the package's own forecast.

Run: ``.venv/bin/python benchmarks/export_speed.py`` (several minutes: one model fit and a few C builds
per model; ``--model-cache DIR`` keeps each fitted model, ``save_model``, and its initial state there and
reuses them on the next run).

Models: GP-dPHS fitted with the default commands (``piml-casadi import-points REC.mat`` then ``fit``:
every frame, default ``GPdPHSConfig``) on each shared recording, ``rightdown`` and ``leftdown``, when
the shared data are present, else on a simulated string with the same config. Forecast: 50 steps of
0.005 s (0.25 s), 20-point grid, 16 pathwise samples, from the state at the last frame. Timed side by
side in one run, median over ``--repeats``:

- the default C build, ``write_export(codegen=True)`` (the ``.casadi`` files, the C of every function
  but ``hamiltonian_var``, gcc -O3), median over ``--build-repeats`` builds; and once the build of
  ``forecast`` and ``deflection_at`` with first-order derivatives (what an NLP needs);
- ``forecast`` evaluated by CasADi's virtual machine (the MX/SX function as exported);
- ``forecast`` as generated C (loaded with ``casadi.external``), wall time and the CPU time of the
  calling thread (less sensitive to the machine's load); and the same built for this machine's
  processor (``NATIVE_CFLAGS``, ``-march=native``: what ``export --codegen --native`` builds);
- the package's own forecast: the same ensemble (the posterior mean and the 16 exact sample densities),
  each integrated with ``StringPDE.solve`` (scipy DOP853, rtol 1e-8), mean and std at the grid nodes;
- the same ensemble with a numpy fixed-step RK4 over ``StringPDE.rhs`` (batched over samples is not
  possible with per-sample densities, so a loop), the exact reference of the exported scheme;
- the time CasADi takes to build the Jacobian of ``rollout`` (``jacobian`` + ``Function``) and to
  evaluate it once.

``estimate`` (the default window of 40 frames, 20 points, 6 modes and the camera's noise) is timed on the
last 40 frames of the recording, interpolated to the grid nodes with a tenth of the entries masked: the
generated C called directly (``ctypes``, what a C planner pays), through ``casadi.external`` from Python
(with ``casadi.DM`` inputs, and with numpy inputs, whose conversion CasADi's Python layer charges), the
function in CasADi's virtual machine, and the package's ``MovingHorizonEstimator.estimate(initial="zero")``,
the smallest of the medians of 5 blocks of ``--estimate-repeats / 5`` calls (the machine is shared), with
the largest difference between the C and the package.
``--estimate-only`` times only that (written to ``export_speed_estimate.json``).

Accuracy: the C forecast against the package's (mean and std, relative to the largest mean and to the
largest std), split into the compact members' part (same RK4, exact samples) and the integrator's, and
the compact members' gradient errors from the manifest (uniform over the fit region and at the data).

Targets: default C build <= 10 s; C forecast <= 2 ms (default and native build) and >= 20x faster than the
package's forecast; C
``estimate`` <= 0.2 ms; the straight-line SX the compiler sees for the posterior mean's gradient below
20000 instructions. The machine's load average is recorded: timings under load
are pessimistic. Writes ``benchmarks/results/export_speed.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import resource
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np
from threadpoolctl import threadpool_limits

from piml_casadi.export import NATIVE_CFLAGS, CodegenConfig, ExportConfig, export_functions, write_export
from piml_casadi.field import DeflectionField
from piml_casadi.forecast import MovingHorizonEstimator, ObservationNoise, ensemble_statistics, rk4_step
from piml_casadi.files import atomic_write_text
from piml_casadi.gp import DerivativeData, GPdPHS, GPdPHSConfig, load_model, save_model
from piml_casadi.recordings import import_points, shared_data_dir
from piml_casadi.sim import StringConfig, simulate_string

ROOT = Path(__file__).resolve().parents[1]
GRID, HORIZON, DT, SAMPLES = 20, 50, 0.005, 16
RECORDINGS = ("rightdown", "leftdown")


def _median_time(fn, repeats: int, warm_up: bool = True, clock=time.perf_counter) -> float:
    if warm_up:
        fn()
    ts = []
    for _ in range(repeats):
        t = clock()
        fn()
        ts.append(clock() - t)
    return float(np.median(ts))


def _training_fields(which: str) -> list:
    """(field, label, cache key) triples: each shared recording (if present) and/or a simulated string."""
    out = []
    data = shared_data_dir()
    if which in ("both", "real", "all"):
        for name in RECORDINGS:
            rec = data / f"{name}.mat" if data else None
            if rec is not None and rec.is_file():
                out.append((import_points(rec), f"{name}, default import-points and fit (every frame)", name))
            else:
                print(f"shared recording {rec or name + '.mat'} not found (set PIML_SHARED_DIR): skipping it")
    if which in ("sim", "all") or not out:
        sim = simulate_string(StringConfig(n_points=20, duration=160 / 226, noise_std=0.001, seed=1))
        out.append((sim.field, "simulated string (160 frames at 226 fps)", "sim"))
    return out


def _median_build(ex, repeats: int, codegen) -> tuple[dict, dict]:
    """Medians of ``write_export`` with ``codegen`` into fresh directories -- wall time, and the CPU time of
    the compiler (less sensitive to the machine's load than the wall time) -- and its codegen entry."""
    wall, cpu = [], []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            man = json.loads(write_export(ex, Path(tmp) / "exp", codegen=codegen).read_text())
            wall.append(time.perf_counter() - t)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
    return {"wall_s": float(np.median(wall)), "compiler_cpu_s": float(np.median(cpu))}, man["codegen"]


def _package_forecast(model, samples, x0, method: str):
    """The package's forecast of the same ensemble: the posterior-mean member and the exact samples, each
    integrated with the adaptive solver (``scipy``) or the package's RK4 step (``rk4``), combined by the one
    definition of mean and std (:func:`piml_casadi.forecast.ensemble_statistics`)."""
    times = DT * np.arange(HORIZON + 1)
    S = []
    for d in [model.mean_, *samples]:
        pde = model.pde(GRID, density=d)
        if method == "scipy":
            S.append(pde.solve(x0, times).s[1:].T)
        else:
            x, out = x0.copy(), []
            for _ in range(HORIZON):
                x = rk4_step(lambda y: pde.rhs(0, y), x, DT)
                out.append(pde.deflection(x))
            S.append(np.array(out).T)
    S = np.stack(S)
    return ensemble_statistics(S[0], S[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20, help="timed repeats of the fast variants (default 20)")
    parser.add_argument("--slow-repeats", type=int, default=3, help="repeats of the scipy/numpy forecasts")
    parser.add_argument("--build-repeats", type=int, default=3, help="default C builds timed (default 3)")
    parser.add_argument("--source", choices=("both", "real", "sim", "all"), default="both",
                        help="model(s) to time: fitted on the real recordings (both, the default, or real), on "
                             "a simulated string (sim; also when the recordings are missing), or all three")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results", help="output folder")
    parser.add_argument("--estimate-repeats", type=int, default=2000, help="timed calls of estimate (default 2000)")
    parser.add_argument("--estimate-only", action="store_true", help="time only estimate, on the shared recordings")
    parser.add_argument("--model-cache", type=Path, default=None,
                        help="folder for the fitted models and initial states: reused if present, else written")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.estimate_only:
        return _estimate_main(args)
    runs = []
    with threadpool_limits(1):
        for field, source, key in _training_fields(args.source):
            runs.append(_run(field, source, key, args))
            _print(runs[-1])
    path = atomic_write_text(args.out / "export_speed.json",
                             json.dumps({"runs": runs, "casadi_version": ca.__version__}, indent=2) + "\n")
    print(f"wrote {path}")


def _fit(field, key: str, cache: Path | None) -> tuple[GPdPHS, np.ndarray, float | None]:
    """The default model of ``field`` and the initial state, from ``cache`` if it holds them (fit time None)."""
    if cache is not None and (cache / f"{key}.npz").is_file() and (cache / f"{key}_x0.npy").is_file():
        return load_model(cache / f"{key}.npz"), np.load(cache / f"{key}_x0.npy"), None
    t = time.perf_counter()
    model = GPdPHS(GPdPHSConfig()).fit(field)
    t_fit = time.perf_counter() - t
    pde = model.pde(GRID)
    # Initial state: the field GP's smooth posterior (p = s_t at the nodes, q = s_z on the cells) at
    # the last training slice -- raw frame differences put tracking noise into q and p, which sends
    # every sample far outside the region the data visit.
    t_last = float(model.data_.t[-1])
    z_cells = 0.5 * (pde.z[1:] + pde.z[:-1])
    p0 = DerivativeData.from_field_gp(model.field_gp_, np.array([t_last]), pde.z).p[0]
    q0 = DerivativeData.from_field_gp(model.field_gp_, np.array([t_last]), z_cells).q[0]
    x0 = np.concatenate([p0[1:-1], q0 - q0.mean()])
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        save_model(model, cache / f"{key}.npz")
        np.save(cache / f"{key}_x0.npy", x0)
    return model, x0, t_fit


def _run(field, source: str, key: str, args) -> dict:
    model, x0, t_fit = _fit(field, key, args.model_cache)
    pde = model.pde(GRID)
    q0 = pde.split_state(x0)[1]

    t = time.perf_counter()
    ex = export_functions(model, horizon=HORIZON, dt=DT, grid=GRID, samples=SAMPLES, seed=0)
    t_export = time.perf_counter() - t
    load_before = list(os.getloadavg())
    t_build, _ = _median_build(ex, args.build_repeats, True)
    t_build_deriv, cg_deriv = _median_build(
        ex, 1, CodegenConfig(functions=("forecast", "deflection_at"), derivatives=1))
    t_build_h, _ = _median_build(ex, 1, CodegenConfig(functions=("hamiltonian",)))
    with tempfile.TemporaryDirectory() as tmp:
        write_export(ex, Path(tmp) / "exp", codegen=True)
        cg = json.loads((Path(tmp) / "exp" / "manifest.json").read_text())["codegen"]
        lib = str(Path(tmp) / "exp" / cg["library"])
        f_c = ca.external(cg["functions"]["forecast"], lib)
        rhs_c = ca.external(cg["functions"]["rhs"], lib)
        f_sx = ex["forecast"]
        # The same forecast built for this machine's processor (NATIVE_CFLAGS), timed alongside.
        native = write_export(ex, Path(tmp) / "native", codegen=CodegenConfig(functions=("forecast",)),
                              cflags=NATIVE_CFLAGS)
        cg_n = json.loads(native.read_text())["codegen"]
        f_native = ca.external(cg_n["functions"]["forecast"], str(Path(tmp) / "native" / cg_n["library"]))
        mean_c, std_c = (np.array(a) for a in f_c(x0, 0))
        native_diff = max(float(np.abs(np.array(a) - b).max()) for a, b in zip(f_native(x0, 0), (mean_c, std_c)))
        mean_sx, std_sx = (np.array(a) for a in f_sx(x0, 0))
        times = {
            "forecast_casadi_vm": _median_time(lambda: f_sx(x0, 0), max(3, args.repeats // 4)),
            "forecast_c": _median_time(lambda: f_c(x0, 0), args.repeats),
            "forecast_c_native": _median_time(lambda: f_native(x0, 0), args.repeats),
            "forecast_c_thread_cpu": _median_time(lambda: f_c(x0, 0), args.repeats, clock=time.thread_time),
            "forecast_package_scipy": _median_time(
                lambda: _package_forecast(model, ex.exact_samples, x0, "scipy"), args.slow_repeats, False),
            "forecast_numpy_rk4": _median_time(
                lambda: _package_forecast(model, ex.exact_samples, x0, "rk4"), args.slow_repeats, False),
            "rhs_casadi_vm": _median_time(lambda: ex["rhs"](x0), args.repeats),
            "rhs_c": _median_time(lambda: rhs_c(x0), args.repeats),
            "rhs_numpy": _median_time(lambda: pde.rhs(0, x0), args.repeats),
        }
    ref_mean, ref_std = _package_forecast(model, ex.exact_samples, x0, "scipy")
    rk_mean, rk_std = _package_forecast(model, ex.exact_samples, x0, "rk4")
    x = ca.MX.sym("x", pde.n_state)
    t = time.perf_counter()
    jac = ca.Function("jac_rollout", [x], [ca.jacobian(ex["rollout"](x), x)])
    t_jac_build = time.perf_counter() - t
    t = time.perf_counter()
    jac(x0)
    t_jac_eval = time.perf_counter() - t

    sizes = ex.manifest["graph_sizes"]
    # the posterior mean's gradient: an MX loop over blocks of centres, each one straight-line SX function
    mean_block_sx = max(int(g.n_instructions()) for g in ex["rhs"].find_functions() if g.is_a("SXFunction"))
    approx = ex.manifest["forecast"]["approximation"]
    scale = float(np.abs(ref_mean).max())
    result = {
    "source": source, "grid": GRID, "horizon_steps": HORIZON, "dt": DT, "samples": SAMPLES,
    "n_centres": int(model.mean_.centres.shape[0]), "damping": model.damping_, "c": model.c_,
    "fit_s": t_fit, "export_build_s": t_export,
    "c_build_default_s": t_build, "c_build_default_functions": list(cg["functions"]),
    "c_build_forecast_deflection_at_derivatives_1_s": t_build_deriv,
    "c_build_hamiltonian_alone_s": t_build_h,
    "c_build_derivative_functions": cg_deriv["derivative_functions"],
    "median_s": times,
    "speedup_c_vs_package_scipy": times["forecast_package_scipy"] / times["forecast_c"],
    "speedup_c_vs_numpy_rk4": times["forecast_numpy_rk4"] / times["forecast_c"],
    "jacobian_rollout_build_s": t_jac_build, "jacobian_rollout_first_eval_s": t_jac_eval,
    "graph_sizes": sizes, "mean_grad_largest_sx_function_instructions": mean_block_sx,
    "model_from_cache": t_fit is None,
    "compact_members": {k: approx.get(k) for k in (
        "basis", "degree", "knots", "tolerance", "met", "rel_rms_grad_error_mean", "rel_rms_grad_error_per_sample",
        "rel_rms_grad_error_at_data_mean", "rel_rms_grad_error_at_data_per_sample", "region")},
    "c_native_vs_c_max_abs_diff": native_diff,
    "c_vs_casadi_vm_max_abs_diff": float(max(np.abs(mean_c - mean_sx).max(), np.abs(std_c - std_sx).max())),
    "forecast_vs_package_max_abs_diff_rel": {
        "mean": float(np.abs(mean_c - ref_mean).max()) / scale,
        "std": float(np.abs(std_c - ref_std).max()) / scale,
        "std_rel_to_max_std": float(np.abs(std_c - ref_std).max() / ref_std.max()),
    },
    "chebyshev_vs_exact_samples_same_rk4_max_abs_diff_rel": {
        "mean": float(np.abs(mean_c - rk_mean).max()) / scale,
        "std": float(np.abs(std_c - rk_std).max()) / scale,
    },
    "rk4_vs_scipy_exact_samples_max_abs_diff_rel": {
        "mean": float(np.abs(rk_mean - ref_mean).max()) / scale,
        "std": float(np.abs(rk_std - ref_std).max()) / scale,
    },
    "forecast_max_abs_mean_m": scale, "forecast_max_std_m": float(ref_std.max()),
    "x0_max_abs_q": float(np.abs(q0).max()),
    "targets": {
        "c_build_default_at_most_10s": t_build["wall_s"] <= 10.0,
        "c_forecast_at_most_2ms": times["forecast_c"] <= 2e-3,
        "c_forecast_native_at_most_2ms": times["forecast_c_native"] <= 2e-3,
        "c_forecast_20x_faster_than_package": times["forecast_package_scipy"] / times["forecast_c"] >= 20,
        "rhs_point_graph_under_20000_sx_instructions": mean_block_sx < 20000,
    },
    "estimate": _estimate_speed(model, field, args.estimate_repeats, ex),
    "repeats": {"fast": args.repeats, "slow": args.slow_repeats, "build": args.build_repeats},
    "load_average_before_builds": load_before,
    "load_average": list(os.getloadavg()),
    }
    return result


def _print(r: dict) -> None:
    ms = {k: 1e3 * v for k, v in r["median_s"].items()}
    sizes, approx = r["graph_sizes"], r["compact_members"]
    print(f"\nmodel: {r['source']}; {r['n_centres']} centres, {r['damping']} damping, c = {r['c']:.4g}")
    print(f"forecast: {HORIZON} steps x {DT} s, grid {GRID}, {SAMPLES} samples (compact members: degree "
          f"{approx['degree']} in p, {approx['knots']} knots in q; rel. RMS grad error <= "
          f"{max(approx['rel_rms_grad_error_per_sample']):.1e} uniform, "
          f"{max(approx['rel_rms_grad_error_at_data_per_sample']):.1e} at the data; met: {approx['met']})")
    print(f"{'variant':52s} {'median [ms]':>12s}  target")
    rows = [("forecast, generated C", "forecast_c", "<= 2 ms"),
            ("forecast, generated C for this processor (-march=native)", "forecast_c_native", "<= 2 ms"),
            ("forecast, generated C (thread CPU time)", "forecast_c_thread_cpu", ""),
            ("forecast, CasADi virtual machine", "forecast_casadi_vm", ""),
            ("forecast, package (StringPDE.solve, scipy DOP853)", "forecast_package_scipy", ""),
            ("forecast, numpy fixed-step RK4 (exact samples)", "forecast_numpy_rk4", ""),
            ("rhs, generated C", "rhs_c", ""), ("rhs, CasADi virtual machine", "rhs_casadi_vm", ""),
            ("rhs, numpy", "rhs_numpy", "")]
    for label, key, target in rows:
        print(f"{label:52s} {ms[key]:12.3f}  {target}")
    print(f"{'C build':52s} {'wall [s]':>12s}  compiler CPU [s]")
    for label, key, target in (("default (write_export codegen=True)", "c_build_default_s", "  target wall <= 10 s"),
                               ("forecast + deflection_at, derivatives 1", "c_build_forecast_deflection_at_derivatives_1_s", ""),
                               ("hamiltonian alone (not in the default)", "c_build_hamiltonian_alone_s", "")):
        print(f"{label:52s} {r[key]['wall_s']:12.2f}  {r[key]['compiler_cpu_s']:8.2f}{target}")
    print(f"speed-up C vs package forecast: {r['speedup_c_vs_package_scipy']:.0f}x "
          f"(vs numpy RK4: {r['speedup_c_vs_numpy_rk4']:.0f}x)")
    print(f"Jacobian of rollout: build {r['jacobian_rollout_build_s']:.2f} s, first evaluation "
          f"{r['jacobian_rollout_first_eval_s']:.3f} s")
    print(f"rhs: MX graph {sizes['rhs']['n_instructions']} instructions; largest SX function of the mean's gradient "
          f"{r['mean_grad_largest_sx_function_instructions']} instructions; ensemble member rhs "
          f"{sizes['rhs_sample (per ensemble member)']['n_instructions']} MX instructions")
    for label, key in (("C forecast vs package (scipy, exact samples)", "forecast_vs_package_max_abs_diff_rel"),
                       ("  of which Chebyshev vs exact samples (same RK4)", "chebyshev_vs_exact_samples_same_rk4_max_abs_diff_rel"),
                       ("  of which RK4 vs scipy (exact samples)", "rk4_vs_scipy_exact_samples_max_abs_diff_rel")):
        d = r[key]
        print(f"{label}: max |diff| / max|mean| = {d['mean']:.1e} (mean), {d['std']:.1e} (std)"
              + (f"; std: max |diff| / max std = {d['std_rel_to_max_std']:.1e}" if "std_rel_to_max_std" in d else ""))
    print(f"forecast max |mean| {r['forecast_max_abs_mean_m']:.4f} m, max std {r['forecast_max_std_m']:.2e} m (model spread only: x0_chol = 0)")
    print(f"export build {r['export_build_s']:.1f} s (model {'from the cache' if r['model_from_cache'] else 'fitted'}); load average {r['load_average_before_builds']} before the "
          f"builds, {r['load_average']} after")
    print(f"targets: {r['targets']}")
    _print_estimate(r["estimate"])


# ---------------------------------------------------------------------- estimate
def _c_call(lib: str, symbol: str, inputs: list, out_sizes: list):
    """A call of ``symbol`` of a CasADi-generated library straight through its C interface (``ctypes``): the
    inputs copied once, column-major, into buffers the returned function and its ``outputs`` keep."""
    so = ctypes.CDLL(lib)
    fn, work = getattr(so, symbol), getattr(so, symbol + "_work")
    cint, dp = ctypes.c_longlong, ctypes.POINTER(ctypes.c_double)  # casadi_int is long long by default
    sizes = [cint() for _ in range(4)]
    if work(*[ctypes.byref(x) for x in sizes]):
        raise RuntimeError(f"{symbol}_work failed")
    n_arg, n_res, n_iw, n_w = (x.value for x in sizes)
    ins = [np.asarray(x, dtype=float).ravel(order="F").copy() for x in inputs]
    outs = [np.zeros(n) for n in out_sizes]
    arg = (dp * n_arg)(*[x.ctypes.data_as(dp) for x in ins])
    res = (dp * n_res)(*[x.ctypes.data_as(dp) for x in outs])
    iw, w = (cint * max(n_iw, 1))(), (ctypes.c_double * max(n_w, 1))()
    fn.argtypes = [ctypes.POINTER(dp), ctypes.POINTER(dp), ctypes.POINTER(cint), ctypes.POINTER(ctypes.c_double),
                   ctypes.c_int]

    def call() -> None:
        if fn(arg, res, iw, w, 0):
            raise RuntimeError(f"{symbol} failed")
    call.buffers = (ins, arg, res, iw, w)  # the pointers above point into these
    return call, outs


def _block_medians(fn, repeats: int, blocks: int = 5) -> list[float]:
    """Medians of ``blocks`` blocks of ``repeats / blocks`` timed calls each: on a shared machine a block that
    overlaps another process's burst is slower, and the smallest median is the function's own time."""
    return [_median_time(fn, max(1, repeats // blocks)) for _ in range(blocks)]


def _estimate_speed(model, field, repeats: int, ex=None) -> dict:
    """``estimate`` of ``ex`` (default: an export with the default estimate options) as generated C (the
    package's C build of it alone), in CasADi's virtual machine and the package's estimator, on the
    recording's last frames at the export's window and positions."""
    cfg = ExportConfig()
    if ex is None:
        ex = export_functions(model, horizon=1, samples=2, grid=GRID, dt=DT)  # estimate does not depend on them
    f = ex["estimate"]
    man = ex.manifest["estimate"]
    W, z_obs, frame_dt = man["window"], np.asarray(man["observed_z"]), man["frame_dt"]
    pde = model.pde(GRID)
    last = field.select_frames(field.n_frames - W, None)
    frames = np.array([np.interp(z_obs, last.z, row) for row in last.s])
    mask = np.random.default_rng(0).random(frames.shape) > 0.1  # a tenth missing, NaN as a tracker gives them
    frames[~mask] = np.nan
    mhe = MovingHorizonEstimator(pde, window=W, n_modes=man["modes"], z0=cfg.z0,
                                 noise=ObservationNoise.from_model(model))
    history = DeflectionField(t=frame_dt * np.arange(W), z=z_obs, s=frames, mask=mask)
    m = mask.astype(float)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        cg = json.loads(write_export(ex, Path(tmp) / "exp", codegen=CodegenConfig(functions=("estimate",)))
                        .read_text())["codegen"]
        t_build = time.perf_counter() - t
        lib = str(Path(tmp) / "exp" / cg["library"])
        f_c = ca.external(cg["functions"]["estimate"], lib)
        direct, (x0_c, chol_c, valid_c) = _c_call(lib, cg["functions"]["estimate"], [frames, m],
                                                  [f.nnz_out(i) for i in range(3)])
        direct()
        ref = mhe.estimate(history, initial="zero")
        frames_dm, mask_dm = ca.DM(frames), ca.DM(m)
        blocks = {
            "c_direct": _block_medians(direct, repeats),
            "c_external_dm_inputs": _block_medians(lambda: f_c(frames_dm, mask_dm), repeats // 4),
            "c_external_numpy_inputs": _block_medians(lambda: f_c(frames, m), repeats // 4),
            "casadi_vm": _block_medians(lambda: f(frames_dm, mask_dm), max(5, repeats // 20)),
            "package_mhe": _block_medians(lambda: mhe.estimate(history, initial="zero"), max(5, repeats // 10)),
        }
        times = {k: min(v) for k, v in blocks.items()}
    cov_c = chol_c.reshape(pde.n_state, pde.n_state, order="F")
    cov_c = cov_c @ cov_c.T
    return {
        "window": W, "points": int(z_obs.size), "modes": man["modes"], "noise": man["noise"],
        "masked_fraction": float(1 - m.mean()), "c_build_estimate_alone_s": t_build, "median_s": times,
        "block_medians_s": blocks,
        "speedup_c_vs_package": times["package_mhe"] / times["c_direct"],
        "c_vs_package_max_abs_diff": {"x0": float(np.abs(x0_c - ref.x).max()),
                                      "cov_rel": float(np.abs(cov_c - ref.state_cov).max()
                                                       / np.abs(ref.state_cov).max())},
        "valid": float(valid_c[0]),
        "target_c_at_most_0.2ms": times["c_direct"] <= 2e-4,
        "repeats": repeats, "load_average": list(os.getloadavg()),
    }


def _print_estimate(e: dict) -> None:
    ms = {k: 1e3 * v for k, v in e["median_s"].items()}
    print(f"estimate: window {e['window']}, {e['points']} points, {e['modes']} modes, "
          f"{100 * e['masked_fraction']:.0f} % masked; smallest median of 5 blocks of {e['repeats'] // 5} calls [ms]")
    for label, key, target in (("generated C, called directly", "c_direct", "<= 0.2 ms"),
                               ("generated C by casadi.external, DM inputs", "c_external_dm_inputs", ""),
                               ("generated C by casadi.external, numpy inputs", "c_external_numpy_inputs", ""),
                               ("CasADi virtual machine", "casadi_vm", ""),
                               ("package MovingHorizonEstimator (initial='zero')", "package_mhe", "")):
        print(f"  {label:52s} {ms[key]:10.4f}  {target}")
    d = e["c_vs_package_max_abs_diff"]
    print(f"  C vs package: max |x0 diff| {d['x0']:.1e}, covariance {d['cov_rel']:.1e} of its largest entry; "
          f"{e['speedup_c_vs_package']:.0f}x faster; C build of estimate alone {e['c_build_estimate_alone_s']:.1f} s; "
          f"load average {e['load_average']}")


def _estimate_main(args) -> None:
    """``--estimate-only``: ``estimate`` on models fitted with the default commands on each shared recording."""
    data = shared_data_dir()
    runs = []
    with threadpool_limits(1):
        for name in RECORDINGS:
            rec = data / f"{name}.mat" if data else None
            if rec is None or not rec.is_file():
                print(f"shared recording {rec or name + '.mat'} not found (set PIML_SHARED_DIR): skipping it")
                continue
            field = import_points(rec)
            model, _, _ = _fit(field, name, args.model_cache)
            runs.append({"source": f"{name}, default import-points and fit (every frame)",
                         "estimate": _estimate_speed(model, field, args.estimate_repeats)})
            print(f"\nmodel: {runs[-1]['source']}")
            _print_estimate(runs[-1]["estimate"])
    path = atomic_write_text(args.out / "export_speed_estimate.json",
                             json.dumps({"runs": runs, "casadi_version": ca.__version__}, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
