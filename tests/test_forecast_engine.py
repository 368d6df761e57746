"""The forecasting engine: every back end gives the same forecast, and every forecaster has one interface.

Contract: on one fitted model, the numpy back end (RK4 on the exact densities) and the exported CasADi
``forecast`` (the same RK4 steps on the same exact densities) give the same mean and std to 1e-9 relative;
with the compact Chebyshev densities the CasADi forecast differs by no more than their measured
approximation allows; and a forecast never comes from another back end than the configured one without
saying so in the result.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from piml_casadi import ConfigError, DeflectionField, StringConfig, simulate_string
from piml_casadi.baselines import HankelDMDForecaster, HoldLast, LinearWave, VanillaGP
from piml_casadi.forecast import (
    Forecast,
    ForecastConfig,
    Forecaster,
    GPdPHSForecastConfig,
    GPdPHSForecaster,
    ensemble_statistics,
    ensemble_variance,
    forecast_model,
)
from piml_casadi.gp import GPdPHSConfig

# The tiny GP-dPHS fits stop at 30 optimiser iterations on purpose (speed), which the package reports.
pytestmark = pytest.mark.filterwarnings("ignore::piml_casadi.gp.ConvergenceWarning")

TINY = GPdPHSConfig(damping="structural", n_slices=8, n_opt_slices=4, n_nodes=10, max_iter=30, n_features=50)
HORIZON, DT, NODES = 8, 0.005, 10


@pytest.fixture(scope="module")
def sim():
    return simulate_string(StringConfig(n_points=20, duration=0.6, noise_std=0.001, seed=2))


@pytest.fixture(scope="module")
def train(sim) -> DeflectionField:
    return sim.field.select_frames(0, 90)


@pytest.fixture(scope="module")
def history(sim) -> DeflectionField:
    return sim.field.select_frames(0, 120)


def _forecaster(train, backend, sample_form="chebyshev", model=None):
    cfg = GPdPHSForecastConfig(model=TINY, samples=3, max_step=DT, backend=backend, sample_form=sample_form)
    fc = GPdPHSForecaster(np.linspace(0.0, train.length, NODES), cfg, horizon=HORIZON, dt=DT)
    if model is None:
        return fc.fit(train)
    fc.from_model(model, z0=float(train.z[0]))
    fc.learn_process_noise(train)  # as fit does: the same frames give the same model error
    return fc


@pytest.fixture(scope="module")
def numpy_fc(train):
    return _forecaster(train, "numpy")


@pytest.fixture(scope="module")
def grid_times(history):
    # The CasADi grid starting at the last frame: both back ends then estimate the state at the same time
    # and take the same RK4 steps of DT.
    return float(history.t[-1]) + DT * np.arange(1, HORIZON + 1)


def test_numpy_and_exact_casadi_back_ends_agree(numpy_fc, train, history, grid_times):
    exact = _forecaster(train, "casadi", "exact", model=numpy_fc.model_)
    a = numpy_fc.forecast(history, grid_times)
    b = exact.forecast(history, grid_times)
    assert (a.backend, b.backend) == ("numpy", "casadi") and "fallback" not in b.info
    assert a.mean.shape == b.mean.shape == a.std.shape == b.std.shape == (HORIZON, NODES)
    # The same densities, state, steps and statistics: only the order of floating-point operations differs
    # (numpy's batched gradient against CasADi's SX), so 1e-9 relative to the largest value is rounding.
    assert_allclose(b.mean, a.mean, rtol=0, atol=1e-9 * np.abs(a.mean).max())
    assert_allclose(b.std, a.std, rtol=0, atol=1e-9 * a.std.max())
    assert np.array_equal(b.t, a.t) and np.array_equal(b.z, a.z)


def test_chebyshev_casadi_back_end_is_within_its_approximation(numpy_fc, train, history, grid_times):
    cheb = _forecaster(train, "casadi", model=numpy_fc.model_)
    assert cheb.export_info_["form"] == "chebyshev" and cheb.export_info_["met"]
    a = numpy_fc.forecast(history, grid_times)
    b = cheb.forecast(history, grid_times)
    assert b.backend == "casadi"
    # Gradients within 1e-6 relative (the fit tolerance) change the dynamics by as much; over 8 steps, far
    # less than a period, the deflections move by about that fraction: 1e-4 leaves room for the error's
    # maximum over its RMS. The std is dominated by the state estimate's part, which both share.
    scale = np.abs(a.mean).max()
    assert np.abs(b.mean - a.mean).max() < 1e-4 * scale
    assert np.abs(b.std - a.std).max() < 1e-4 * scale


def test_a_forecast_says_which_back_end_made_it(numpy_fc, train, history, grid_times):
    cheb = _forecaster(train, "casadi", model=numpy_fc.model_)
    off = cheb.forecast(history, grid_times[:3])  # not the CasADi grid
    assert off.backend == "numpy" and "grid" in off.info["fallback"]
    cheb.export_ = lambda x0, chol: (np.full((NODES, HORIZON), np.nan),) * 2  # a diverged member
    diverged = cheb.forecast(history, grid_times)
    assert diverged.backend == "numpy" and "diverged" in diverged.info["fallback"]
    assert np.all(np.isfinite(diverged.mean))
    assert numpy_fc.forecast(history, grid_times).info.get("fallback") is None


def test_learned_observation_noise_recovers_the_simulated_camera_noise(numpy_fc, history, grid_times):
    # The simulator adds white noise of 1 mm to every point. The noise of a new observation about the
    # forecasts is learned from a few thousand residuals at the raw frames (16 forecasts, up to 8 leads,
    # 18 points): the sampling error of a variance from n residuals is sqrt(2 / n), a few per cent; the
    # tolerance (0.7 to 1.4 times) leaves room for what the carried variance misses at the first leads
    # of a tiny model, which the fit can only book as noise.
    pn = numpy_fc.process_noise_
    assert pn.observation_var is not None
    assert 0.7e-6 <= pn.observation_var <= 1.4e-6
    assert pn.to_dict()["observation_var"] == pn.observation_var
    f = numpy_fc.forecast(history, grid_times)
    assert f.noise_var == pn.observation_var  # the predictive std is for the camera's points
    np.testing.assert_allclose(f.predictive_std**2, f.std**2 + pn.observation_var)


def test_forecast_before_fit_is_a_clear_error(history, grid_times):
    fc = GPdPHSForecaster(np.linspace(0.0, history.length, NODES), horizon=HORIZON, dt=DT)
    with pytest.raises(ConfigError, match="fit"):
        fc.forecast(history, grid_times)


def test_ensemble_statistics_is_the_posterior_mean_and_the_samples_unbiased_spread():
    rng = np.random.default_rng(0)
    centre, samples = rng.normal(size=(4, 3)), rng.normal(size=(5, 4, 3))
    mean, std = ensemble_statistics(centre, samples)
    assert np.array_equal(mean, centre)
    assert_allclose(std, samples.std(axis=0, ddof=1), rtol=1e-14)
    assert_allclose(ensemble_variance(list(samples)), samples.var(axis=0, ddof=1), rtol=1e-14)
    with pytest.raises(Exception, match="2 samples"):
        ensemble_statistics(centre, samples[:1])


def test_forecast_model_mean_is_the_posterior_mean_model(numpy_fc, history, grid_times):
    cfg = ForecastConfig(grid=NODES, samples=3, state_uncertainty=False)
    ens = forecast_model(numpy_fc.model_, history, grid_times, config=cfg)
    mean_only = forecast_model(numpy_fc.model_, history, grid_times, config=cfg, mean_only=True)
    assert ens.backend == mean_only.backend == "adaptive"
    assert np.array_equal(ens.mean, mean_only.mean) and mean_only.std is None and np.all(ens.std >= 0)


def test_the_samples_integrated_as_one_system_give_the_member_by_member_forecast(numpy_fc, history, grid_times,
                                                                                   monkeypatch):
    import piml_casadi.forecast._physics as physics

    cfg = ForecastConfig(grid=NODES, samples=4, process_noise=False, rtol=1e-6, atol=1e-9)
    batched = forecast_model(numpy_fc.model_, history, grid_times, config=cfg)
    monkeypatch.setattr(physics, "_integrate_samples", lambda *a, **k: None)
    single = forecast_model(numpy_fc.model_, history, grid_times, config=cfg)
    assert batched.info["members"] == single.info["members"] == 5
    assert np.array_equal(batched.mean, single.mean)  # the centre is integrated alone either way
    # Other step sequences at rtol 1e-6: the samples agree to 1e-5 of the largest deflection.
    assert_allclose(batched.std, single.std, rtol=0, atol=1e-5 * np.abs(single.mean).max())


# ----------------------------------------------------------------------------- one interface
def _every_forecaster(train, numpy_fc):
    yield numpy_fc
    yield LinearWave(grid=11, n_modes=2, config=ForecastConfig(grid=11)).fit(train)
    yield VanillaGP().fit(train)
    yield HankelDMDForecaster(delays=10, svd_rank=4).fit(train)
    yield HoldLast()
    from piml_casadi.nominal import NominalLSTMForecaster

    yield NominalLSTMForecaster().fit(train)


def test_every_forecaster_has_the_one_interface(train, history, numpy_fc):
    times = float(history.t[-1]) + 0.01 * np.arange(1, 6)
    for fc in _every_forecaster(train, numpy_fc):
        assert isinstance(fc, Forecaster)
        f = fc.forecast(history, times)
        name = type(fc).__name__
        assert isinstance(f, Forecast), name
        assert np.array_equal(f.t, times) and f.mean.shape == (times.size, f.z.size), name
        assert f.std is None or f.std.shape == f.mean.shape, name
        assert np.all(np.isfinite(f.mean)), name


def test_evaluate_seed_reaches_the_gp_dphs_ensemble_with_a_forecast_config(sim):
    from piml_casadi.evaluate import evaluate

    field = sim.field.select_frames(0, 110)
    cfg = ForecastConfig(grid=NODES, samples=3, seed=0)
    std = {seed: evaluate(field, methods=["gp-dphs"], seed=seed, gp_config=TINY,
                          forecast_config=cfg).methods["gp-dphs"].forecast.std for seed in (0, 1)}
    assert not np.allclose(std[0], std[1])  # another seed, other samples
    again = evaluate(field, methods=["gp-dphs"], gp_config=TINY, forecast_config=cfg).methods["gp-dphs"].forecast.std
    assert np.array_equal(again, std[0])  # no seed given: the config's


def test_nominal_lstm_forecast_is_its_rollout_at_the_frame_times(train):
    from piml_casadi.nominal import NominalLSTMForecaster

    fc = NominalLSTMForecaster().fit(train)
    times = float(train.t[-1]) + np.arange(1, 8) / train.fps
    f = fc.forecast(train, times)
    assert isinstance(fc, Forecaster) and f.std is None and f.mean.shape == (7, train.n_points)
    # At the frame times the linear interpolation between rolled-out frames is exact; forecast feeds the
    # network its last 10 frames, predict the whole field, which changes the rounding of the resampling to
    # the model's grid (measured 2e-9 m on a 40 mm swing): 1e-8 m.
    np.testing.assert_allclose(f.mean, fc.predict(7), rtol=0, atol=1e-8)


def test_process_noise_on_the_grid_integrates_the_exported_forecast(numpy_fc, train, history):
    # With the exact densities the exported forecast is the numpy back end's RK4 (the module's contract,
    # 1e-9 relative): the grid's forecasts of the process-noise fit are the numpy ones at the grid's leads.
    cfg = GPdPHSForecastConfig(model=TINY, samples=3, max_step=DT, sample_form="exact", process_leads="grid")
    fc = GPdPHSForecaster(np.linspace(0.0, train.length, NODES), cfg, horizon=HORIZON, dt=DT)
    fc.from_model(numpy_fc.model_, z0=float(train.z[0]))
    hists = [history.select_frames(0, n) for n in (40, 70, 100)]
    mean, std = fc._grid_batch(hists, HORIZON - 2)
    ref_mean, ref_std, _ = fc._batch(hists, DT * np.arange(1, HORIZON - 1), process=False)
    assert_allclose(mean, ref_mean, rtol=1e-9, atol=1e-12)
    assert_allclose(std, ref_std, rtol=1e-9, atol=1e-12)


def test_process_noise_on_the_grid_and_on_the_frames_agree(numpy_fc, train):
    # The same model error sampled at other lead times (the grid's 5 ms against the frames' 4.4 ms, 16
    # origins): the maximum-likelihood intensities differ by their sampling error, well inside 0.6-1.6x
    # (a factor 2 would change the band's shape visibly). Without a CasADi grid "grid" falls back to the
    # frames, exactly.
    def learned(leads, backend):
        cfg = GPdPHSForecastConfig(model=TINY, samples=3, max_step=DT, backend=backend, process_leads=leads)
        fc = GPdPHSForecaster(np.linspace(0.0, train.length, NODES), cfg, horizon=HORIZON, dt=DT)
        fc.from_model(numpy_fc.model_, z0=float(train.z[0]))
        return fc.learn_process_noise(train)

    grid, frames = learned("grid", "casadi"), learned("frames", "casadi")
    assert 0.6 <= grid.intensity / frames.intensity <= 1.6
    assert 0.6 <= grid.observation_var / frames.observation_var <= 1.6
    assert learned("grid", "numpy") == learned("frames", "numpy")
    with pytest.raises(ConfigError, match="process_leads"):
        GPdPHSForecastConfig(process_leads="every frame")


def test_a_compiled_forecast_is_the_virtual_machines_to_rounding(numpy_fc, train, history, grid_times):
    vm = _forecaster(train, "casadi", model=numpy_fc.model_)
    compiled = _forecaster(train, "casadi", model=numpy_fc.model_).compile()
    assert vm.compile_s_ is None and compiled.compile_s_ > 0
    a, b = vm.forecast(history, grid_times), compiled.forecast(history, grid_times)
    assert b.backend == "casadi" and "fallback" not in b.info
    # The same SX graph as machine code with -O3 -march=native, whose fused multiply-adds round
    # differently from the virtual machine's separate ones: 1e-9 of the largest value is rounding over
    # the horizon's 32 RK4 stages.
    assert_allclose(b.mean, a.mean, rtol=0, atol=1e-9 * np.abs(a.mean).max())
    assert_allclose(b.std, a.std, rtol=0, atol=1e-9 * a.std.max())


def test_compile_needs_a_fitted_forecaster_with_the_casadi_forecast(numpy_fc, history):
    with pytest.raises(ConfigError, match="before compile"):
        GPdPHSForecaster(np.linspace(0.0, history.length, NODES), horizon=HORIZON, dt=DT).compile()
    with pytest.raises(ConfigError, match="backend='casadi'"):
        numpy_fc.compile()
