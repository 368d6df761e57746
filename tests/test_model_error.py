"""Tests of the forecast's own uncertainty: the camera's frame noise in the state estimate, the process
noise that makes the std grow with lead time, and the causal motion estimate the online band scores.

The linear string (h = p^2/2 + T q^2/2, structural damping) is exactly its own linearisation, so on its
trajectories every linear-Gaussian statement is exact and checkable by Monte Carlo.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.linalg import expm

from piml_casadi import ConfigError, DataError, DeflectionField
from piml_casadi.forecast import MovingHorizonEstimator, ObservationNoise, ProcessNoise, fit_process_noise
from piml_casadi.gp import FieldGP
from piml_casadi.motion import RecentMotion, recent_motion
from piml_casadi.pde import StringPDE

FPS = 226.0  # the camera rate of the recordings [Hz]


@pytest.fixture(scope="module")
def pde(linear_pde) -> StringPDE:
    return linear_pde


def _trajectory(pde: StringPDE, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    z = pde.z / pde.length
    x0 = pde.state_from_deflection(0.03 * np.sin(np.pi * z) - 0.008 * np.sin(2 * np.pi * z), 0.2 * np.sin(np.pi * z))
    t = np.arange(n_frames) / FPS
    sol = pde.solve(x0, t, rtol=1e-11, atol=1e-14)
    assert sol.success
    return t, sol.s


# ----------------------------------------------------------------------------- frame noise
def test_frame_noise_covariance_is_the_true_sampling_covariance(pde):
    """With noise shared by the points of a frame, the estimate's covariance under that noise is its true
    spread over noise draws, and the white-noise covariance understates it."""
    noise = ObservationNoise(white_var=0.0005**2, frame_var=0.002**2, frame_lengthscale=0.1)
    t, s = _trajectory(pde, 30)
    rng = np.random.default_rng(0)
    L = np.linalg.cholesky(noise.covariance(pde.z[1:-1]))
    gls = MovingHorizonEstimator(pde, window=30, n_modes=4, noise=noise)
    ols = MovingHorizonEstimator(pde, window=30, n_modes=4)
    j = 5
    est_g, est_o, var_g, var_o = [], [], [], []
    for _ in range(300):
        noisy = s.copy()
        noisy[:, 1:-1] += rng.standard_normal((s.shape[0], pde.grid - 2)) @ L.T
        field = DeflectionField(t=t, z=pde.z, s=noisy)
        g, o = gls.estimate(field, initial="zero"), ols.estimate(field, initial="zero")
        est_g.append(g.s[j]), est_o.append(o.s[j]), var_g.append(g.cov[j, j]), var_o.append(o.cov[j, j])
    spread_g = np.var(np.array(est_g) - s[-1, j])
    # 300 draws: the sample variance has a relative standard error of sqrt(2/300) = 8 %; 25 % is three of it.
    assert np.median(var_g) == pytest.approx(spread_g, rel=0.25)
    # White noise treats the 10 interior points of a frame as 10 independent looks: the frame noise (the
    # larger part here) then seems 10 times smaller than it is.
    assert np.median(var_o) < 0.5 * np.var(np.array(est_o) - s[-1, j])
    # The noise model changes the covariance only: the estimate is the same least-squares fit.
    assert_allclose(est_g, est_o, rtol=0, atol=1e-12)
    assert gls.estimate(DeflectionField(t=t, z=pde.z, s=s), initial="zero").noise_var == pytest.approx(noise.point_var)


def test_observation_noise_validation():
    with pytest.raises(ConfigError, match="white_var"):
        ObservationNoise(white_var=0.0)
    with pytest.raises(ConfigError, match="frame_var"):
        ObservationNoise(white_var=1e-6, frame_var=-1.0)
    assert ObservationNoise.from_model(object()) is None


# ----------------------------------------------------------------------------- process noise
def test_process_response_is_the_integrated_covariance(pde):
    """``process_response`` against the Gramian integrated numerically with matrix exponentials."""
    mhe = MovingHorizonEstimator(pde, window=30, n_modes=4)
    A = mhe._V @ np.diag(mhe._w) @ mhe._Vinv
    G = np.zeros((pde.n_state, pde.grid - 2))
    G[: pde.grid - 2] = np.eye(pde.grid - 2)
    D = mhe._D
    lead = np.array([0.0, 0.01, 0.05, 0.12])
    u = np.linspace(0.0, lead[-1], 2401)
    Es = np.stack([expm(A.real * ui) @ G for ui in u])
    integrand = np.einsum("uij,ukj->uik", Es, Es)
    ref = []
    for tau in lead:
        m = u <= tau + 1e-15
        P = np.trapezoid(integrand[m], u[m], axis=0) if m.sum() > 1 else np.zeros_like(integrand[0])
        ref.append(np.diag(D @ P @ D.T))
    ref = np.array(ref).T
    got = mhe.process_response(lead)
    # The trapezoid rule on 2400 steps of 50 us errs by (h^2 / 12) |f''| ~ 1e-7 relative for modes of up
    # to 60 Hz; 1e-4 leaves room for the eigendecomposition's rounding. atol for the fixed ends (exactly 0).
    assert_allclose(got, ref, rtol=1e-4, atol=1e-16)
    assert np.all(np.diff(got[1:-1], axis=1) > 0)  # the error only grows with lead time


def test_fit_process_noise_recovers_a_known_intensity():
    rng = np.random.default_rng(3)
    a = rng.uniform(0.5, 2.0, (40, 12, 10)) * 1e-6
    b = np.broadcast_to(np.linspace(0.1, 4.0, 12)[None, :, None] ** 2, a.shape) * 1e-6
    for q in (0.3, 2.0):
        r = rng.standard_normal(a.shape) * np.sqrt(a + q * b)
        pn = fit_process_noise(r, a, b, max_lead=0.12)
        # 4800 entries: the maximum-likelihood estimate's relative standard error is about 3 %; 12 % is four.
        assert pn.intensity == pytest.approx(q, rel=0.12)
        assert pn.calibrated_ratio == pytest.approx(1.0, abs=0.1) and pn.variance_ratio > pn.calibrated_ratio
    # Residuals smaller than the carried variance need no process noise: exactly zero.
    r = 0.5 * rng.standard_normal(a.shape) * np.sqrt(a)
    assert fit_process_noise(r, a, b).intensity == 0.0


def test_fit_process_noise_bad_input():
    a = np.ones((2, 3, 4))
    with pytest.raises(DataError, match="share a shape"):
        fit_process_noise(np.ones((2, 3)), a, a[0])
    with pytest.raises(DataError, match="No finite"):
        fit_process_noise(np.full_like(a, np.nan), a, a[0])
    with pytest.raises(DataError, match="carried_var"):
        fit_process_noise(a, 0 * a, a[0])
    with pytest.raises(ConfigError, match="intensity"):
        ProcessNoise(intensity=-1.0)


# ----------------------------------------------------------------------------- causal motion
def test_recent_motion_removes_the_noise_causally(pde):
    t, s = _trajectory(pde, 80)
    rng = np.random.default_rng(5)
    noisy = s + 0.002 * rng.standard_normal(s.shape)
    noisy[:, [0, -1]] = 0.0
    field = DeflectionField(t=t, z=pde.z, s=noisy)
    gp = FieldGP().fit(field.select_frames(0, 60))
    hist = field.select_frames(0, 75)
    t_q = float(t[72])
    got = recent_motion(hist, t_q, pde.z, field_gp=gp)
    # Conditioned on 20 frames of 2 mm noise, the posterior std of the motion is well under 1 mm; the raw
    # frame errs by 2 mm per point.
    err = np.abs(got - s[72])
    assert np.sqrt(np.mean(err[1:-1] ** 2)) < 0.5 * 0.002
    assert got[0] == 0.0 and got[-1] == 0.0  # the fixed ends
    # Causal: frames after the history do not change it.
    future = field.replace(s=np.where(t[:, None] > t[74], 1.0, field.s))
    assert_allclose(recent_motion(future.select_frames(0, 75), t_q, pde.z, field_gp=gp), got, rtol=0, atol=0)
    with pytest.raises(DataError, match="outside the recent frames"):
        recent_motion(hist, float(t[76]), pde.z, field_gp=gp)


@pytest.mark.parametrize("masked", [False, True])
def test_recondition_is_a_fresh_fit(pde, masked):
    t, s = _trajectory(pde, 40)
    rng = np.random.default_rng(11)
    noisy = s + 0.002 * rng.standard_normal(s.shape)
    mask = np.ones(s.shape, bool)
    if masked:  # a few missing entries: the dense path
        mask[[3, 8, 15], [4, 9, 2]] = False
    a = DeflectionField(t=t[:20], z=pde.z, s=noisy[:20], mask=mask[:20])
    b = DeflectionField(t=t[20:], z=pde.z, s=noisy[20:], mask=mask[:20])  # same design, later frames
    gp_a = FieldGP().fit(a)
    hp = gp_a.hyperparameters()
    fresh = FieldGP().fit(b, hyperparameters=hp)
    again = gp_a.recondition(b.s, t0=float(b.t[0]))
    assert again.complete_ is not masked
    tq = np.linspace(b.t[2], b.t[-3], 5)
    m1, v1 = fresh.predict_grid(tq, pde.z, dt=1, return_var=True)
    m2, v2 = again.predict_grid(tq, pde.z, dt=1, return_var=True)
    # Both solve the same small systems; what is left is rounding in a different order.
    assert_allclose(m2, m1, rtol=1e-9, atol=1e-12)
    assert_allclose(v2, v1, rtol=1e-9, atol=1e-15)
    assert again.log_marginal_likelihood_ == pytest.approx(fresh.log_marginal_likelihood_, rel=1e-10)
    # The original is untouched.
    refit = FieldGP().fit(a, hyperparameters=hp)
    assert_allclose(gp_a.predict_grid(a.t[5:6], pde.z), refit.predict_grid(a.t[5:6], pde.z), rtol=1e-12, atol=1e-15)
    with pytest.raises(ConfigError, match="shape"):
        gp_a.recondition(b.s[:5], t0=0.0)
    bad = b.s.copy()
    bad[1, 1] = np.nan
    with pytest.raises(DataError, match="non-finite"):
        gp_a.recondition(bad, t0=0.0)


def test_recent_motion_in_a_loop_is_the_fresh_estimate(pde):
    t, s = _trajectory(pde, 90)
    rng = np.random.default_rng(12)
    noisy = s + 0.002 * rng.standard_normal(s.shape)
    noisy[:, [0, -1]] = 0.0
    mask = np.ones(s.shape, bool)
    mask[50:53, 6] = False  # a short dropout: the design changes for a while, then comes back
    field = DeflectionField(t=t, z=pde.z, s=noisy, mask=mask)
    gp = FieldGP().fit(field.select_frames(0, 40))
    z = np.linspace(0.0, pde.length, 9)
    loop = RecentMotion(gp, z)
    refits = 0
    for n in range(40, 90):
        hist = field.select_frames(0, n)
        tq = float(hist.t[-1] - 2.5 / FPS)
        key = loop._key
        got, var = loop(hist, tq, return_var=True)
        refits += key != loop._key
        want, want_var = recent_motion(hist, tq, z, field_gp=gp, return_var=True)
        assert_allclose(got, want, rtol=1e-9, atol=1e-12)
        assert_allclose(var, want_var, rtol=1e-9, atol=1e-15)
    # Conditioned afresh at the start, when the dropout enters and when it has left the window (and
    # while it moves through it, since the masked entries' place in the window changes).
    assert 3 <= refits <= 2 + 20 + 3


def test_recent_motion_variance_and_calibration_target_variance(pde):
    from piml_casadi.forecast import calibration_forecasts
    from piml_casadi.motion import denoised

    t, s = _trajectory(pde, 60)
    rng = np.random.default_rng(6)
    noisy = s + 0.002 * rng.standard_normal(s.shape)
    noisy[:, [0, -1]] = 0.0
    field = DeflectionField(t=t, z=pde.z, s=noisy)
    gp = FieldGP().fit(field)
    mean, var = recent_motion(field, float(t[55]), pde.z, field_gp=gp, return_var=True)
    assert var.shape == mean.shape and var[0] == var[-1] == 0.0
    # 20 frames of 2 mm noise: the posterior variance of the motion lies between 0 and one frame's noise.
    assert np.all(var[1:-1] > 0) and np.all(var[1:-1] < 0.002**2)
    clean, cvar = denoised(field, return_var=True)
    assert cvar.shape == field.s.shape and np.all(cvar[:, [0, -1]] == 0.0)

    class Flat:  # a forecaster of zero motion with a fixed std, for the scoring alone
        def forecast(self, history, times):
            from piml_casadi.forecast import Forecast

            z = history.z
            return Forecast(t=times, z=z, mean=np.zeros((times.size, z.size)), std=np.full((times.size, z.size), 1e-3))

    kw = dict(first_origin=30, last_target=60, horizon=3, dt=1 / FPS, targets=clean)
    _, _, s_plain = calibration_forecasts(Flat(), field, **kw)
    _, _, s_comb = calibration_forecasts(Flat(), field, **kw, target_var=cvar)
    assert np.all(s_plain == 1e-3) and np.all(s_comb >= s_plain)
    # The horizon steps are frames here (dt = 1 / FPS): the added variance is the target's at that frame.
    origins = np.arange(30, 57)
    assert s_comb.shape[0] == origins.size
    for k in range(1, 4):
        assert_allclose(s_comb[:, k - 1] ** 2 - 1e-6, cvar[origins + k], rtol=1e-6, atol=1e-18)
    with pytest.raises(DataError, match="target_var"):
        calibration_forecasts(Flat(), field, **kw, target_var=cvar[:, :3])
