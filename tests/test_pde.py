"""Tests of the staggered-grid port-Hamiltonian string discretization (piml_casadi.pde)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from piml_casadi import ConfigError, DataError
from piml_casadi.baselines import LinearDensity  # h = p^2/2 + T q^2/2: the linear wave equation, speed sqrt(T)
from piml_casadi.forecast import fundamental_mode
from piml_casadi.pde import StringPDE
from piml_casadi.sim import StringDensity

LENGTH = 0.4191
TENSION = 11.24


def _jacobian(pde: StringPDE) -> np.ndarray:
    """Jacobian of the right-hand side at x = 0 (exact for a linear density: rhs is linear)."""
    eye = np.eye(pde.n_state)
    return np.stack([pde.rhs(0.0, eye[i]) - pde.rhs(0.0, 0 * eye[i]) for i in range(pde.n_state)], axis=1)


def _random_state(pde: StringPDE, seed: int, scale: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = scale * rng.standard_normal(pde.n_state)
    p, q = pde.split_state(x)
    q -= q.mean()  # fixed right end: sum(q) dz = 0
    return x


def _crossing_times(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Times where y changes sign, by linear interpolation between samples."""
    i = np.nonzero(np.sign(y[:-1]) * np.sign(y[1:]) < 0)[0]
    return t[i] - y[i] * (t[i + 1] - t[i]) / (y[i + 1] - y[i])


# ---------------------------------------------------------------------------------------------- structure
@pytest.mark.parametrize("damping", ["viscous", "structural"])
def test_port_hamiltonian_structure(damping: str) -> None:
    """rhs = (J - R) e with J skew, R symmetric PSD, and e = grad H / dz (finite differences)."""
    density = StringDensity(tension=TENSION, stiffening=30.0)
    pde = StringPDE(density, grid=12, length=LENGTH, damping=damping, c=0.02)
    n, m = pde.grid - 2, pde.grid - 1
    J = np.block([[np.zeros((n, n)), -pde.G.T], [pde.G, np.zeros((m, m))]])
    R = np.zeros_like(J)
    R[:n, :n] = pde.R
    assert_allclose(J, -J.T, atol=0)
    assert_allclose(pde.R, pde.R.T, atol=0)
    assert np.linalg.eigvalsh(pde.R).min() >= -1e-12 * np.abs(pde.R).max()
    for seed in range(3):
        x = _random_state(pde, seed)
        e = np.concatenate(pde.efforts(x))
        assert_allclose(pde.rhs(0.0, x), (J - R) @ e, rtol=1e-12, atol=1e-12)
        # Central differences of H: truncation error ~ eps^2 H''' ~ 1e-10, round-off ~ 1e-16 H / eps ~ 1e-10.
        eps = 1e-5
        eye = np.eye(pde.n_state)
        g = np.array([pde.energy(x + eps * eye[i]) - pde.energy(x - eps * eye[i]) for i in range(pde.n_state)])
        assert_allclose(g / (2 * eps) / pde.dz, e, rtol=1e-6, atol=1e-6)
        # Power balance at an instant: dH/dt = grad H . rhs = -dissipation (exactly, by skewness of J).
        dHdt = pde.dz * e @ pde.rhs(0.0, x)
        assert_allclose(dHdt, -pde.dissipation(x), rtol=1e-10, atol=1e-12)
        assert pde.dissipation(x) >= 0


def test_batched_rhs_matches_single() -> None:
    pde = StringPDE(StringDensity(tension=TENSION), grid=9, length=LENGTH, c=0.01)
    xs = np.stack([_random_state(pde, s) for s in range(4)])
    assert_allclose(pde.rhs(0.0, xs), np.stack([pde.rhs(0.0, x) for x in xs]), rtol=1e-14)
    assert_allclose(pde.energy(xs), [pde.energy(x) for x in xs], rtol=1e-14)


def test_a_batch_of_states_is_solved_as_one_system_with_each_members_trajectory() -> None:
    pde = StringPDE(StringDensity(tension=TENSION), grid=9, length=LENGTH, c=0.01)
    xs = np.stack([_random_state(pde, s) for s in range(3)])
    t = np.linspace(0.0, 0.2, 9)
    batch = pde.solve(xs, t, rtol=1e-10, atol=1e-12)
    assert batch.success and batch.x.shape == (3, t.size, pde.n_state) and batch.s.shape == (3, t.size, pde.grid)
    for x0, x, s in zip(xs, batch.x, batch.s):
        one = pde.solve(x0, t, rtol=1e-10, atol=1e-12)
        # Different step sequences at rtol 1e-10: they agree to a few times that of the state's scale.
        assert_allclose(x, one.x, rtol=0, atol=1e-8 * np.abs(one.x).max())
        assert_allclose(s, one.s, rtol=0, atol=1e-8 * np.abs(one.s).max())
    with pytest.raises(DataError, match="batch"):
        pde.solve(np.zeros((2, 2, pde.n_state)), t)


def test_state_deflection_round_trip() -> None:
    pde = StringPDE(StringDensity(tension=TENSION), grid=15, length=LENGTH)
    s = 0.05 * np.sin(np.pi * pde.z / LENGTH) + 0.01 * np.sin(3 * np.pi * pde.z / LENGTH)
    x = pde.state_from_deflection(s)
    assert_allclose(pde.deflection(x), s, atol=1e-15)
    p, _ = pde.split_state(x)
    assert np.all(p == 0)


# ---------------------------------------------------------------------------------------------- linear string
@pytest.mark.parametrize("n_points", [20, 41])
def test_linear_mode_frequencies(n_points: int) -> None:
    """Discrete modes of the linear string against the analytic sqrt(T) n / (2L).

    The staggered scheme gives omega_n = (2 sqrt(T)/dz) sin(k_n dz/2) exactly (the matrix is the classical
    second-order Laplacian), so the relative dispersion error is 1 - sin(x)/x with x = k_n dz / 2, which
    lies in [x^2/6 - x^4/120, x^2/6] = about (k_n dz)^2 / 24.
    """
    pde = StringPDE(LinearDensity(TENSION), grid=n_points, length=LENGTH, c=0.0)
    lam = np.linalg.eigvals(_jacobian(pde))
    assert np.abs(lam.real).max() < 1e-8 * np.abs(lam).max()  # conservative: purely imaginary spectrum
    omega = np.sort(lam.imag[lam.imag > 1e-9])
    n = np.arange(1, n_points - 1)
    k = n * np.pi / LENGTH
    discrete = 2 * np.sqrt(TENSION) / pde.dz * np.sin(k * pde.dz / 2)
    # No spurious modes: N - 2 distinct frequencies, each the discrete formula.
    assert omega.size == n_points - 2
    assert_allclose(omega, discrete, rtol=1e-9)
    f1 = omega[0] / (2 * np.pi)
    f1_exact = np.sqrt(TENSION) / (2 * LENGTH)
    x = k[0] * pde.dz / 2
    assert 0 < (f1_exact - f1) / f1_exact <= x**2 / 6
    assert (f1_exact - f1) / f1_exact >= x**2 / 6 - x**4 / 120


@pytest.mark.parametrize("damping,c", [("viscous", 1.3), ("structural", 0.02), ("viscous", 0.0)])
def test_fundamental_mode_is_the_slowest_modes_frequency_and_decay(damping: str, c: float) -> None:
    pde = StringPDE(LinearDensity(TENSION), grid=21, length=LENGTH, damping=damping, c=c, force=-2.0)
    f, sigma = fundamental_mode(pde)
    # The discrete mode 1 (the staggered Laplacian's eigenvalue) and its damping: c/2 viscous, c k^2/2
    # structural with k^2 = omega_1^2 / T its eigenvalue of G^T G; the body force only shifts the equilibrium.
    omega1 = 2 * np.sqrt(TENSION) / pde.dz * np.sin(np.pi * pde.dz / (2 * LENGTH))
    sigma_ref = c / 2 if damping == "viscous" else c * omega1**2 / (2 * TENSION)
    # The Jacobian is a central difference of a linear right-hand side: exact up to round-off (~1e-9).
    assert sigma == pytest.approx(sigma_ref, rel=1e-6, abs=1e-9)
    assert f == pytest.approx(np.sqrt(omega1**2 - sigma_ref**2) / (2 * np.pi), rel=1e-6)


def test_linear_mode_time_domain() -> None:
    """A discrete mode shape released from rest oscillates as A cos(omega_1 t) sin(k_1 z) with fixed ends."""
    pde = StringPDE(LinearDensity(TENSION), grid=31, length=LENGTH, c=0.0)
    k = np.pi / LENGTH
    omega = 2 * np.sqrt(TENSION) / pde.dz * np.sin(k * pde.dz / 2)
    amp = 0.05
    x0 = pde.state_from_deflection(amp * np.sin(k * pde.z))
    t = np.linspace(0.0, 1.0, 401)  # four periods
    sol = pde.solve(x0, t, rtol=1e-10, atol=1e-12)
    assert sol.success
    expected = amp * np.cos(omega * t)[:, None] * np.sin(k * pde.z)[None, :]
    # Integrator error with rtol 1e-10 over ~100 steps: well below 1e-7 of the amplitude.
    assert_allclose(sol.s, expected, atol=1e-7 * amp)
    assert np.abs(sol.s[:, [0, -1]]).max() < 1e-15


# ---------------------------------------------------------------------------------------------- energy
def test_energy_conserved_without_damping() -> None:
    """With c = 0 the discrete energy is an invariant; only the integrator changes it.

    DOP853 keeps each step's local error below about rtol |x|; H is quadratic to leading order, so each
    step changes H by at most about 2 rtol H, and over n_steps steps (n_steps ~ nfev / 12 for DOP853)
    the drift is bounded by 2 n_steps rtol H, typically far less because the errors are not aligned.
    """
    density = StringDensity(tension=TENSION, stiffening=20.0)
    pde = StringPDE(density, grid=21, length=LENGTH, c=0.0)
    z = pde.z / LENGTH
    s0 = -0.07 * np.where(z <= 0.7, z / 0.7, (1 - z) / 0.3)  # sharp pluck: all modes excited
    x0 = pde.state_from_deflection(s0)
    t = np.linspace(0.0, 2.5, 501)  # 10 periods of the 4 Hz fundamental
    rtol = 1e-10
    sol = pde.solve(x0, t, rtol=rtol, atol=1e-13)
    assert sol.success
    e = pde.energy(sol.x)
    drift = np.abs(e - e[0]).max() / e[0]
    bound = 2 * (sol.nfev / 12) * rtol
    assert drift < bound, (drift, bound)
    assert drift < 1e-6
    # The nonlinear coupling moves energy between modes, yet the right end stays fixed.
    assert np.abs(sol.s[:, -1]).max() < 1e-12


@pytest.mark.parametrize("damping,c", [("viscous", 0.8), ("structural", 0.02)])
def test_energy_decays_with_damping(damping: str, c: float) -> None:
    """With c > 0, H never increases and H(0) - H(t) equals the integrated dissipation."""
    pde = StringPDE(StringDensity(tension=TENSION), grid=21, length=LENGTH, damping=damping, c=c)
    z = pde.z / LENGTH
    x0 = pde.state_from_deflection(-0.07 * np.where(z <= 0.7, z / 0.7, (1 - z) / 0.3))
    t = np.linspace(0.0, 0.5, 2001)
    sol = pde.solve(x0, t, rtol=1e-10, atol=1e-13)
    assert sol.success
    e = pde.energy(sol.x)
    d = pde.dissipation(sol.x)
    assert e[-1] < 0.95 * e[0]
    # Monotone up to integrator noise (2 rtol H per step, see the conservation test).
    assert np.all(np.diff(e) <= 1e-9 * e[0])
    # Trapezoidal quadrature of the dissipation on dt = 2.5e-4 s: error ~ dt^2/12 * max|d''| * T_total,
    # about 1e-5 of the energy for the fastest (about 50 Hz) modes here; allow 1e-4.
    lost = np.concatenate([[0.0], np.cumsum(0.5 * (d[1:] + d[:-1]) * np.diff(t))])
    assert_allclose(e[0] - e, lost, atol=1e-4 * e[0])


# ---------------------------------------------------------------------------------------------- nonlinearity
def _fundamental_period(density, amplitude: float) -> float:
    pde = StringPDE(density, grid=41, length=LENGTH, c=0.0)
    x0 = pde.state_from_deflection(amplitude * np.sin(np.pi * pde.z / LENGTH))
    t = np.linspace(0.0, 1.0, 2001)
    sol = pde.solve(x0, t, rtol=1e-10, atol=1e-13)
    mid = sol.s[:, pde.grid // 2]
    tc = _crossing_times(t, mid)
    return 2 * (tc[-1] - tc[0]) / (tc.size - 1)


@pytest.mark.parametrize("stiffening_over_t", [0.0, 2.0])
def test_nonlinear_frequency_shift(stiffening_over_t: float) -> None:
    """Large-amplitude frequency vs the linear string, against the one-mode (Duffing) prediction.

    With s = a sin(k z) and q = a k cos(k z), h ~ p^2/2 + T q^2/2 + (b/4 - T/8) q^4, a Galerkin projection
    gives a'' = -omega0^2 a - beta a^3 with beta = k^4 (3b/4 - 3T/8), so to first order in eps = k a
    omega / omega0 = 1 + (9/32) (b/T - 1/2) eps^2: tension alone softens (-9/64 eps^2), b > T/2 hardens.
    Coupling to mode 3 and the next order in eps^2 (eps = 0.37 here) change the shift by roughly
    eps^2 ~ 0.14 relative, so the measured shift must agree within 15% (and have the right sign); it
    agrees within 3% in practice.
    """
    amp = 0.05
    eps = np.pi / LENGTH * amp
    b = stiffening_over_t * TENSION
    t_lin = _fundamental_period(LinearDensity(TENSION), amp)
    t_nl = _fundamental_period(StringDensity(tension=TENSION, stiffening=b), amp)
    shift = t_lin / t_nl - 1.0  # frequency ratio - 1
    predicted = 9 / 32 * (stiffening_over_t - 0.5) * eps**2
    assert np.sign(shift) == np.sign(predicted)
    assert abs(shift - predicted) < 0.15 * abs(predicted), (shift, predicted)


# ---------------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"grid": 2}, "grid"),
        ({"length": 0.0}, "length"),
        ({"length": float("nan")}, "length"),
        ({"damping": "coulomb"}, "damping"),
        ({"c": -0.1}, "passivity"),
    ],
)
def test_pde_config_errors(kwargs: dict, match: str) -> None:
    args = {"grid": 10, "length": LENGTH, "damping": "structural", "c": 0.0} | kwargs
    with pytest.raises(ConfigError, match=match):
        StringPDE(StringDensity(tension=TENSION), **args)


def test_solve_input_errors() -> None:
    pde = StringPDE(StringDensity(tension=TENSION), grid=10, length=LENGTH)
    with pytest.raises(DataError, match="x0"):
        pde.solve(np.zeros(3), np.linspace(0, 1, 5))
    with pytest.raises(DataError, match="t_eval"):
        pde.solve(np.zeros(pde.n_state), np.array([0.0, 0.2, 0.1]))
    with pytest.raises(DataError, match="node values"):
        pde.state_from_deflection(np.zeros(4))
    with pytest.raises(ConfigError, match="energy"):
        StringPDE(StringDensity(tension=TENSION).grad, grid=10, length=LENGTH).energy(np.zeros(pde.n_state))


def test_sine_modes_are_the_fixed_end_modes_and_their_derivatives():
    from piml_casadi.pde import sine_modes

    z = np.linspace(0.1, 0.5, 41)
    phi, dphi = sine_modes(z, (0.1, 0.5), 3), sine_modes(z, (0.1, 0.5), 3, derivative=1)
    assert phi.shape == dphi.shape == (3, 41)
    np.testing.assert_allclose(phi[:, [0, -1]], 0.0, atol=1e-15)  # zero at both fixed ends
    np.testing.assert_allclose(phi[1], np.sin(2 * np.pi * (z - 0.1) / 0.4), rtol=0, atol=1e-15)
    # The derivative against central differences (step 1e-6 m: truncation ~1e-12 relative to k^3).
    h = 1e-6
    fd = (sine_modes(z + h, (0.1, 0.5), 3) - sine_modes(z - h, (0.1, 0.5), 3)) / (2 * h)
    np.testing.assert_allclose(dphi, fd, rtol=0, atol=1e-6 * np.abs(dphi).max())
    # orthogonal on a fine grid (trapezoid rule of sin(m x) sin(n x) over the span)
    zz = np.linspace(0.1, 0.5, 4001)
    f = sine_modes(zz, (0.1, 0.5), 3)[:, None] * sine_modes(zz, (0.1, 0.5), 3)[None]
    G = (zz[1] - zz[0]) * (f.sum(axis=-1) - 0.5 * (f[..., 0] + f[..., -1]))
    np.testing.assert_allclose(G, 0.2 * np.eye(3), atol=1e-6)
