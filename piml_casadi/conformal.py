"""Split conformal prediction for out-of-distribution monitoring and for calibrated uncertainty bands.

The module is independent of any particular forecaster: it works with any object that satisfies
:class:`WindowPredictor` (``n_history`` frames in, ``n_horizon`` frames out, plus its own ``prepare``
step that turns a :class:`~piml_casadi.DeflectionField` into an array in the predictor's working units).

Per-window test (DESIGN.md section 5)
-------------------------------------
The nonconformity score of a window is ``R = max_j RMS_j``, the largest over the ``n_horizon`` forecast
steps of the root-mean-square error over the points of that step (``reduce="mean"`` averages the steps
instead). With ``K`` calibration scores from windows that were not used for training and are
exchangeable with the test window (one window per held-out trajectory, at a seeded uniformly random
offset), the threshold is the ``k``-th smallest calibration score with ``k = ceil((K + 1)(1 - delta))``;
when ``k > K`` the threshold is ``+inf`` (nothing can be flagged) and a :class:`ConformalWarning` says how
many calibration windows are needed. A window is flagged when ``R > threshold``, which is the same event
as the conformal p-value ``(1 + #{R_i >= R}) / (K + 1)`` being ``<= delta``. For a test window
exchangeable with the calibration windows, ``P(flag) <= delta`` (and ``>= delta - 1/(K + 1)`` without
ties).

Persistent decision (the model switch)
--------------------------------------
Windows of one stream overlap and their scores are strongly correlated, so per-window exceedances come in
clusters: a "run of ``m`` flags" at the per-window level alone would fire on most long in-distribution
streams. The monitor therefore calibrates the *stream* as well. For a stream with window scores
``R_1, R_2, ...`` define the run statistic ``Q_H = max_{t <= H} min(R_{t-m+1}, ..., R_t)`` (the highest
level exceeded by ``m`` consecutive windows within the first ``H`` checks). Over the ``K_s`` held-out
calibration trajectories (each monitored from its start over ``H`` checks) the switch threshold ``C_s`` is
the conformal threshold of the ``Q`` values at level ``switch_delta``. The stream is declared OOD, and
stays OOD (latched), at the first check where the last ``m`` window scores all exceed
``max(threshold, C_s)``, i.e. a run of ``m`` per-window flags that also clears the stream-calibrated level.
A window that cannot be scored (masked history frames, or no valid observed entry) gets a NaN score and
p-value, is never flagged, and breaks a run.
Because the declaration within ``H`` checks implies ``Q_H > C_s``, an in-distribution stream exchangeable
with the calibration trajectories switches within its first ``H`` checks with probability at most
``switch_delta`` (exact, finite-sample; beyond ``H`` checks the bound is not claimed). One chance
exceedance never switches the model.

Bands for the physics branch
----------------------------
:func:`calibrate_band` uses the same rule on the scores ``max |s - mu| / sigma`` of exchangeable
calibration samples and returns the multiplier ``kappa`` such that ``|s - mu| <= kappa * sigma`` holds at
every point of a new exchangeable sample with probability at least ``1 - delta``.
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from ._errors import ConfigError, DataError
from .field import DeflectionField

__all__ = [
    "ConformalWarning",
    "WindowPredictor",
    "conformal_rank",
    "conformal_threshold",
    "conformal_pvalues",
    "window_scores",
    "run_statistic",
    "ConformalCalibration",
    "SwitchCalibration",
    "BandCalibration",
    "calibrate_band",
    "MonitorConfig",
    "MonitorStep",
    "MonitorResult",
    "MonitorStream",
    "ConformalMonitor",
    "sliding_windows",
    "calibration_scores",
]

Reduce = Literal["max", "mean"]


class ConformalWarning(UserWarning):
    """The calibration set is too small for the requested level: the threshold is ``+inf``."""


@runtime_checkable
class WindowPredictor(Protocol):
    """What the monitor needs from a forecaster.

    Attributes
    ----------
    n_history : int
        Frames the predictor reads.
    n_horizon : int
        Frames it forecasts.
    """

    n_history: int
    n_horizon: int

    def prepare(self, field: DeflectionField) -> np.ndarray:  # pragma: no cover - protocol
        """Frames of ``field`` in the predictor's working units, shape (T, N'); NaN where masked."""

    def predict(self, history: np.ndarray) -> np.ndarray:  # pragma: no cover - protocol
        """Forecast (B, n_horizon, N') from prepared histories (B, n_history, N')."""


# ---------------------------------------------------------------------------------------------- rules
def _check_delta(delta: float, name: str = "delta") -> float:
    try:
        d = float(delta)
    except (TypeError, ValueError):
        raise ConfigError(f"`{name}` must be a number in (0, 1); got {delta!r}.") from None
    if not (0.0 < d < 1.0):
        raise ConfigError(f"`{name}` must lie strictly between 0 and 1 (for example 0.05); got {delta!r}.")
    return d


def conformal_rank(n_calibration: int, delta: float) -> int:
    """The rank ``k = ceil((K + 1)(1 - delta))`` of the conformal threshold among ``K`` scores.

    Computed in exact rational arithmetic from the decimal value of ``delta``, so that for example
    ``K = 19, delta = 0.05`` gives ``k = 19`` and not 20 through rounding.

    Parameters
    ----------
    n_calibration : int
        Number ``K >= 1`` of calibration scores.
    delta : float
        Miscoverage level in (0, 1).

    Returns
    -------
    int
        ``k``; it exceeds ``K`` when ``K < 1/delta - 1``.

    Raises
    ------
    ConfigError
        If ``delta`` is not in (0, 1) or ``K < 1``.
    """
    d = _check_delta(delta)
    if int(n_calibration) != n_calibration or n_calibration < 1:
        raise ConfigError(f"The calibration set needs at least one score; got K = {n_calibration!r}.")
    frac = (int(n_calibration) + 1) * (1 - Fraction(repr(d)))
    return int(math.ceil(frac))


def _as_scores(scores: Any, name: str = "scores") -> np.ndarray:
    a = np.asarray(scores, dtype=float)
    if a.ndim != 1 or a.size < 1:
        raise DataError(f"`{name}` must be a non-empty 1-D array of scores; got shape {a.shape}.")
    if not np.all(np.isfinite(a)):
        raise DataError(f"`{name}` has NaN or infinite values; drop the windows that could not be scored.")
    return a


def conformal_threshold(scores: Any, delta: float, *, warn: bool = True, what: str = "calibration windows") -> float:
    """The ``k``-th smallest calibration score, ``k = ceil((K + 1)(1 - delta))``; ``+inf`` when ``k > K``.

    Parameters
    ----------
    scores : array_like, shape (K,)
        Calibration scores (exchangeable with the test score).
    delta : float
        Miscoverage level in (0, 1).
    warn : bool
        Emit a :class:`ConformalWarning` when the threshold is ``+inf``.
    what : str
        What the scores come from, for the warning's advice.

    Returns
    -------
    float
        The threshold; a new exchangeable score exceeds it with probability at most ``delta``.

    Raises
    ------
    ConfigError
        If ``delta`` is not in (0, 1).
    DataError
        If ``scores`` is empty, not 1-D or not finite.
    """
    a = _as_scores(scores)
    k = conformal_rank(a.size, delta)
    if k > a.size:
        if warn:
            need = int(math.ceil(1.0 / float(delta) - 1.0 - 1e-12))
            warnings.warn(
                f"Only K = {a.size} calibration scores: delta = {delta} needs k = {k} > K, so the threshold is "
                f"+inf and nothing will be flagged; use at least {need} {what} or a larger delta.",
                ConformalWarning,
                stacklevel=2,
            )
        return math.inf
    return float(np.sort(a)[k - 1])


def conformal_pvalues(calibration_scores: Any, scores: Any) -> np.ndarray:
    """Conformal p-values ``(1 + #{R_i >= R}) / (K + 1)`` of test scores against calibration scores.

    Parameters
    ----------
    calibration_scores : array_like, shape (K,)
    scores : array_like
        Test scores of any shape; NaN gives NaN.

    Returns
    -------
    numpy.ndarray
        p-values of the shape of ``scores``, in ``[1/(K+1), 1]``.
    """
    cal = np.sort(_as_scores(calibration_scores, "calibration_scores"))
    r = np.asarray(scores, dtype=float)
    n_ge = cal.size - np.searchsorted(cal, r, side="left")
    p = (1.0 + n_ge) / (cal.size + 1.0)
    return np.where(np.isnan(r), np.nan, p)


def window_scores(forecast: Any, observed: Any, *, reduce: Reduce = "max") -> np.ndarray:
    """Nonconformity scores of windows: per-step RMS error over the points, reduced over the steps.

    Parameters
    ----------
    forecast, observed : array_like, shape (B, w, N) or (w, N)
        Forecast and observed frames in the same units. NaN in ``observed`` marks a missing entry.
    reduce : {"max", "mean"}
        ``"max"`` (default): the worst step; ``"mean"``: the average over the steps.

    Returns
    -------
    numpy.ndarray, shape (B,) or ()
        Scores; NaN for a window without any valid entry.

    Raises
    ------
    DataError
        If the shapes differ.
    ConfigError
        If ``reduce`` is unknown.
    """
    f = np.asarray(forecast, dtype=float)
    o = np.asarray(observed, dtype=float)
    if f.shape != o.shape or f.ndim not in (2, 3):
        raise DataError(f"`forecast` {f.shape} and `observed` {o.shape} must share a (B, w, N) or (w, N) shape.")
    if reduce not in ("max", "mean"):
        raise ConfigError(f"`reduce` must be 'max' or 'mean'; got {reduce!r}.")
    err2 = (f - o) ** 2
    valid = np.isfinite(err2)
    n = valid.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.where(valid, err2, 0.0).sum(axis=-1) / n)  # NaN where a step has no valid point
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows give NaN on purpose
        out = np.nanmax(rms, axis=-1) if reduce == "max" else np.nanmean(rms, axis=-1)
    return out


def run_statistic(scores: Any, run_length: int, horizon: int | None = None) -> float:
    """``max over t <= H of min(R_{t-m+1}, ..., R_t)``: the level that ``m`` consecutive scores exceed.

    Parameters
    ----------
    scores : array_like, shape (T,)
        Window scores of one stream in check order (NaN counts as not exceeding anything).
    run_length : int
        ``m >= 1``.
    horizon : int, optional
        Number ``H`` of checks to cover (default: all).

    Returns
    -------
    float
        The statistic; ``-inf`` when the stream has fewer than ``m`` checks.
    """
    r = np.asarray(scores, dtype=float)
    if horizon is not None:
        r = r[: int(horizon)]
    m = int(run_length)
    if m < 1:
        raise ConfigError(f"`run_length` must be >= 1; got {run_length!r}.")
    if r.size < m:
        return -math.inf
    r = np.where(np.isnan(r), -math.inf, r)
    mins = np.lib.stride_tricks.sliding_window_view(r, m).min(axis=1)
    return float(mins.max())


# ----------------------------------------------------------------------------------------- results
def _ro(a: Any, dtype: Any = float) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ConformalCalibration:
    """A calibrated split-conformal test: sorted calibration scores, level, rank and threshold.

    Build it with :meth:`from_scores`.

    Attributes
    ----------
    scores : numpy.ndarray, shape (K,)
        Calibration scores, sorted ascending (read-only).
    delta : float
        Miscoverage level.
    rank : int
        ``k = ceil((K + 1)(1 - delta))``.
    threshold : float
        ``scores[k - 1]``, or ``+inf`` when ``k > K``.
    """

    scores: np.ndarray
    delta: float
    rank: int
    threshold: float

    @classmethod
    def from_scores(cls, scores: Any, delta: float, *, warn: bool = True) -> ConformalCalibration:
        """Calibrate on ``scores`` at level ``delta`` (see :func:`conformal_threshold`)."""
        a = np.sort(_as_scores(scores))
        d = _check_delta(delta)
        with warnings.catch_warnings():
            if not warn:
                warnings.simplefilter("ignore", ConformalWarning)
            thr = conformal_threshold(a, d, warn=warn)
        return cls(scores=_ro(a), delta=d, rank=conformal_rank(a.size, d), threshold=thr)

    @property
    def size(self) -> int:
        """Number ``K`` of calibration scores."""
        return int(self.scores.size)

    def with_delta(self, delta: float) -> ConformalCalibration:
        """The same calibration scores at another level (no recomputation of scores)."""
        return ConformalCalibration.from_scores(self.scores, delta)

    def pvalues(self, scores: Any) -> np.ndarray:
        """Conformal p-values of ``scores`` (see :func:`conformal_pvalues`)."""
        return conformal_pvalues(self.scores, scores)

    def flags(self, scores: Any) -> np.ndarray:
        """``scores > threshold`` (NaN is never flagged); the same event as ``pvalue <= delta``."""
        r = np.asarray(scores, dtype=float)
        return np.where(np.isnan(r), False, r > self.threshold)


@dataclass(frozen=True, eq=False)
class SwitchCalibration:
    """Stream-level calibration of the persistent decision (see the module docstring).

    Attributes
    ----------
    statistics : numpy.ndarray, shape (K_s,)
        Run statistics ``Q_H`` of the calibration streams, sorted ascending.
    run_length : int
        ``m``: consecutive flagged windows needed.
    horizon : int
        ``H``: number of checks the guarantee covers.
    delta : float
        ``switch_delta``: bound on the probability of a false switch within ``H`` checks.
    threshold : float
        ``C_s``, the conformal threshold of ``statistics`` (``+inf`` if ``K_s`` is too small).
    """

    statistics: np.ndarray
    run_length: int
    horizon: int
    delta: float
    threshold: float

    @classmethod
    def from_streams(
        cls, stream_scores: Sequence[Any], *, run_length: int, delta: float, horizon: int | None = None
    ) -> SwitchCalibration:
        """Calibrate from the window scores of held-out calibration streams (one array per stream).

        Raises
        ------
        DataError
            If no stream is given or a stream has fewer than ``horizon`` checks.
        """
        streams = [np.asarray(s, dtype=float) for s in stream_scores]
        if not streams:
            raise DataError("Need at least one calibration stream to calibrate the switch.")
        m = int(run_length)
        if m < 1:
            raise ConfigError(f"`run_length` must be >= 1; got {run_length!r}.")
        shortest = min(s.size for s in streams)
        h = shortest if horizon is None else int(horizon)
        if h < m or h > shortest:
            raise DataError(
                f"The switch horizon must lie between run_length = {m} and the shortest calibration stream "
                f"({shortest} checks); got {h}. Use longer calibration trajectories."
            )
        if len({s.size for s in streams}) == 1:  # one vectorised pass for equally long streams
            r = np.stack(streams)[:, :h]
            r = np.where(np.isnan(r), -math.inf, r)
            q = np.sort(np.lib.stride_tricks.sliding_window_view(r, m, axis=1).min(axis=2).max(axis=1))
        else:
            q = np.sort([run_statistic(s, m, h) for s in streams])
        d = _check_delta(delta, "switch_delta")
        return cls(statistics=_ro(q), run_length=m, horizon=h, delta=d, threshold=conformal_threshold(q, d, what="calibration streams"))

    @classmethod
    def from_statistics(
        cls, statistics: Any, *, run_length: int, horizon: int, delta: float
    ) -> SwitchCalibration:
        """Calibrate from stored run statistics ``Q_H`` (one per calibration stream, see :func:`run_statistic`)."""
        q = np.sort(_as_scores(statistics, "statistics"))
        m = int(run_length)
        if m < 1 or int(horizon) < m:
            raise ConfigError(f"Need 1 <= run_length <= horizon; got {run_length!r} and {horizon!r}.")
        d = _check_delta(delta, "switch_delta")
        thr = conformal_threshold(q, d, what="calibration streams")
        return cls(statistics=_ro(q), run_length=m, horizon=int(horizon), delta=d, threshold=thr)

    @property
    def size(self) -> int:
        """Number ``K_s`` of calibration streams."""
        return int(self.statistics.size)


@dataclass(frozen=True, eq=False)
class BandCalibration:
    """A conformally calibrated band multiplier.

    Attributes
    ----------
    kappa : float
        ``|s - mu| <= kappa * sigma`` everywhere on a new exchangeable sample with probability
        ``>= 1 - delta`` (``+inf`` when the calibration set is too small).
    delta : float
    scores : numpy.ndarray, shape (K,)
        Per-sample scores ``max |s - mu| / sigma``, sorted.
    rank : int
        ``k = ceil((K + 1)(1 - delta))``.
    """

    kappa: float
    delta: float
    scores: np.ndarray
    rank: int

    @property
    def size(self) -> int:
        """Number ``K`` of calibration samples."""
        return int(self.scores.size)


def calibrate_band(observed: Any, mean: Any, std: Any, *, delta: float) -> BandCalibration:
    """Calibrate the multiplier ``kappa`` of a ``mean +- kappa * std`` band with a coverage guarantee.

    Parameters
    ----------
    observed, mean, std : array_like, shape (K, ...)
        Observations, predicted means and predicted standard deviations of ``K`` exchangeable
        calibration samples (first axis), for example ``K`` forecast horizons of ``w`` steps and ``N``
        points. NaN in ``observed`` marks a missing entry; each sample needs a valid entry.
    delta : float
        Miscoverage level in (0, 1).

    Returns
    -------
    BandCalibration
        With ``kappa`` the ``k``-th smallest of the scores ``max over the sample of |s - mu| / sigma``,
        ``k = ceil((K + 1)(1 - delta))``; for a new sample exchangeable with the calibration samples,
        ``P(|s - mu| <= kappa * sigma at every entry) >= 1 - delta``.

    Raises
    ------
    DataError
        On shape mismatch, non-positive or non-finite ``std``, or a sample with no valid entry.
    ConfigError
        If ``delta`` is not in (0, 1).
    """
    s = np.asarray(observed, dtype=float)
    mu = np.asarray(mean, dtype=float)
    sd = np.asarray(std, dtype=float)
    if s.shape != mu.shape or s.shape != sd.shape or s.ndim < 1 or s.shape[0] < 1:
        raise DataError(
            f"`observed` {s.shape}, `mean` {mu.shape} and `std` {sd.shape} must share a shape (K, ...) with K >= 1."
        )
    if not np.all(np.isfinite(mu)):
        raise DataError("`mean` has NaN or infinite values.")
    if not np.all(np.isfinite(sd)) or np.any(sd <= 0):
        raise DataError("`std` must be finite and strictly positive everywhere; add a noise floor to it.")
    z = np.abs(s - mu) / sd
    flat = z.reshape(z.shape[0], -1)
    if np.any(~np.isfinite(flat).any(axis=1)):
        raise DataError("A calibration sample has no valid observation; drop it.")
    scores = np.nanmax(flat, axis=1)
    cal = ConformalCalibration.from_scores(scores, delta)
    return BandCalibration(kappa=cal.threshold, delta=cal.delta, scores=cal.scores, rank=cal.rank)


# ----------------------------------------------------------------------------------------- monitor
def sliding_windows(frames: np.ndarray, n_history: int, n_horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """All windows of ``n_history + n_horizon`` consecutive frames (stride 1).

    Returns
    -------
    history : numpy.ndarray, shape (W, n_history, N)
    future : numpy.ndarray, shape (W, n_horizon, N)

    Raises
    ------
    DataError
        If there are fewer frames than one window.
    """
    a = np.asarray(frames, dtype=float)
    span = n_history + n_horizon
    if a.ndim != 2:
        raise DataError(f"Frames must be a (T, N) array; got shape {a.shape}.")
    if a.shape[0] < span:
        raise DataError(
            f"Need at least {span} frames ({n_history} history + {n_horizon} forecast) for one window; "
            f"got {a.shape[0]}. Give a longer recording or frame range."
        )
    w = np.lib.stride_tricks.sliding_window_view(a, span, axis=0)  # (W, N, span)
    w = np.moveaxis(w, -1, 1)
    return np.ascontiguousarray(w[:, :n_history]), np.ascontiguousarray(w[:, n_history:])


@dataclass(frozen=True, kw_only=True)
class MonitorConfig:
    """Settings of the conformal monitor.

    Parameters
    ----------
    delta : float
        Per-window miscoverage level (false-alarm rate of one window), in (0, 1).
    switch_delta : float
        Bound on the probability that an in-distribution stream switches within the calibrated horizon.
    run_length : int
        ``m``: consecutive flagged windows needed for the persistent decision.
    reduce : {"max", "mean"}
        How the per-step RMS errors of a window are combined into its score.
    """

    delta: float = 0.05
    switch_delta: float = 0.01
    run_length: int = 3
    reduce: Reduce = "max"

    def __post_init__(self) -> None:
        _check_delta(self.delta)
        _check_delta(self.switch_delta, "switch_delta")
        if isinstance(self.run_length, bool) or int(self.run_length) != self.run_length or self.run_length < 1:
            raise ConfigError(f"`run_length` must be an integer >= 1; got {self.run_length!r}.")
        if self.reduce not in ("max", "mean"):
            raise ConfigError(f"`reduce` must be 'max' or 'mean'; got {self.reduce!r}.")


@dataclass(frozen=True)
class MonitorStep:
    """The monitor's verdict on one window.

    Attributes
    ----------
    index : int
        Check number in the stream (0-based).
    score : float
        Nonconformity score (NaN if the window could not be scored).
    p_value : float
        Conformal p-value (NaN if not scored).
    flag : bool
        ``score > threshold`` (per-window test at level ``delta``).
    ood : bool
        Persistent decision after this check (latched once True).
    switched : bool
        True only at the check where the persistent decision became True.
    forecast : numpy.ndarray
        The predictor's forecast of the observed frames, shape (n_horizon, N').
    """

    index: int
    score: float
    p_value: float
    flag: bool
    ood: bool
    switched: bool
    forecast: np.ndarray = field(repr=False)


@dataclass(frozen=True, eq=False)
class MonitorResult:
    """Scores, p-values, flags and the persistent decision over all windows of a field.

    Attributes
    ----------
    window_start_frames, window_end_frames : numpy.ndarray of int, shape (W,)
        Frame numbers (the input's own numbering) of each window's first history frame and last
        observed frame; a window's verdict is available once its last frame has been observed.
    scores, p_values : numpy.ndarray, shape (W,)
    flags, ood : numpy.ndarray of bool, shape (W,)
        Per-window flags and the persistent decision after each window.
    first_ood_frame : int or None
        Frame at which OOD was declared (last observed frame of the deciding window), or None.
    delta, threshold, switch_threshold : float
    calibration_size, switch_calibration_size : int
    """

    window_start_frames: np.ndarray
    window_end_frames: np.ndarray
    scores: np.ndarray
    p_values: np.ndarray
    flags: np.ndarray
    ood: np.ndarray
    first_ood_frame: int | None
    delta: float
    threshold: float
    calibration_size: int
    switch_threshold: float
    switch_calibration_size: int
    run_length: int

    @property
    def n_windows(self) -> int:
        """Number ``W`` of windows."""
        return int(self.scores.size)

    @property
    def declared_ood(self) -> bool:
        """Whether the persistent decision declared OOD."""
        return bool(self.ood.any())

    @property
    def false_alarm_rate(self) -> float:
        """Fraction of scored windows that were flagged."""
        ok = ~np.isnan(self.scores)
        return float(self.flags[ok].mean()) if ok.any() else math.nan


class MonitorStream:
    """Stateful stream view of a :class:`ConformalMonitor` (what the plug-and-play switch consumes).

    Feed either whole windows with :meth:`update` or single frames with :meth:`push`. The persistent
    decision latches: once OOD, every later step reports ``ood=True``.
    """

    def __init__(self, monitor: ConformalMonitor) -> None:
        self._monitor = monitor
        self._index = 0
        self._recent: deque[float] = deque(maxlen=monitor.config.run_length)
        self._ood = False
        self._frames: deque[np.ndarray] = deque(maxlen=monitor.predictor.n_history + monitor.predictor.n_horizon)

    @property
    def ood(self) -> bool:
        """Current persistent decision."""
        return self._ood

    @property
    def n_checks(self) -> int:
        """Number of windows checked so far."""
        return self._index

    def update(self, frame_window: Any, observed: Any) -> MonitorStep:
        """Score one window: ``frame_window`` (n_history, N') history, ``observed`` (n_horizon, N') frames.

        Both in the predictor's working units (``monitor.prepare(field)``).

        Raises
        ------
        DataError
            If the shapes do not match the predictor.
        """
        mon = self._monitor
        h, w = mon.predictor.n_history, mon.predictor.n_horizon
        hist = np.asarray(frame_window, dtype=float)
        obs = np.asarray(observed, dtype=float)
        if hist.ndim != 2 or hist.shape[0] != h or obs.ndim != 2 or obs.shape[0] != w or obs.shape[1] != hist.shape[1]:
            raise DataError(
                f"`frame_window` must be ({h}, N) and `observed` ({w}, N); got {hist.shape} and {obs.shape}."
            )
        score, forecast = mon._score_batch(hist[None], obs[None])
        return self._advance(float(score[0]), forecast[0])

    def push(self, frame: Any) -> MonitorStep | None:
        """Append one prepared frame (N',); return the step once a full window has been seen, else None."""
        f = np.asarray(frame, dtype=float)
        if f.ndim != 1:
            raise DataError(f"`frame` must be a 1-D array of points; got shape {f.shape}.")
        self._frames.append(f)
        if len(self._frames) < self._frames.maxlen:  # type: ignore[operator]
            return None
        stack = np.stack(self._frames)
        h = self._monitor.predictor.n_history
        return self.update(stack[:h], stack[h:])

    def _advance(self, score: float, forecast: np.ndarray) -> MonitorStep:
        mon = self._monitor
        p = float(mon.calibration.pvalues(np.array([score]))[0])
        flag = bool(mon.calibration.flags(np.array([score]))[0])
        self._recent.append(score if np.isfinite(score) else -math.inf)
        switched = False
        if not self._ood and len(self._recent) == self._recent.maxlen and min(self._recent) > mon.decision_level:
            self._ood = switched = True
        step = MonitorStep(
            index=self._index, score=score, p_value=p, flag=flag, ood=self._ood, switched=switched, forecast=forecast
        )
        self._index += 1
        return step


class ConformalMonitor:
    """Conformal OOD monitor around any :class:`WindowPredictor`.

    Parameters
    ----------
    predictor : WindowPredictor
        The forecaster being monitored.
    calibration : ConformalCalibration
        Per-window calibration (its ``delta`` is the per-window level).
    switch : SwitchCalibration, optional
        Stream-level calibration of the persistent decision; without it the decision is a plain run of
        ``run_length`` per-window flags (no false-switch bound beyond ``delta``).
    config : MonitorConfig, optional
        Run length and score reduction (its ``delta`` is overridden by ``calibration.delta``).

    Notes
    -----
    Use :meth:`calibrate` to calibrate from held-out fields, or build the calibrations from stored
    scores (as the shipped nominal model does) so that no forecasts are needed at start-up.
    """

    def __init__(
        self,
        predictor: WindowPredictor,
        calibration: ConformalCalibration,
        switch: SwitchCalibration | None = None,
        config: MonitorConfig | None = None,
    ) -> None:
        if not isinstance(predictor, WindowPredictor):
            raise ConfigError(
                "`predictor` must provide n_history, n_horizon, prepare(field) and predict(history)."
            )
        if config is None:
            cfg = MonitorConfig(
                delta=calibration.delta,
                switch_delta=0.01 if switch is None else switch.delta,
                run_length=3 if switch is None else switch.run_length,
            )
        else:
            cfg = config
            if cfg.delta != calibration.delta:
                raise ConfigError(
                    f"`config.delta` = {cfg.delta} differs from the calibration's delta = {calibration.delta}; "
                    "use calibration.with_delta(config.delta)."
                )
            if switch is not None and (cfg.run_length != switch.run_length or cfg.switch_delta != switch.delta):
                raise ConfigError(
                    f"`config` (run_length {cfg.run_length}, switch_delta {cfg.switch_delta}) does not match the "
                    f"switch calibration (run_length {switch.run_length}, switch_delta {switch.delta})."
                )
        self.predictor = predictor
        self.calibration = calibration
        self.switch = switch
        self.config = cfg

    # ------------------------------------------------------------------ construction
    @classmethod
    def calibrate(
        cls,
        predictor: WindowPredictor,
        fields: Sequence[DeflectionField],
        *,
        config: MonitorConfig | None = None,
        seed: int = 0,
        horizon: int | None = None,
    ) -> ConformalMonitor:
        """Calibrate on held-out fields: one window per field (seeded uniform offset) and each full stream.

        Parameters
        ----------
        predictor : WindowPredictor
        fields : sequence of DeflectionField
            Held-out calibration trajectories (not used to train ``predictor``), exchangeable with the
            in-distribution streams to be monitored.
        config : MonitorConfig, optional
        seed : int
            Seed of the window offsets.
        horizon : int, optional
            Checks covered by the switch guarantee (default: the shortest calibration stream).

        Returns
        -------
        ConformalMonitor
        """
        cfg = config or MonitorConfig()
        per_window, streams = calibration_scores(predictor, fields, reduce=cfg.reduce, seed=seed)
        cal = ConformalCalibration.from_scores(per_window, cfg.delta)
        sw = SwitchCalibration.from_streams(streams, run_length=cfg.run_length, delta=cfg.switch_delta, horizon=horizon)
        return cls(predictor, cal, sw, cfg)

    def with_delta(self, delta: float) -> ConformalMonitor:
        """The same monitor at another per-window level (reuses the stored calibration scores)."""
        cfg = MonitorConfig(
            delta=delta,
            switch_delta=self.config.switch_delta,
            run_length=self.config.run_length,
            reduce=self.config.reduce,
        )
        return ConformalMonitor(self.predictor, self.calibration.with_delta(delta), self.switch, cfg)

    # ------------------------------------------------------------------ properties
    @property
    def threshold(self) -> float:
        """Per-window threshold."""
        return self.calibration.threshold

    @property
    def decision_level(self) -> float:
        """Level that ``run_length`` consecutive scores must exceed: ``max(threshold, switch threshold)``."""
        if self.switch is None:
            return self.calibration.threshold
        return max(self.calibration.threshold, self.switch.threshold)

    # ------------------------------------------------------------------ scoring
    def prepare(self, field: DeflectionField) -> np.ndarray:
        """The field's frames in the predictor's working units (delegates to the predictor)."""
        return np.asarray(self.predictor.prepare(field), dtype=float)

    def _score_batch(self, history: np.ndarray, future: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ok = np.all(np.isfinite(history), axis=(1, 2))
        scores = np.full(history.shape[0], np.nan)
        forecast = np.full(future.shape, np.nan)
        if ok.any():
            forecast[ok] = self.predictor.predict(history[ok])
            scores[ok] = window_scores(forecast[ok], future[ok], reduce=self.config.reduce)
        return scores, forecast

    def stream(self) -> MonitorStream:
        """A fresh stateful stream (see :class:`MonitorStream`)."""
        return MonitorStream(self)

    def score(self, field: DeflectionField) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scores of every window (stride 1) of ``field``, with each window's first and last frame number.

        Returns
        -------
        scores : numpy.ndarray, shape (W,)
            NaN where the history is masked or no forecast frame is valid.
        start_frames, end_frames : numpy.ndarray of int, shape (W,)
            First history frame and last observed frame, in the field's own numbering.

        Raises
        ------
        DataError
            If the field has fewer frames than one window.
        """
        frames = self.prepare(field)
        h, w = self.predictor.n_history, self.predictor.n_horizon
        hist, fut = sliding_windows(frames, h, w)
        scores, _ = self._score_batch(hist, fut)
        numbers = field.frame_numbers
        n = scores.size
        return scores, numbers[:n].copy(), numbers[h + w - 1 : h + w - 1 + n].copy()

    def decide(self, scores: Any, start_frames: Any, end_frames: Any) -> MonitorResult:
        """p-values, flags and the persistent decision for a stream of window scores (in check order)."""
        sc = np.asarray(scores, dtype=float)
        starts = np.asarray(start_frames, dtype=int)
        ends = np.asarray(end_frames, dtype=int)
        if sc.ndim != 1 or starts.shape != sc.shape or ends.shape != sc.shape:
            raise DataError("`scores`, `start_frames` and `end_frames` must be 1-D arrays of one length.")
        stream = self.stream()
        empty = np.empty((self.predictor.n_horizon, 0))
        steps = [stream._advance(float(v), empty) for v in sc]
        first = next((int(ends[i]) for i, st in enumerate(steps) if st.switched), None)
        return MonitorResult(
            window_start_frames=_ro(starts, int),
            window_end_frames=_ro(ends, int),
            scores=_ro(sc),
            p_values=_ro([st.p_value for st in steps]),
            flags=_ro([st.flag for st in steps], bool),
            ood=_ro([st.ood for st in steps], bool),
            first_ood_frame=first,
            delta=self.calibration.delta,
            threshold=self.calibration.threshold,
            calibration_size=self.calibration.size,
            switch_threshold=math.nan if self.switch is None else self.switch.threshold,
            switch_calibration_size=0 if self.switch is None else self.switch.size,
            run_length=self.config.run_length,
        )

    def run(self, field: DeflectionField) -> MonitorResult:
        """Monitor every window (stride 1) of ``field`` as a stream from its first frame.

        Equivalent to feeding the windows one by one to :meth:`stream` ``.update``.

        Raises
        ------
        DataError
            If the field has fewer frames than one window.
        """
        return self.decide(*self.score(field))


def calibration_scores(
    predictor: WindowPredictor,
    fields: Sequence[DeflectionField],
    *,
    reduce: Reduce = "max",
    seed: int = 0,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Per-window calibration scores (one window per field at a seeded uniform offset) and stream scores.

    Returns
    -------
    per_window : numpy.ndarray, shape (K,)
    streams : list of numpy.ndarray
        Every window's score of each field, in order (for :class:`SwitchCalibration`).

    Raises
    ------
    DataError
        If no field is given, a field is shorter than one window, or a chosen window cannot be scored.
    """
    if len(fields) == 0:
        raise DataError("Need at least one calibration field.")
    rng = np.random.default_rng(seed)
    h, w = predictor.n_history, predictor.n_horizon
    per_window = np.empty(len(fields))
    streams: list[np.ndarray] = []
    for i, fld in enumerate(fields):
        hist, fut = sliding_windows(np.asarray(predictor.prepare(fld), dtype=float), h, w)
        ok = np.all(np.isfinite(hist), axis=(1, 2))
        sc = np.full(hist.shape[0], np.nan)
        if ok.any():
            sc[ok] = window_scores(predictor.predict(hist[ok]), fut[ok], reduce=reduce)
        j = int(rng.integers(0, sc.size))
        if not np.isfinite(sc[j]):
            raise DataError(f"Calibration field {i}: window {j} cannot be scored (masked history or future).")
        per_window[i] = sc[j]
        streams.append(sc)
    return per_window, streams

