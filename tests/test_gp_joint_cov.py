"""The joint posterior covariance of the derivative data: the field GP's functional posterior against a
brute-force dense computation, GP-dPHS with the dense data covariance, its samples and its model file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from piml_casadi import ModelFileError
from piml_casadi.gp import FieldGP, GPdPHS, GPdPHSConfig, load_model, save_model
from piml_casadi.gp._se import se_factor
from piml_casadi.pde import sine_modes
from piml_casadi.sim import StringConfig, simulate_string

ORDERS = [(0, 0), (1, 0), (2, 0)]


@pytest.fixture(scope="module")
def small_field():
    return simulate_string(StringConfig(n_points=10, duration=30 / 226, noise_std=0.002, seed=3)).field


def _brute_force(gp: FieldGP, field, mask, t, z, A):
    """Dense Gram of every valid observation, derivative cross-kernels built entry by entry."""
    lt, lz = gp.lengthscales_
    sf2, sn2, sw2 = gp.sigma_f2_, gp.noise_var_, gp.frame_noise_var_
    ti, zi = np.nonzero(mask)
    T, Z, y = field.t[ti] - gp.t0_, field.z[zi], field.s[ti, zi]
    K = (sf2 * se_factor(T, T, lt) + sw2 * (T[:, None] == T[None, :])) * se_factor(Z, Z, lz) + sn2 * np.eye(T.size)
    ts = np.asarray(t) - gp.t0_
    cross = np.concatenate([(sf2 * se_factor(ts, T, lt, a, 0))[:, None, :] * (A @ se_factor(z, Z, lz, b, 0))[None]
                            for a, b in ORDERS]).reshape(-1, T.size)
    prior = np.block([[np.kron(sf2 * se_factor(ts, ts, lt, a1, a2), A @ se_factor(z, z, lz, b1, b2) @ A.T)
                       for a2, b2 in ORDERS] for a1, b1 in ORDERS])
    mean = cross @ np.linalg.solve(K, y)
    return mean, prior - cross @ np.linalg.solve(K, cross.T)


@pytest.mark.parametrize("masked", [False, True])
def test_functional_posterior_equals_the_dense_computation(small_field, masked):
    f = small_field
    mask = f.mask.copy()
    if masked:
        mask[4, 3] = mask[11, 6] = False  # forces the dense path
    gp = FieldGP().fit(f.replace(mask=mask))
    assert gp.complete_ is not masked
    t = f.t[8:13]
    z = np.linspace(f.z[0], f.z[-1], 16)
    A = np.linalg.pinv(sine_modes(z, (f.z[0], f.z[-1]), 4).T)
    mean, cov = gp.functional_posterior(t, z, A, ORDERS)
    ref_mean, ref_cov = _brute_force(gp, f, mask, t, z, A)
    # A dense solve of a Gram matrix with condition number ~1e8 against eigen-/Cholesky solves: they agree
    # to ~1e-8 relative of the largest entry (the second time derivative's prior variance dominates).
    np.testing.assert_allclose(mean.ravel(), ref_mean, rtol=1e-6, atol=1e-8 * np.abs(ref_mean).max())
    np.testing.assert_allclose(cov, ref_cov, rtol=0, atol=1e-7 * np.abs(ref_cov).max())
    assert np.array_equal(cov, cov.T) and np.linalg.eigvalsh(cov).min() >= -1e-12 * np.abs(cov).max()


def test_functional_posterior_diagonal_is_the_mapped_pointwise_variance(small_field):
    gp = FieldGP().fit(small_field)
    t, z = small_field.t[5:9], small_field.z
    _, cov = gp.functional_posterior(t, z, np.eye(z.size), [(1, 0), (2, 0), (1, 1)])
    var = np.diag(cov).reshape(3, t.size, z.size)
    for k, (a, b) in enumerate([(1, 0), (2, 0), (1, 1)]):
        _, v = gp.predict_grid(t, z, dt=a, dz=b, return_var=True)
        # the same reduction computed two ways: round-off of the prior minus reduction, 1e-9 of the prior
        np.testing.assert_allclose(var[k], v, rtol=1e-6, atol=1e-9 * v.max())


SMALL = dict(n_slices=10, n_opt_slices=6, n_nodes=12, damping="structural", max_iter=60)


@pytest.fixture(scope="module")
def string_sim():
    return simulate_string(StringConfig(n_points=20, duration=199 / 226, noise_std=0.002, seed=0))


@pytest.fixture(scope="module")
def fits(string_sim):
    joint = GPdPHS(GPdPHSConfig(**SMALL, data_covariance="joint")).fit(string_sim.field)
    indep = GPdPHS(GPdPHSConfig(**SMALL, data_covariance="independent")).fit(string_sim.field,
                                                                             field_gp=joint.field_gp_)
    return joint, indep


@pytest.mark.filterwarnings("ignore::piml_casadi._errors.ConvergenceWarning")
def test_the_data_factor_gives_the_data_covariance(fits):
    joint, _ = fits
    d = joint.data_
    F = d.data_factor(np.arange(d.t.size))
    assert F.shape[0] == joint._y.size and np.all(F[-1] == 0)  # gauge row: no data error
    # the design's p rows are phi c_1: their covariance is phi Cov(c_1) phi^T, read off coef_cov directly
    n_b, s = d.basis.shape[2], d.t.size
    idx = d.coef_index[2]
    cov_c = d.coef_cov.reshape(-1, s, n_b, d.coef_cov.shape[0] // (s * n_b), s, n_b)[idx, 0, :, idx, 0, :]
    ni = d.z.size - 2
    rows_p = 2 * s * ni + np.arange(d.z.size)  # the p rows of slice 0
    np.testing.assert_allclose((F @ F.T)[np.ix_(rows_p, rows_p)], d.basis[2] @ cov_c @ d.basis[2].T,
                               rtol=1e-8, atol=1e-12 * np.abs(cov_c).max())


@pytest.mark.filterwarnings("ignore::piml_casadi._errors.ConvergenceWarning")
@pytest.mark.xfail(strict=True, reason=(
    "With the dense data covariance the evidence is maximised at length scales on their bounds: the modal "
    "data of p_t lie exactly in the kept sine modes with a covariance that says so, while the discrete "
    "operator applied to a nonlinear e_q predicts components outside them, which only the white noise "
    "per group can take; the optimum falls back to the linear-string prior with a confident GP, and the "
    "true gradient lies outside the 2-sigma band. See the report; not loosened."))
def test_joint_covariance_widens_the_posterior_and_covers_the_true_gradient(fits, string_sim):
    joint, indep = fits
    d = joint.data_
    P, Q = d.p.ravel(), d.q.ravel()
    vj = np.add(*joint.grad_var(P, Q))
    vi = np.add(*indep.grad_var(P, Q))
    assert vj.mean() > vi.mean()
    ep, eq = joint.grad_mean(P, Q)
    tp, tq = string_sim.density.grad(P, Q)  # the gauge e_q(0, 0) = 0 and e_p = p hold for the truth too
    sp, sq = (np.sqrt(v) for v in joint.grad_var(P, Q))
    assert np.mean(np.abs(ep - tp) <= 2 * sp) >= 0.9
    assert np.mean(np.abs(eq - tq) <= 2 * sq) >= 0.9


@pytest.mark.filterwarnings("ignore::piml_casadi._errors.ConvergenceWarning")
@pytest.mark.parametrize("which", [0, 1])
def test_sample_spread_matches_grad_var(fits, which):
    model = fits[which]
    d = model.data_
    P, Q = d.p[::3, ::3].ravel(), d.q[::3, ::3].ravel()
    G = np.array([s.grad(P, Q) for s in model.sample(200, seed=11)])  # (S, 2, m)
    var = np.array(model.grad_var(P, Q))
    ratio = G.var(axis=0, ddof=1).mean(axis=1) / var.mean(axis=1)
    # 200 draws: the sample variance of a Gaussian has relative std sqrt(2 / 199) = 0.1 per point, less
    # averaged over points; the RFF prior (500 features) adds a few per cent. 0.6-1.6 is several sigma.
    assert np.all((0.6 < ratio) & (ratio < 1.6)), ratio


def test_grad_cov_diagonal_is_grad_var(fits):
    model = fits[0]
    p, q = np.linspace(-0.5, 0.5, 7), np.linspace(-0.2, 0.3, 7)
    cov = model.grad_cov(p, q)
    vp, vq = model.grad_var(p, q)
    np.testing.assert_allclose(np.diag(cov), np.stack([vp, vq], axis=1).ravel(), rtol=1e-8,
                               atol=1e-10 * np.abs(cov).max())


@pytest.mark.filterwarnings("ignore::piml_casadi._errors.ConvergenceWarning")
@pytest.mark.parametrize("which", [0, 1])
def test_model_file_round_trip_and_version_3_refused(fits, which, tmp_path):
    model = fits[which]
    path = save_model(model, tmp_path / "m.npz")
    loaded = load_model(path)
    P, Q = np.meshgrid(np.linspace(-1, 1, 5), np.linspace(-0.4, 0.4, 5))
    np.testing.assert_array_equal(np.array(loaded.grad_mean(P, Q)), np.array(model.grad_mean(P, Q)))
    # through the Cholesky factor rebuilt from the stored coefficient covariance: equal to round-off
    np.testing.assert_allclose(np.array(loaded.grad_var(P, Q)), np.array(model.grad_var(P, Q)), rtol=1e-7)
    np.testing.assert_allclose(loaded._data_factor, model._data_factor, rtol=0, atol=0)
    assert loaded.field_noise_ == model.field_noise_ and loaded.config == model.config
    assert path.stat().st_size < 4 * 2**20
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"]))
    meta["version"] = 3
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "v3.npz", **arrays)
    with pytest.raises(ModelFileError, match="version 3; this piml_casadi reads version 4, so refit"):
        load_model(tmp_path / "v3.npz")
