"""Tests of the split-conformal band of the nominal LSTM's forecasts (CalibratedNominalForecaster)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.interpolate import CubicHermiteSpline

from piml_casadi import ConfigError, DataError
from piml_casadi.forecast import Forecast
from piml_casadi.nominal import CalibratedNominalForecaster, load_nominal
from piml_casadi.sim import StickConfig, simulate_stick

LENGTH = StickConfig().length
NODES = np.linspace(0.0, LENGTH, 6)
DELTA = 0.1
N_TRAJ = 450  # 150 for the scale, 300 conformal scores


@pytest.fixture(scope="module")
def band() -> CalibratedNominalForecaster:
    return CalibratedNominalForecaster(NODES, horizon=20, dt=0.01, delta=DELTA, noise_std=0.001,
                                       n_trajectories=N_TRAJ, seed=2).calibrate()


def _truth(f, times: np.ndarray) -> np.ndarray:
    prov = f.meta["provenance"]
    theta = CubicHermiteSpline(f.t, prov["theta_rad"], prov["omega_rad_s"])(times)
    return np.sin(theta)[:, None] * NODES[None, :]


def test_band_learned_attributes_and_conformal_rank(band: CalibratedNominalForecaster) -> None:
    assert band.scale_.shape == (20, NODES.size) and np.all(band.scale_ >= 1e-6)
    n = band.scores_.size
    assert n == N_TRAJ - N_TRAJ // 3 and band.n_scale_forecasts_ == 5 * (N_TRAJ // 3)
    # the finite-sample conformal quantile: the ceil((n + 1)(1 - delta))-th smallest score
    assert band.kappa_ == band.scores_[math.ceil((n + 1) * (1 - DELTA)) - 1]
    assert np.mean(band.scores_ <= band.kappa_) >= 1 - DELTA
    assert band.stick_config_["noise_std"] == 0.001


def test_band_std_shape_floor_and_tip(band: CalibratedNominalForecaster) -> None:
    f = simulate_stick(duration=0.5, seed=77, noise_std=0.001)
    hist = f.select_frames(0, 60)
    t_now = float(hist.t[-1]) + 0.002
    times = t_now + 0.01 * np.arange(1, 8)
    fc = band.forecast(hist, times)
    assert isinstance(fc, Forecast)
    assert fc.mean.shape == fc.std.shape == (7, NODES.size)
    np.testing.assert_array_equal(fc.std, band.scale_[:7])
    assert np.all(fc.std >= 1e-6)
    assert np.all(fc.std[:, -1] > fc.std[:, 0])  # the tip moves most, the pivot not at all
    assert fc.info["kappa"] == band.kappa_


def test_batched_calibration_forecast_equals_forecast_path(band: CalibratedNominalForecaster) -> None:
    f = simulate_stick(duration=0.6, seed=78, noise_std=0.001)
    t_now = 0.3131
    k = int(math.floor(t_now * f.fps))
    mean, truth = band._batch(band.model_, [(f, np.array([t_now]))])
    fc = band.forecast(f.select_frames(0, k + 1), t_now + 0.01 * np.arange(1, 21))
    # float32 network, batched versus single windows: last-bit differences only (1e-9 m = 1 nm)
    np.testing.assert_allclose(mean[0], fc.mean, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(truth[0], _truth(f, fc.t), rtol=0, atol=1e-12)


def test_band_covers_fresh_in_distribution_forecasts(band: CalibratedNominalForecaster) -> None:
    """Coverage on forecasts from fresh stick trajectories (other seeds) at random origins.

    The coverage given the calibration draw is Beta distributed around 1 - delta with standard deviation
    sqrt(delta (1 - delta) / n) = 0.017 for n = 300 scores; the fresh estimate from 300 forecasts adds a
    binomial standard deviation of 0.017. Three standard deviations of the sum, 0.07, is the tolerance.
    """
    rng = np.random.default_rng(12345)
    lo, hi = 9 / 226, 2.0 - 0.2
    hits = []
    for s in range(300):
        t_now = float(rng.uniform(lo, hi))
        f = simulate_stick(duration=t_now + 0.21, seed=900_000 + s, noise_std=0.001)
        k = int(math.floor(t_now * f.fps + 1e-9))
        times = t_now + 0.01 * np.arange(1, 21)
        fc = band.forecast(f.select_frames(0, k + 1), times)
        hits.append(bool(np.all(np.abs(fc.mean - _truth(f, times)) <= band.kappa_ * fc.std)))
    assert np.mean(hits) >= 1 - DELTA - 0.07


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"horizon": 0}, "horizon"),
        ({"dt": -0.01}, "dt"),
        ({"delta": 1.5}, "delta"),
        ({"noise_std": -1e-3}, "noise_std"),
        ({"n_trajectories": 10, "delta": 0.05}, "n_trajectories"),
        ({"floor": 0.0}, "floor"),
        ({"z_nodes": np.zeros((2, 2))}, "z_nodes"),
    ],
)
def test_band_bad_arguments(kwargs: dict, match: str) -> None:
    args = {"z_nodes": NODES, **kwargs}
    with pytest.raises(ConfigError, match=match):
        CalibratedNominalForecaster(args.pop("z_nodes"), **args)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"z_nodes": np.array([0.0, 2 * LENGTH])}, "on the stick"),
        ({"seed": 0}, "training or validation"),
        ({"horizon": 400}, "does not fit"),
    ],
)
def test_band_bad_calibration_settings(kwargs: dict, match: str) -> None:
    args = {"z_nodes": NODES, "n_trajectories": 30, "delta": 0.2, **kwargs}
    with pytest.raises(ConfigError, match=match):
        CalibratedNominalForecaster(args.pop("z_nodes"), load_nominal(), **args).calibrate()


def test_band_forecast_needs_calibration_and_the_grid(band: CalibratedNominalForecaster) -> None:
    f = simulate_stick(duration=0.3, seed=5, noise_std=0.001)
    t0 = float(f.t[-1])
    with pytest.raises(DataError, match="calibrate"):
        CalibratedNominalForecaster(NODES).forecast(f, t0 + 0.01 * np.arange(1, 4))
    with pytest.raises(DataError, match="spaced"):
        band.forecast(f, t0 + 0.02 * np.arange(1, 4))
    with pytest.raises(DataError, match="1 to 20"):
        band.forecast(f, t0 + 0.01 * np.arange(1, 30))
    with pytest.raises(DataError, match="before the last frame"):
        band.forecast(f, t0 - 0.05 + 0.01 * np.arange(1, 4))


def test_band_at_the_cameras_points_matches_the_forecast_path() -> None:
    """At 21 observed points the batched calibration forecasts go through the model grid and back as forecast() does."""
    b = CalibratedNominalForecaster(NODES, load_nominal(), delta=0.2, n_trajectories=30, n_points=21).calibrate()
    assert b.stick_config_["n_points"] == 21
    f = simulate_stick(duration=0.6, seed=79, noise_std=0.001, n_points=21)
    t_now = 0.4017
    k = int(math.floor(t_now * f.fps))
    mean, _ = b._batch(b.model_, [(f, np.array([t_now]))])
    fc = b.forecast(f.select_frames(0, k + 1), t_now + 0.01 * np.arange(1, 21))
    # float32 network and two spline paths that are the same linear maps: 1e-9 m (1 nm) covers rounding
    np.testing.assert_allclose(mean[0], fc.mean, rtol=1e-5, atol=1e-9)
    with pytest.raises(ConfigError, match="n_points"):
        CalibratedNominalForecaster(NODES, n_points=2)
