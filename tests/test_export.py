"""Tests of the CasADi export (piml_casadi.export, ``piml-casadi export``).

Every exported function is checked against the numpy implementation it stands for (StringPDE, the
model's closed-form mean, gradient and variance, an RK4 loop over StringPDE.rhs) on random inputs, and
its CasADi Jacobians against the closed form and finite differences.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from numpy.testing import assert_allclose

from piml_casadi import ConfigError, ModelFileError
from piml_casadi.cli import main
from piml_casadi.export import C_EXCLUDED_BY_DEFAULT, FUNCTION_NAMES, ExportConfig, export_functions, fit_chebyshev, model_hash, write_export
from piml_casadi.gp import GPdPHS, GPdPHSConfig, save_model
from piml_casadi.sim import StringConfig, simulate_string

GRID = 20
HORIZON = 10
SAMPLES = 4
DT = 0.005


# ---------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def model() -> GPdPHS:
    sim = simulate_string(StringConfig(n_points=20, duration=120 / 226, noise_std=0.001, seed=1))
    return GPdPHS(GPdPHSConfig(n_slices=14, n_opt_slices=8, n_nodes=20, damping="structural")).fit(sim.field)


@pytest.fixture(scope="module")
def exported(model):
    return export_functions(model, horizon=HORIZON, dt=DT, grid=GRID, samples=SAMPLES, seed=3)


@pytest.fixture(scope="module")
def model_file(model, tmp_path_factory) -> Path:
    return save_model(model, tmp_path_factory.mktemp("model") / "model.npz")


@pytest.fixture(scope="module")
def codegen_dir(exported, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cg") / "export"
    write_export(exported, out, codegen=True)
    return out


def _x0(pde, amplitude=0.03, seed=0):
    """A plausible state inside the region the data visit: a smooth pulled shape, small velocity."""
    rng = np.random.default_rng(seed)
    z = pde.z
    s = amplitude * (np.sin(np.pi * z / pde.length) + 0.2 * rng.standard_normal() * np.sin(2 * np.pi * z / pde.length))
    v = 0.1 * rng.standard_normal() * np.sin(np.pi * z / pde.length)
    return pde.state_from_deflection(-s, v)


def _random_states(pde, n, seed, scale=0.3):
    rng = np.random.default_rng(seed)
    return scale * rng.standard_normal((n, pde.n_state))


def _np(a) -> np.ndarray:
    return np.array(ca.DM(a))


def _rk4(f, x, dt):
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _np_rollout(pde, x0, dt, n):
    """Reference: the same fixed-step RK4 over StringPDE.rhs, deflection after each step (M, N)."""
    x, out = np.asarray(x0, float), []
    for _ in range(n):
        x = _rk4(lambda y: pde.rhs(0.0, y), x, dt)
        out.append(pde.deflection(x))
    return np.array(out).T


def _np_forecast(model, mean_density, densities, x0, dt, n, starts=None):
    """The mean member's trajectory and the samples' std (ddof 1); ``starts`` (n_state, K) gives each sample
    its own initial state."""
    x0s = [x0] * len(densities) if starts is None else list(starts.T)
    S = np.stack([_np_rollout(model.pde(GRID, density=d), x, dt, n) for d, x in zip(densities, x0s)])
    return _np_rollout(model.pde(GRID, density=mean_density), x0, dt, n), S.std(axis=0, ddof=1)


# ---------------------------------------------------------------------- point functions
def test_hamiltonian_matches_closed_form_mean_and_gradient(model, exported):
    f = exported["hamiltonian"]
    rng = np.random.default_rng(0)
    P, Q = rng.uniform(-1.5, 1.5, 50), rng.uniform(-0.4, 0.7, 50)
    h, ep, eq = (np.array([float(f(p, q)[i]) for p, q in zip(P, Q)]) for i in range(3))
    gp, gq = model.mean_.grad(P, Q)
    # 1e-10 relative to the largest value: both are double-precision sums of a few hundred terms of
    # size <= max|h| * (a few), so rounding is ~1e-14 relative; 1e-10 is a safe margin.
    assert_allclose(h, model.mean_.h(P, Q), rtol=0, atol=1e-10 * np.abs(h).max())
    assert_allclose(ep, gp, rtol=0, atol=1e-10 * np.abs(gp).max())
    assert_allclose(eq, gq, rtol=0, atol=1e-10 * np.abs(gq).max())


def test_hamiltonian_jacobian_against_closed_form_and_finite_differences(model, exported):
    f = exported["hamiltonian"]
    p, q = ca.MX.sym("p"), ca.MX.sym("q")
    h = f(p, q)[0]
    J = ca.Function("J", [p, q], [ca.jacobian(h, ca.vertcat(p, q)), ca.hessian(h, ca.vertcat(p, q))[0]])
    fh = ca.Function("fh", [p, q], [ca.vertcat(*f(p, q)[1:])])
    rng = np.random.default_rng(1)
    for p0, q0 in zip(rng.uniform(-1, 1, 10), rng.uniform(-0.3, 0.6, 10)):
        jac, hess = (_np(a) for a in J(p0, q0))
        gp, gq = model.mean_.grad(np.array([p0]), np.array([q0]))
        assert_allclose(jac.ravel(), [gp[0], gq[0]], rtol=1e-10, atol=1e-12)
        # Central differences with step eps: truncation |h'''| eps^2 / 6, with h varying on the length
        # scales (l_p ~ 16, l_q ~ 4 here: |h'''| ~ |grad| / l^2), ~1e-10 |grad| at eps = 1e-4; rounding
        # of h, a sum of terms ~sigma_f2 |w| ~ 1e4 that cancel, ~1e-12 absolute, / eps ~ 1e-8. So the
        # difference is bounded by 1e-6 of the gradient's norm (components can be much smaller).
        eps = 1e-4
        fd = [(float(f(p0 + eps, q0)[0]) - float(f(p0 - eps, q0)[0])) / (2 * eps),
              (float(f(p0, q0 + eps)[0]) - float(f(p0, q0 - eps)[0])) / (2 * eps)]
        assert_allclose(jac.ravel(), fd, rtol=0, atol=1e-6 * np.linalg.norm(jac))
        # The Hessian (AD of AD) against differences of the exported gradient.
        fdh = np.column_stack([(_np(fh(p0 + eps, q0)) - _np(fh(p0 - eps, q0))) / (2 * eps),
                               (_np(fh(p0, q0 + eps)) - _np(fh(p0, q0 - eps))) / (2 * eps)])
        assert_allclose(hess, fdh, rtol=0, atol=1e-6 * np.abs(hess).max())


def test_hamiltonian_var_matches_posterior_variance(model, exported):
    f = exported["hamiltonian_var"]
    rng = np.random.default_rng(2)
    # inside the data, and ten length scales away from it
    P = np.concatenate([rng.uniform(-1.3, 1.4, 20), 10 * model.lengthscales_[0] * rng.choice([-1, 1], 5)])
    Q = np.concatenate([rng.uniform(-0.3, 0.6, 20), 10 * model.lengthscales_[1] * rng.choice([-1, 1], 5)])
    got = np.array([float(f(p, q)) for p, q in zip(P, Q)])
    # var = sigma_f2 - |V|^2 cancels: rounding is ~1e-16 sigma_f2 * cond, so the tolerance is absolute,
    # relative to sigma_f2 (the prior variance), not to the (small) posterior variance itself.
    assert_allclose(got, model.h_var(P, Q), rtol=0, atol=1e-10 * model.sigma_f2_)
    assert np.all(got[-5:] > 0.99 * model.sigma_f2_)  # far from the data the prior comes back


# ---------------------------------------------------------------------- grid functions
def test_energy_and_rhs_match_string_pde(model, exported):
    pde = model.pde(GRID)
    for x in _random_states(pde, 8, seed=3):
        H = float(exported["energy"](x))
        assert abs(H - pde.energy(x)) <= 1e-10 * max(1.0, abs(pde.energy(x)))
        ref = pde.rhs(0.0, x)
        # 1e-10 relative to the largest component: same sums in another order (rounding ~1e-14).
        assert_allclose(_np(exported["rhs"](x)).ravel(), ref, rtol=0, atol=1e-10 * np.abs(ref).max())
    assert pde.force != 0.0  # the body force is part of what is compared


def test_energy_gradient_is_the_effort_and_rhs_jacobian_matches_differences(model, exported):
    pde = model.pde(GRID)
    x = ca.MX.sym("x", pde.n_state)
    dH = ca.Function("dH", [x], [ca.gradient(exported["energy"](x), x)])
    Jr = ca.Function("Jr", [x], [ca.jacobian(exported["rhs"](x), x)])
    for x0 in _random_states(pde, 3, seed=4):
        e_p, e_q = pde.efforts(x0)
        g = _np(dH(x0)).ravel()
        # grad H = dz * (e_p, e_q) is the discrete port-Hamiltonian identity the rhs is built on.
        assert_allclose(g, pde.dz * np.concatenate([e_p, e_q]), rtol=0, atol=1e-10 * np.abs(g).max())
        J = _np(Jr(x0))
        eps = 1e-6  # rhs has entries ~1e3 and curvature on the kernel length scales: FD error < 1e-6 rel
        E = np.eye(pde.n_state) * eps
        fd = np.column_stack([(pde.rhs(0, x0 + E[i]) - pde.rhs(0, x0 - E[i])) / (2 * eps) for i in range(pde.n_state)])
        assert_allclose(J, fd, rtol=0, atol=1e-6 * np.abs(fd).max())


def test_step_and_rollout_match_numpy_rk4(model, exported):
    pde = model.pde(GRID)
    x0 = _x0(pde)
    for dt in (1e-3, DT):
        ref = _rk4(lambda y: pde.rhs(0.0, y), x0, dt)
        got = _np(exported["step"](x0, dt)).ravel()
        assert_allclose(got, ref, rtol=0, atol=1e-10 * np.abs(ref).max())
    S = _np(exported["rollout"](x0))
    assert S.shape == (GRID, HORIZON)
    ref = _np_rollout(pde, x0, DT, HORIZON)
    assert_allclose(S, ref, rtol=0, atol=1e-10 * np.abs(ref).max())


def _variant(model, *, c, force):
    m = copy.copy(model)
    m.c_, m.force_ = c, force
    return m


def _energies(ex, x0, dt, n):
    x, H = x0, [float(ex["energy"](x0))]
    for _ in range(n):
        x = _np(ex["step"](x, dt)).ravel()
        H.append(float(ex["energy"](x)))
    return np.array(H)


def test_energy_conserved_to_rk4_order_without_damping_and_decreasing_with_damping(model):
    x0 = _x0(model.pde(GRID), amplitude=0.03, seed=5)
    ex0 = export_functions(_variant(model, c=0.0, force=0.0), horizon=1, grid=GRID, samples=2)
    T = 0.1
    drift = {}
    for dt in (2e-3, 1e-3):
        H = _energies(ex0, x0, dt, int(round(T / dt)))
        drift[dt] = np.abs(H - H[0]).max() / abs(H[0])
    # RK4 on a Hamiltonian system: the energy error after a fixed time is O(dt^4), so halving dt divides
    # it by ~16; accept 8..32 (the leading term dominates at these steps), and small in absolute terms.
    ratio = drift[2e-3] / drift[1e-3]
    assert 8 < ratio < 32, drift
    assert drift[1e-3] < 1e-6
    exc = export_functions(_variant(model, c=max(model.c_, 0.02), force=0.0), horizon=1, grid=GRID, samples=2)
    H = _energies(exc, x0, DT, 60)
    assert np.all(np.diff(H) <= 1e-12 * abs(H[0]))
    assert H[-1] < H[0] * (1 - 1e-3)  # and it really dissipates


def test_parametric_weights_are_an_input(model):
    ex = export_functions(model, horizon=2, grid=GRID, samples=2, parametric=True)
    pde = model.pde(GRID)
    x = _random_states(pde, 1, seed=6)[0]
    w = np.asarray(ex.manifest["parameters"]["w"])
    assert ex["rhs"].name_in() == ["x", "w"]
    ref = pde.rhs(0, x)
    assert_allclose(_np(ex["rhs"](x, w)).ravel(), ref, rtol=0, atol=1e-10 * np.abs(ref).max())
    # Other weights (an online update) give the expansion with those weights, without rebuilding.
    other = copy.copy(model.mean_)
    object.__setattr__(other, "weights", 0.5 * model.mean_.weights[::-1].copy())
    ref2 = model.pde(GRID, density=other).rhs(0, x)
    assert_allclose(_np(ex["rhs"](x, other.weights.ravel())).ravel(), ref2, rtol=0, atol=1e-10 * np.abs(ref2).max())
    S = _np(ex["rollout"](x, w))
    assert_allclose(S, _np_rollout(pde, x, ex.manifest["horizon"]["dt"], 2), rtol=0, atol=1e-10 * np.abs(S).max())


# ---------------------------------------------------------------------- forecast
def test_forecast_equals_rk4_ensemble_of_its_densities(model, exported):
    x0 = _x0(model.pde(GRID))
    mean, std = (_np(a) for a in exported["forecast"](x0, 0))
    assert mean.shape == std.shape == (GRID, HORIZON)
    ref_mean, ref_std = _np_forecast(model, exported.mean_density, exported.samples, x0, DT, HORIZON)
    scale = np.abs(ref_mean).max()
    assert_allclose(mean, ref_mean, rtol=0, atol=1e-10 * scale)
    assert_allclose(std, ref_std, rtol=0, atol=1e-9 * scale)  # sqrt near small variances loses some digits
    assert np.all(std[0] == 0) and np.all(std[1:-1] > 0)


def test_forecast_alone_is_the_exports_forecast(model, exported):
    # What a forecaster builds (forecast_function) is the export's forecast: the same densities and draws
    # from the same seed, so the same values exactly, and the same approximation report.
    from piml_casadi.export import ExportConfig, forecast_function

    f, info = forecast_function(model, ExportConfig(horizon=HORIZON, dt=DT, grid=GRID, samples=SAMPLES, seed=3))
    x0 = _x0(model.pde(GRID))
    chol = np.diag(np.full(x0.size, 1e-3))
    for a, b in zip(f(x0, chol), exported["forecast"](x0, chol)):
        assert np.array_equal(_np(a), _np(b))
    assert info == exported.manifest["forecast"]["approximation"]


def test_forecast_with_initial_state_uncertainty(model, exported):
    # Sample k starts from x0 + x0_chol xi_k with the draws fixed at export time, the mean member from x0.
    x0 = _x0(model.pde(GRID))
    chol = np.tril(np.random.default_rng(3).uniform(0, 2e-3, (x0.size, x0.size)))
    mean, std = (_np(a) for a in exported["forecast"](x0, chol))
    starts = x0[:, None] + chol @ exported.state_draws
    ref_mean, ref_std = _np_forecast(model, exported.mean_density, exported.samples, x0, DT, HORIZON, starts=starts)
    scale = np.abs(ref_mean).max()
    assert_allclose(mean, ref_mean, rtol=0, atol=1e-10 * scale)
    assert_allclose(std, ref_std, rtol=0, atol=1e-9 * scale)
    # the state spread adds to the model spread, and the mean member does not move with it
    mean0, std0 = (_np(a) for a in exported["forecast"](x0, 0))
    assert np.mean(std[1:-1]) > np.mean(std0[1:-1])
    assert np.array_equal(mean, mean0)


def test_forecast_close_to_the_exact_samples(model, exported):
    """The Chebyshev samples against the exact pathwise samples they replace (the approximation)."""
    info = exported.manifest["forecast"]["approximation"]
    assert info["form"] == "chebyshev" and info["met"]
    assert max(info["rel_rms_grad_error_per_sample"]) <= 1e-6
    x0 = _x0(model.pde(GRID))
    mean, std = (_np(a) for a in exported["forecast"](x0, 0))
    ref_mean, ref_std = _np_forecast(model, model.mean_, exported.exact_samples, x0, DT, HORIZON)
    # A relative gradient error of 1e-6 changes the dynamics by ~1e-6 relative; over 10 steps (well under
    # a period) the deflections differ by ~1e-6 of their size. 1e-4 leaves margin for the error maximum
    # exceeding its RMS.
    scale = np.abs(ref_mean).max()
    assert np.abs(mean - ref_mean).max() < 1e-4 * scale
    assert np.abs(std - ref_std).max() < 1e-4 * scale


def test_compact_members_gradients_at_the_data(model, exported):
    """The compact members against the exact densities at the model's data points (inside the region)."""
    info = exported.manifest["forecast"]["approximation"]
    P, Q = (np.asarray(model.mean_.centres)[:, k] for k in (0, 1))
    dens = [exported.mean_density, *exported.samples]
    exact = [model.mean_, *exported.exact_samples]
    reported = [info["rel_rms_grad_error_at_data_mean"], *info["rel_rms_grad_error_at_data_per_sample"]]
    for fit, ex, rep in zip(dens, exact, reported):
        (ap, aq), (gp, gq) = fit.grad(P, Q), ex.grad(P, Q)
        err = max(np.sqrt(np.mean((ap - gp) ** 2) / np.mean(gp**2)), np.sqrt(np.mean((aq - gq) ** 2) / np.mean(gq**2)))
        assert err == pytest.approx(rep, rel=1e-9)  # the manifest reports what the members do
        # the rule bounds the error over the region (1e-6); at the data it may differ by the ratio of the
        # gradients' sizes there to the region's, a few times here: 1e-5 is the margin, 1e-4 of a
        # forecast's size the budget of test_forecast_close_to_the_exact_samples
        assert err < 1e-5


def test_exact_sample_forecast_matches_reference(model):
    ex = export_functions(model, horizon=3, grid=GRID, samples=2, seed=1, sample_form="exact")
    x0 = _x0(model.pde(GRID), seed=2)
    mean, std = (_np(a) for a in ex["forecast"](x0, 0))
    ref_mean, ref_std = _np_forecast(model, model.mean_, model.sample(2, seed=1), x0, DT, 3)
    scale = np.abs(ref_mean).max()
    assert_allclose(mean, ref_mean, rtol=0, atol=1e-10 * scale)
    assert_allclose(std, ref_std, rtol=0, atol=1e-9 * scale)


def test_chebyshev_fit_is_exact_for_polynomials():
    class Poly:
        def h(self, p, q):
            return p**2 / 2 + 3 * q**2 + 0.5 * p * q**3

        def grad(self, p, q):
            return p + 0.5 * q**3, 6 * q + 1.5 * p * q**2

    box = np.array([[-1.0, 2.0], [-0.5, 0.3]])
    fit = fit_chebyshev(Poly(), box, 4)
    rng = np.random.default_rng(7)
    P, Q = rng.uniform(-1, 2, 100), rng.uniform(-0.5, 0.3, 100)
    for a, b in zip(fit.grad(P, Q), Poly().grad(P, Q)):
        assert_allclose(a, b, rtol=0, atol=1e-12)  # a degree-4 h is in the basis: only rounding remains
    assert_allclose(fit.h(P, Q), Poly().h(P, Q), rtol=0, atol=1e-12)


# ---------------------------------------------------------------------- deflection_at
def test_deflection_at_interpolates_and_is_differentiable(model, exported):
    pde = model.pde(GRID)
    x0 = _x0(pde)
    mean, std = (_np(a) for a in exported["forecast"](x0, 0))
    f = lambda z, k, a, b: exported["deflection_at"](z, k, a, b, x0, 0)  # noqa: E731 - the state is fixed here
    for j in (0, 5, GRID - 1):
        for k in (1, 4, HORIZON):
            s, sd, pt, _ = (_np(a).ravel() for a in f(pde.z[j], k, mean, std))
            assert abs(s[0] - mean[j, k - 1]) < 1e-12 and abs(sd[0] - std[j, k - 1]) < 1e-12
            assert_allclose(pt, [pde.z[j], mean[j, k - 1], 0.0], atol=1e-12)
    # linear in the horizon step between columns
    s = float(f(0.2, 2.5, mean, std)[0])
    s2, s3 = float(f(0.2, 2, mean, std)[0]), float(f(0.2, 3, mean, std)[0])
    assert abs(s - 0.5 * (s2 + s3)) < 1e-13
    z = ca.MX.sym("z")
    dz = ca.Function("d", [z], [ca.jacobian(f(z, 3, mean, std)[0], z)])
    for z0 in (0.05, 0.17, 0.33):
        eps = 1e-6  # smooth sine series: central-difference error ~ s''' eps^2, far below 1e-6 relative
        fd = (float(f(z0 + eps, 3, mean, std)[0]) - float(f(z0 - eps, 3, mean, std)[0])) / (2 * eps)
        assert abs(float(dz(z0)) - fd) < 1e-6 * max(1.0, abs(fd))


def test_deflection_at_world_coordinates(model):
    ex = export_functions(model, horizon=2, grid=GRID, samples=2, anchor=(1.0, 2.0), angle=np.pi / 2)
    A = np.ones((GRID, 2)) * 0.01
    x0 = np.zeros(2 * GRID - 3)
    pt = _np(ex["deflection_at"](0.1, 1, A, A, x0, 0)[2]).ravel()
    s = float(ex["deflection_at"](0.1, 1, A, A, x0, 0)[0])
    assert_allclose(pt, [1.0 - s, 2.0 + 0.1, 0.0], atol=1e-12)  # chord along +y, deflection along -x


def test_opti_with_deflection_at_constraint_solves_with_ipopt(model, exported):
    pde = model.pde(GRID)
    x0 = _x0(pde, amplitude=0.04)
    mean, std = (_np(a) for a in exported["forecast"](x0, 0))
    f = lambda z, k, a, b: exported["deflection_at"](z, k, a, b, x0, 0)  # noqa: E731 - the state is fixed here
    opti = ca.Opti()
    z, y = opti.variable(), opti.variable()
    k = opti.parameter()
    s_mean, s_std = f(z, k, mean, std)[:2]
    radius, kappa = 0.01, 2.0
    # A robot point wants to sit at (0.3 * L, -0.1), below the obstacle, but must keep above the
    # obstacle's lower band minus its radius... i.e. stay clear of the band: y <= s - kappa std - r.
    opti.minimize((z - 0.3 * pde.length) ** 2 + (y - 0.05) ** 2)
    opti.subject_to(y <= s_mean - kappa * s_std - radius)
    opti.subject_to(opti.bounded(0.02, z, pde.length - 0.02))
    opti.set_value(k, HORIZON)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    sol = opti.solve()
    assert sol.stats()["success"]
    zs, ys = sol.value(z), sol.value(y)
    sm, ss = (float(a) for a in f(zs, HORIZON, mean, std)[:2])
    assert ys <= sm - kappa * ss - radius + 1e-7


# ---------------------------------------------------------------------- files, C code, clients
def test_write_export_files_and_manifest(model, exported, tmp_path):
    out = tmp_path / "exp"
    path = write_export(exported, out)
    man = json.loads(path.read_text())
    assert sorted(p.name for p in out.iterdir()) == sorted([f"{n}.casadi" for n in FUNCTION_NAMES]
                                                               + ["manifest.json", "acados_model.py", "do_mpc_template.py"])
    assert man["model_hash"] == model_hash(model)
    fc = man["functions"]["forecast"]
    assert fc["inputs"] == [{"name": "x0", "shape": [2 * GRID - 3, 1]},
                            {"name": "x0_chol", "shape": [2 * GRID - 3, 2 * GRID - 3]}]
    assert fc["outputs"] == [{"name": "mean", "shape": [GRID, HORIZON]}, {"name": "std", "shape": [GRID, HORIZON]}]
    assert man["graph_sizes"]["rhs"]["n_instructions"] > 0
    # the per-point SX graph rhs calls is far below the 20000-instruction budget
    assert man["graph_sizes"]["mean_grad_point (SX, called per point by rhs)"]["n_instructions"] < 20000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left
    write_export(exported, out)  # replacing an existing export works
    assert (out / "rhs.casadi").is_file()


# The start of a client script: piml_casadi cannot be imported, casadi and numpy can.
BLOCK_PACKAGE = textwrap.dedent('''
    import importlib.abc, sys
    class _Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] == "piml_casadi":
                raise ImportError("piml_casadi is blocked in this client")
    sys.meta_path.insert(0, _Block())
    import casadi, numpy as np
''')
_CLIENT = BLOCK_PACKAGE + textwrap.dedent('''
    try:
        import piml_casadi
        raise SystemExit("piml_casadi importable")
    except ImportError:
        pass
    import json
    d, inp, out = sys.argv[1], sys.argv[2], sys.argv[3]
    data = dict(np.load(inp))
    codegen = json.load(open(d + "/manifest.json")).get("codegen", {})
    res = {}
    for name, args in (("hamiltonian", ["p", "q"]), ("hamiltonian_var", ["p", "q"]), ("energy", ["x"]),
                       ("rhs", ["x"]), ("step", ["x", "dt"]), ("rollout", ["x"]), ("forecast", ["x", "S"]),
                       ("deflection_at", ["z", "k", "A", "B", "x", "S"])):
        f = casadi.Function.load(d + "/" + name + ".casadi")
        vals = f(*[data[a] for a in args])
        vals = vals if isinstance(vals, tuple) else (vals,)
        for i, v in enumerate(vals):
            res[name + str(i)] = np.array(v)
        if len(sys.argv) > 4 and name in codegen["functions"]:
            g = casadi.external(codegen["functions"][name], d + "/" + codegen["library"])
            gv = g(*[data[a] for a in args])
            gv = gv if isinstance(gv, tuple) else (gv,)
            for i, v in enumerate(gv):
                res["c_" + name + str(i)] = np.array(v)
    np.savez(out, **res)
''')


def test_round_trip_in_a_process_without_the_package_and_generated_c(model, exported, codegen_dir, tmp_path):
    pde = model.pde(GRID)
    x = _x0(pde)
    A = np.random.default_rng(8).uniform(-0.01, 0.01, (GRID, HORIZON))
    S = np.tril(np.random.default_rng(9).uniform(0, 1e-3, (x.size, x.size)))  # x0_chol, a small covariance
    data = {"p": np.array(0.3), "q": np.array(-0.1), "x": x, "dt": np.array(0.002), "z": np.array(0.1),
            "k": np.array(2.0), "A": A, "B": np.abs(A), "S": S}
    np.savez(tmp_path / "in.npz", **data)
    script = tmp_path / "client.py"
    script.write_text(_CLIENT)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([sys.executable, "-I", str(script), str(codegen_dir), str(tmp_path / "in.npz"),
                          str(tmp_path / "out.npz"), "c"], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    got = dict(np.load(tmp_path / "out.npz"))
    args = {"hamiltonian": ["p", "q"], "hamiltonian_var": ["p", "q"], "energy": ["x"], "rhs": ["x"],
            "step": ["x", "dt"], "rollout": ["x"], "forecast": ["x", "S"],
            "deflection_at": ["z", "k", "A", "B", "x", "S"]}
    for name, a in args.items():
        vals = exported[name](*[data[v] for v in a])
        vals = vals if isinstance(vals, tuple) else (vals,)
        for i, v in enumerate(vals):
            ref = _np(v)
            # the loaded file is the same graph: identical numbers
            assert_allclose(got[f"{name}{i}"].reshape(ref.shape), ref, rtol=0, atol=0)
            if name in C_EXCLUDED_BY_DEFAULT:  # not in the default C build
                assert f"c_{name}{i}" not in got
                continue
            # generated C evaluates the same operations (compiled with -O3, no fast-math), possibly
            # contracted into fused multiply-adds: rounding-level differences only
            assert_allclose(got[f"c_{name}{i}"].reshape(ref.shape), ref, rtol=1e-12,
                            atol=1e-12 * max(1.0, np.abs(ref).max()))
    # the manifest records the generated files, named by the prefix
    cg = json.loads((codegen_dir / "manifest.json").read_text())["codegen"]
    assert cg["library"] == f"lib{cg['prefix']}.so" and (codegen_dir / cg["library"]).is_file()


def test_do_mpc_client_runs_the_exported_rhs(model, codegen_dir):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import do_mpc
    rhs = ca.Function.load(str(codegen_dir / "rhs.casadi"))
    step = ca.Function.load(str(codegen_dir / "step.casadi"))
    n = rhs.size1_in(0)
    dmodel = do_mpc.model.Model("continuous", "MX")
    x = dmodel.set_variable(var_type="_x", var_name="x", shape=(n, 1))
    dmodel.set_variable(var_type="_u", var_name="u", shape=(1, 1))  # do-mpc needs an input; unused
    dmodel.set_rhs("x", rhs(x))
    dmodel.setup()
    dt = 2e-3
    sim = do_mpc.simulator.Simulator(dmodel)
    # Adams with functional iteration: the string is not stiff at this grid, and it spares CVODES the
    # dense Jacobian of the mapped rhs at every step (10 times faster).
    sim.set_param(t_step=dt, integration_tool="cvodes", abstol=1e-10, reltol=1e-10,
                  integration_opts={"linear_multistep_method": "adams", "nonlinear_solver_iteration": "functional"})
    sim.setup()
    x0 = _x0(model.pde(GRID), amplitude=0.03)
    sim.x0 = x0
    xs, xr = x0.copy(), x0.copy()
    worst = 0.0
    for _ in range(100):
        xs = np.asarray(sim.make_step(np.zeros((1, 1)))).ravel()
        xr = _np(step(xr, dt)).ravel()
        worst = max(worst, np.abs(xs - xr).max())
    # Reference: RK4's own error over these 100 steps, from one step of dt vs two of dt/2 (Richardson):
    # the do-mpc trajectory must agree with RK4 to within a few times that, plus CVODES' own error
    # (tolerance 1e-10 per step, accumulated over a few hundred internal steps: < 1e-8 relative).
    xh = x0.copy()
    xf = x0.copy()
    for _ in range(100):
        xf = _np(step(xf, dt)).ravel()
        xh = _np(step(_np(step(xh, dt / 2)).ravel(), dt / 2)).ravel()
    rk4_err = np.abs(xf - xh).max() * 16 / 15
    assert worst <= 10 * rk4_err + 1e-8 * np.abs(xr).max(), (worst, rk4_err)
    assert worst < 1e-4 * np.abs(xr).max()  # and both are close in absolute terms


# ---------------------------------------------------------------------- bad input and CLI
@pytest.mark.parametrize("kwargs, match", [
    ({"horizon": 0}, "horizon"), ({"grid": 0}, "grid"), ({"grid": 2}, "grid"), ({"samples": 1}, "samples"),
    ({"dt": -1.0}, "dt"), ({"sample_form": "spline"}, "sample_form"), ({"horizon": 2.5}, "integer"),
])
def test_bad_options_raise_config_error(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        ExportConfig(**kwargs)


def test_unfitted_model_and_unknown_option(model):
    with pytest.raises(ConfigError, match="fitted"):
        export_functions(GPdPHS())
    with pytest.raises(ConfigError, match="Unknown export option"):
        export_functions(model, horizonn=3)


def test_unwritable_targets(exported, tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        write_export(exported, tmp_path / "missing" / "exp")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ConfigError, match="is a file"):
        write_export(exported, tmp_path / "afile")


def test_failed_write_leaves_nothing(exported, tmp_path, monkeypatch):
    class Broken:
        def save(self, path):
            raise OSError("disk full")

    broken = type(exported)(functions={**exported.functions, "step": Broken()}, manifest=exported.manifest)
    with pytest.raises(OSError):
        write_export(broken, tmp_path / "exp")
    assert list(tmp_path.iterdir()) == []


def test_missing_compiler_writes_nothing(exported, tmp_path):
    with pytest.raises(ConfigError, match="compiler"):
        write_export(exported, tmp_path / "exp", codegen=True, compiler="no-such-cc-piml")
    assert list(tmp_path.iterdir()) == []


def test_export_does_not_modify_the_model(model):
    before = model_hash(model), model._M.copy(), model._L.copy()
    export_functions(model, horizon=1, grid=5, samples=2)
    assert model_hash(model) == before[0]
    assert np.array_equal(model._M, before[1]) and np.array_equal(model._L, before[2])


def test_cli_export_json_and_errors(model_file, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["export", str(model_file), "-o", str(out), "--horizon", "3", "--samples", "2", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["horizon"] == 3 and (out / "forecast.casadi").is_file()
    man = json.loads((out / "manifest.json").read_text())
    assert man["functions"]["forecast"]["outputs"][0]["shape"] == [20, 3]
    assert man["model_file"]["name"] == "model.npz"
    # bad input: one-line messages, exit code 1
    assert main(["export", str(model_file), "-o", str(tmp_path / "x"), "--grid", "0"]) == 1
    assert "`grid`" in capsys.readouterr().err
    assert main(["export", str(model_file), "-o", str(tmp_path / "no" / "x")]) == 1
    assert "does not exist" in capsys.readouterr().err
    with np.load(model_file) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"]))
    meta["version"] = 999
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "v999.npz", **arrays)
    assert main(["export", str(tmp_path / "v999.npz"), "-o", str(tmp_path / "y")]) == 1
    assert "version" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()
    with pytest.raises(ModelFileError):
        from piml_casadi.gp import load_model

        load_model(tmp_path / "v999.npz")


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["export", "--help"])
    assert exc.value.code == 0
    assert "--codegen" in capsys.readouterr().out


def test_members_leaving_the_fit_region_stay_bounded_and_match_reference(model, exported):
    """Outside the Chebyshev region a member's gradient is held at the boundary (SX and numpy alike)."""
    d = exported.samples[0]
    (p0, p1), (q0, q1) = d.box
    inside = d.grad(np.array([p1]), np.array([q1]))
    outside = d.grad(np.array([p1 + 5.0]), np.array([q1 + 3.0]))
    assert_allclose(np.ravel(outside), np.ravel(inside), rtol=0, atol=0)
    x0 = _x0(model.pde(GRID), amplitude=0.3)  # strains well beyond the region the data visit
    _, q = model.pde(GRID).split_state(x0)
    assert np.abs(q).max() > q1
    mean, std = (_np(a) for a in exported["forecast"](x0, 0))
    ref_mean, ref_std = _np_forecast(model, exported.mean_density, exported.samples, x0, DT, HORIZON)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(std))
    scale = np.abs(ref_mean).max()
    assert_allclose(mean, ref_mean, rtol=0, atol=1e-10 * scale)
    assert_allclose(std, ref_std, rtol=0, atol=1e-9 * scale)
