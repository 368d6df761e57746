"""Tests of the moving-horizon state estimator (piml_casadi.forecast.MovingHorizonEstimator).

A linear string (h = p^2/2 + T q^2/2, structural damping) is exactly its own linearisation, so on its
trajectories the estimator's model is exact: a clean trajectory started in the fitted modes is recovered
to the integrator's tolerance, the least-squares covariance is the true sampling covariance under white
noise, and the carried std is the exact linear propagation.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from piml_casadi import ConfigError, DataError, DeflectionField
from piml_casadi.forecast import MovingHorizonEstimator, estimate_state_mhe
from piml_casadi.pde import StringPDE

FPS = 226.0  # the camera rate of the recordings [Hz]


@pytest.fixture(scope="module")
def pde(linear_pde) -> StringPDE:
    return linear_pde


@pytest.fixture(scope="module")
def estimator(pde) -> MovingHorizonEstimator:
    return MovingHorizonEstimator(pde, window=30, n_modes=4)


def _modal_state(pde: StringPDE) -> np.ndarray:
    """A state in the span of the first sine modes: 30 mm and 8 mm of deflection, 0.2 m/s of velocity."""
    z = pde.z / pde.length
    s = 0.03 * np.sin(np.pi * z) - 0.008 * np.sin(2 * np.pi * z)
    v = 0.2 * np.sin(np.pi * z)
    return pde.state_from_deflection(s, v)


def _trajectory(pde: StringPDE, x0: np.ndarray, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n_frames) / FPS
    sol = pde.solve(x0, t, rtol=1e-11, atol=1e-14)
    assert sol.success
    return t, sol.s


def test_recovers_a_clean_modal_trajectory(pde, estimator):
    t, s = _trajectory(pde, _modal_state(pde), 31)
    hist = DeflectionField(t=t[:30], z=pde.z, s=s[:30])
    est = estimator.estimate(hist, initial="zero")
    # The linear model is exact and the state lies in the fitted modes: only the integrator's error
    # (rtol 1e-11 on 30 mm) and the least squares' rounding remain; 1e-7 m is far above both.
    assert_allclose(est.s, s[29], rtol=0, atol=1e-7)
    assert est.t == pytest.approx(t[29])
    # Carried one frame ahead by the flow, it is the next frame.
    ahead = estimator.estimate(hist, initial="zero", at=float(t[30]))
    assert_allclose(ahead.s, s[30], rtol=0, atol=1e-7)
    assert ahead.state_cov.shape == (pde.n_state, pde.n_state) and ahead.x.shape == (pde.n_state,)


@pytest.mark.parametrize("noise", [False, True])
def test_estimates_in_a_loop_equal_a_fresh_estimators(pde, noise):
    from piml_casadi.forecast import ObservationNoise

    t, s = _trajectory(pde, _modal_state(pde), 80)
    rng = np.random.default_rng(3)
    mask = np.ones(s.shape, bool)
    mask[40:43, 5] = False  # the design changes while the dropout passes through the window
    field = DeflectionField(t=t, z=pde.z, s=s + 0.001 * rng.standard_normal(s.shape), mask=mask)
    kw = {"window": 20, "n_modes": 4,
          "noise": ObservationNoise(white_var=1e-6, frame_var=4e-6, frame_lengthscale=0.1) if noise else None}
    loop = MovingHorizonEstimator(pde, **kw)
    reused = 0
    for n in range(25, 80, 3):
        hist = field.select_frames(0, n)
        at = float(t[n - 1] + 0.004)
        before = loop._last_design
        got = loop.estimate(hist, initial="zero", at=at)
        reused += before is not None and loop._last_design is before
        want = MovingHorizonEstimator(pde, **kw).estimate(hist, initial="zero", at=at)
        # The loop reuses a design whose frame times relative to the first agree to a nanosecond; what
        # differs is the rounding of t - t_a in the flow (1e-16 relative), which the least squares
        # amplifies by its condition number: 1e-10 of each output's largest entry holds it (an entry
        # that cancels to nearly zero carries that rounding absolutely).
        for name in ("s", "v", "x", "cov", "state_cov"):
            ref = getattr(want, name)
            assert_allclose(getattr(got, name), ref, rtol=0, atol=1e-10 * np.abs(ref).max())
        assert got.noise_var == pytest.approx(want.noise_var, rel=1e-10)
    # Rebuilt while the dropout is in the window (7 of the 19 windows), reused otherwise.
    assert reused >= 10


def test_field_gp_initial_guess_agrees_on_clean_data(pde, estimator):
    t, s = _trajectory(pde, _modal_state(pde), 30)
    hist = DeflectionField(t=t, z=pde.z, s=s)
    a = estimator.estimate(hist, initial="zero")
    b = estimator.estimate(hist, initial="field-gp")
    # The modal correction absorbs whatever the field GP's guess gets wrong within the modes; outside them
    # the guess of a smooth clean field is off by far less than 0.1 mm.
    assert_allclose(b.s, a.s, rtol=0, atol=1e-4)
    wrapper = estimate_state_mhe(hist, pde, window=30, n_modes=4)
    assert_allclose(wrapper.s, b.s, rtol=0, atol=1e-12)


def test_covariance_covers_the_true_state_under_white_noise(pde, estimator):
    """Over many noise draws the z-scores of the estimate are standard normal (exact model, white noise)."""
    t, s = _trajectory(pde, _modal_state(pde), 30)
    rng = np.random.default_rng(0)
    j = 6  # an interior node
    zs = []
    for _ in range(300):
        noisy = s + 0.002 * rng.standard_normal(s.shape)
        noisy[:, [0, -1]] = 0.0  # the fixed ends are not noisy
        est = estimator.estimate(DeflectionField(t=t, z=pde.z, s=noisy), initial="zero")
        zs.append((est.s[j] - s[-1, j]) / np.sqrt(est.cov[j, j]))
    zs = np.array(zs)
    # 300 draws: the standard error of a coverage fraction near 0.95 is 0.013 and of the std of the z-scores
    # 0.04; the bounds are about three of each.
    assert 0.91 <= np.mean(np.abs(zs) <= 1.96) <= 0.99
    assert 0.88 <= np.std(zs) <= 1.12


def test_deflection_std_is_the_exact_linear_propagation(pde, estimator):
    t, s = _trajectory(pde, _modal_state(pde), 30)
    rng = np.random.default_rng(1)
    est = estimator.estimate(DeflectionField(t=t, z=pde.z, s=s + 0.001 * rng.standard_normal(s.shape)),
                             initial="zero")
    lead = np.array([0.0, 0.03, 0.1])
    got = estimator.deflection_std(est, lead)
    # Reference: the flow map column by column with the adaptive integrator (the model is linear).
    eye = np.eye(pde.n_state)
    cols = [pde.solve(eye[i], np.r_[0.0, lead[1:]], rtol=1e-11, atol=1e-14).s for i in range(pde.n_state)]
    M = np.stack(cols, axis=-1)  # (T, n_points, n_state): deflection at the nodes per unit initial state
    # Clipped at 0 as the estimator clips: at the fixed ends the variance is rounding of either sign.
    ref = np.sqrt(np.maximum(np.einsum("tij,jk,tik->it", M, est.state_cov, M), 0.0))
    assert got.shape == (pde.grid, lead.size)
    # rtol: the integrator's 1e-11 against the eigendecomposition's rounding; atol 1 nm: at the fixed ends
    # the reference is exactly 0 while the complex eigenvectors leave rounding of order 1e-10 m.
    assert_allclose(got, ref, rtol=1e-6, atol=1e-9)
    assert_allclose(got[:, 0], np.sqrt(np.diag(est.cov)[: pde.grid]), rtol=1e-8, atol=1e-9)


def test_bad_input(pde, estimator):
    t, s = _trajectory(pde, _modal_state(pde), 30)
    hist = DeflectionField(t=t, z=pde.z, s=s)
    with pytest.raises(DataError, match="causal"):
        estimator.estimate(hist, at=float(t[-2]))
    with pytest.raises(ConfigError, match="initial"):
        estimator.estimate(hist, initial="guess")
    with pytest.raises(DataError, match="at least 5"):
        estimator.estimate(hist.select_frames(0, 3))
    with pytest.raises(ConfigError, match="window"):
        MovingHorizonEstimator(pde, window=3)
    with pytest.raises(ConfigError, match="n_modes"):
        MovingHorizonEstimator(pde, n_modes=0)
    with pytest.raises(DataError, match="Lead times"):
        estimator.deflection_std(estimator.estimate(hist), [-0.1])
