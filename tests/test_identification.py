"""Identification of the string's parameters: by GP-dPHS under a large static sag, the damping structure, and
the linear string's trajectory fit from a coarse start."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from piml_casadi.gp import GPdPHS, GPdPHSConfig, fit_linear_string
from piml_casadi.recordings import import_points
from piml_casadi.sim import StringConfig, simulate_string


def _sagging_string(seed: int, *, amplitude: float, sag: float):
    """A simulated linear string with the static sag of a uniform body force added.

    The string is linear, so the swing plus the exact equilibrium ``T s'' + g = 0`` (a parabola of depth
    ``sag`` at mid-span) is again an exact solution, with ``g = -8 T sag / L^2``.
    """
    cfg = StringConfig(n_points=20, duration=159 / 226, noise_std=0.001, seed=seed, amplitude=amplitude,
                       stiffening=0.0)
    f = simulate_string(cfg).field
    a, b = f.z[0], f.z[-1]
    shape = -sag * 4 * (f.z - a) * (b - f.z) / (b - a) ** 2
    return f.replace(s=f.s + shape[None, :]), cfg.tension, -8 * cfg.tension * sag / (b - a) ** 2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tension_and_force_are_recovered_under_a_large_sag(seed):
    # A 10 mm swing under a 30 mm sag: the later windows of the recordings look like this. The modal
    # derivative data keep only the leading modes of the parabola; when the body force was not seen in
    # the same modes the fit traded the misfit against the tension and learned half of it.
    field, tension, force = _sagging_string(seed, amplitude=-0.01, sag=0.03)
    m = GPdPHS(GPdPHSConfig(damping="structural")).fit(field)
    P, Q = m.data_.p.ravel(), m.data_.q.ravel()
    h = 1e-4
    stiffness = (m.grad_mean(P, Q + h)[1] - m.grad_mean(P, Q - h)[1]) / (2 * h)  # the effective tension
    # Seeds 0-2 recover T within 1 % and g within 3.1 %: 3 % and 5 % leave room for other noise draws
    # while a tension off by a tenth (what the frequency of the swing would show) still fails.
    np.testing.assert_allclose(np.median(stiffness), tension, rtol=0.03)
    np.testing.assert_allclose(m.force_, force, rtol=0.05)


@pytest.mark.parametrize("damping", ["structural", "viscous"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_evidence_chooses_the_true_damping_structure(damping, seed):
    # Both structures damp the first mode alike (the default c halves it in 1.1 s either way); they differ
    # in how fast the higher modes decay, which the trajectories over 0.7 s show.
    field = simulate_string(StringConfig(n_points=20, duration=159 / 226, noise_std=0.002, seed=seed,
                                         damping=damping)).field
    m = GPdPHS(GPdPHSConfig()).fit(field)
    assert m.damping_ == damping, m.evidence_
    true_c = StringConfig(damping=damping).c
    # The trajectory fit puts c 5-6 % above the truth for the viscous string and 3 % for the structural one
    # on these seeds (the linear string stands in for a mildly nonlinear one); 15 % leaves room for other
    # draws, while the evidence's c (0.0001 to 1.8 for the viscous string, true 1.26) would fail.
    np.testing.assert_allclose(m.c_, true_c, rtol=0.15)


@pytest.mark.parametrize("first", [118, 227, 337])
def test_the_trajectory_fit_finds_the_swing_from_a_coarse_spectral_start(shared_data_dir, first):
    # 90 frames (0.4 s, what a planner fits on) of leftdown: the spectrum's peak resolves 2.5 Hz at 4 Hz,
    # and from that start the descent used to damp the swing away (viscous c ~ 1e10, a flat trajectory
    # 18-36 mm off, on these windows with one BLAS thread, as GP-dPHS fits).
    field = import_points(shared_data_dir / "leftdown.mat", frames=(first, first + 90), n_points=21, ends="fit")
    with threadpool_limits(1):
        fits = fit_linear_string(field)
    for f in fits.values():
        # Both structures fit the 4 Hz swing (T about 12, f = sqrt(T) / 2L) to 1.6-3.8 mm, the camera's
        # noise and the model's error; a damping that kills the swing is off by far more.
        assert 10 < f.tension < 14 and f.rms < 0.005, f
    assert fits["viscous"].c < 5 and fits["structural"].c < 0.1
