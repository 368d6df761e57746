"""Tests of the export's planner functions: ``estimate``, the safe queries, the stage function, the bundle, the std.

Each is checked against the package's own computation (the moving-horizon estimator, the deflection of a
state, RK4 of the model, the sample covariance of many draws), on seeded random inputs, and the files in a
process that has casadi and numpy but cannot import ``piml_casadi``.
"""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from numpy.testing import assert_allclose

from piml_casadi import ConfigError
from piml_casadi.cli import main
from piml_casadi.export import ExportConfig, export_functions, write_export
from piml_casadi.field import DeflectionField
from piml_casadi.forecast import MovingHorizonEstimator, ObservationNoise
import test_export as base
from test_export import DT, GRID, HORIZON, SAMPLES, _np, _rk4, _x0

# The fitted model and its file of the export tests, reused (pytest finds fixtures by name).
model, model_file = base.model, base.model_file

WINDOW = 12
FRAME_DT = 1 / 226


@pytest.fixture(scope="module")
def planner(model):
    """A small export for the planner functions: the estimate reads 12 frames at the camera's rate."""
    return export_functions(model, horizon=HORIZON, dt=DT, grid=GRID, samples=SAMPLES, seed=3, window=WINDOW,
                            frame_dt=FRAME_DT, anchor=(0.5, -1.0, 0.2), angle=0.7, roll=0.3, stage_points=3)


@pytest.fixture(scope="module")
def planner_dir(planner, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("planner") / "export"
    write_export(planner, out, codegen=True)
    return out


def _frames(model, seed, missing=0.2):
    """Frames of a simulated string at the observed positions (the grid nodes), with entries missing at
    random (NaN, as a tracker reports them) and the history the package's estimator reads."""
    from piml_casadi.sim import StringConfig, simulate_string

    sim = simulate_string(StringConfig(n_points=GRID, duration=60 / 226, noise_std=0.001, seed=seed))
    rng = np.random.default_rng(seed)
    start = int(rng.integers(0, sim.field.n_frames - WINDOW))
    s = np.array(sim.field.s[start : start + WINDOW], dtype=float)
    mask = rng.random(s.shape) > missing
    s[~mask] = np.nan
    t = 0.3 + FRAME_DT * np.arange(WINDOW)
    return s, mask, DeflectionField(t=t, z=model.pde(GRID).z, s=s, mask=mask)


def _package_estimate(model, history, noise=True):
    mhe = MovingHorizonEstimator(model.pde(GRID), window=WINDOW, n_modes=6,
                                 noise=ObservationNoise.from_model(model) if noise else None)
    return mhe.estimate(history, initial="zero")


def _state_std(pde, chol):
    """Deflection std at the nodes of a state with covariance chol chol^T."""
    D = pde.deflection(np.eye(pde.n_state)).T
    return np.sqrt(np.sum((D @ chol) ** 2, axis=1))


# ---------------------------------------------------------------------- estimate
@pytest.mark.parametrize("noise", [True, False])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_estimate_equals_the_package_estimator_on_raw_frames(model, noise, seed):
    ex = planner_for_noise(model, noise)
    s, mask, history = _frames(model, seed)
    ref = _package_estimate(model, history, noise)
    x0, chol, valid = (_np(a) for a in ex["estimate"](s, mask.astype(float)))
    # The same least squares by normal equations on unit-norm columns instead of a QR (lstsq): they differ
    # by rounding times the condition number of H (about 1e3 here), ~1e-13 of the state; 1e-9 is the
    # contract a planner relies on.
    assert_allclose(x0.ravel(), ref.x, rtol=0, atol=1e-9)
    cov = chol @ chol.T
    assert_allclose(cov, ref.state_cov, rtol=0, atol=1e-9 * np.abs(ref.state_cov).max())
    assert valid.item() == 1.0


_NOISE_EXPORTS: dict = {}


def planner_for_noise(model, noise):
    """Exports with the camera's noise and with white noise (built once per module run)."""
    if noise not in _NOISE_EXPORTS:
        _NOISE_EXPORTS[noise] = export_functions(model, horizon=2, dt=DT, grid=GRID, samples=2, window=WINDOW,
                                                 frame_dt=FRAME_DT, observation_noise=noise)
    return _NOISE_EXPORTS[noise]


def test_estimate_at_other_positions_and_origin(model):
    # Frames observed at 15 points that are not the grid nodes, in coordinates whose origin is 0.1 m
    # before the left fixed end: the estimate interpolates the model's nodes to them as the package does.
    pde = model.pde(GRID)
    z0 = 0.1
    z_obs = z0 + np.linspace(0.02, pde.length - 0.03, 15)
    ex = export_functions(model, horizon=2, dt=DT, grid=GRID, samples=2, window=WINDOW, frame_dt=FRAME_DT,
                          observed_z=tuple(z_obs), z0=z0)
    s, mask, _ = _frames(model, 5)
    s_obs = np.array([np.interp(z_obs - z0, pde.z, row) for row in np.nan_to_num(s)])
    mask = np.random.default_rng(5).random(s_obs.shape) > 0.15
    s_obs[~mask] = np.nan
    history = DeflectionField(t=0.3 + FRAME_DT * np.arange(WINDOW), z=z_obs, s=s_obs, mask=mask)
    mhe = MovingHorizonEstimator(pde, window=WINDOW, n_modes=6, z0=z0, noise=ObservationNoise.from_model(model))
    ref = mhe.estimate(history, initial="zero")
    x0, chol, _ = (_np(a) for a in ex["estimate"](s_obs, mask.astype(float)))
    assert_allclose(x0.ravel(), ref.x, rtol=0, atol=1e-9)  # as in the test above
    assert_allclose(chol @ chol.T, ref.state_cov, rtol=0, atol=1e-9 * np.abs(ref.state_cov).max())


def test_estimate_ignores_masked_values_and_flags_too_few(model, planner):
    s, mask, _ = _frames(model, 4)
    a = _np(planner["estimate"](s, mask.astype(float))[0])
    s2 = np.where(mask, s, 1e3)  # any value under the mask: NaN above, a wild one here
    assert np.array_equal(_np(planner["estimate"](s2, mask.astype(float))[0]), a)
    few = np.zeros_like(mask)
    few[-1, 1:4] = True  # 3 observations: fewer than 4 per fitted mode
    assert _np(planner["estimate"](np.nan_to_num(s), few.astype(float))[2]).item() == 0.0


def test_equilibrium_and_conserved_quantity_in_the_manifest(model, planner):
    man = planner.manifest
    pde = model.pde(GRID)
    x_eq = np.asarray(man["equilibrium"]["x"])
    rhs = planner["rhs"]
    r = _np(rhs(x_eq)).ravel()
    assert np.abs(r).max() <= 1e-6 * np.abs(_np(rhs(np.zeros(pde.n_state)))).max()
    cons = man["conserved"]
    assert cons["jacobian_rank"] == pde.n_state - 1
    c = np.asarray(cons["quantities"][0]["vector"])
    rng = np.random.default_rng(5)
    for x in 0.3 * rng.standard_normal((5, pde.n_state)):
        dxdt = _np(rhs(x)).ravel()
        # c^T rhs is the momentum at the two fixed ends (zero) times dz: exact, up to the rounding of
        # the sum over 19 cells of terms ~|rhs|.
        assert abs(c @ dxdt) <= 1e-12 * np.abs(dxdt).max()
    # estimate keeps the conserved value of the equilibrium: the fitted modes have none of it
    s, mask, _ = _frames(model, 1)
    x0 = _np(planner["estimate"](s, mask.astype(float))[0]).ravel()
    assert abs(c @ x0 - cons["quantities"][0]["value_at_equilibrium"]) <= 1e-12


# ---------------------------------------------------------------------- deflection_at, deflection_stage
def test_deflection_at_k0_is_the_state_and_out_of_range_is_clamped_and_flagged(model, planner):
    pde = model.pde(GRID)
    x0 = _x0(pde)
    chol = np.tril(np.random.default_rng(3).uniform(0, 1e-3, (x0.size, x0.size)))
    mean, std = (_np(a) for a in planner["forecast"](x0, chol))
    f = planner["deflection_at"]
    anchor, t, n = (np.asarray(v) for v in (planner.manifest["deflection_at"][k] for k in ("anchor", "t", "n")))
    s_nodes, sd_nodes = pde.deflection(x0), _state_std(pde, chol)
    for j in range(1, GRID - 1):
        s, sd, pt, ok = (_np(a).ravel() for a in f(pde.z[j], 0, mean, std, x0, chol))
        # the sine series is exact at the nodes: only rounding of a 18-term sum
        assert abs(s[0] - s_nodes[j]) <= 1e-12 and abs(sd[0] - sd_nodes[j]) <= 1e-12
        assert_allclose(pt, anchor + pde.z[j] * t + s[0] * n, rtol=0, atol=1e-12)
        assert ok[0] == 1.0
    rng = np.random.default_rng(6)
    for z in rng.uniform(0, pde.length, 5):
        at = lambda k, zz=z: [_np(a).ravel() for a in f(zz, k, mean, std, x0, chol)]  # noqa: E731
        for k_out, k_in in ((-0.5, 0), (-7, 0), (HORIZON + 0.3, HORIZON), (1e6, HORIZON)):
            out, inside = at(k_out), at(k_in)
            assert_allclose(np.concatenate(out[:3]), np.concatenate(inside[:3]), rtol=0, atol=0)
            assert out[3][0] == 0.0 and inside[3][0] == 1.0
        assert abs(at(HORIZON)[0][0]) > 0  # the last column holds beyond the horizon, not the chord
    for z, end in ((-0.1, 0.0), (-5.0, 0.0), (pde.length + 0.1, pde.length)):
        s, sd, pt, ok = (_np(a).ravel() for a in f(z, 3, mean, std, x0, chol))
        assert abs(s[0]) <= 1e-15 and abs(sd[0]) <= 1e-15 and ok[0] == 0.0  # the fixed end, not a sine tail
        assert_allclose(pt, anchor + end * t, rtol=0, atol=1e-12)


def test_deflection_at_derivatives_are_finite_with_a_known_state(model, planner):
    # x0_chol = 0 (a known state) puts the k = 0 std at its floor: the adjoint through its square root
    # must stay finite for a solver.
    pde = model.pde(GRID)
    x0 = _x0(pde)
    mean, std = (_np(a) for a in planner["forecast"](x0, 0))
    z, k = ca.MX.sym("z"), ca.MX.sym("k")
    s_mean, s_std = planner["deflection_at"](z, k, mean, std, x0, 0)[:2]
    g = ca.Function("g", [z, k], [ca.gradient(s_mean - 2 * s_std, ca.vertcat(z, k))])
    for z0, k0 in ((0.1, 0.0), (0.2, 0.5), (0.3, HORIZON - 0.5)):
        assert np.all(np.isfinite(_np(g(z0, k0))))


def test_world_pose_is_a_rigid_frame(planner):
    _, t, n = (np.asarray(planner.manifest["deflection_at"][k]) for k in ("anchor", "t", "n"))
    assert_allclose([t @ t, n @ n, t @ n], [1, 1, 0], rtol=0, atol=1e-15)
    a, r = 0.7, 0.3
    assert_allclose(t, [math.cos(a), math.sin(a), 0], atol=1e-15)
    assert_allclose(n, [-math.sin(a) * math.cos(r), math.cos(a) * math.cos(r), math.sin(r)], atol=1e-15)


def test_stage_function_equals_deflection_at_on_each_column(model, planner):
    pde = model.pde(GRID)
    x0 = _x0(pde, seed=2)
    chol = np.tril(np.random.default_rng(4).uniform(0, 1e-3, (x0.size, x0.size)))
    mean, std = (_np(a) for a in planner["forecast"](x0, chol))
    cols = np.column_stack([pde.deflection(x0), mean])
    cols_std = np.column_stack([np.r_[0, _state_std(pde, chol)[1:-1], 0], std])
    stage = planner["deflection_stage"]
    zs = np.array([-0.05, 0.13, pde.length * 0.77])  # one outside, two inside
    for k in range(HORIZON + 1):
        got = [_np(a) for a in stage(zs, cols[:, k], cols_std[:, k])]
        for i, z in enumerate(zs):
            ref = [_np(a).ravel() for a in planner["deflection_at"](z, k, mean, std, x0, chol)]
            # One point query serves both: the same operations, except the interpolation weights of
            # deflection_at (exactly one weight 1 at an integer k), so the values agree to rounding.
            assert_allclose(got[0][i], ref[0], rtol=0, atol=1e-15)
            assert_allclose(got[1][i], ref[1], rtol=0, atol=1e-15)
            assert_allclose(got[2][:, i], ref[2], rtol=0, atol=1e-15)
            assert got[3][i, 0] == ref[3][0]


# ---------------------------------------------------------------------- the forecast's std
def _linear(model):
    """The model with the kernel weights of its mean at zero: the quadratic prior mean, a linear string."""
    m = copy.copy(model)
    mean = copy.copy(model.mean_)
    object.__setattr__(mean, "weights", np.zeros_like(model.mean_.weights))
    m.mean_ = mean
    return m


def _state_var(ex, x0, chol):
    """The state part of the linearised std: var(x0_chol) - var(0) (the ensemble's part cancels)."""
    return _np(ex["forecast"](x0, chol)[1]) ** 2 - _np(ex["forecast"](x0, 0)[1]) ** 2


def test_linearised_std_is_exact_for_a_linear_model(model):
    lin = _linear(model)
    ex = export_functions(lin, horizon=HORIZON, dt=DT, grid=GRID, samples=2, state_std="linearised")
    pde = lin.pde(GRID, density=ex.mean_density)
    x0 = _x0(pde, amplitude=0.01)
    chol = np.tril(np.random.default_rng(7).uniform(0, 1e-3, (x0.size, x0.size)))
    # The exact covariance of RK4 of a linear model: its step matrix (differences of an affine map are
    # exact up to rounding, |x| 1e-16 / eps ~ 1e-14 relative), applied j times to the factor.
    eps = 1e-3
    step = lambda X: _rk4(lambda y: pde.rhs(0.0, y), X, DT)  # noqa: E731
    Phi = ((step(x0[None, :] + eps * np.eye(x0.size)) - step(x0)[None, :]) / eps).T
    D = pde.deflection(np.eye(pde.n_state)).T
    L, ref = chol.copy(), []
    for _ in range(HORIZON):
        L = Phi @ L
        ref.append(np.sum((D @ L) ** 2, axis=1))
    ref = np.array(ref).T
    got = _state_var(ex, x0, chol)
    # var(chol) - var(0) cancels the ensemble's variance (~1e-12 m^2, 1e-5 of the state's): what rounding
    # leaves of it is ~1e-16 of ref's scale.
    assert_allclose(got[1:-1], ref[1:-1], rtol=0, atol=1e-9 * ref.max())


def test_linearised_std_is_the_limit_of_the_sample_std(model):
    ex = export_functions(model, horizon=HORIZON, dt=DT, grid=GRID, samples=2, state_std="linearised")
    pde = model.pde(GRID, density=ex.mean_density)
    x0 = _x0(pde)
    chol = np.tril(np.random.default_rng(8).uniform(0, 1e-4, (x0.size, x0.size)))
    lin_std = np.sqrt(_state_var(ex, x0, chol))[1:-1]
    rng = np.random.default_rng(9)
    for n in (250, 4000):
        X = x0[None, :] + rng.standard_normal((n, x0.size)) @ chol.T
        emp = np.linalg.cholesky(np.cov(X.T))  # a factor of the draws' own sample covariance
        S = []
        for _ in range(HORIZON):
            X = _rk4(lambda y: pde.rhs(0.0, y), X, DT)
            S.append(pde.deflection(X))
        sample_std = np.array(S).std(axis=1, ddof=1).T[1:-1]  # (interior nodes, steps)
        rel = np.abs(sample_std / lin_std - 1)
        # The sample std of n Gaussian draws has a relative standard error 1 / sqrt(2 (n - 1)); 5 of them
        # bound every entry (the draws are seeded). The state spread (~1e-4) is four orders below the
        # model's strain scales, so the linearisation's error, second order in it, is ~1e-8 relative.
        assert rel.max() <= 5 / math.sqrt(2 * (n - 1)) + 1e-8, (n, rel.max())
        # What is left is the draws' sampling error alone: carried from their own sample covariance, the
        # linearised std is the sample std up to that second-order term.
        emp_std = np.sqrt(_state_var(ex, x0, emp))[1:-1]
        assert_allclose(sample_std, emp_std, rtol=1e-8, atol=0)


def test_linearised_std_without_state_uncertainty_is_the_ensemble_std(model, planner):
    ex = export_functions(model, horizon=HORIZON, dt=DT, grid=GRID, samples=SAMPLES, seed=3, state_std="linearised")
    x0 = _x0(model.pde(GRID))
    a, b = (_np(v) for v in planner["forecast"](x0, 0)), (_np(v) for v in ex["forecast"](x0, 0))
    for u, v in zip(a, b):
        assert_allclose(u, v, rtol=0, atol=1e-15)


def test_centred_draws_keep_the_mean(model, planner):
    xi = planner.state_draws
    assert np.abs(xi.mean(axis=1)).max() <= 1e-15 * np.abs(xi).max() * xi.shape[1]
    x0 = _x0(model.pde(GRID))
    chol = np.tril(np.random.default_rng(10).uniform(0, 2e-3, (x0.size, x0.size)))
    starts = x0[:, None] + chol @ xi
    assert_allclose(starts.mean(axis=1), x0, rtol=0, atol=1e-15)
    assert np.array_equal(_np(planner["forecast"](x0, chol)[0]), _np(planner["forecast"](x0, 0)[0]))
    K = planner.manifest["forecast"]["samples"]
    assert planner.manifest["forecast"]["std_relative_mc_error"]["value"] == pytest.approx(1 / math.sqrt(2 * (K - 1)))


# ---------------------------------------------------------------------- files, without the package
_CLIENT = base.BLOCK_PACKAGE + textwrap.dedent('''
    import importlib.util
    d, inp, out = sys.argv[1], sys.argv[2], sys.argv[3]
    data = dict(np.load(inp))
    res = {}
    import json
    cg = json.load(open(d + "/manifest.json"))["codegen"]  # the library and its symbols, as the manifest names them
    lib = d + "/" + cg["library"]
    for tag, f in (("file", casadi.Function.load(d + "/estimate.casadi")),
                   ("c", casadi.external(cg["functions"]["estimate"], lib))):
        x0, chol, valid = f(data["frames"], data["mask"])
        res[tag + "_x0"], res[tag + "_chol"] = np.array(x0), np.array(chol)
    for tag, f in (("file", casadi.Function.load(d + "/deflection_at.casadi")),
                   ("c", casadi.external(cg["functions"]["deflection_at"], lib))):
        res[tag + "_at"] = np.array(f(data["z"], 0, data["mean"], data["std"], x0, chol)[0])

    def module(name):
        spec = importlib.util.spec_from_file_location(name, d + "/" + name + ".py")
        m = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(m)
        return m

    acados = module("acados_model")
    om = acados.obstacle_model()
    f_expl = casadi.Function("f", [om.x], [om.f_expl_expr])
    res["f_expl"] = np.column_stack([np.array(f_expl(x)) for x in data["states"]])
    f_impl = casadi.Function("g", [om.x, om.xdot], [om.f_impl_expr])
    res["f_impl"] = np.array(f_impl(data["states"][0], data["states"][1]))
    res["name"] = np.array(om.name)
    res["sizes"] = np.array([om.u.numel(), om.p.numel(), om.z.numel(), om.x.numel(), om.xdot.numel()])
    target = type("AcadosModel", (), {})()
    res["copied"] = np.array(acados.to_acados(om, target).f_expl_expr is om.f_expl_expr)
    dm = module("do_mpc_template")
    s, point = dm.obstacle_point(casadi.DM(data["states"][0]), casadi.DM(data["zs"]))
    res["do_mpc_s"], res["do_mpc_point"] = np.array(s), np.array(point)
    model = dm.template_model()
    res["do_mpc_states"] = np.array(model.n_x)
    np.savez(out, **res)
''')


def test_planner_loop_from_the_files_alone(model, planner, planner_dir, tmp_path):
    """Frames in, state, forecast and bundle out, in a process without piml_casadi (loaded files and C)."""
    s, mask, history = _frames(model, 2)
    ref = _package_estimate(model, history)
    pde = model.pde(GRID)
    x0 = ref.x
    mean, std = (_np(a) for a in planner["forecast"](x0, 0))
    states = 0.3 * np.random.default_rng(11).standard_normal((4, pde.n_state))
    zs = np.array([0.05, 0.2, 0.35])
    np.savez(tmp_path / "in.npz", frames=s, mask=mask.astype(float), z=np.array(0.15), mean=mean, std=std,
             states=states, zs=zs)
    script = tmp_path / "client.py"
    script.write_text(_CLIENT)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([sys.executable, "-I", str(script), str(planner_dir), str(tmp_path / "in.npz"),
                          str(tmp_path / "out.npz")], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    got = dict(np.load(tmp_path / "out.npz"))
    for tag in ("file", "c"):
        # the package's estimate to 1e-9 (see the in-process test); C may contract into fused
        # multiply-adds: rounding-level differences only
        assert_allclose(got[tag + "_x0"].ravel(), ref.x, rtol=0, atol=1e-9)
        cov = got[tag + "_chol"] @ got[tag + "_chol"].T
        assert_allclose(cov, ref.state_cov, rtol=0, atol=1e-9 * np.abs(ref.state_cov).max())
        s_ref = float(planner["deflection_at"](0.15, 0, mean, std, got[tag + "_x0"], got[tag + "_chol"])[0])
        assert abs(got[tag + "_at"].item() - s_ref) <= 1e-12
    # the bundle's dynamics are rhs: same graph evaluated on SX, rounding only
    ref_rhs = np.column_stack([_np(planner["rhs"](x)) for x in states])
    assert_allclose(got["f_expl"], ref_rhs, rtol=0, atol=1e-12 * np.abs(ref_rhs).max())
    assert_allclose(got["f_impl"].ravel(), states[1] - ref_rhs[:, 0], rtol=0, atol=1e-12 * np.abs(ref_rhs).max())
    assert str(got["name"]).startswith("piml_obstacle_") and got["copied"].item()
    assert got["sizes"].tolist() == [0, 0, 0, pde.n_state, pde.n_state]
    sm, _, pts, _ = (_np(a) for a in planner["deflection_stage"](zs, pde.deflection(states[0]), np.zeros(GRID)))
    assert_allclose(got["do_mpc_s"], sm, rtol=0, atol=1e-15)
    assert_allclose(got["do_mpc_point"], pts, rtol=0, atol=1e-15)
    assert got["do_mpc_states"].item() == pde.n_state


def test_generated_c_needs_only_the_c_library(planner_dir):
    """The C build includes no CasADi header and links no CasADi library, so ``casadi.external`` of any CasADi
    version loads it (unlike the ``.casadi`` files, whose format is the writing version's)."""
    import re
    import shutil

    cg = json.loads((planner_dir / "manifest.json").read_text())["codegen"]
    source = (planner_dir / cg["source"]).read_text()
    assert set(re.findall(r"#include\s*[<\"]([^>\"]+)", source)) <= {"math.h", "stdlib.h", "string.h", "stdio.h"}
    readelf = shutil.which("readelf")
    if readelf is None:
        pytest.skip("readelf not found: the library's dependencies are not listed")
    dynamic = subprocess.run([readelf, "-d", str(planner_dir / cg["library"])], capture_output=True, text=True).stdout
    needed = set(re.findall(r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]", dynamic))
    assert needed and all(re.fullmatch(r"lib(c|m)\.so(\.\d+)*", n) for n in needed), needed


def test_bundle_of_a_parametric_export_takes_the_weights_as_p(model, tmp_path):
    import importlib.util

    ex = export_functions(model, horizon=2, dt=DT, grid=GRID, samples=2, parametric=True)
    write_export(ex, tmp_path / "par")
    spec = importlib.util.spec_from_file_location("acados_model", tmp_path / "par" / "acados_model.py")
    bundle = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bundle)
    om = bundle.obstacle_model("MX")
    w = bundle.parameter_values()
    assert om.p.numel() == w.size == 2 * model.mean_.centres.shape[0]
    f = ca.Function("f", [om.x, om.p], [om.f_expl_expr])
    for x in 0.3 * np.random.default_rng(12).standard_normal((3, 2 * GRID - 3)):
        ref = model.pde(GRID).rhs(0.0, x)
        # rhs with the fitted weights as an input is the model's rhs (test_export: 1e-10 of the largest)
        assert_allclose(_np(f(x, w)).ravel(), ref, rtol=0, atol=1e-10 * np.abs(ref).max())


# ---------------------------------------------------------------------- options and CLI
@pytest.mark.parametrize("kwargs, match", [
    ({"anchor": (1.0,)}, "anchor"), ({"anchor": (0, 0, math.inf)}, "anchor"), ({"angle": math.nan}, "angle"),
    ({"state_std": "both"}, "state_std"), ({"window": 4}, "window"), ({"frame_dt": 0.0}, "frame_dt"),
    ({"observed_z": (0.2, 0.1)}, "observed_z"), ({"stage_points": 0}, "stage_points"),
    ({"observation_noise": 1}, "observation_noise"),
])
def test_bad_planner_options_raise_config_error(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        ExportConfig(**kwargs)


def test_cli_pose_window_and_linearised_std(model_file, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["export", str(model_file), "-o", str(out), "--horizon", "2", "--samples", "2", "--anchor", "1", "2",
                 "--angle", "0.5", "--window", "8", "--frame-dt", "0.004", "--linearised-std", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert "acados_model.py" in data["files"] and "do_mpc_template.py" in data["files"]
    man = json.loads((out / "manifest.json").read_text())
    assert man["deflection_at"]["anchor"] == [1.0, 2.0, 0.0] and man["deflection_at"]["angle"] == 0.5
    assert man["estimate"]["window"] == 8 and man["estimate"]["frame_dt"] == 0.004
    assert man["forecast"]["state_std"] == "linearised"
    assert man["functions"]["estimate"]["inputs"] == [{"name": "frames", "shape": [8, GRID]},
                                                      {"name": "mask", "shape": [8, GRID]}]
