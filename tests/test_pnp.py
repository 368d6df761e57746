"""Tests of the plug-and-play pipeline (``piml_casadi.pnp``) and ``piml-casadi run-pnp``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from piml_casadi import ConfigError, DataError, DeflectionField
from piml_casadi.cli import main
from piml_casadi.forecast import ForecastConfig
from piml_casadi.gp import GPdPHSConfig
from piml_casadi.pnp import BRANCHES, PlugAndPlay, PnPConfig, PnPResult
from piml_casadi.sim import simulate_stick, simulate_string

# Tiny GP-dPHS and ensemble settings: a fit takes about a second, a physics forecast well under one.
TINY = PnPConfig(
    fit_frames=40,
    min_fit_frames=20,
    every=15,
    gp=GPdPHSConfig(n_slices=10, n_opt_slices=5, n_nodes=14, n_features=200),
    forecast=ForecastConfig(samples=4, state_window=20),
)
JSON_KEYS = {
    "switch_frame", "fit_frame", "fit_range", "fit_message", "branches", "nmse", "delta", "threshold",
    "decision_level", "calibration_size", "windows", "flags", "forecasts",
}


@pytest.fixture(scope="module")
def pp() -> PlugAndPlay:
    return PlugAndPlay(TINY)


@pytest.fixture(scope="module")
def string_field() -> DeflectionField:
    return simulate_string(n_points=20, duration=0.4, noise_std=0.001, seed=3).field


@pytest.fixture(scope="module")
def string_result(pp: PlugAndPlay, string_field: DeflectionField) -> PnPResult:
    return pp.run(string_field)


def _stick(seed: int, duration: float = 0.6) -> DeflectionField:
    return simulate_stick(n_points=20, duration=duration, seed=seed)


def _check_bookkeeping(
    res: PnPResult, fld: DeflectionField, cfg: PnPConfig, scored: DeflectionField | None = None
) -> None:
    """Branch order, origin spacing, observed slices and per-forecast errors all consistent with the field."""
    scored = fld if scored is None else scored
    nums = list(fld.frame_numbers)
    idx = np.array([nums.index(o) for o in res.origin_frames])
    assert np.all(np.diff(idx) == cfg.every)
    assert idx[0] == 9  # the first origin with 10 history frames for the LSTM
    assert np.all(idx + cfg.horizon < fld.n_frames)  # every forecast has its observed frames
    assert set(res.branches) <= set(BRANCHES)
    for j, i in enumerate(idx):
        np.testing.assert_array_equal(res.observed[j], scored.s[i + 1 : i + 1 + cfg.horizon])
        if res.fit_frame is not None and res.origin_frames[j] >= res.fit_frame:
            assert res.branches[j] == "physics"
        else:
            assert res.branches[j] == "nominal"  # before the switch, and while the fit waits for frames
            assert np.all(np.isnan(res.std[j]))  # the LSTM gives no std
    var = np.var(scored.s[scored.mask])
    expect = np.nanmean((res.mean - res.observed) ** 2, axis=(1, 2)) / var
    np.testing.assert_allclose(res.errors, expect, rtol=1e-12)  # same arithmetic, rounding only
    counts = res.branch_counts()
    assert sum(counts.values()) == res.origin_frames.size


def _check_matches_batch_monitor(pp: PlugAndPlay, res: PnPResult, fld: DeflectionField) -> None:
    """Streaming the frames one at a time gives exactly the batch monitor's verdicts."""
    batch = pp.monitor.run(fld)
    np.testing.assert_array_equal(res.window_end_frames, batch.window_end_frames)
    # float32 LSTM on a batch of 1 vs a batch of all windows: forecasts of span-normalised deflections of
    # order 0.1 agree to float32 rounding (~1e-8 absolute), so do the scores (~3e-5) they are RMS errors of
    np.testing.assert_allclose(res.scores, batch.scores, rtol=0, atol=1e-8)
    np.testing.assert_array_equal(res.flags, batch.flags)
    np.testing.assert_array_equal(res.ood, batch.ood)
    assert res.switch_frame == batch.first_ood_frame


# ------------------------------------------------------------------------------------------ switching
def test_switches_on_simulated_string(pp: PlugAndPlay, string_result: PnPResult, string_field: DeflectionField) -> None:
    res = string_result
    assert res.switched and res.switch_frame is not None
    assert res.switch_frame <= 30  # the string's second mode is far outside the stick data: OOD within 2 windows
    # the fit waits for min_fit_frames frames, and uses the newest fit_frames frames up to the fit frame
    assert res.fit_frame == max(res.switch_frame, TINY.min_fit_frames - 1)
    assert res.fit_range == (max(0, res.fit_frame - TINY.fit_frames + 1), res.fit_frame)
    assert res.model is not None and res.fit_message == "" and res.failures == {}
    counts = res.branch_counts()
    assert counts["physics"] >= 3 and counts["nominal"] >= 1 and counts["none"] == 0
    phys = res.branches == "physics"
    # an ensemble std: finite everywhere, zero only at the fixed ends
    assert np.all(np.isfinite(res.std[phys])) and np.all(res.std[phys][:, :, 1:-1] > 0)
    # The nominal LSTM, trained on rigid stick motion, forecasts the plucked string badly (NMSE 0.67 here);
    # the fitted physics model forecasts it to about the noise level (0.003). A factor 10 leaves a wide margin.
    assert res.branch_nmse["physics"] < 0.1 * res.branch_nmse["nominal"]
    _check_bookkeeping(res, string_field, TINY)
    _check_matches_batch_monitor(pp, res, string_field)


def test_a_failed_physics_forecast_is_recorded_with_its_reason(pp: PlugAndPlay, string_field, monkeypatch) -> None:
    import piml_casadi.pnp as pnp_module
    from piml_casadi import DataError

    def unstable(*args, **kwargs):
        raise DataError("every member diverged")

    monkeypatch.setattr(pnp_module, "forecast_model", unstable)
    res = pp.run(string_field)
    assert res.switched and res.branch_counts()["physics"] == 0
    none = res.origin_frames[res.branches == "none"]
    assert none.size >= 3 and set(res.failures) == set(int(f) for f in none)
    assert all("diverged" in why for why in res.failures.values())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_does_not_switch_on_stick_data(pp: PlugAndPlay, seed: int) -> None:
    fld = _stick(seed)
    res = pp.run(fld)
    assert not res.switched and res.fit_frame is None and res.model is None
    assert res.branch_counts() == {"nominal": res.origin_frames.size, "physics": 0, "none": 0}
    assert set(res.branch_nmse) == {"nominal"}
    _check_bookkeeping(res, fld, TINY)
    _check_matches_batch_monitor(pp, res, fld)


def test_nominal_forecasts_are_the_predictors(pp: PlugAndPlay) -> None:
    fld = _stick(5, duration=0.3)
    res = pp.run(fld)
    for j, o in enumerate(res.origin_frames):
        expect = pp.monitor.predictor.forecast(fld.select_frames(o - 9, o + 1), TINY.horizon)
        # the pipeline runs the float32 LSTM on one thread, this call on the default pool: the sums are
        # reordered, so they agree to float32 rounding of deflections of a few mm (1e-9 m), not bitwise
        np.testing.assert_allclose(res.mean[j], expect, rtol=0, atol=1e-8)


def test_causal(pp: PlugAndPlay, string_field: DeflectionField, string_result: PnPResult) -> None:
    """Forecasts and verdicts up to a frame do not change when the frames after it are different."""
    cut = 60
    later = string_field.s.copy()
    later[cut:] = later[cut:] * -3.0 + 0.01  # wildly different future
    other = string_field.replace(s=later)
    res = pp.run(other)
    keep = string_result.origin_frames + TINY.horizon < cut  # forecasts whose observed frames precede the cut
    n = int(keep.sum())
    assert n >= 2
    np.testing.assert_array_equal(res.origin_frames[:n], string_result.origin_frames[keep])
    np.testing.assert_array_equal(res.branches[:n], string_result.branches[keep])
    np.testing.assert_array_equal(res.mean[:n], string_result.mean[keep])
    np.testing.assert_array_equal(res.std[:n], string_result.std[keep])
    assert res.switch_frame == string_result.switch_frame and res.fit_range == string_result.fit_range
    w = string_result.window_end_frames < cut
    np.testing.assert_array_equal(res.scores[: int(w.sum())], string_result.scores[w])


def test_masked_history_gives_no_nominal_forecast(pp: PlugAndPlay) -> None:
    fld = _stick(7, duration=0.3)
    s = fld.s.copy()
    s[20] = np.nan  # one lost frame
    res = pp.run(fld.replace(s=s, mask=np.isfinite(s)))
    idx = res.origin_frames
    hit = (idx >= 20) & (idx - 9 <= 20)  # origins whose 10-frame history holds frame 20
    assert hit.any()
    assert np.all(res.branches[hit] == "none") and np.all(res.branches[~hit] == "nominal")
    assert np.all(np.isnan(res.mean[hit])) and np.all(np.isnan(res.errors[hit]))
    # a window whose history holds the lost frame cannot be scored; one whose observed frames hold it can
    e = res.window_end_frames
    in_hist = (e - 14 <= 20) & (e - 5 >= 20)
    assert np.isnan(res.scores[in_hist]).all() and np.isfinite(res.scores[~in_hist]).all()


def test_input_not_modified(pp: PlugAndPlay) -> None:
    fld = _stick(8, duration=0.2)
    before = fld.s.copy()
    pp.run(fld)
    np.testing.assert_array_equal(fld.s, before)


# ------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"delta": 0.0}, "delta"),
        ({"delta": 1.0}, "delta"),
        ({"delta": 1.5}, "delta"),
        ({"switch_delta": -0.1}, "switch_delta"),
        ({"run_length": 0}, "run_length"),
        ({"fit_frames": 10, "min_fit_frames": 20}, "min_fit_frames"),
        ({"min_fit_frames": 3}, "min_fit_frames"),
        ({"horizon": 0}, "horizon"),
        ({"every": 0}, "every"),
        ({"every": 2.5}, "every"),
        ({"gp": "fast"}, "gp"),
        ({"forecast": None}, "forecast"),
    ],
)
def test_config_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        PnPConfig(**kwargs)


def test_config_is_keyword_only_and_frozen() -> None:
    with pytest.raises(TypeError):
        PnPConfig(0.05)  # type: ignore[misc]
    with pytest.raises(AttributeError):
        TINY.delta = 0.1  # type: ignore[misc]


def test_too_few_frames(pp: PlugAndPlay) -> None:
    fld = _stick(1, duration=0.3).select_frames(0, 14)
    with pytest.raises(DataError, match="14 frames.*at least 15"):
        pp.run(fld)


def test_too_few_points(pp: PlugAndPlay) -> None:
    t = np.arange(30) / 226.0
    fld = DeflectionField(t=t, z=np.array([0.0, 0.4]), s=np.zeros((30, 2)))
    with pytest.raises(DataError, match="2 points"):
        pp.run(fld)


def test_not_a_field(pp: PlugAndPlay) -> None:
    with pytest.raises(DataError, match="DeflectionField"):
        pp.run(np.zeros((30, 20)))  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------ CLI
def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def stick_npz(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("pnp") / "stick.npz"
    _stick(11, duration=0.4).save(p)
    return p


def test_cli_json(stick_npz: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "pnp.png"
    code, out, err = _run(["run-pnp", str(stick_npz), "--every", "10", "--json", "--plot", str(png)], capsys)
    assert code == 0, err
    data = json.loads(out)
    assert set(data) == JSON_KEYS
    assert data["switch_frame"] is None and data["fit_frame"] is None
    assert data["delta"] == 0.05 and data["threshold"] > 0 and data["decision_level"] >= data["threshold"]
    n_frames = DeflectionField.load(stick_npz).n_frames
    assert data["windows"] == n_frames - 14
    assert data["branches"] == {"nominal": len(data["forecasts"]), "physics": 0, "none": 0}
    assert set(data["nmse"]) == {"nominal"} and data["nmse"]["nominal"] < 0.1
    assert [f["origin_frame"] for f in data["forecasts"]] == list(range(9, n_frames - 5, 10))
    assert png.stat().st_size > 0 and png.read_bytes()[:4] == b"\x89PNG"


def test_cli_text(stick_npz: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(["run-pnp", str(stick_npz), "--every", "20", "--delta", "0.1"], capsys)
    assert code == 0
    assert "no OOD declared" in out and "delta 0.1" in out


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--delta", "1.5"], "delta"),
        (["--every", "0"], "every"),
        (["--fit-frames", "10"], "min_fit_frames"),
        (["--plot", "out.jpg"], "png"),
        (["--points", "2"], "points"),
        (["--samples", "1"], "samples"),
    ],
)
def test_cli_errors(stick_npz: Path, extra: list[str], match: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(["run-pnp", str(stick_npz), *extra], capsys)
    assert code == 1
    assert match in err and err.count("\n") == 1


def test_cli_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["run-pnp", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--json" in out and "--plot" in out and "--every" in out


def test_monitor_must_be_a_monitor() -> None:
    with pytest.raises(ConfigError, match="ConformalMonitor"):
        PlugAndPlay(TINY, monitor="shipped")  # type: ignore[arg-type]


def test_real_recording_switches_early(pp: PlugAndPlay, shared_data_dir: Path) -> None:
    """On the paper's window of a real spring recording the switch comes within 20 frames."""
    from piml_casadi import import_points

    fld = import_points(shared_data_dir / "rightdown.mat", frames=(102, 201), n_points=20)
    masked = import_points(shared_data_dir / "rightdown.mat", frames=(102, 201), n_points=20, mask_repeated=True)
    assert (~masked.mask).any()  # the recording repeats frames
    cfg = PnPConfig(fit_frames=60, min_fit_frames=40, every=15, gp=TINY.gp, forecast=TINY.forecast)
    res = PlugAndPlay(cfg, monitor=pp.monitor).run(fld, physics_field=masked)
    assert res.switch_frame is not None and res.switch_frame <= 102 + 20
    assert res.fit_range == (102, 102 + 39)  # waited for min_fit_frames
    assert res.branch_counts()["physics"] >= 2 and np.isfinite(res.branch_nmse["physics"])
    _check_bookkeeping(res, fld, cfg, scored=masked)
    # the default import observes the tracked part of the spring only; the model is the string between the
    # fitted clamps
    assert not fld.observes_ends
    assert res.model is not None and res.model.length_ == pytest.approx(fld.span_length) and res.model.z0_ == 0.0


def test_physics_field_must_match(pp: PlugAndPlay) -> None:
    fld = _stick(3, duration=0.3)
    with pytest.raises(DataError, match="same frames"):
        pp.run(fld, physics_field=fld.select_frames(1, None))
    with pytest.raises(DataError, match="physics_field"):
        pp.run(fld, physics_field=fld.s)  # type: ignore[arg-type]
    wider = fld.replace(span=(fld.z[0] - 0.01, fld.z[-1] + 0.01))  # same frames and points, other fixed ends
    with pytest.raises(DataError, match="span"):
        pp.run(fld, physics_field=wider)


# ------------------------------------------------------------------------------------------ same as evaluate
def test_defaults_are_evaluates() -> None:
    """One GP-dPHS fit and one forecast configuration for run-pnp and evaluate (their defaults)."""
    assert PnPConfig().gp == GPdPHSConfig()
    assert PnPConfig().forecast == ForecastConfig()


def test_physics_forecast_at_the_fit_frame_is_evaluates(pp: PlugAndPlay, string_field: DeflectionField) -> None:
    """Same fit frames, same test frames: the pipeline's physics forecast is evaluate()'s GP-dPHS forecast."""
    from piml_casadi.evaluate import evaluate

    cfg = PnPConfig(fit_frames=40, min_fit_frames=40, every=1, gp=TINY.gp, forecast=TINY.forecast)
    fld = string_field.select_frames(0, 46)  # origins up to frame 40: the fit frame (39) and one after
    res = PlugAndPlay(cfg, monitor=pp.monitor).run(fld)
    assert res.switch_frame is not None and res.switch_frame <= 39  # so the fit waits for frame 39
    assert res.fit_frame == 39 and res.fit_range == (0, 39)
    j = int(np.flatnonzero(res.origin_frames == 39)[0])
    assert res.branches[j] == "physics"
    ev = evaluate(fld.select_frames(0, 45), horizon=cfg.horizon, methods=["gp-dphs"], gp_config=cfg.gp,
                  forecast_config=cfg.forecast)
    fc = ev.methods["gp-dphs"].forecast
    np.testing.assert_array_equal(fc.t, fld.t[40:45])
    # The same computation on the same inputs in one process (one BLAS thread in the fit): equal up to
    # the last bits a reordered sum could change, far below the 1 um the integrator resolves.
    np.testing.assert_allclose(res.mean[j], fc.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.std[j], fc.std, rtol=0, atol=1e-12)
