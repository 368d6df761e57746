"""Tests of the split-conformal machinery: exact quantile rule, coverage, p-values, bands, stream switch.

Tolerances: empirical rates over ``n`` independent Bernoulli draws are compared with 4 binomial standard
deviations ``4 sqrt(p (1 - p) / n)`` (a false failure has probability below 1e-4 per check); every draw is
seeded, so the tests are deterministic anyway.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from piml_casadi import ConfigError, DataError, DeflectionField
from piml_casadi.conformal import (
    ConformalCalibration,
    ConformalMonitor,
    ConformalWarning,
    MonitorConfig,
    SwitchCalibration,
    calibrate_band,
    conformal_pvalues,
    conformal_rank,
    conformal_threshold,
    run_statistic,
    sliding_windows,
    window_scores,
)


def _tol(p: float, n: int) -> float:
    return 4.0 * math.sqrt(p * (1.0 - p) / n)


class PersistencePredictor:
    """A predictor independent of the LSTM: repeat the last frame (span-normalised)."""

    n_history = 3
    n_horizon = 2

    def prepare(self, field: DeflectionField) -> np.ndarray:
        return np.asarray(field.s) / field.length

    def predict(self, history: np.ndarray) -> np.ndarray:
        h = np.asarray(history)
        return np.repeat(h[..., -1:, :], self.n_horizon, axis=-2)


def _walk_field(seed: int, n_frames: int = 40, n_points: int = 5, step: float = 0.01, first: int = 0) -> DeflectionField:
    rng = np.random.default_rng(seed)
    s = np.cumsum(step * rng.standard_normal((n_frames, n_points)), axis=0)
    meta = {"fps": 100.0, "provenance": {"frames": list(range(first, first + n_frames))}}
    return DeflectionField(t=np.arange(n_frames) / 100.0, z=np.linspace(0, 1, n_points), s=s, meta=meta)


# ------------------------------------------------------------------------------------- exact rule
@pytest.mark.parametrize(
    ("K", "delta", "k"),
    [
        (19, 0.05, 19),  # 20 * 0.95 = 19 exactly: float rounding must not push it to 20
        (9, 0.1, 9),  # 10 * 0.9 = 9 exactly
        (10, 0.1, 10),  # ceil(9.9)
        (99, 0.01, 99),  # 100 * 0.99 = 99 exactly
        (98, 0.01, 99),  # ceil(98.01) = 99 > K
        (5, 0.1, 6),  # ceil(5.4) = 6 > K
        (100, 0.05, 96),  # ceil(95.95)
        (1, 0.5, 1),  # ceil(1.0)
    ],
)
def test_conformal_rank_hand_computed(K: int, delta: float, k: int) -> None:
    assert conformal_rank(K, delta) == k


def test_threshold_hand_computed() -> None:
    scores = [5.0, 1.0, 4.0, 2.0, 3.0]
    assert conformal_threshold(scores, 0.2) == 5.0  # k = ceil(6 * 0.8) = 5
    assert conformal_threshold(scores, 0.4) == 4.0  # k = ceil(3.6) = 4
    assert conformal_threshold(scores, 0.5) == 3.0  # k = ceil(3.0) = 3
    assert conformal_threshold(scores, 0.9) == 1.0  # k = ceil(0.6) = 1


def test_threshold_infinite_with_warning_when_k_exceeds_K() -> None:
    with pytest.warns(ConformalWarning, match="at least 9 calibration windows"):
        thr = conformal_threshold([1.0, 2.0, 3.0, 4.0, 5.0], 0.1)  # k = 6 > K = 5; 1/0.1 - 1 = 9 needed
    assert thr == math.inf
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cal = ConformalCalibration.from_scores([1.0, 2.0], 0.2, warn=False)  # k = ceil(2.4) = 3 > 2
    assert cal.threshold == math.inf
    assert not cal.flags([1e300]).any()


def test_pvalues_hand_computed() -> None:
    cal = [1.0, 2.0, 3.0, 4.0, 5.0]
    p = conformal_pvalues(cal, [3.5, 6.0, 0.0, 3.0, np.nan])
    np.testing.assert_allclose(p[:4], [3 / 6, 1 / 6, 6 / 6, 4 / 6])
    assert np.isnan(p[4])


def test_flag_iff_pvalue_at_most_delta_with_ties() -> None:
    rng = np.random.default_rng(0)
    for _ in range(300):
        K = int(rng.integers(1, 60))
        delta = float(rng.choice([0.01, 0.05, 0.1, 0.2, 0.33, 0.5]))
        cal_scores = rng.integers(0, 6, K).astype(float)  # many ties on purpose
        test = rng.integers(-1, 8, 50).astype(float)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConformalWarning)
            cal = ConformalCalibration.from_scores(cal_scores, delta)
        np.testing.assert_array_equal(cal.flags(test), cal.pvalues(test) <= delta)


# ------------------------------------------------------------------------------------- coverage
@pytest.mark.parametrize(("K", "delta"), [(19, 0.1), (24, 0.1), (49, 0.05), (120, 0.05), (150, 0.01)])
def test_coverage_over_random_draws(K: int, delta: float) -> None:
    """Miss rate P(R_test > threshold) lies in [delta - 1/(K+1), delta] for exchangeable continuous scores."""
    rng = np.random.default_rng(K)
    n = 4000  # >= 200 draws, each with a fresh calibration set and a fresh test score
    draws = rng.lognormal(size=(n, K + 1))
    misses = np.empty(n, dtype=bool)
    for i in range(n):
        thr = conformal_threshold(draws[i, :K], delta)
        misses[i] = draws[i, K] > thr
    rate = misses.mean()
    exact = 1 - conformal_rank(K, delta) / (K + 1)  # the exact miss probability without ties
    assert delta - 1 / (K + 1) - 1e-12 <= exact <= delta + 1e-12
    assert rate <= delta + _tol(delta, n)
    assert rate >= delta - 1 / (K + 1) - _tol(delta, n)
    assert abs(rate - exact) <= _tol(exact, n)


def test_pvalues_uniform_under_exchangeability() -> None:
    """The p-value of an exchangeable test score takes j/(K+1), j = 1..K+1, each with probability 1/(K+1)."""
    rng = np.random.default_rng(1)
    K, n = 9, 6000
    draws = rng.standard_normal((n, K + 1))
    p = np.array([conformal_pvalues(d[:K], d[K:])[0] for d in draws])
    counts = np.bincount(np.rint(p * (K + 1)).astype(int), minlength=K + 2)[1:]
    expected = n / (K + 1)
    sd = math.sqrt(n * (1 / (K + 1)) * (1 - 1 / (K + 1)))
    assert np.all(np.abs(counts - expected) <= 4 * sd), counts
    for a in (0.1, 0.25, 0.5, 0.8):  # super-uniform: P(p <= a) <= a
        assert (p <= a).mean() <= a + _tol(a, n)


def test_band_coverage_and_kappa() -> None:
    rng = np.random.default_rng(2)
    K, delta, n = 99, 0.1, 1500
    covered = np.empty(n, dtype=bool)
    for i in range(n):
        mu = rng.standard_normal((K + 1, 5, 4))
        sd = rng.uniform(0.5, 2.0, (K + 1, 5, 4))
        s = mu + sd * rng.standard_normal((K + 1, 5, 4))
        band = calibrate_band(s[:K], mu[:K], sd[:K], delta=delta)
        covered[i] = np.all(np.abs(s[K] - mu[K]) <= band.kappa * sd[K])
    exact = conformal_rank(K, delta) / (K + 1)  # 0.9 for K = 99
    assert abs(covered.mean() - exact) <= _tol(exact, n)
    assert band.size == K and band.rank == 90 and np.isfinite(band.kappa)


def test_band_bad_input() -> None:
    ones = np.ones((10, 3))
    with pytest.raises(DataError, match="strictly positive"):
        calibrate_band(ones, ones, np.zeros((10, 3)), delta=0.1)
    with pytest.raises(DataError, match="share a shape"):
        calibrate_band(ones, ones[:, :2], ones, delta=0.1)
    with pytest.raises(ConfigError, match="between 0 and 1"):
        calibrate_band(ones, ones, ones, delta=1.0)


# ------------------------------------------------------------------------------------- scores
def test_window_scores_hand_computed() -> None:
    obs = np.array([[[3.0, 4.0], [0.0, 0.0]], [[1.0, np.nan], [2.0, 2.0]]])
    f = np.zeros_like(obs)
    # window 0: step RMS sqrt(12.5), 0; window 1: step RMS 1 (one valid point), 2
    np.testing.assert_allclose(window_scores(f, obs), [math.sqrt(12.5), 2.0])
    np.testing.assert_allclose(window_scores(f, obs, reduce="mean"), [math.sqrt(12.5) / 2, 1.5])
    assert np.isnan(window_scores(np.zeros((1, 2)), np.full((1, 2), np.nan)))


def test_run_statistic() -> None:
    r = [1, 5, 6, 2, 7, 8, 9, 0]
    assert run_statistic(r, 1) == 9
    assert run_statistic(r, 2) == 8  # min(8, 9)
    assert run_statistic(r, 3) == 7  # min(7, 8, 9)
    assert run_statistic(r, 3, horizon=4) == 2  # windows (1,5,6) and (5,6,2) -> 1, 2
    assert run_statistic([1.0], 2) == -math.inf


def test_switch_false_alarm_bound_on_correlated_streams() -> None:
    """P(an ID stream switches within H checks) <= switch_delta although window scores are autocorrelated."""
    rng = np.random.default_rng(3)

    K, H, m, delta_s, n = 99, 60, 3, 0.05, 1500
    e = rng.standard_normal((n, K + 1, H))
    x = np.empty_like(e)
    x[..., 0] = e[..., 0]
    for t in range(1, H):  # AR(1) with correlation 0.9: clustered exceedances, like overlapping windows
        x[..., t] = 0.9 * x[..., t - 1] + math.sqrt(1 - 0.81) * e[..., t]
    all_streams = np.exp(x)
    switched = np.empty(n, dtype=bool)
    plain_run = np.empty(n, dtype=bool)
    for i in range(n):
        s = all_streams[i]
        sw = SwitchCalibration.from_streams(list(s[:K]), run_length=m, delta=delta_s)
        switched[i] = run_statistic(s[K], m, H) > sw.threshold
        per_window = conformal_threshold(s[:K, int(rng.integers(H))], 0.05)
        plain_run[i] = run_statistic(s[K], m, H) > per_window
    assert switched.mean() <= delta_s + _tol(delta_s, n)
    # Without the stream calibration a run of 3 per-window flags at delta = 0.05 fires on far more streams
    # than delta_s (about 29% here over only 60 checks): the reason for calibrating the stream.
    assert plain_run.mean() > 3 * delta_s


# ------------------------------------------------------------------------------------- monitor
def _monitor(**cfg: object) -> ConformalMonitor:
    cfg.setdefault("switch_delta", 0.05)  # 60 calibration streams support switch_delta >= 1/61
    fields = [_walk_field(100 + i) for i in range(60)]
    return ConformalMonitor.calibrate(PersistencePredictor(), fields, config=MonitorConfig(**cfg), seed=0)


def test_monitor_calibrate_uses_one_window_per_field() -> None:
    mon = _monitor(delta=0.1, switch_delta=0.05, run_length=2)
    assert mon.calibration.size == 60 and mon.switch is not None and mon.switch.size == 60
    assert mon.switch.horizon == 40 - 5 + 1
    assert mon.decision_level == max(mon.threshold, mon.switch.threshold)


def test_monitor_run_reports_own_frame_numbers_and_latches() -> None:
    mon = _monitor(delta=0.1, switch_delta=0.05, run_length=2)
    quiet = _walk_field(999, n_frames=40, first=500)
    wild = np.asarray(quiet.s).copy()
    wild[20:] += np.cumsum(0.5 * np.random.default_rng(0).standard_normal((20, 5)), axis=0)  # OOD from frame 520
    res = mon.run(quiet.replace(s=wild))
    assert res.window_start_frames[0] == 500 and res.window_end_frames[0] == 504
    assert res.declared_ood
    i = int(np.argmax(res.ood))
    assert res.first_ood_frame == res.window_end_frames[i] >= 520
    assert np.all(res.ood[i:]) and not res.ood[:i].any()  # latched
    assert np.all(res.scores[i - 1 : i + 1] > mon.decision_level)


def test_stream_single_exceedance_does_not_switch() -> None:
    mon = _monitor(delta=0.1, switch_delta=0.05, run_length=3)
    st = mon.stream()
    z = np.zeros((3, 5))
    big = np.full((2, 5), 10.0)
    steps = [st.update(z, np.zeros((2, 5))), st.update(z, big), st.update(z, np.zeros((2, 5)))]
    assert steps[1].flag and steps[1].p_value == pytest.approx(1 / 61) and not any(s.ood for s in steps)
    steps = [st.update(z, big) for _ in range(3)]
    assert [s.ood for s in steps] == [False, False, True] and steps[2].switched
    assert st.update(z, np.zeros((2, 5))).ood  # stays OOD
    # push(): one frame at a time gives the same verdicts as update()
    st2 = mon.stream()
    out = [st2.push(np.zeros(5)) for _ in range(4)]
    assert out == [None] * 4
    step = st2.push(np.full(5, 10.0))
    assert step is not None and step.flag and step.index == 0


def test_with_delta_reuses_scores() -> None:
    mon = _monitor(delta=0.1)
    m2 = mon.with_delta(0.2)
    assert m2.calibration.size == mon.calibration.size and m2.threshold <= mon.threshold
    np.testing.assert_array_equal(m2.calibration.scores, mon.calibration.scores)


@pytest.mark.parametrize("delta", [0.0, 1.0, -0.1, 1.5, float("nan"), "a"])
def test_bad_delta(delta: object) -> None:
    with pytest.raises(ConfigError, match="delta"):
        conformal_threshold([1.0, 2.0], delta)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="delta"):
        MonitorConfig(delta=delta)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("call", "exc", "match"),
    [
        (lambda: sliding_windows(np.zeros((4, 3)), 3, 2), DataError, "at least 5 frames"),
        (lambda: conformal_threshold([], 0.1), DataError, "non-empty"),
        (lambda: conformal_threshold([1.0, np.nan], 0.1), DataError, "NaN"),
        (lambda: conformal_rank(0, 0.1), ConfigError, "at least one"),
        (lambda: MonitorConfig(run_length=0), ConfigError, "run_length"),
        (lambda: window_scores(np.zeros((2, 3)), np.zeros((2, 4))), DataError, "shape"),
        (lambda: SwitchCalibration.from_streams([], run_length=2, delta=0.1), DataError, "at least one"),
        (lambda: ConformalMonitor(object(), ConformalCalibration.from_scores([1.0], 0.5)), ConfigError, "predictor"),
    ],
)
def test_error_table(call, exc, match) -> None:
    with pytest.raises(exc, match=match):
        call()


def test_monitor_rejects_short_field() -> None:
    mon = _monitor()
    with pytest.raises(DataError, match="at least 5 frames"):
        mon.run(_walk_field(1, n_frames=4))


def test_inputs_not_modified() -> None:
    cal = np.array([3.0, 1.0, 2.0])
    before = cal.copy()
    ConformalCalibration.from_scores(cal, 0.5)
    conformal_pvalues(cal, [1.5])
    np.testing.assert_array_equal(cal, before)


def test_run_equals_streaming_updates() -> None:
    mon = _monitor(delta=0.1, run_length=2)
    fld = _walk_field(7, n_frames=30)
    fld = fld.replace(s=np.asarray(fld.s) * np.linspace(1, 30, 30)[:, None])  # growing steps: switches midway
    res = mon.run(fld)
    frames = mon.prepare(fld)
    st = mon.stream()
    steps = [st.update(frames[i : i + 3], frames[i + 3 : i + 5]) for i in range(res.n_windows)]
    np.testing.assert_allclose([s.score for s in steps], res.scores)
    np.testing.assert_allclose([s.p_value for s in steps], res.p_values)
    np.testing.assert_array_equal([s.flag for s in steps], res.flags)
    np.testing.assert_array_equal([s.ood for s in steps], res.ood)
    assert res.declared_ood
