"""A calibrated per-window split-conformal test."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._misc import _ro
from ._rules import ConformalWarning, _as_scores, _check_delta, conformal_pvalues, conformal_rank, conformal_threshold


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
