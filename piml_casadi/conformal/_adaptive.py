"""Adaptive conformal thresholds: one rule whose long-run miss rate is held at a target (ACI, quantile tracking)."""

from __future__ import annotations

import bisect
import math
from collections import deque
from fractions import Fraction
from typing import Any

import numpy as np

from .._errors import ConfigError, DataError
from .._validate import check_fraction, check_int, check_number, check_positive
from ._misc import _ro
from ._rules import _as_scores

_RULES = ("aci", "quantile")
_POOLS = ("offline", "growing")
_STEPS = ("constant", "scale")


def _rank(n: int, level: float) -> int:
    """``ceil((n + 1)(1 - level))`` for ``level`` in (0, 1), exactly as :func:`conformal_rank` computes it.

    Float arithmetic is exact enough except next to an integer; there the decimal value of ``level`` is
    used in rational arithmetic (as :func:`conformal_rank` does), so that ``n = 19, level = 0.05`` gives 19.
    """
    x = (n + 1) * (1.0 - level)
    if abs(x - round(x)) <= 1e-9 * max(1.0, x):
        return int(math.ceil((n + 1) * (1 - Fraction(repr(float(level))))))
    return int(math.ceil(x))


def _level_threshold(sorted_scores: Any, level: float) -> float:
    """The conformal threshold of a sorted pool at ``level``: ``-inf`` (empty set) at ``level >= 1``,
    ``+inf`` at ``level <= 0`` or when the rank exceeds the pool."""
    if level >= 1.0:
        return -math.inf
    if level <= 0.0:
        return math.inf
    k = _rank(len(sorted_scores), level)
    return math.inf if k > len(sorted_scores) else float(sorted_scores[k - 1])


def _check_score(score: object, name: str = "score") -> float:
    try:
        x = float(score)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DataError(f"`{name}` must be a number; got {score!r}.") from None
    if not math.isfinite(x) or x < 0:
        raise DataError(
            f"`{name}` must be a finite non-negative score (such as max |s - mu| / sigma); got {score!r}. "
            "Skip a step whose score could not be computed instead of passing NaN."
        )
    return x


class AdaptiveConformal:
    """A conformal threshold that adapts online so that its long-run miss rate is ``alpha``.

    At each step the caller reads :attr:`threshold`, then, once the step's score is known, calls
    :meth:`update`; the miss ``err_t = score_t > threshold_t`` drives the next threshold. Two rules:

    ``rule="aci"`` (adaptive conformal inference, Gibbs and Candes 2021)
        A working level ``alpha_t`` (``alpha_1 = alpha``) is updated as
        ``alpha_{t+1} = alpha_t + gamma (alpha - err_t)``, and the threshold is the conformal quantile of
        the pool of ``n`` scores at level ``alpha_t``: the ``k``-th smallest, ``k = ceil((n + 1)(1 - alpha_t))``
        (the rank of :func:`conformal_rank`); ``+inf`` when ``alpha_t <= 0`` or ``k > n``; ``-inf`` when
        ``alpha_t >= 1``, the empty set, so that every score is a miss there (a band multiplier is then
        ``max(threshold, 0) = 0``). The pool holds the offline calibration scores (``pool="offline"``) or
        those plus every score seen online (``pool="growing"``).
    ``rule="quantile"`` (quantile tracking, the P part of Angelopoulos, Candes and Tibshirani 2023)
        The threshold itself is updated, ``q_{t+1} = q_t + eta_t (err_t - alpha)``, from ``q_1`` the offline
        conformal threshold at level ``alpha`` (the largest offline score when that is ``+inf``). The step
        is ``eta_t = gamma`` (``step="constant"``) or ``eta_t = gamma * max`` of the last ``window`` scores
        (``step="scale"``, the scale-adaptive step, with the largest offline score before any online one).
        ``q_t`` can fall slightly below 0 (down to ``-alpha eta``), which makes every score a miss.

    Parameters
    ----------
    offline_scores : array_like, shape (K,)
        Offline calibration scores, finite and non-negative (for example ``max |s - mu| / sigma``).
    alpha : float
        Target long-run miss rate, in (0, 1).
    gamma : float
        Step: of the level for ``"aci"`` (in (0, 1]; Gibbs and Candes use 0.005 to 0.05), of the threshold
        in score units for ``"quantile"`` with ``step="constant"``, of the threshold relative to the recent
        largest score for ``step="scale"`` (both > 0).
    rule : {"aci", "quantile"}
    pool : {"offline", "growing"}, optional
        The scores the ``"aci"`` quantile is taken over; default ``"offline"``. Not used by ``"quantile"``.
    step : {"constant", "scale"}
        The step of ``"quantile"``; only ``"constant"`` with ``"aci"``.
    window : int
        Number of recent scores whose maximum scales the step of ``step="scale"``.

    Raises
    ------
    ConfigError
        On an option out of range or not applicable to the rule.
    DataError
        If ``offline_scores`` is empty, not 1-D, not finite or negative.

    Notes
    -----
    Guarantees (deterministic, for every score sequence, with no exchangeability; ``T`` = number of
    updates, each judged against the current threshold):

    * ACI: ``alpha_t`` stays in ``(-gamma, 1 + gamma)`` because ``alpha_t <= 0`` forces ``err_t = 0`` and
      ``alpha_t >= 1`` forces ``err_t = 1``; summing the update gives
      ``|(1/T) sum err_t - alpha| <= (max(alpha_1, 1 - alpha_1) + gamma) / (gamma T)``.
    * Quantile tracking with scores in ``[0, B]``: ``q_t`` stays in ``[-alpha eta, B + (1 - alpha) eta]``, so
      ``|(1/T) sum err_t - alpha| <= (B + eta) / (eta T)``; with a varying step (``step="scale"``) the bound
      is ``(B + max_t eta_t) ||D||_1 / T`` with ``||D||_1 = 1/eta_1 + sum_{t>=2} |1/eta_t - 1/eta_{t-1}|``.

    When the miss is judged against a threshold from ``l`` updates earlier (delayed feedback: the lead-``tau``
    error of a forecast becomes known ``tau`` steps after its band was used, see :class:`HorizonConformal`),
    the same arguments give the bounds with ``gamma`` (``eta``) in the numerator replaced by
    ``(l + 1) gamma`` (``(l + 1) eta``); :meth:`bound` takes ``lag=l``.

    Neither rule says anything about the probability of a miss at a single step; these are long-run
    frequencies. The offline split-conformal statement ``P(miss) <= alpha`` for one new sample needs the
    sample to be exchangeable with the calibration samples, which overlapping windows of one trajectory
    and a decaying swing violate.
    """

    def __init__(self, offline_scores: Any, *, alpha: float, gamma: float, rule: str = "aci",
                 pool: str | None = None, step: str = "constant", window: int = 50) -> None:
        a = _as_scores(offline_scores, "offline_scores")
        if np.any(a < 0):
            raise DataError("`offline_scores` must be non-negative (scores such as max |s - mu| / sigma).")
        self.alpha = check_fraction(alpha, "alpha")
        if rule not in _RULES:
            raise ConfigError(f"`rule` must be one of {_RULES}; got {rule!r}.")
        if step not in _STEPS:
            raise ConfigError(f"`step` must be one of {_STEPS}; got {step!r}.")
        if rule == "aci":
            self.gamma = check_number(gamma, "gamma", low=0.0, high=1.0, closed="high")
            if pool is None:
                pool = "offline"
            if pool not in _POOLS:
                raise ConfigError(f"`pool` must be one of {_POOLS}; got {pool!r}.")
            if step != "constant":
                raise ConfigError("`step` applies to rule='quantile' only; leave it at 'constant' for 'aci'.")
        else:
            self.gamma = check_positive(gamma, "gamma")
            if pool is not None:
                raise ConfigError("`pool` applies to rule='aci' only; the quantile rule tracks the threshold itself.")
        self.rule = rule
        self.pool = pool
        self.step = step
        self.window = check_int(window, "window", minimum=1)
        self._offline = _ro(np.sort(a))
        self._pool: list[float] = self._offline.tolist()
        self._level = self.alpha
        self._n = 0
        self._misses = 0
        self._max_seen = 0.0
        self._recent: deque[float] = deque(maxlen=self.window)
        q1 = _level_threshold(self._pool, self.alpha)
        self._q = float(self._offline[-1]) if math.isinf(q1) else q1
        self._eta_max = 0.0
        self._inv_tv = 0.0  # ||D||_1 of the steps used so far
        self._last_inv = math.nan

    # --------------------------------------------------------------------------------- state
    @property
    def threshold(self) -> float:
        """The current threshold (``+inf``: no finite threshold; ``-inf`` or negative: every score misses)."""
        if self.rule == "quantile":
            return self._q
        return _level_threshold(self._pool, self._level)

    @property
    def alpha_t(self) -> float:
        """The current working level of ``"aci"`` (for ``"quantile"``, which has none, the target ``alpha``)."""
        return self._level if self.rule == "aci" else self.alpha

    @property
    def offline_scores(self) -> np.ndarray:
        """The offline calibration scores, sorted (read-only)."""
        return self._offline

    @property
    def n_updates(self) -> int:
        """Number ``T`` of updates so far."""
        return self._n

    @property
    def n_misses(self) -> int:
        """Number of updates whose score exceeded the threshold it was judged against."""
        return self._misses

    @property
    def miss_rate(self) -> float:
        """``n_misses / n_updates`` (NaN before the first update)."""
        return self._misses / self._n if self._n else math.nan

    # -------------------------------------------------------------------------------- update
    def update(self, score: float, *, threshold: float | None = None) -> bool:
        """Record the score of the step and adapt; returns the miss ``err_t = score > threshold``.

        Parameters
        ----------
        score : float
            The step's score, finite and non-negative.
        threshold : float, optional
            The threshold the miss is judged against: by default the current :attr:`threshold`. Pass the
            threshold that was in force when the prediction was made when its score arrives with a delay
            (the guarantee then holds with the lag term of :meth:`bound`).

        Returns
        -------
        bool
            ``err_t``.

        Raises
        ------
        DataError
            If ``score`` is not finite and non-negative, or ``threshold`` is NaN.
        """
        x = _check_score(score)
        if threshold is None:
            thr = self.threshold
        else:
            thr = float(threshold)
            if math.isnan(thr):
                raise DataError("`threshold` is NaN; pass the threshold that was used, or None for the current one.")
        err = x > thr
        self._n += 1
        self._misses += int(err)
        self._max_seen = max(self._max_seen, x)
        self._recent.append(x)
        if self.rule == "aci":
            self._level += self.gamma * (self.alpha - float(err))
            if self.pool == "growing":
                bisect.insort(self._pool, x)
        else:
            eta = self.gamma if self.step == "constant" else self.gamma * max(self._recent)
            self._eta_max = max(self._eta_max, eta)
            inv = 1.0 / eta if eta > 0 else math.inf
            self._inv_tv += inv if self._n == 1 else abs(inv - self._last_inv)
            self._last_inv = inv
            self._q += eta * (float(err) - self.alpha)
        return bool(err)

    def bound(self, *, lag: int = 0, score_bound: float | None = None) -> float:
        """The proven bound on ``|miss_rate - alpha|`` after the updates so far (``+inf`` before any).

        Parameters
        ----------
        lag : int
            The largest number of updates between the threshold a miss was judged against and that miss's
            update (0 when every update used the current threshold).
        score_bound : float, optional
            ``B`` for ``"quantile"``; by default the largest score seen, offline or online (the bound only
            needs the realised scores to lie in ``[0, B]``).

        Returns
        -------
        float
            ``(max(alpha, 1 - alpha) + (lag + 1) gamma) / (gamma T)`` for ``"aci"``;
            ``(B + (lag + 1) max_t eta_t) ||D||_1 / T`` for ``"quantile"`` (``(B + (lag + 1) eta) / (eta T)``
            with a constant step).
        """
        lag = check_int(lag, "lag", minimum=0)
        if self._n == 0:
            return math.inf
        if self.rule == "aci":
            return (max(self.alpha, 1.0 - self.alpha) + (lag + 1) * self.gamma) / (self.gamma * self._n)
        top = max(float(self._offline[-1]), self._max_seen)
        if score_bound is None:
            b = top
        else:
            b = check_number(score_bound, "score_bound", low=0.0, closed="low")
            if b < top:
                raise ConfigError(
                    f"`score_bound` = {b:g} is below a score seen ({top:g}); the bound needs every score <= B."
                )
        return (b + (lag + 1) * self._eta_max) * self._inv_tv / self._n
