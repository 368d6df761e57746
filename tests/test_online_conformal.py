"""Tests of the online conformal rules: the long-run miss bounds, the per-lead bookkeeping, the level choice.

Tolerances: the long-run bounds of ACI and of quantile tracking are deterministic (they hold for every score
sequence), so they are checked on every seeded stream, adversarial ones included, with a slack of 1e-12 only:
the working level and threshold are sums of a few thousand float steps, whose rounding is below 1e-13.
Everything else is compared exactly.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from piml_casadi import ConfigError, DataError
from piml_casadi.conformal import (
    AdaptiveConformal,
    ConformalWarning,
    ForecastConformal,
    HorizonConformal,
    calibrate_band,
    choose_level,
    conformal_threshold,
    horizon_scores,
)

SLACK = 1e-12  # float rounding of the accumulated level / threshold; the bounds themselves are exact
# (alpha, gamma, T): gamma T >= 20, so that the bound (about 1/(gamma T)) is tighter than alpha itself.
ACI_CASES = [(0.1, 0.05, 500), (0.05, 0.02, 1500), (0.2, 0.1, 300), (0.5, 0.2, 200)]


def _scale(kind: str, t: np.ndarray, T: int) -> np.ndarray:
    """Multiplier of the score's scale over time: none, a drift up, a step, an oscillation."""
    if kind == "iid":
        return np.ones_like(t, dtype=float)
    if kind == "drift":
        return 1.0 + 4.0 * t / T
    if kind == "step":
        return np.where(t < T // 2, 1.0, 5.0)
    return 1.0 + 0.9 * np.sin(2 * np.pi * t / 37.0)


def _run(rule: AdaptiveConformal, kind: str, T: int, rng: np.random.Generator, cap: float) -> None:
    if kind in ("above", "below"):
        # Adversaries with scores in [0, cap]: just above the threshold whenever a miss is possible, or exactly
        # at it (never a miss unless forced); `cap` when the threshold is +inf or beyond `cap`.
        for _ in range(T):
            thr = max(rule.threshold, 0.0)
            rule.update(min(thr + 1e-9 if kind == "above" else thr, cap))
        return
    scores = np.minimum(rng.exponential(size=T) * _scale(kind, np.arange(T), T), cap)
    for x in scores:
        rule.update(float(x))


STREAMS = ["iid", "drift", "step", "oscillate", "above", "below"]


def test_aci_long_run_bound_on_every_stream() -> None:
    worst = 0.0
    for seed in range(200):
        rng = np.random.default_rng(seed)
        alpha, gamma, T = ACI_CASES[seed % len(ACI_CASES)]
        pool = "growing" if seed % 2 else "offline"
        offline = rng.exponential(size=int(rng.integers(5, 80)))
        for kind in STREAMS:
            rule = AdaptiveConformal(offline, alpha=alpha, gamma=gamma, pool=pool)
            _run(rule, kind, T, rng, cap=10.0 * offline.max())
            bound = (max(alpha, 1 - alpha) + gamma) / (gamma * T)
            assert rule.n_updates == T
            assert abs(rule.miss_rate - alpha) <= bound + SLACK, (seed, kind, rule.miss_rate)
            assert rule.bound() == pytest.approx(bound, rel=1e-15)
            assert -gamma < rule.alpha_t < 1 + gamma  # the invariant the proof rests on
            worst = max(worst, abs(rule.miss_rate - alpha) / bound)
    assert worst > 0.3  # the adversaries push the miss rate well towards the bound: the test has teeth


def test_quantile_tracker_bound_for_bounded_scores() -> None:
    B = 6.0
    for seed in range(200):
        rng = np.random.default_rng(1000 + seed)
        alpha = (0.05, 0.1, 0.3)[seed % 3]
        eta, T = ((0.1, 800), (0.3, 400))[seed % 2]
        offline = rng.uniform(0.0, 2.0, size=30)
        for kind in STREAMS:
            rule = AdaptiveConformal(offline, alpha=alpha, gamma=eta, rule="quantile")
            _run(rule, kind, T, rng, cap=B)
            bound = (B + eta) / (eta * T)
            assert abs(rule.miss_rate - alpha) <= bound + SLACK, (seed, kind, rule.miss_rate)
            assert rule.bound(score_bound=B) == pytest.approx(bound, rel=1e-12)


def test_quantile_tracker_scale_adaptive_step_bound() -> None:
    B, window = 6.0, 20
    for seed in range(100):
        rng = np.random.default_rng(5000 + seed)
        alpha, lr, T = 0.1, 0.05, 600
        offline = rng.uniform(0.0, 2.0, size=30)
        rule = AdaptiveConformal(offline, alpha=alpha, gamma=lr, rule="quantile", step="scale", window=window)
        kind = STREAMS[seed % 4]
        s = np.minimum(rng.exponential(size=T) * _scale(kind, np.arange(T), T), B)
        for x in s:
            rule.update(float(x))
        # The steps recomputed here: lr times the largest of the last `window` scores, the current one included.
        eta = np.array([lr * s[max(0, t - window + 1): t + 1].max() for t in range(T)])
        inv = 1.0 / eta
        d1 = inv[0] + np.abs(np.diff(inv)).sum()
        bound = (B + eta.max()) * d1 / T
        assert abs(rule.miss_rate - alpha) <= bound + SLACK
        assert rule.bound(score_bound=B) == pytest.approx(bound, rel=1e-9)


# ------------------------------------------------------------------------------------- per horizon
def _forecaster(rng: np.random.Generator, T: int, H: int, N: int, drift: bool):
    """Truth ``y`` (T + H + 1, N) and forecasts whose error grows with the lead and, if ``drift``, in time,
    while the reported std only grows with the lead (so the offline kappa stops holding)."""
    y = np.cumsum(0.1 * rng.standard_normal((T + H + 1, N)), axis=0)
    lead = 0.1 * np.arange(1, H + 1)[:, None]

    def forecast(t: int):
        grow = 1.0 + (3.0 * t / T if drift else 0.0)
        err = lead * grow * rng.standard_normal((H, N))
        return y[t + 1: t + H + 1] + err, np.broadcast_to(lead, (H, N)).copy()

    return y, forecast


def _calibration(rng: np.random.Generator, K: int, H: int, N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``K`` calibration forecasts of the stationary forecaster: (observed, mean, std), each (K, H, N)."""
    y, fc = _forecaster(rng, K, H, N, drift=False)
    cal = [fc(t) for t in range(K)]
    obs = np.stack([y[t + 1: t + H + 1] for t in range(K)])
    return obs, np.stack([c[0] for c in cal]), np.stack([c[1] for c in cal])


def test_horizon_each_lead_within_its_bound_on_drifting_forecasts() -> None:
    H, N, T, K, alpha, gamma = 5, 4, 300, 40, 0.1, 0.05
    for seed in range(20):
        rng = np.random.default_rng(200 + seed)
        hc = HorizonConformal.from_forecasts(*_calibration(rng, K, H, N), alpha=alpha, gamma=gamma,
                                             pool=("offline", "growing")[seed % 2])
        y, fc = _forecaster(rng, T, H, N, drift=True)
        hc.record(0, *fc(0))
        for t in range(1, T + 1):
            hc.observe(t, y[t])
            hc.record(t, *fc(t))
        for tau in range(1, H + 1):
            n = T - tau + 1
            assert hc.n_updates[tau - 1] == n
            # lead tau's misses are judged against the kappa of tau - 1 updates earlier: lag tau - 1
            bound = (max(alpha, 1 - alpha) + tau * gamma) / (gamma * n)
            assert hc.bounds()[tau - 1] == pytest.approx(bound, rel=1e-15)
            assert abs(hc.miss_rates[tau - 1] - alpha) <= bound + SLACK
        # The union bound, counted: a forecast misses only if one of its leads does.
        outs = hc.outcomes
        assert [o.t_index for o in outs] == list(range(T - H + 1))  # complete once step s + H is observed
        assert sum(o.missed for o in outs) <= sum(int(o.misses.sum()) for o in outs) <= hc.n_misses.sum()


def test_lead_tau_is_fed_the_forecast_made_tau_steps_earlier() -> None:
    H, N = 3, 2
    hc = HorizonConformal(np.tile([[0.5], [1.0], [1.5]], (1, H)), alpha=0.4, gamma=0.01)
    kappa0 = hc.kappa.copy()
    zero, one = np.zeros((H, N)), np.ones((H, N))
    for t in range(6):
        if t:
            step = hc.observe(t, np.zeros(N))
            if t == 4:  # lead 2 of the forecast made at step 2 is off by 10 sigma; nothing else is
                np.testing.assert_array_equal(step.scores, [0.0, 10.0, 0.0])
                np.testing.assert_array_equal(step.misses, [False, True, False])
            else:
                assert not step.misses.any() and np.nan_to_num(step.scores).max() == 0.0
        mean = zero.copy()
        if t == 2:
            mean[1] = 10.0
        hc.record(t, mean, one)
    np.testing.assert_array_equal(hc.n_misses, [0, 1, 0])
    np.testing.assert_array_equal(hc.n_updates, [5, 4, 3])
    out = {o.t_index: o for o in hc.outcomes}
    assert sorted(out) == [0, 1, 2] and out[2].missed and not out[0].missed and not out[1].missed
    np.testing.assert_array_equal(out[2].misses, [False, True, False])
    np.testing.assert_array_equal(out[0].kappa, kappa0)
    assert hc.forecast_miss_rate == pytest.approx(1 / 3)


def test_missing_truth_skips_the_update() -> None:
    hc = HorizonConformal(np.ones((5, 2)), alpha=0.4, gamma=0.01)
    hc.record(0, np.zeros((2, 3)), np.ones((2, 3)))
    step = hc.observe(1, np.full(3, np.nan))
    assert np.isnan(step.scores).all() and hc.n_updates.sum() == 0
    hc.record(1, np.zeros((2, 3)), np.ones((2, 3)))
    step = hc.observe(2, np.array([np.nan, 3.0, np.nan]))
    np.testing.assert_array_equal(step.scores, [3.0, 3.0])


# ------------------------------------------------------------------------------------- level choice
def _miss(scores: np.ndarray, level: float) -> tuple[np.ndarray, float]:
    """Per-lead conformal kappas at ``level`` (through conformal_threshold) and the calibration miss fraction."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        kappa = np.array([conformal_threshold(c[np.isfinite(c)], level, warn=False) for c in scores.T])
    hit = np.where(np.isnan(scores), False, scores > np.where(np.isnan(scores), 0.0, kappa))
    return kappa, float(hit.any(axis=1).mean())


@pytest.mark.parametrize("delta", [0.05, 0.1, 0.2, 0.4])
def test_choose_level_largest_level_within_delta(delta: float) -> None:
    rng = np.random.default_rng(int(delta * 100))
    K, H = 80, 6
    scores = rng.exponential(size=(K, H)) * (1.0 + 0.3 * np.arange(H)) + 0.2 * rng.exponential(size=(K, 1))
    scores[rng.random((K, H)) < 0.1] = np.nan
    choice = choose_level(scores, delta)
    kappa, rate = _miss(scores, choice.alpha)
    np.testing.assert_array_equal(choice.kappa, kappa)
    assert rate == choice.miss_rate <= delta
    _, above = _miss(scores, choice.alpha_sup + 1e-9)  # the next candidate level
    assert above == choice.next_miss_rate > delta
    assert choice.alpha < choice.alpha_sup and choice.alpha > delta / H  # better than the union-bound level


def test_choose_level_warns_when_a_band_is_infinite() -> None:
    # Lead 2 has only 3 scores: below the level 1/4 its conformal rank exceeds 3 and its kappa is +inf, while
    # lead 1's 100 scores already miss more than delta = 0.05 of the forecasts above a level near 0.05.
    rng = np.random.default_rng(0)
    scores = rng.exponential(size=(100, 2))
    scores[3:, 1] = np.nan
    with pytest.warns(ConformalWarning, match=r"infinite at lead\(s\) \[2\]"):
        choice = choose_level(scores, 0.05)
    assert np.isinf(choice.kappa[1]) and np.isfinite(choice.kappa[0]) and choice.miss_rate <= 0.05


def test_choose_level_in_sample_top_rank() -> None:
    # In-sample, the top rank (kappa = the largest calibration score) never misses, so a delta below 1/K
    # still gets finite bands: the statement is about the calibration forecasts only.
    scores = np.random.default_rng(1).exponential(size=(5, 2))
    choice = choose_level(scores, 0.05)
    np.testing.assert_array_equal(choice.kappa, scores.max(axis=0))
    assert choice.miss_rate == 0.0 and choice.next_miss_rate > 0.05


# ------------------------------------------------------------------------------------- offline limit
def test_small_gamma_keeps_the_offline_kappa_equal_to_calibrate_band() -> None:
    rng = np.random.default_rng(7)
    K, N, delta = 40, 5, 0.1  # (K + 1)(1 - delta) = 36.9, far from an integer: small steps keep rank 37
    mu = rng.standard_normal((K, 1, N))
    sd = rng.uniform(0.5, 2.0, (K, 1, N))
    obs = mu + sd * rng.standard_normal((K, 1, N))
    band = calibrate_band(obs, mu, sd, delta=delta)
    np.testing.assert_array_equal(np.sort(horizon_scores(obs, mu, sd)[:, 0]), band.scores)  # one score function
    hc = HorizonConformal.from_forecasts(obs, mu, sd, alpha=delta, gamma=1e-6)
    assert hc.kappa[0] == band.kappa
    for t in range(200):
        x = 3.0 * rng.exponential()
        hc.rules[0].update(x)
        assert hc.kappa[0] == band.kappa
    # And on the rank boundary (K = 19, delta = 0.05: k = 19 exactly) the initial threshold agrees too.
    s19 = rng.exponential(size=19)
    assert AdaptiveConformal(s19, alpha=0.05, gamma=0.01).threshold == conformal_threshold(s19, 0.05)


# ------------------------------------------------------------------------------------- bad input
def _hc() -> HorizonConformal:
    return HorizonConformal(np.ones((4, 2)), alpha=0.2, gamma=0.01)


def _recorded() -> HorizonConformal:
    hc = _hc()
    hc.record(3, np.zeros((2, 3)), np.ones((2, 3)))
    return hc


@pytest.mark.parametrize(
    ("call", "exc", "match"),
    [
        (lambda: AdaptiveConformal([], alpha=0.1, gamma=0.1), DataError, "non-empty"),
        (lambda: AdaptiveConformal([1.0, np.nan], alpha=0.1, gamma=0.1), DataError, "NaN"),
        (lambda: AdaptiveConformal([1.0, -1.0], alpha=0.1, gamma=0.1), DataError, "non-negative"),
        (lambda: AdaptiveConformal([1.0], alpha=0.0, gamma=0.1), ConfigError, "`alpha`"),
        (lambda: AdaptiveConformal([1.0], alpha=1.0, gamma=0.1), ConfigError, "`alpha`"),
        (lambda: AdaptiveConformal([1.0], alpha=float("nan"), gamma=0.1), ConfigError, "`alpha`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=0.0), ConfigError, "`gamma`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=1.5), ConfigError, "`gamma`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=math.inf, rule="quantile"), ConfigError, "`gamma`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=True), ConfigError, "`gamma`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=0.1, rule="pid"), ConfigError, "`rule`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=0.1, pool="all"), ConfigError, "`pool`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=0.1, rule="quantile", pool="growing"), ConfigError,
         "`pool`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=0.1, step="scale"), ConfigError, "`step`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=0.1, rule="quantile", window=0), ConfigError, "`window`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=0.1).update(np.nan), DataError, "`score`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=0.1).update(-1.0), DataError, "`score`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=0.1).update("x"), DataError, "`score`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=0.1).update(1.0, threshold=np.nan), DataError,
         "`threshold`"),
        (lambda: AdaptiveConformal([1.0], alpha=0.1, gamma=0.1).bound(lag=-1), ConfigError, "`lag`"),
        (lambda: HorizonConformal(np.ones(4), alpha=0.2, gamma=0.01), DataError, r"shape \(K, H\)"),
        (lambda: HorizonConformal([[1.0, np.nan]], alpha=0.2, gamma=0.01), DataError, r"lead\(s\) \[2\]"),
        (lambda: HorizonConformal([[1.0, np.inf]], alpha=0.2, gamma=0.01), DataError, "finite"),
        (lambda: HorizonConformal(np.ones((4, 2)), alpha=[0.1, 0.2, 0.3], gamma=0.01), ConfigError, "one per lead"),
        (lambda: HorizonConformal(np.ones((4, 2)), alpha=[0.1, 2.0], gamma=0.01), ConfigError, r"`alpha\[1\]`"),
        (lambda: HorizonConformal(np.ones((4, 2)), alpha=0.2, gamma=0.01, kappa=1.0), TypeError, "kappa"),
        (lambda: _hc().observe(0, np.zeros(3)), DataError, "call `record` before"),
        (lambda: _hc().record(0, np.zeros((3, 3)), np.ones((3, 3))), DataError, "H = 2"),
        (lambda: _hc().record(0, np.zeros((2, 3)), np.ones((2, 4))), DataError, r"shape \(H, N\)"),
        (lambda: _hc().record(0, np.zeros((2, 3)), np.zeros((2, 3))), DataError, "strictly positive"),
        (lambda: _hc().record(0, np.full((2, 3), np.nan), np.ones((2, 3))), DataError, "`mean`"),
        (lambda: _hc().record(1.5, np.zeros((2, 3)), np.ones((2, 3))), ConfigError, "`t_index`"),
        (lambda: _recorded().record(3, np.zeros((2, 3)), np.ones((2, 3))), DataError, "not after the last recorded"),
        (lambda: _recorded().record(4, np.zeros((2, 4)), np.ones((2, 4))), DataError, "earlier forecasts had 3"),
        (lambda: _recorded().observe(4, np.zeros(4)), DataError, r"shape \(3,\)"),
        (lambda: _recorded().observe(4, np.array([0.0, np.inf, 0.0])), DataError, "infinite"),
        (lambda: horizon_scores(np.zeros((2, 3)), np.zeros((2, 3)), np.ones((2, 3))), DataError, r"\(K, H, N\)"),
        (lambda: choose_level(np.ones((4, 2)), 0.0), ConfigError, "`delta`"),
        (lambda: choose_level(np.ones(3), 0.1), DataError, "shape"),
    ],
)
def test_error_table(call, exc, match) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        with pytest.raises(exc, match=match):
            call()


def test_observe_and_record_order() -> None:
    hc = _recorded()
    hc.observe(5, np.zeros(3))
    with pytest.raises(DataError, match="not after the last observed"):
        hc.observe(5, np.zeros(3))
    with pytest.raises(DataError, match="before the last observed"):
        hc.record(4, np.zeros((2, 3)), np.ones((2, 3)))
    hc.record(5, np.zeros((2, 3)), np.ones((2, 3)))  # the step of the last observation is allowed


def test_score_bound_below_a_seen_score_is_rejected() -> None:
    rule = AdaptiveConformal([1.0, 2.0], alpha=0.1, gamma=0.1, rule="quantile")
    rule.update(5.0)
    with pytest.raises(ConfigError, match="score_bound"):
        rule.bound(score_bound=3.0)


# ------------------------------------------------------------------------------------ forecast level
def test_forecast_form_bounds_the_rate_of_missed_forecasts() -> None:
    """One multiplier on the forecast-level event: the rate of missed forecasts stays within the
    quantile tracker's bound with the lag of a horizon, on drifting forecasts, for every seed."""
    H, N, T, K, alpha, gamma = 5, 4, 400, 40, 0.1, 0.05
    for seed in range(20):
        rng = np.random.default_rng(500 + seed)
        offline = calibrate_band(*_calibration(rng, K, H, N), delta=alpha)
        rules = ("quantile", "aci")[seed % 2]
        fcf = ForecastConformal(offline.scores, horizon=H, alpha=alpha, gamma=gamma, rule=rules,
                                **({"step": "scale"} if rules == "quantile" else {"pool": "growing"}))
        np.testing.assert_array_equal(fcf.kappa, np.full(H, offline.kappa))  # it starts at the offline kappa
        y, fc = _forecaster(rng, T, H, N, drift=True)
        made = {0: fc(0)}
        fcf.record(0, *made[0])
        for t in range(1, T + 1):
            fcf.observe(t, y[t])
            made[t] = fc(t)
            fcf.record(t, *made[t])
        outs = fcf.outcomes
        # Every forecast whose last lead was observed is decided, once; later ones only if they missed early.
        idx = [o.t_index for o in outs]
        assert len(set(idx)) == len(idx) and set(range(T - H + 1)) <= set(idx)
        assert all(o.missed for o in outs if o.t_index > T - H)
        assert fcf.rule.n_updates == len(outs) and fcf.rule.n_misses == sum(o.missed for o in outs)
        # The event decided is the band's own: the truth outside mean +- kappa std at some observed lead.
        for o in outs[:50]:
            mu, sd = made[o.t_index]
            z = np.abs(y[o.t_index + 1: o.t_index + H + 1] - mu) / sd
            first = np.flatnonzero(z.max(axis=1) > o.kappa[0])
            assert o.missed == bool(first.size)
        assert abs(fcf.forecast_miss_rate - alpha) <= fcf.bound() + SLACK
        if rules == "aci":  # (0.9 + 6 gamma) / (gamma T) = 0.06 here: the bound says something at this length
            assert fcf.bound() < 0.07


def test_forecast_form_decides_a_miss_at_its_first_lead_outside() -> None:
    H, N = 4, 2
    fcf = ForecastConformal(np.array([0.5, 1.0, 1.5]), horizon=H, alpha=0.3, gamma=0.1, rule="quantile",
                            step="constant")
    k0 = float(fcf.kappa[0])
    zero, one = np.zeros((H, N)), np.ones((H, N))
    mean = zero.copy()
    mean[0] = 10.0  # lead 1 of the forecast made at step 0 is off by 10 sigma
    fcf.record(0, mean, one)
    step = fcf.observe(1, np.zeros(N))
    assert step.misses[0] and [o.t_index for o in step.completed] == [0] and step.completed[0].missed
    # Decided at once: the multiplier of the next forecast has already risen by one step.
    assert fcf.kappa[0] == pytest.approx(k0 + 0.1 * (1 - 0.3))
    fcf.record(1, zero, one)
    for t in range(2, 2 + H):
        step = fcf.observe(t, np.zeros(N))
    assert [o.t_index for o in fcf.outcomes] == [0, 1] and not fcf.outcomes[1].missed
    with pytest.raises(DataError, match="record"):
        ForecastConformal(np.ones(3), horizon=2, alpha=0.1, gamma=0.1).observe(0, np.zeros(2))
    with pytest.raises(ConfigError, match="horizon"):
        ForecastConformal(np.ones(3), horizon=0, alpha=0.1, gamma=0.1)


def test_truth_with_its_own_variance_is_scored_against_the_combined_std() -> None:
    """An estimate of the motion as truth: the score is |truth - mu| / sqrt(sigma^2 + var), exactly."""
    for make in (lambda: HorizonConformal(np.ones((5, 2)), alpha=0.2, gamma=0.01),
                 lambda: ForecastConformal(np.ones(5), horizon=2, alpha=0.2, gamma=0.01)):
        rules = make()
        rules.record(0, np.zeros((2, 3)), np.ones((2, 3)))
        step = rules.observe(1, np.array([2.0, 0.0, 0.0]), np.array([3.0, 0.0, 0.0]))
        assert step.scores[0] == pytest.approx(1.0)  # 2 / sqrt(1 + 3)
        with pytest.raises(DataError, match="truth_var"):
            rules.observe(2, np.zeros(3), np.array([-1.0, 0.0, 0.0]))
