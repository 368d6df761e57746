"""Tests of the nominal LSTM: shipped weights, file checks, normalisation, training, baselines, monitor."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from piml_casadi import ConfigError, DataError, DeflectionField, ModelFileError
from piml_casadi.conformal import ConformalMonitor, MonitorConfig, WindowPredictor
from piml_casadi.nominal import (
    BASELINES,
    LSTMConfig,
    NominalLSTM,
    NominalLSTMForecaster,
    RetrainConfig,
    RetrainedLSTMForecaster,
    TrainConfig,
    default_model_dir,
    heldout_error,
    load_monitor,
    load_nominal,
    make_baseline,
    train_nominal,
)
from piml_casadi.nominal._model import sha256_file
from piml_casadi.sim import simulate_string, stick_dataset

MODELS = default_model_dir()


@pytest.fixture(scope="module")
def shipped() -> NominalLSTM:
    return load_nominal()


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny model trained in the test (3 trajectories, 1 epoch): exercises the training path quickly."""
    d = tmp_path_factory.mktemp("tiny")
    cfg = TrainConfig(n_trajectories=3, n_validation=1, n_calibration=20, n_test=1, epochs=1, seed=5,
                      lstm=LSTMConfig(hidden=8), stick={"duration": 0.3})
    train_nominal(cfg, out_dir=d, progress=False)
    return d


# ------------------------------------------------------------------------------------- shipped model
def test_shipped_files_small_and_hash_matches(shipped: NominalLSTM) -> None:
    meta = json.loads((MODELS / "nominal_lstm.json").read_text())
    wpath = MODELS / meta["weights"]["file"]
    assert wpath.stat().st_size <= 10 * 2**20
    assert sha256_file(wpath) == meta["weights"]["sha256"]
    assert sha256_file(MODELS / meta["calibration"]["file"]) == meta["calibration"]["sha256"]
    for key in ("architecture", "normalisation", "training", "heldout", "calibration", "weights"):
        assert key in meta
    tr = meta["training"]
    for key in ("seed", "dataset_seeds", "stick_config", "frames", "seconds", "final_train_loss", "final_validation_loss"):
        assert key in tr
    assert tr["frames"] >= 100_000  # the paper's D0 size
    assert isinstance(shipped, WindowPredictor)
    assert (shipped.n_history, shipped.n_horizon, shipped.n_points) == (10, 5, 100)


def test_shipped_reproduces_recorded_heldout_error(shipped: NominalLSTM) -> None:
    ho = shipped.meta["heldout"]
    stick = dict(shipped.meta["training"]["stick_config"])
    n_points = stick.pop("n_points")
    fields = stick_dataset(n_trajectories=ho["n_trajectories"], seed=ho["dataset_seed"], n_points=n_points, **stick)
    err = heldout_error(shipped, fields)
    # float32 network: summation order may differ with the thread count; 1e-4 relative covers that.
    assert err["windows"] == ho["windows"]
    np.testing.assert_allclose(err["rmse"], ho["rmse"], rtol=1e-4)
    np.testing.assert_allclose(err["mean_score"], ho["mean_score"], rtol=1e-4)
    # and the error is small: 1e-3 of the span is 0.4 mm on the 0.42 m stick
    assert err["rmse"] < 1e-3


# ------------------------------------------------------------------------------------- damaged files
def _copy_model(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for f in src.glob("nominal_lstm*"):
        shutil.copy(f, dst / f.name)
    return dst


def _rehash(d: Path) -> None:
    meta = json.loads((d / "nominal_lstm.json").read_text())
    meta["weights"]["sha256"] = sha256_file(d / "nominal_lstm.pt")
    (d / "nominal_lstm.json").write_text(json.dumps(meta))


def test_damaged_weights_give_hash_error(tiny_dir: Path, tmp_path: Path) -> None:
    d = _copy_model(tiny_dir, tmp_path / "m")
    raw = bytearray((d / "nominal_lstm.pt").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (d / "nominal_lstm.pt").write_bytes(bytes(raw))
    with pytest.raises(ModelFileError, match="SHA-256"):
        load_nominal(d)


def test_unreadable_weights_with_matching_hash(tiny_dir: Path, tmp_path: Path) -> None:
    d = _copy_model(tiny_dir, tmp_path / "m")
    (d / "nominal_lstm.pt").write_bytes(b"not a torch file")
    _rehash(d)
    with pytest.raises(ModelFileError, match="cannot be read"):
        load_nominal(d)


class _Evil:
    def __reduce__(self):  # a pickle that would run code if loaded without weights_only
        return (print, ("executed",))


def test_weights_with_code_are_refused(tiny_dir: Path, tmp_path: Path) -> None:
    d = _copy_model(tiny_dir, tmp_path / "m")
    torch.save({"x": _Evil()}, d / "nominal_lstm.pt")
    _rehash(d)
    with pytest.raises(ModelFileError, match="cannot be read"):
        load_nominal(d)


def test_mismatching_shapes(tiny_dir: Path, tmp_path: Path) -> None:
    d = _copy_model(tiny_dir, tmp_path / "m")
    torch.save(NominalLSTM(LSTMConfig(hidden=9)).state_dict(), d / "nominal_lstm.pt")  # metadata says 8
    _rehash(d)
    with pytest.raises(ModelFileError, match="does not match the architecture"):
        load_nominal(d)


@pytest.mark.parametrize("what", ["missing_meta", "missing_weights", "bad_json", "other_format", "missing_calibration"])
def test_missing_or_damaged_metadata(tiny_dir: Path, tmp_path: Path, what: str) -> None:
    d = _copy_model(tiny_dir, tmp_path / "m")
    if what == "missing_meta":
        (d / "nominal_lstm.json").unlink()
    elif what == "missing_weights":
        (d / "nominal_lstm.pt").unlink()
    elif what == "bad_json":
        (d / "nominal_lstm.json").write_text("{not json")
    elif what == "other_format":
        meta = json.loads((d / "nominal_lstm.json").read_text())
        meta["format_version"] = 99
        (d / "nominal_lstm.json").write_text(json.dumps(meta))
    else:
        (d / "nominal_lstm_calibration.npz").unlink()
    with pytest.raises(ModelFileError):
        load_monitor(d)


# ------------------------------------------------------------------------------------- normalisation
def _sine_field(n_points: int, length: float, n_frames: int = 30, amp: float = 0.05) -> DeflectionField:
    t = np.arange(n_frames) / 226.0
    z = np.linspace(0, length, n_points)
    s = amp * length * np.sin(2 * np.pi * 4 * t)[:, None] * np.sin(np.pi * z / length)[None, :]
    return DeflectionField(t=t, z=z, s=s, meta={"fps": 226.0})


def test_prepare_resamples_and_normalises_by_span(shipped: NominalLSTM) -> None:
    a = shipped.prepare(_sine_field(20, 0.42))
    b = shipped.prepare(_sine_field(100, 2.0))
    assert a.shape == b.shape == (30, 100)
    # a 20-point spline of a half sine is accurate to ~1e-5 of the amplitude (0.05)
    np.testing.assert_allclose(a, b, atol=5e-6)
    f = _sine_field(100, 0.42)
    np.testing.assert_allclose(shipped.prepare(f), f.s / 0.42)


def test_forecast_on_own_grid(shipped: NominalLSTM) -> None:
    f = _sine_field(20, 0.42)
    out = shipped.forecast(f, 7)
    assert out.shape == (7, 20) and np.all(np.isfinite(out))


@pytest.mark.parametrize(
    ("call", "exc", "match"),
    [
        (lambda m: m.prepare(_sine_field(2, 0.42)), DataError, "at least 3"),
        (lambda m: m.predict(np.zeros((2, 9, 100))), DataError, "shape"),
        (lambda m: m.predict(np.full((10, 100), np.nan)), DataError, "NaN"),
        (lambda m: m.forecast(_sine_field(20, 0.42, n_frames=5), 3), DataError, "at least 10 frames"),
        (lambda m: LSTMConfig(n_points=2), ConfigError, "n_points"),
        (lambda m: TrainConfig(epochs=0), ConfigError, "epochs"),
        (lambda m: RetrainConfig(learning_rate=2.0), ConfigError, "learning_rate"),
        (lambda m: make_baseline("nope"), ConfigError, "Unknown baseline"),
        (lambda m: NominalLSTMForecaster(m).predict(3), DataError, "fit"),
    ],
)
def test_error_table(shipped: NominalLSTM, call, exc, match) -> None:
    with pytest.raises(exc, match=match):
        call(shipped)


# ------------------------------------------------------------------------------------- training
def test_training_is_seeded_and_round_trips(tiny_dir: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(n_trajectories=3, n_validation=1, n_calibration=20, n_test=1, epochs=1, seed=5,
                      lstm=LSTMConfig(hidden=8), stick={"duration": 0.3})
    res = train_nominal(cfg, out_dir=tmp_path, progress=False)
    meta_a = json.loads((tiny_dir / "nominal_lstm.json").read_text())
    assert res.model.meta["weights"]["sha256"] == meta_a["weights"]["sha256"]  # same seed, same weights
    loaded = load_nominal(tmp_path)
    x = np.random.default_rng(0).normal(scale=0.05, size=(4, 10, 100))
    np.testing.assert_array_equal(loaded.predict(x), res.model.predict(x))
    assert len(res.train_losses) == 1 and np.isfinite(res.validation_losses[0])


def test_train_rejects_missing_dir(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="existing, writable directory"):
        train_nominal(TrainConfig(), out_dir=tmp_path / "nope")


# ------------------------------------------------------------------------------------- baselines
def test_baselines(shipped: NominalLSTM) -> None:
    assert set(BASELINES) == {"nominal-lstm", "lstm-retrained"}
    train = _sine_field(20, 0.42, n_frames=60)
    before = shipped.state_dict()
    nom = NominalLSTMForecaster(shipped).fit(train)
    ret = RetrainedLSTMForecaster(shipped, RetrainConfig(epochs=30)).fit(train)
    for k, v in shipped.state_dict().items():  # the shipped model is never modified
        assert torch.equal(v, before[k])
    assert ret.losses_[-1] < ret.losses_[0]
    truth = _sine_field(20, 0.42, n_frames=70).s[60:]
    e_nom = np.mean((nom.predict(10) - truth) ** 2)
    e_ret = np.mean((ret.predict(10) - truth) ** 2)
    assert nom.predict(10).shape == (10, 20)
    assert e_ret < e_nom  # fine-tuning on the new motion helps on that motion


# ------------------------------------------------------------------------------------- monitor
def test_shipped_monitor_stick_in_distribution_and_string_ood() -> None:
    mon = load_monitor()
    assert isinstance(mon, ConformalMonitor)
    assert mon.calibration.size == mon.predictor.meta["calibration"]["n_trajectories"]
    assert np.isfinite(mon.threshold) and np.isfinite(mon.switch.threshold)
    # seeded: fresh stick trajectories (not the calibration seed) stay in distribution
    for f in stick_dataset(n_trajectories=3, seed=4242):
        assert not mon.run(f).declared_ood
    string = simulate_string(n_points=20, duration=0.5).field
    res = mon.run(string)
    assert res.declared_ood and res.first_ood_frame <= 20


def test_monitor_other_run_length_needs_recompute() -> None:
    with pytest.raises(ConfigError, match="recompute"):
        load_monitor(config=MonitorConfig(run_length=7))


def test_recomputed_calibration_equals_stored(tiny_dir: Path) -> None:
    stored = load_monitor(tiny_dir, config=MonitorConfig(delta=0.2, switch_delta=0.2))
    again = load_monitor(tiny_dir, config=MonitorConfig(delta=0.2, switch_delta=0.2), recompute=True)
    # same seeds and model; training scored with 1 torch thread, this process may use 2, so float32 sums
    # can differ in the last bits: rtol 1e-5 covers that and nothing else
    np.testing.assert_allclose(again.calibration.scores, stored.calibration.scores, rtol=1e-5)
    np.testing.assert_allclose(again.switch.statistics, stored.switch.statistics, rtol=1e-5)
    assert again.switch.horizon == stored.switch.horizon
