"""Tests of the ground-truth simulators (piml_casadi.sim) and the `simulate` command."""

from __future__ import annotations

import json
import math
from dataclasses import FrozenInstanceError

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from piml_casadi import ConfigError, DeflectionField
from piml_casadi.cli import main
from piml_casadi.pde import StringPDE
from piml_casadi.sim import (
    DEFAULT_HALF_LIFE,
    DEFAULT_LENGTH,
    StickConfig,
    StringConfig,
    StringDensity,
    default_damping,
    pluck_shape,
    simulate_stick,
    simulate_string,
    stick_angles,
    stick_dataset,
)

# Short, coarse runs keep the file fast; the physics checks of the fine grid are in test_pde.py.
FAST = {"duration": 0.25, "fine_points": 41}


@pytest.fixture(scope="module")
def short_sim():
    return simulate_string(StringConfig(**FAST))


# ---------------------------------------------------------------------------------------------- density
@pytest.mark.parametrize("stiffening", [0.0, 40.0])
def test_density_gradient_and_hessian_vs_finite_differences(stiffening: float) -> None:
    d = StringDensity(tension=11.24, stiffening=stiffening)
    rng = np.random.default_rng(1)
    p = rng.normal(size=50)
    q = rng.normal(scale=0.8, size=50)
    eps = 1e-6
    # Central differences: truncation ~ eps^2 |h'''| ~ 1e-11, round-off ~ 1e-16 |h| / eps ~ 1e-10.
    hp, hq = d.grad(p, q)
    assert_allclose(hp, (d.h(p + eps, q) - d.h(p - eps, q)) / (2 * eps), rtol=1e-7, atol=1e-8)
    assert_allclose(hq, (d.h(p, q + eps) - d.h(p, q - eps)) / (2 * eps), rtol=1e-7, atol=1e-8)
    hpp, hpq, hqq = d.hessian(p, q)
    assert_allclose(hpp, (d.grad(p + eps, q)[0] - d.grad(p - eps, q)[0]) / (2 * eps), rtol=1e-7, atol=1e-7)
    assert_allclose(hpq, (d.grad(p, q + eps)[0] - d.grad(p, q - eps)[0]) / (2 * eps), atol=1e-7)
    assert_allclose(hqq, (d.grad(p, q + eps)[1] - d.grad(p, q - eps)[1]) / (2 * eps), rtol=1e-7, atol=1e-7)
    assert np.all(hqq > 0)  # convex in q: a stable string


def test_density_small_strain_limit_and_cancellation() -> None:
    d = StringDensity(tension=9.0)
    q = np.array([1e-9, 1e-4])
    # h = T q^2/2 - T q^4/8 + ...; the cancellation-free form is exact to rounding even at q = 1e-9.
    assert_allclose(d.h(0.0, q), 9.0 * (q**2 / 2 - q**4 / 8), rtol=1e-12)
    assert d.wave_speed == 3.0
    assert d.linear_frequency(1.5, mode=2) == 2.0


def test_default_tension_gives_4hz_fundamental() -> None:
    cfg = StringConfig()
    assert_allclose(cfg.density.linear_frequency(cfg.length), 4.0, rtol=1e-12)
    assert cfg.length == DEFAULT_LENGTH == 0.4191


@pytest.mark.parametrize("damping", ["structural", "viscous"])
def test_default_damping_matches_half_life(damping: str) -> None:
    """The linearised fine grid's mode-1 eigenvalue has real part -ln 2 / DEFAULT_HALF_LIFE.

    The discrete mode-1 damping is c k_d^2 / 2 (structural) with k_d = (2/dz) sin(k dz / 2), so it differs
    from the continuum value by (k dz)^2 / 12 relative (1e-3 for 41 nodes); viscous damping is exact.
    """
    c = default_damping(damping)
    assert StringConfig(damping=damping).c == c
    pde = StringPDE(StringDensity(tension=11.24), grid=41, length=DEFAULT_LENGTH, damping=damping, c=c)
    eps = 1e-7
    eye = np.eye(pde.n_state)
    A = np.stack([(pde.rhs(0, eps * eye[i]) - pde.rhs(0, -eps * eye[i])) / (2 * eps) for i in range(pde.n_state)], 1)
    lam = np.linalg.eigvals(A)
    lam = lam[lam.imag > 1e-6]
    mode1 = lam[np.argmin(lam.imag)]
    assert_allclose(-mode1.real, math.log(2) / DEFAULT_HALF_LIFE, rtol=2e-3)


def test_density_validation() -> None:
    with pytest.raises(ConfigError, match="tension"):
        StringDensity(tension=0.0)
    with pytest.raises(ConfigError, match="stiffening"):
        StringDensity(tension=1.0, stiffening=-1.0)
    with pytest.raises(TypeError):
        StringDensity(11.0)  # keyword-only
    with pytest.raises(FrozenInstanceError):
        StringDensity(tension=1.0).tension = 2.0  # type: ignore[misc]


# ---------------------------------------------------------------------------------------------- pluck shape
def test_pluck_shape() -> None:
    z = np.linspace(0.0, 0.4, 401)
    sharp = pluck_shape(z, length=0.4, pluck_at=0.7, amplitude=-0.07, width=0.0)
    assert_allclose(sharp[[0, -1]], 0.0, atol=1e-17)
    assert sharp.min() == pytest.approx(-0.07)
    assert z[np.argmin(sharp)] == pytest.approx(0.28)
    smooth = pluck_shape(z, length=0.4, pluck_at=0.7, amplitude=-0.07, width=0.05)
    assert_allclose(smooth[[0, -1]], 0.0, atol=1e-12)
    assert smooth.min() == pytest.approx(-0.07, rel=1e-4)
    # Gaussian smoothing reproduces linear pieces exactly; 4 widths from the kink its effect is
    # slope jump * sigma * (phi(4) - 4 (1 - Phi(4))) ~ 0.83 * 0.02 * 4e-6 ~ 7e-8 m. Rescaling to the
    # requested peak multiplies the whole shape by a constant >= 1 (smoothing lowers the peak).
    far = np.abs(z - 0.28) > 4 * 0.05 * 0.4
    scale = np.dot(smooth[far], sharp[far]) / np.dot(sharp[far], sharp[far])
    assert 1.0 < scale < 1.1
    assert np.abs(smooth[far] - scale * sharp[far]).max() < 1e-6
    assert np.abs(np.diff(smooth, 2)).max() < 0.2 * np.abs(np.diff(sharp, 2)).max()  # kink smoothed


# ---------------------------------------------------------------------------------------------- string simulation
def test_simulate_string_outputs(short_sim) -> None:
    sim = short_sim
    cfg = sim.config
    n_frames = int(math.floor(0.25 * 226)) + 1
    for f in (sim.field, sim.clean):
        assert isinstance(f, DeflectionField)
        assert f.s.shape == (n_frames, 20)
        assert f.fps == 226.0
        assert f.meta["source"] == "simulate:string"
        assert_allclose(f.z, np.linspace(0, 0.4191, 20))
        assert_allclose(f.t, np.arange(n_frames) / 226.0)
        assert np.all(f.mask)
        assert_array_equal(f.s[:, [0, -1]], 0.0)  # fixed ends
    prov = sim.field.meta["provenance"]
    assert prov["config"] == json.loads(json.dumps(prov["config"]))  # round-trips JSON
    assert prov["config"]["seed"] == 0 and prov["density"]["tension"] == cfg.tension
    assert prov["damping"] == {"structure": "structural", "c": cfg.c}
    # Released from rest in the pulled-down shape: the first clean frame is the pluck shape.
    s0 = pluck_shape(sim.clean.z, length=cfg.length, pluck_at=0.7, amplitude=-0.07, width=0.05)
    # Cubic spline from 41 nodes (dz = 10 mm) of a kink rounded over sigma = 21 mm: error ~ dz^4 |s''''| / 384
    # with |s''''| ~ slope jump / sigma^3 ~ 1e5 m^-3, i.e. ~3e-6 m near the pluck point.
    assert_allclose(sim.clean.s[0], s0, atol=1e-5)
    assert sim.clean.s[0].min() < -0.069
    p0, _ = sim.pde.split_state(sim.states[0])
    assert_array_equal(p0, 0.0)
    assert sim.states.shape == (n_frames, 2 * 41 - 3)
    assert_allclose(sim.pde.deflection(sim.states), sim.pde.deflection(sim.states))
    # Noise: interior only, std as configured (19 x 57 samples: relative error of the std ~ 2%).
    noise = (sim.field.s - sim.clean.s)[:, 1:-1]
    assert noise.std() == pytest.approx(0.001, rel=0.1)
    assert abs(noise.mean()) < 4 * 0.001 / np.sqrt(noise.size)


def test_simulate_string_energy(short_sim) -> None:
    sim = short_sim
    e = sim.energy
    assert e.shape == (sim.field.n_frames,)
    assert_allclose(e, sim.pde.energy(sim.states))
    assert np.all(np.diff(e) <= 1e-9 * e[0])  # structural damping: never increases
    assert e[-1] < e[0]
    assert np.all(sim.dissipation >= 0)
    # Initial energy is all strain energy of the pulled shape: dz sum over cells of h(0, q).
    _, q = sim.pde.split_state(sim.states[0])
    assert_allclose(e[0], sim.pde.dz * sim.density.h(0.0, q).sum(), rtol=1e-12)


def test_simulate_string_undamped_conserves_energy() -> None:
    # 0.5 s = 2 periods at 4 Hz on the default 101-node grid with the default tolerances.
    sim = simulate_string(c=0.0, duration=0.5, noise_std=0.0)
    drift = np.abs(sim.energy - sim.energy[0]).max() / sim.energy[0]
    # Bound as in test_pde.test_energy_conserved_without_damping: 2 rtol per DOP853 step.
    assert drift < 2 * (sim.nfev / 12) * sim.config.rtol
    assert_array_equal(sim.field.s, sim.clean.s)


def test_integrator_error_far_below_noise(short_sim) -> None:
    """The default tolerances against rtol 1e-12: the difference is the integrator's own error."""
    tight = simulate_string(rtol=1e-12, atol=1e-14, **FAST)
    err = np.abs(tight.clean.s - short_sim.clean.s).max()
    assert err < 1e-3 * short_sim.config.noise_std, err


def test_simulate_string_frequency_near_4hz(short_sim) -> None:
    mid = short_sim.clean.s[:, 10]
    t = short_sim.clean.t
    # Pulled down at t = 0, the first upward crossing of the mid-span through zero is near T1/4 = 62.5 ms
    # (softening and the pluck's higher modes shift it by a few per cent).
    i = np.nonzero((mid[:-1] < 0) & (mid[1:] >= 0))[0][0]
    assert 0.055 < t[i] < 0.075


def test_simulate_string_deterministic_by_seed() -> None:
    a = simulate_string(seed=3, **FAST)
    b = simulate_string(StringConfig(seed=3, **FAST))
    c = simulate_string(seed=4, **FAST)
    assert_array_equal(a.field.s, b.field.s)
    assert_array_equal(a.clean.s, c.clean.s)  # the physics does not depend on the seed
    assert not np.array_equal(a.field.s, c.field.s)
    assert np.abs(a.field.s - c.field.s).max() > 1e-4


def test_default_c_rederived_only_when_default() -> None:
    cfg = StringConfig(damping="viscous")
    assert cfg.c == default_damping("viscous")
    assert StringConfig(damping="viscous", c=0.3).c == 0.3
    base = StringConfig(**{**FAST, "duration": 0.05})
    sim = simulate_string(base, damping="viscous", length=0.3)
    assert sim.config.c == default_damping("viscous", length=0.3)
    sim = simulate_string(StringConfig(**{**FAST, "duration": 0.05, "c": 0.01}), length=0.3)
    assert sim.config.c == 0.01  # a c the user chose is kept
    stick = simulate_stick(duration=0.05, length=0.6)
    assert stick.meta["provenance"]["config"]["pendulum_length"] == pytest.approx(0.4)
    chosen = StickConfig(duration=0.05, pendulum_length=0.1)
    assert simulate_stick(chosen, length=0.6).meta["provenance"]["config"]["pendulum_length"] == 0.1


def test_numpy_scalars_are_normalised() -> None:
    cfg = StringConfig(n_points=np.int64(10), fps=np.float32(100.0), duration=np.float64(0.05), fine_points=41)
    assert type(cfg.n_points) is int and type(cfg.fps) is float and type(cfg.duration) is float
    sim = simulate_string(cfg)
    assert sim.field.meta["provenance"]["config"]["fps"] == 100.0
    stick = StickConfig(n_points=np.int32(5), max_angle=np.float32(0.1))
    assert type(stick.n_points) is int and type(stick.max_angle) is float


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"n_points": 2}, "n_points"),
        ({"n_points": 5.0}, "n_points"),
        ({"fine_points": 10}, "fine_points"),
        ({"fps": 0.0}, "fps"),
        ({"fps": float("inf")}, "fps"),
        ({"duration": -1.0}, "duration"),
        ({"length": 0.0}, "length"),
        ({"tension": -1.0}, "tension"),
        ({"stiffening": -1.0}, "stiffening"),
        ({"damping": "dry"}, "damping"),
        ({"c": -0.01}, "`c`"),
        ({"pluck_at": 1.0}, "pluck_at"),
        ({"pluck_at": 0.0}, "pluck_at"),
        ({"amplitude": float("nan")}, "amplitude"),
        ({"amplitude": 1.0}, "amplitude"),
        ({"pluck_width": 0.3}, "pluck_width"),
        ({"noise_std": -0.001}, "noise_std"),
        ({"rtol": 0.0}, "rtol"),
        ({"atol": 2.0}, "atol"),
        ({"seed": -1}, "seed"),
        ({"seed": True}, "seed"),
    ],
)
def test_string_config_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        StringConfig(**kwargs)


def test_string_config_is_frozen_keyword_only() -> None:
    with pytest.raises(TypeError):
        StringConfig(20)  # type: ignore[misc]
    with pytest.raises(FrozenInstanceError):
        StringConfig().fps = 100.0  # type: ignore[misc]
    with pytest.raises(ConfigError, match="Unknown"):
        simulate_string(frames=3)
    with pytest.raises(ConfigError, match="StringConfig"):
        simulate_string(StickConfig())  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- stick
def test_simulate_stick_field() -> None:
    f = simulate_stick(duration=0.5, seed=5)
    cfg = StickConfig(duration=0.5, seed=5)
    prov = f.meta["provenance"]
    assert f.s.shape == (cfg.n_frames, 100) and f.n_frames == 114
    assert f.meta["source"] == "simulate:stick" and f.fps == 226.0
    assert_allclose(f.z, np.linspace(0.0, DEFAULT_LENGTH, 100))
    theta = np.asarray(prov["theta_rad"])
    # s = z sin(theta): zero at the pivot, linear along the stick, tip at length * sin(theta).
    assert_allclose(f.s, np.sin(theta)[:, None] * f.z[None, :], rtol=1e-14)
    assert_array_equal(f.s[:, 0], 0.0)
    assert np.linalg.matrix_rank(f.s, tol=1e-12) == 1
    theta0 = prov["initial_angle_rad"]
    assert theta[0] == theta0 and prov["omega_rad_s"][0] == 0.0
    assert 0.25 * 0.17 <= abs(theta0) <= 0.17
    assert cfg.pendulum_length == pytest.approx(2 / 3 * DEFAULT_LENGTH)
    # Comparable in scale with the spring: tip deflection of tens of millimetres.
    assert 0.01 < np.abs(f.s).max() < 0.08


def test_stick_noise_free_pendulum() -> None:
    """Without noise: energy conserved (velocity Verlet: O(h^2) bounded error) and the pendulum period."""
    cfg = StickConfig(duration=3.0, angular_velocity_noise=0.0, max_angle=0.5, seed=2)
    theta, omega, theta0 = stick_angles(cfg)
    k = cfg.gravity / cfg.pendulum_length
    energy = 0.5 * omega**2 + k * (1 - np.cos(theta))
    # Verlet's energy error ~ (omega h)^2 / 8 relative with omega h ~ 1.3e-3: about 2e-7.
    assert np.abs(energy / energy[0] - 1).max() < 1e-6
    t = cfg.times()
    i = np.nonzero(np.sign(theta[:-1]) * np.sign(theta[1:]) < 0)[0]
    tc = t[i] - theta[i] * (t[i + 1] - t[i]) / (theta[i + 1] - theta[i])
    period = 2 * (tc[-1] - tc[0]) / (tc.size - 1)
    # Large-amplitude period T0 (1 + theta0^2/16 + 11 theta0^4/3072): series truncation ~ 1e-5 at 0.5 rad.
    expected = 2 * np.pi / math.sqrt(k) * (1 + theta0**2 / 16 + 11 * theta0**4 / 3072)
    assert period == pytest.approx(expected, rel=1e-4)


def test_stick_angular_velocity_noise_intensity() -> None:
    """Frame-to-frame omega increments minus the pendulum drift have std sigma sqrt(1/fps)."""
    sigma = 0.5
    cfg = StickConfig(duration=4.0, angular_velocity_noise=sigma, seed=11)
    theta, omega, _ = stick_angles(cfg)
    dt = 1 / cfg.fps
    k = cfg.gravity / cfg.pendulum_length
    drift = -k * 0.5 * (np.sin(theta[1:]) + np.sin(theta[:-1])) * dt  # trapezoid: error ~ 1e-6 << 0.03
    resid = np.diff(omega) - drift
    # 904 increments: the sample std has relative standard error 1/sqrt(2n) = 2.4%; allow 4 of those.
    assert resid.std() == pytest.approx(sigma * math.sqrt(dt), rel=0.1)
    assert abs(resid.mean()) < 4 * sigma * math.sqrt(dt) / math.sqrt(resid.size)


def test_stick_deterministic_and_dataset() -> None:
    a = simulate_stick(duration=0.2, seed=9)
    b = simulate_stick(StickConfig(duration=0.2, seed=9))
    c = simulate_stick(duration=0.2, seed=10)
    assert_array_equal(a.s, b.s)
    assert not np.array_equal(a.s, c.s)
    ds = stick_dataset(n_trajectories=4, seed=1, duration=0.2, n_points=30)
    assert len(ds) == 4 and all(f.s.shape == (46, 30) for f in ds)
    seeds = [f.meta["provenance"]["config"]["seed"] for f in ds]
    assert len(set(seeds)) == 4 and all(0 <= s < 2**53 for s in seeds)
    angles = [f.meta["provenance"]["initial_angle_rad"] for f in ds]
    assert len(set(angles)) == 4
    again = stick_dataset(n_trajectories=2, seed=1, duration=0.2, n_points=30)
    for f, g in zip(again, ds):  # a prefix does not depend on the count
        assert_array_equal(f.s, g.s)
    other = stick_dataset(n_trajectories=2, seed=2, duration=0.2, n_points=30)
    assert not np.array_equal(other[0].s, ds[0].s)


def test_stick_observation_noise_seeded_std_recovered_default_exact() -> None:
    clean = simulate_stick(duration=2.0, seed=21)
    assert_array_equal(clean.s, simulate_stick(duration=2.0, seed=21, noise_std=0.0).s)
    # the default leaves every field bit-identical: the exact z sin(theta) of the recorded angles
    theta = np.asarray(clean.meta["provenance"]["theta_rad"])
    assert_array_equal(clean.s, np.sin(theta)[:, None] * clean.z[None, :])
    assert clean.meta["provenance"]["observation_noise"] == "none"
    noisy = simulate_stick(duration=2.0, seed=21, noise_std=0.002)
    again = simulate_stick(duration=2.0, seed=21, noise_std=0.002)
    other = simulate_stick(duration=2.0, seed=22, noise_std=0.002)
    assert_array_equal(noisy.s, again.s)
    assert noisy.meta["provenance"]["theta_rad"] == clean.meta["provenance"]["theta_rad"]  # same motion
    resid = noisy.s - clean.s
    assert_array_equal(resid[:, 0], 0.0)  # the pivot is the fixed end
    assert not np.array_equal(resid[:, 1:], (other.s - simulate_stick(duration=2.0, seed=22).s)[:, 1:])
    # 453 x 99 = 44,847 draws: the sample std has relative standard error 1/sqrt(2n) = 0.33%; allow 2%.
    assert resid[:, 1:].std() == pytest.approx(0.002, rel=0.02)
    assert abs(resid[:, 1:].mean()) < 4 * 0.002 / math.sqrt(resid[:, 1:].size)
    # white: neighbouring frames and points uncorrelated (|r| ~ 1/sqrt(n) = 0.005; allow 0.03)
    r = resid[:, 1:]
    assert abs(np.corrcoef(r[1:].ravel(), r[:-1].ravel())[0, 1]) < 0.03
    assert abs(np.corrcoef(r[:, 1:].ravel(), r[:, :-1].ravel())[0, 1]) < 0.03
    assert "0.002" in noisy.meta["provenance"]["observation_noise"]
    assert noisy.meta["provenance"]["config"]["noise_std"] == 0.002


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"noise_std": -0.001}, "noise_std"),
        ({"n_points": 1}, "n_points"),
        ({"fps": -1.0}, "fps"),
        ({"duration": 0.0}, "duration"),
        ({"length": -0.1}, "length"),
        ({"gravity": 0.0}, "gravity"),
        ({"pendulum_length": 0.0}, "pendulum_length"),
        ({"max_angle": 0.0}, "max_angle"),
        ({"max_angle": 2.0}, "max_angle"),
        ({"angular_velocity_noise": -1.0}, "angular_velocity_noise"),
        ({"substeps": 0}, "substeps"),
        ({"seed": -3}, "seed"),
    ],
)
def test_stick_config_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        StickConfig(**kwargs)


def test_stick_dataset_errors() -> None:
    with pytest.raises(ConfigError, match="n_trajectories"):
        stick_dataset(n_trajectories=0, seed=0)
    with pytest.raises(ConfigError, match="Unknown"):
        stick_dataset(n_trajectories=2, seed=0, tension=3.0)


# ---------------------------------------------------------------------------------------------- CLI
def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_string_json(tmp_path, capsys) -> None:
    out = tmp_path / "s.npz"
    code, stdout, _ = _run(
        capsys, "simulate", "string", "-o", str(out), "--duration", "0.2", "--fine-points", "41",
        "--points", "12", "--seed", "7", "--json",
    )
    assert code == 0
    data = json.loads(stdout)
    for key in ("kind", "frames", "points", "fps", "duration_s", "max_abs_deflection_m", "seed",
                "energy_initial", "energy_final"):
        assert key in data
    assert data["kind"] == "string" and data["frames"] == 46 and data["points"] == 12 and data["seed"] == 7
    assert data["energy_final"] < data["energy_initial"]
    f = DeflectionField.load(out)
    assert f.s.shape == (46, 12)
    assert data["max_abs_deflection_m"] == pytest.approx(np.abs(f.s).max())
    ref = simulate_string(duration=0.2, fine_points=41, n_points=12, seed=7)
    assert_array_equal(f.s, ref.field.s)


def test_cli_stick_json_and_text(tmp_path, capsys) -> None:
    out = tmp_path / "k.npz"
    code, stdout, _ = _run(capsys, "simulate", "stick", "-o", str(out), "--duration", "0.3", "--json")
    assert code == 0
    data = json.loads(stdout)
    assert {"kind", "frames", "points", "fps", "duration_s", "max_abs_deflection_m", "seed"} <= set(data)
    assert data["kind"] == "stick" and data["points"] == 100 and data["frames"] == 68
    assert DeflectionField.load(out).meta["source"] == "simulate:stick"
    code, stdout, _ = _run(capsys, "simulate", "stick", "-o", str(out), "--duration", "0.1")
    assert code == 0 and stdout.startswith("wrote")
    code, stdout, _ = _run(capsys, "simulate", "stick", "-o", str(out), "--duration", "0.3", "--noise", "0.001",
                           "--seed", "4", "--json")
    assert code == 0 and json.loads(stdout)["noise_std_m"] == 0.001
    assert_array_equal(DeflectionField.load(out).s, simulate_stick(duration=0.3, noise_std=0.001, seed=4).s)


@pytest.mark.parametrize(
    "args,match",
    [
        (["string", "--points", "2"], "`--points` must be an integer >= 3"),
        (["string", "--fps", "0"], "`--fps`"),
        (["string", "--c", "-1"], "`--c`"),
        (["string", "--fine-points", "10"], "`--fine-points`"),
        (["string", "--pluck-at", "1.5"], "`--pluck-at`"),
        (["stick", "--tension", "3"], "applies to `simulate string`"),
        (["stick", "--damping", "viscous"], "applies to `simulate string`"),
        (["string", "--max-angle", "0.1"], "applies to `simulate stick`"),
        (["stick", "--max-angle", "3"], "`--max-angle`"),
    ],
)
def test_cli_bad_options(tmp_path, capsys, args: list[str], match: str) -> None:
    out = tmp_path / "x.npz"
    code, stdout, err = _run(capsys, "simulate", *args, "-o", str(out))
    assert code == 1
    assert stdout == ""
    assert err.count("\n") == 1 and match in err and err.startswith("piml-casadi simulate: error:")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_unwritable_output(tmp_path, capsys) -> None:
    code, _, err = _run(capsys, "simulate", "string", "-o", str(tmp_path / "missing" / "x.npz"))
    assert code == 1 and "does not exist" in err and err.count("\n") == 1
    code, _, err = _run(capsys, "simulate", "string", "-o", str(tmp_path / "x.txt"))
    assert code == 1 and ".npz" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args", [["string", "--points", "abc"], ["string", "--damping", "dry"], ["rod"], ["string"]])
def test_cli_usage_errors(tmp_path, capsys, args: list[str]) -> None:
    argv = ["simulate", *args] + (["-o", str(tmp_path / "x.npz")] if args != ["string"] else [])
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert list(tmp_path.iterdir()) == []


def test_cli_help(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--omega-noise" in out and "--pluck-at" in out and "--json" in out
