"""The split-conformal quantile rule: rank, threshold, p-values and the too-small-calibration warning."""

from __future__ import annotations

import math
import warnings
from fractions import Fraction
from typing import Any

import numpy as np

from .._errors import ConfigError, DataError


class ConformalWarning(UserWarning):
    """The calibration set is too small for the requested level: the threshold is ``+inf``."""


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
