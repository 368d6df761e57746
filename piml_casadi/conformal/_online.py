"""Online (adaptive) conformal calibration of a band multiplier, one rule per forecast lead time."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from .._errors import ConfigError, DataError
from .._validate import check_fraction, check_int
from ._adaptive import AdaptiveConformal, _level_threshold
from ._band import _max_scores
from ._misc import _ro
from ._rules import ConformalWarning, _check_delta


def _check_lead_array(a: Any, h: int, name: str, check: Any) -> np.ndarray:
    v = np.asarray(a, dtype=object)
    if v.ndim == 0:
        return np.full(h, check(a, name))
    if v.shape != (h,):
        raise ConfigError(f"`{name}` must be a number or one per lead, shape ({h},); got shape {v.shape}.")
    return np.array([check(x, f"{name}[{i}]") for i, x in enumerate(v.tolist())])


def horizon_scores(observed: Any, mean: Any, std: Any) -> np.ndarray:
    """Per-forecast, per-lead band scores ``max over the points of |s - mu| / sigma``.

    Parameters
    ----------
    observed, mean, std : array_like, shape (K, H, N)
        For ``K`` calibration forecasts, ``H`` lead times and ``N`` points: the observations (NaN =
        missing), the predicted means and the predicted standard deviations.

    Returns
    -------
    numpy.ndarray, shape (K, H)
        The scores; NaN where a forecast has no valid observation at a lead.

    Raises
    ------
    DataError
        On shapes that differ or are not 3-D, a non-finite ``mean``, or a ``std`` that is not finite and
        strictly positive.
    """
    s = np.asarray(observed, dtype=float)
    mu = np.asarray(mean, dtype=float)
    sd = np.asarray(std, dtype=float)
    if s.ndim != 3 or s.shape != mu.shape or s.shape != sd.shape or min(s.shape) < 1:
        raise DataError(
            f"`observed` {s.shape}, `mean` {mu.shape} and `std` {sd.shape} must share a shape (K, H, N), "
            "all at least 1."
        )
    return _max_scores(s, mu, sd, n_keep=2)


def _check_offline(offline_scores: Any) -> np.ndarray:
    a = np.asarray(offline_scores, dtype=float)
    if a.ndim != 2 or min(a.shape) < 1:
        raise DataError(f"`offline_scores` must have shape (K, H), one row per calibration forecast; got {a.shape}.")
    if np.any(np.isinf(a)) or np.any(a < 0):
        raise DataError("`offline_scores` must be non-negative and finite, NaN where a lead was not scored.")
    empty = np.flatnonzero(np.isnan(a).all(axis=0))
    if empty.size:
        raise DataError(f"`offline_scores` has no score at lead(s) {(empty + 1).tolist()}; every lead needs one.")
    return a


@dataclass(frozen=True, eq=False)
class ForecastOutcome:
    """How one recorded forecast fared once every lead's time has been observed.

    Attributes
    ----------
    t_index : int
        The step the forecast was made at.
    kappa : numpy.ndarray, shape (H,)
        The band multipliers in force when it was recorded (the band the planner used).
    scores : numpy.ndarray, shape (H,)
        ``max |truth - mu| / sigma`` per lead; NaN where the truth was missing or not observed.
    misses : numpy.ndarray of bool, shape (H,)
        Per lead, the truth left the band (False where not scored).
    missed : bool
        The truth left the band at some scored lead: the forecast-level event.
    """

    t_index: int
    kappa: np.ndarray
    scores: np.ndarray
    misses: np.ndarray
    missed: bool

    @property
    def n_scored(self) -> int:
        """Number of leads that were scored."""
        return int(np.isfinite(self.scores).sum())


@dataclass(frozen=True, eq=False)
class HorizonStep:
    """What :meth:`HorizonConformal.observe` did at one step.

    Attributes
    ----------
    t_index : int
    scores : numpy.ndarray, shape (H,)
        At lead ``tau``, the score of the forecast made at ``t_index - tau``; NaN where there is none or the
        truth has no valid point.
    misses : numpy.ndarray of bool, shape (H,)
        At lead ``tau``, the truth left that forecast's band (its ``kappa`` at recording).
    completed : tuple of ForecastOutcome
        The forecasts whose last lead this step observed.
    """

    t_index: int
    scores: np.ndarray
    misses: np.ndarray
    completed: tuple[ForecastOutcome, ...]


class _ForecastStream:
    """The bookkeeping both online band rules share: forecasts recorded at increasing steps, observations
    at increasing steps, one forecast shape; subclasses set ``n_horizon`` and call ``_init_stream``."""

    n_horizon: int

    def _init_stream(self) -> None:
        self._n_points: int | None = None
        self._last_record: int | None = None
        self._last_observe: int | None = None

    def _check_record(self, t_index: int, mean: Any, std: Any) -> tuple[int, np.ndarray, np.ndarray]:
        t = check_int(t_index, "t_index")
        mu = np.asarray(mean, dtype=float)
        sd = np.asarray(std, dtype=float)
        h = self.n_horizon
        if mu.ndim != 2 or mu.shape[0] != h or mu.shape != sd.shape or mu.shape[1] < 1:
            raise DataError(f"`mean` {mu.shape} and `std` {sd.shape} must both have shape (H, N) with H = {h}.")
        if self._n_points is not None and mu.shape[1] != self._n_points:
            raise DataError(f"`mean` has {mu.shape[1]} points; earlier forecasts had {self._n_points}.")
        _max_scores(np.zeros_like(mu), mu, sd, n_keep=1)  # the score's checks of mean and std
        if self._last_record is not None and t <= self._last_record:
            raise DataError(f"`t_index` = {t} is not after the last recorded forecast ({self._last_record}).")
        if self._last_observe is not None and t < self._last_observe:
            raise DataError(
                f"`t_index` = {t} is before the last observed step ({self._last_observe}); its first leads could "
                "never be scored. Record each forecast at the step it was made, before observing later steps."
            )
        self._n_points = mu.shape[1]
        self._last_record = t
        return t, mu, sd

    def _check_observe(self, t_index: int, truth: Any, truth_var: Any = None) -> tuple[int, np.ndarray, np.ndarray]:
        t = check_int(t_index, "t_index")
        if self._n_points is None:
            raise DataError("No forecast has been recorded yet; call `record` before `observe`.")
        y = np.asarray(truth, dtype=float)
        if y.shape != (self._n_points,):
            raise DataError(f"`truth` must have shape ({self._n_points},), one value per point; got {y.shape}.")
        if np.any(np.isinf(y)):
            raise DataError("`truth` has infinite values; mark a missing point with NaN.")
        var = np.zeros_like(y) if truth_var is None else np.asarray(truth_var, dtype=float)
        if var.shape != y.shape or np.any(np.isinf(var)) or np.any(var < 0):
            raise DataError(f"`truth_var` must be >= 0 and finite (NaN where missing), shape ({self._n_points},); "
                            f"got shape {var.shape}.")
        if self._last_observe is not None and t <= self._last_observe:
            raise DataError(f"`t_index` = {t} is not after the last observed step ({self._last_observe}).")
        self._last_observe = t
        return t, y, np.nan_to_num(var)

    def _lead_scores(self, t: int, y: np.ndarray, var: np.ndarray) -> dict[int, float]:
        """``{s: score}`` of each pending forecast made at ``s = t - tau`` (``tau = 1..H``): ``max |y - mean| /
        sqrt(std^2 + var)`` over the points of its lead ``tau`` (NaN if none is valid), all in one array
        operation."""
        made = [s for s in sorted(self._pending) if 1 <= t - s <= self.n_horizon]
        if not made:
            return {}
        mean = np.stack([self._pending[s]["mean"][t - s - 1] for s in made])
        std = np.stack([self._pending[s]["std"][t - s - 1] for s in made])
        scores = _max_scores(np.broadcast_to(y, mean.shape), mean, np.sqrt(std**2 + var), n_keep=1)
        return dict(zip(made, scores.tolist()))


class HorizonConformal(_ForecastStream):
    """Online conformal band multipliers ``kappa_tau``, one adaptive rule per lead ``tau = 1..H``.

    The per-horizon form for receding-horizon planning (Dixit, Lindemann, Wei, Cleaveland, Pappas and
    Burdick 2023): the planner's band at lead ``tau`` is ``mu_t(tau) +- kappa_tau sigma_t(tau)``, and lead
    ``tau``'s :class:`AdaptiveConformal` rule is fed the ``tau``-step error of the forecast made ``tau``
    steps earlier, judged against the ``kappa_tau`` that forecast was flown with. Its loop::

        hc = HorizonConformal(offline_scores, alpha=level, gamma=0.01)
        for t in steps:
            hc.observe(t, truth_t)          # scores the forecasts made at t - 1, ..., t - H
            kappa = hc.kappa                # (H,), for the band of the forecast made now
            hc.record(t, mean_t, std_t)     # (H, N) each: this forecast, flown with kappa

    (the first ``observe`` comes after the first ``record``).

    Parameters
    ----------
    offline_scores : array_like, shape (K, H)
        Per calibration forecast and lead, ``max`` over the points of ``|s - mu| / sigma`` (NaN where not
        scored); :func:`horizon_scores` computes them, :meth:`from_forecasts` in one call.
    alpha : float or array_like, shape (H,)
        Target long-run miss rate of each lead (see :func:`choose_level`).
    gamma : float
        Step of every lead's rule.
    rule, pool, step, window
        As for :class:`AdaptiveConformal`.

    Raises
    ------
    DataError
        If ``offline_scores`` is not (K, H), has an infinite or negative score or a lead with no score.
    ConfigError
        As :class:`AdaptiveConformal`.

    Notes
    -----
    Guarantee: lead ``tau``'s misses (truth outside the band that was flown) satisfy, over its ``T_tau``
    updates and for any sequence of forecasts and truths, ``|miss_rate_tau - alpha_tau| <= bound_tau``
    (:meth:`bounds`): the :class:`AdaptiveConformal` bound with ``lag`` the largest number of updates of
    that lead between a forecast's recording and its scoring, ``tau - 1`` in the loop above (so lead 1 has
    exactly the Gibbs-Candes bound). A forecast misses when some lead misses, so the long-run
    forecast-level miss rate is at most the sum over leads of the per-lead ones (a union bound, up to the
    few forecasts at the ends of the stream). Nothing is claimed about one step.

    When the updated band makes the planner's problem infeasible (a larger or infinite ``kappa``), the
    planner must not lower ``kappa`` to regain feasibility: that voids the guarantee. It flies its safe
    fallback for that step, counts the step as a failed solve, and keeps recording and observing, so the
    rules go on adapting. An infinite ``kappa`` (``alpha_t <= 0``, or too few pooled scores for the level)
    means that no finite band carries the guarantee at that step.
    """

    def __init__(self, offline_scores: Any, *, alpha: Any, gamma: float, rule: str = "aci",
                 pool: str | None = None, step: str = "constant", window: int = 50) -> None:
        a = _check_offline(offline_scores)
        h = a.shape[1]
        alphas = _check_lead_array(alpha, h, "alpha", check_fraction)
        self.rules = tuple(
            AdaptiveConformal(col[np.isfinite(col)], alpha=float(al), gamma=gamma, rule=rule, pool=pool,
                              step=step, window=window)
            for col, al in zip(a.T, alphas)
        )
        self.n_horizon = h
        self.alpha = _ro(alphas)
        self._init_stream()
        self._pending: dict[int, dict[str, Any]] = {}
        self._max_lag = np.zeros(h, dtype=int)
        self._outcomes: list[ForecastOutcome] = []

    @classmethod
    def from_forecasts(cls, observed: Any, mean: Any, std: Any, **options: Any) -> HorizonConformal:
        """Build from calibration forecasts of shape (K, H, N) (see :func:`horizon_scores`); ``options``
        are those of the constructor."""
        return cls(horizon_scores(observed, mean, std), **options)

    # --------------------------------------------------------------------------------- state
    @property
    def kappa(self) -> np.ndarray:
        """Current band multipliers, shape (H,): ``max(threshold, 0)`` per lead, ``inf`` where infinite."""
        return np.array([max(r.threshold, 0.0) for r in self.rules])

    @property
    def alpha_t(self) -> np.ndarray:
        """Current working level of each lead's rule, shape (H,)."""
        return np.array([r.alpha_t for r in self.rules])

    @property
    def n_updates(self) -> np.ndarray:
        """Updates per lead, shape (H,)."""
        return np.array([r.n_updates for r in self.rules])

    @property
    def n_misses(self) -> np.ndarray:
        """Misses per lead, shape (H,)."""
        return np.array([r.n_misses for r in self.rules])

    @property
    def miss_rates(self) -> np.ndarray:
        """Long-run miss rate per lead, shape (H,) (NaN before a lead's first update)."""
        return np.array([r.miss_rate for r in self.rules])

    def bounds(self, *, score_bound: float | None = None) -> np.ndarray:
        """Per lead, the proven bound on ``|miss_rate_tau - alpha_tau|`` so far, shape (H,); see the Notes."""
        return np.array([r.bound(lag=int(lag), score_bound=score_bound)
                         for r, lag in zip(self.rules, self._max_lag)])

    @property
    def outcomes(self) -> tuple[ForecastOutcome, ...]:
        """The forecasts whose every lead time has been observed, in order."""
        return tuple(self._outcomes)

    @property
    def forecast_miss_rate(self) -> float:
        """Fraction of completed forecasts with at least one scored lead that missed at some lead."""
        scored = [o for o in self._outcomes if o.n_scored]
        return sum(o.missed for o in scored) / len(scored) if scored else math.nan

    # -------------------------------------------------------------------------------- stream
    def record(self, t_index: int, mean: Any, std: Any) -> None:
        """Record the forecast made at step ``t_index``, to be flown with the current :attr:`kappa`.

        Parameters
        ----------
        t_index : int
            Its step; strictly after the previous forecast's and not before the last observed step.
        mean, std : array_like, shape (H, N)
            Mean and standard deviation at leads ``1..H`` and the ``N`` points (``N`` fixed by the first call).

        Raises
        ------
        DataError
            On a wrong shape, a non-finite mean, a std not finite and positive, or a step out of order.
        """
        t, mu, sd = self._check_record(t_index, mean, std)
        h = self.n_horizon
        self._pending[t] = {
            "mean": _ro(mu), "std": _ro(sd),
            "threshold": np.array([r.threshold for r in self.rules]),
            "n_updates": self.n_updates,
            "scores": np.full(h, np.nan), "misses": np.zeros(h, dtype=bool),
        }

    def observe(self, t_index: int, truth: Any, truth_var: Any = None) -> HorizonStep:
        """Score the forecasts made at ``t_index - tau`` (``tau = 1..H``) against the truth at ``t_index``.

        Each lead ``tau`` that has such a forecast and a valid point gets the score
        ``max |truth - mean[tau - 1]| / std[tau - 1]`` and one update of its rule, judged against the
        threshold that forecast was recorded with.

        Parameters
        ----------
        t_index : int
            The step; strictly after the previous observed step.
        truth : array_like, shape (N,)
            The observation at the ``N`` points; NaN marks a missing point.
        truth_var : array_like, shape (N,), optional
            The variance of ``truth``'s own error, when it is an estimate of the motion (such as
            :func:`piml_casadi.motion.recent_motion`): the score is then ``|truth - mu| / sqrt(sigma^2 +
            truth_var)``, the normalised difference of two uncertain values. Default 0.

        Returns
        -------
        HorizonStep
            The per-lead scores and misses, and the forecasts completed at this step.

        Raises
        ------
        DataError
            Before any :meth:`record`, on a wrong shape or an infinite value, or a step out of order.
        """
        t, y, var = self._check_observe(t_index, truth, truth_var)
        h = self.n_horizon
        scores = np.full(h, np.nan)
        misses = np.zeros(h, dtype=bool)
        for s, score in sorted(self._lead_scores(t, y, var).items(), reverse=True):  # lead 1 first
            rec, i = self._pending[s], t - s - 1
            if math.isnan(score):
                continue
            rule = self.rules[i]
            self._max_lag[i] = max(self._max_lag[i], rule.n_updates - int(rec["n_updates"][i]))
            err = rule.update(score, threshold=float(rec["threshold"][i]))
            scores[i], misses[i] = score, err
            rec["scores"][i], rec["misses"][i] = score, err
        done = []
        for s in sorted(k for k in self._pending if k + h <= t):
            rec = self._pending.pop(s)
            out = ForecastOutcome(
                t_index=s, kappa=_ro(np.maximum(rec["threshold"], 0.0)), scores=_ro(rec["scores"]),
                misses=_ro(rec["misses"], bool), missed=bool(rec["misses"].any()),
            )
            self._outcomes.append(out)
            done.append(out)
        return HorizonStep(t_index=t, scores=_ro(scores), misses=_ro(misses, bool), completed=tuple(done))


@dataclass(frozen=True, eq=False)
class LevelChoice:
    """The per-lead level chosen by :func:`choose_level`.

    Attributes
    ----------
    alpha : float
        The level to give :class:`HorizonConformal` (just below ``alpha_sup``).
    alpha_sup : float
        The supremum, not attained, of the levels whose bands give the same miss fraction: at ``alpha_sup``
        the next conformal rank of some lead starts and the calibration miss exceeds ``delta``.
    kappa : numpy.ndarray, shape (H,)
        The offline per-lead conformal multipliers at ``alpha``.
    miss_rate : float
        Fraction of calibration forecasts whose truth left these bands at some lead (``<= delta``).
    next_miss_rate : float
        The same at the next candidate level (``> delta``; NaN when there is none).
    delta : float
    """

    alpha: float
    alpha_sup: float
    kappa: np.ndarray
    miss_rate: float
    next_miss_rate: float
    delta: float


def _kappas(cols: list[np.ndarray], level: float) -> np.ndarray:
    return np.array([_level_threshold(c, level) for c in cols])


def _forecast_miss(a: np.ndarray, kappa: np.ndarray, rows: np.ndarray) -> float:
    with np.errstate(invalid="ignore"):
        hit = np.where(np.isnan(a), False, a > kappa[None, :])
    return float(hit[rows].any(axis=1).mean())


def choose_level(offline_scores: Any, delta: float) -> LevelChoice:
    """The largest per-lead level whose conformal bands miss at most ``delta`` of the calibration forecasts.

    Lead ``tau``'s offline band multiplier at level ``a`` is the conformal threshold of its ``n_tau``
    scores, rank ``ceil((n_tau + 1)(1 - a))``; it changes only at the levels ``1 - k/(n_tau + 1)``, so the
    fraction of calibration forecasts with a score above its lead's multiplier at some lead is a
    non-decreasing step function of ``a``. It is searched by bisection over those candidate levels.

    Parameters
    ----------
    offline_scores : array_like, shape (K, H)
        Per calibration forecast and lead scores (NaN where not scored), as for :class:`HorizonConformal`.
    delta : float
        The allowed fraction of calibration forecasts that miss somewhere in the horizon, in (0, 1).

    Returns
    -------
    LevelChoice

    Raises
    ------
    DataError
        As :class:`HorizonConformal` for ``offline_scores``.
    ConfigError
        If ``delta`` is not in (0, 1).

    Warns
    -----
    ConformalWarning
        When some lead's multiplier at the chosen level is infinite (too few calibration forecasts for
        ``delta``).

    Notes
    -----
    The forecast-level statement is empirical, on the calibration forecasts themselves; it is not a
    guarantee for new forecasts, and it is in-sample: at the top rank (``kappa`` the largest calibration
    score) no calibration forecast misses, so a ``delta`` below ``1/K`` still gets finite bands. The exact statement is per lead: run online, each lead's long-run miss
    rate stays within its ACI bound of ``alpha``, and by a union bound the long-run forecast-level miss rate
    is at most the sum of the per-lead ones (``H alpha`` plus the bounds; ``alpha = delta / H`` would make
    that ``delta``, at the price of much wider bands).
    """
    d = _check_delta(delta)
    a = _check_offline(offline_scores)
    cols = [np.sort(c[np.isfinite(c)]) for c in a.T]
    rows = np.isfinite(a).any(axis=1)
    cand = sorted({Fraction(1) - Fraction(k, c.size + 1) for c in cols for k in range(1, c.size + 1)} | {Fraction(0)})
    cand.append(Fraction(1))  # intervals [cand[i], cand[i+1]), the bands constant on each

    def miss(i: int) -> float:
        mid = (cand[i] + cand[i + 1]) / 2
        return _forecast_miss(a, _kappas(cols, float(mid)), rows)

    lo, hi = 0, len(cand) - 1  # miss(0) = 0 <= delta (all infinite); find the last i with miss(i) <= delta
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if miss(mid) <= d:
            lo = mid
        else:
            hi = mid
    sup = cand[lo + 1]
    # Just below the supremum, far enough that rounding cannot carry the rank to the next interval.
    level = float(sup - min(Fraction(1, 10**9), (sup - cand[lo]) / 2))
    kappa = _kappas(cols, level)
    rate = _forecast_miss(a, kappa, rows)
    nxt = miss(lo + 1) if lo + 1 < len(cand) - 1 else math.nan
    if np.any(np.isinf(kappa)):
        warnings.warn(
            f"At the level chosen for delta = {delta} the band is infinite at lead(s) "
            f"{(np.flatnonzero(np.isinf(kappa)) + 1).tolist()}: too few of the K = {int(rows.sum())} calibration "
            "forecasts are scored there; use more calibration forecasts or a larger delta.",
            ConformalWarning,
            stacklevel=2,
        )
    return LevelChoice(alpha=level, alpha_sup=float(sup), kappa=_ro(kappa), miss_rate=rate, next_miss_rate=nxt,
                       delta=d)


class ForecastConformal(_ForecastStream):
    """One online band multiplier for a whole forecast, adapted on the forecast-level event.

    The event the conformal level bounds for a planner is that the truth leaves the band
    ``mu_t +- kappa sigma_t`` somewhere in the horizon. This rule tracks that event directly: the
    score of the forecast made at step ``t`` is ``max`` over its leads and points of ``|s - mu| / sigma``
    (the score of :func:`calibrate_band`), and one :class:`AdaptiveConformal` rule, started from the
    offline split-conformal threshold, is updated once per forecast as soon as its miss is decided: at
    the first lead whose score exceeds the multiplier it was flown with (a miss), or when its last lead
    has been observed (no miss). Same loop as :class:`HorizonConformal` (``observe``, read ``kappa``,
    ``record``); :attr:`kappa` is the same multiplier for every lead.

    Parameters
    ----------
    offline_scores : array_like, shape (K,)
        Per calibration forecast, ``max |s - mu| / sigma`` over its horizon (:attr:`BandCalibration.scores`).
    horizon : int
        Lead times ``H`` per forecast.
    alpha : float
        Target long-run rate of missed forecasts (the conformal ``delta``).
    gamma, rule, pool, step, window
        As for :class:`AdaptiveConformal`; ``step`` defaults to ``"scale"`` for ``rule="quantile"``.

    Notes
    -----
    Guarantee: a forecast's miss is decided at most ``H`` steps after it was recorded, so at most
    ``H`` updates lie between the threshold it was judged against and its update; the
    :class:`AdaptiveConformal` bound with ``lag = H`` then holds for the rate of missed forecasts, for
    any sequence of forecasts and truths. Deciding a miss early (at its first lead outside the band)
    shortens the delay after misses, which is when the rule must react. Compared with
    :class:`HorizonConformal` at a common per-lead level, this bounds the planner's event itself rather
    than each lead's, so it needs no assumption on how the leads' misses overlap; the price is a
    multiplier shared by all leads (the std's own growth with the lead must be right).

    When the updated band makes the planner's problem infeasible, the same holds as for
    :class:`HorizonConformal`: fly the fallback, count the step as failed, never lower ``kappa``.
    """

    def __init__(self, offline_scores: Any, *, horizon: int, alpha: float, gamma: float, rule: str = "quantile",
                 pool: str | None = None, step: str | None = None, window: int = 50) -> None:
        self.n_horizon = check_int(horizon, "horizon", minimum=1)
        if step is None:  # the scale-adaptive step for the tracker; ACI has only the constant one
            step = "scale" if rule == "quantile" else "constant"
        self.rule = AdaptiveConformal(offline_scores, alpha=alpha, gamma=gamma, rule=rule, pool=pool, step=step,
                                      window=window)
        self.alpha = self.rule.alpha
        self._init_stream()
        self._pending: dict[int, dict[str, Any]] = {}
        self._outcomes: list[ForecastOutcome] = []

    @property
    def kappa(self) -> np.ndarray:
        """The multiplier for the forecast made now, repeated per lead, shape (H,) (``inf``: no finite band)."""
        return np.full(self.n_horizon, max(self.rule.threshold, 0.0))

    @property
    def outcomes(self) -> tuple[ForecastOutcome, ...]:
        """The decided forecasts, in the order they were decided."""
        return tuple(self._outcomes)

    @property
    def forecast_miss_rate(self) -> float:
        """Fraction of decided forecasts that missed (NaN before any)."""
        return self.rule.miss_rate

    def bound(self) -> float:
        """The proven bound on ``|forecast_miss_rate - alpha|`` so far (:meth:`AdaptiveConformal.bound`, lag H)."""
        return self.rule.bound(lag=self.n_horizon)

    def record(self, t_index: int, mean: Any, std: Any) -> None:
        """Record the forecast made at step ``t_index`` (``mean``, ``std`` of shape (H, N)), flown with the
        current :attr:`kappa`; same rules as :meth:`HorizonConformal.record`."""
        t, mu, sd = self._check_record(t_index, mean, std)
        h = self.n_horizon
        self._pending[t] = {"mean": _ro(mu), "std": _ro(sd), "threshold": self.rule.threshold,
                            "scores": np.full(h, np.nan)}

    def observe(self, t_index: int, truth: Any, truth_var: Any = None) -> HorizonStep:
        """Score the pending forecasts at step ``t_index`` against ``truth`` (N,), NaN where missing, with
        ``truth_var`` its own error variance (see :meth:`HorizonConformal.observe`).

        Returns the per-lead scores and misses of this step (lead ``tau``: the forecast made ``tau`` steps
        earlier) and the forecasts decided at it.
        """
        t, y, var = self._check_observe(t_index, truth, truth_var)
        h = self.n_horizon
        scores = np.full(h, np.nan)
        misses = np.zeros(h, dtype=bool)
        done = []
        for s, score in self._lead_scores(t, y, var).items():
            tau = t - s
            rec = self._pending[s]
            i = tau - 1
            if not math.isnan(score):
                scores[i] = rec["scores"][i] = score
                misses[i] = score > rec["threshold"]
            seen = rec["scores"][np.isfinite(rec["scores"])]
            if misses[i] or tau == h:
                del self._pending[s]
                if seen.size:  # decided: a miss now, or no miss over the whole horizon
                    self.rule.update(float(seen.max()), threshold=float(rec["threshold"]))
                lead_miss = np.isfinite(rec["scores"]) & (np.nan_to_num(rec["scores"]) > rec["threshold"])
                out = ForecastOutcome(t_index=s, kappa=_ro(np.full(h, max(rec["threshold"], 0.0))),
                                      scores=_ro(rec["scores"].copy()), misses=_ro(lead_miss, bool),
                                      missed=bool(lead_miss.any()))
                self._outcomes.append(out)
                done.append(out)
        for s in [s for s in self._pending if t - s > h]:  # never scored at its last lead: drop it
            del self._pending[s]
        return HorizonStep(t_index=t, scores=_ro(scores), misses=_ro(misses, bool), completed=tuple(done))
