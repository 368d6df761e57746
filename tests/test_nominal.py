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


def test_shipped_metadata_records_the_camera_noise(shipped: NominalLSTM) -> None:
    tr, cal, ho = shipped.meta["training"], shipped.meta["calibration"], shipped.meta["heldout"]
    cam = tr["camera_noise_m"]
    assert cam > 0 and "input_noise_m" in tr
    assert tr["stick_config"]["noise_std"] == 0.0  # the training targets are clean
    assert cal["noise_std_m"] == cam and cal["stick_config"]["noise_std"] == cam and ho["noise_std_m"] == cam


def test_shipped_reproduces_recorded_heldout_error(shipped: NominalLSTM) -> None:
    ho = shipped.meta["heldout"]
    stick = dict(shipped.meta["training"]["stick_config"])
    n_points = stick.pop("n_points")
    clean = stick_dataset(n_trajectories=ho["n_trajectories"], seed=ho["dataset_seed"], n_points=n_points, **stick)
    stick["noise_std"] = ho["noise_std_m"]
    fields = stick_dataset(n_trajectories=ho["n_trajectories"], seed=ho["dataset_seed"], n_points=n_points, **stick)
    err = heldout_error(shipped, fields)
    # float32 network: summation order may differ with the thread count; 1e-4 relative covers that.
    assert err["windows"] == ho["windows"]
    np.testing.assert_allclose(err["rmse"], ho["rmse"], rtol=1e-4)
    np.testing.assert_allclose(err["mean_score"], ho["mean_score"], rtol=1e-4)
    truth = heldout_error(shipped, fields, truth=clean)
    np.testing.assert_allclose(truth["rmse"], ho["rmse_clean_truth"], rtol=1e-4)
    # against the clean stick the error is below the camera noise (span-normalised: noise / span)
    assert truth["rmse"] < ho["noise_std_m"] / fields[0].length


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


class _Evil:
    def __reduce__(self):  # a pickle that would run code if loaded without weights_only
        return (print, ("executed",))


def _save_pt(d: Path, state: object) -> None:
    torch.save(state, d / "nominal_lstm.pt")
    _rehash(d)  # past the hash check, so that the reading of the weights themselves is tested


def _tiny_state(d: Path) -> dict[str, torch.Tensor]:
    return torch.load(d / "nominal_lstm.pt", weights_only=True)


def _edit_meta(key: str, value: object):
    """A damage that sets (or, for value None, deletes) the dotted metadata entry ``key``."""

    def damage(d: Path) -> None:
        meta = json.loads((d / "nominal_lstm.json").read_text())
        *parents, last = key.split(".")
        node = meta
        for part in parents:
            node = node[part]
        if value is None:
            del node[last]
        else:
            node[last] = value
        (d / "nominal_lstm.json").write_text(json.dumps(meta))

    return damage


def _not_torch(d: Path) -> None:
    (d / "nominal_lstm.pt").write_bytes(b"not a torch file")
    _rehash(d)


def _nan_state(d: Path) -> None:
    state = _tiny_state(d)
    state["head.bias"][0] = float("nan")
    _save_pt(d, state)


def _missing_tensor(d: Path) -> None:
    state = _tiny_state(d)
    del state["head.bias"]
    _save_pt(d, state)


# Each damage with the phrase its error must contain; every error is one line naming the file and what to do.
BAD_MODEL_FILES = {
    "pt_not_torch": (_not_torch, "cannot be read"),
    "pt_with_code": (lambda d: _save_pt(d, {"x": _Evil()}), "cannot be read"),
    "pt_not_a_dict": (lambda d: _save_pt(d, [torch.zeros(3)]), "not a state dict of tensors"),
    "pt_other_shapes": (lambda d: _save_pt(d, NominalLSTM(LSTMConfig(hidden=9)).state_dict()), "does not match the architecture"),
    "pt_missing_tensor": (_missing_tensor, "missing ['head.bias']"),
    "pt_nan": (_nan_state, "non-finite"),
    "json_not_json": (lambda d: (d / "nominal_lstm.json").write_text("{not json"), "not JSON"),
    "json_not_a_dict": (lambda d: (d / "nominal_lstm.json").write_text("[1, 2]"), "not nominal-LSTM metadata"),
    "json_no_hidden": (_edit_meta("architecture.hidden", None), "no entry `architecture.hidden`"),
    "json_hidden_string": (_edit_meta("architecture.hidden", "8"), "`architecture.hidden` must be an integer"),
    "json_hidden_bool": (_edit_meta("architecture.hidden", True), "`architecture.hidden` must be an integer"),
    "json_hidden_zero": (_edit_meta("architecture.hidden", 0), "`hidden` must be an integer >= 1"),
    "json_no_weights": (_edit_meta("weights", None), "no entry `weights.sha256`"),
    "json_scale_string": (_edit_meta("normalisation.scale", "0.1"), "`normalisation.scale` must be a number"),
    "json_scale_negative": (_edit_meta("normalisation.scale", -1.0), "`scale` must be a positive finite number"),
    "json_version_string": (_edit_meta("format_version", "1"), "`format_version` must be an integer"),
}


@pytest.mark.parametrize("what", sorted(BAD_MODEL_FILES))
def test_bad_model_file_gives_one_line_error(tiny_dir: Path, tmp_path: Path, what: str) -> None:
    damage, phrase = BAD_MODEL_FILES[what]
    d = _copy_model(tiny_dir, tmp_path / "m")
    damage(d)
    with pytest.raises(ModelFileError) as info:
        load_nominal(d)
    msg = str(info.value)
    assert phrase in msg
    assert "\n" not in msg and str(d) in msg
    assert "piml-casadi train-nominal" in msg and "PIML_MODEL_DIR" in msg


def test_weights_with_code_are_not_run(tiny_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = _copy_model(tiny_dir, tmp_path / "m")
    _save_pt(d, {"x": _Evil()})
    with pytest.raises(ModelFileError):
        load_nominal(d)
    assert "executed" not in capsys.readouterr().out


# ------------------------------------------------------------------------------------- model location
def test_shipped_model_dir_is_inside_the_package(monkeypatch: pytest.MonkeyPatch) -> None:
    import piml_casadi

    monkeypatch.delenv("PIML_MODEL_DIR", raising=False)
    d = default_model_dir()
    assert d == Path(piml_casadi.__file__).resolve().parent / "models"
    for f in ("nominal_lstm.json", "nominal_lstm.pt", "nominal_lstm_calibration.npz"):
        assert (d / f).is_file()


@pytest.mark.parametrize("empty", [False, True])
def test_model_dir_env_overrides_shipped(tiny_dir: Path, monkeypatch: pytest.MonkeyPatch, empty: bool) -> None:
    monkeypatch.setenv("PIML_MODEL_DIR", "" if empty else str(tiny_dir))
    if empty:  # an empty value is "unset", as a shell's `PIML_MODEL_DIR= cmd` means
        assert default_model_dir().parent.name == "piml_casadi"
    else:
        assert default_model_dir() == tiny_dir
        assert load_nominal().config.hidden == 8
        assert load_monitor(config=MonitorConfig(delta=0.2, switch_delta=0.2)).calibration.size > 0


def test_model_dir_env_pointing_nowhere(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PIML_MODEL_DIR", str(tmp_path / "nope"))
    with pytest.raises(ModelFileError, match="does not exist.*PIML_MODEL_DIR"):
        load_nominal()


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
        (lambda m: TrainConfig(camera_noise=-1e-3), ConfigError, "camera_noise"),
        (lambda m: TrainConfig(train_noise=-1e-3), ConfigError, "train_noise"),
        (lambda m: TrainConfig(calibration_duration=0.0), ConfigError, "calibration_duration"),
        (lambda m: TrainConfig(stick={"noise_std": 1e-3}), ConfigError, "camera_noise"),
        (lambda m: heldout_error(m, [_sine_field(100, 0.42, n_frames=20)], truth=[]), DataError, "one per field"),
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


def test_shipped_monitor_noisy_stick_in_distribution_noisy_string_ood() -> None:
    mon = load_monitor()
    cam = mon.predictor.meta["training"]["camera_noise_m"]
    # seeded stick trajectories seen through the camera the monitor is calibrated for stay in distribution
    for f in stick_dataset(n_trajectories=3, seed=4243, duration=1.0, noise_std=cam):
        assert not mon.run(f).declared_ood
    # the string seen through the same camera is declared OOD within 20 frames
    string = simulate_string(n_points=21, duration=0.3, noise_std=cam, seed=3).field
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
