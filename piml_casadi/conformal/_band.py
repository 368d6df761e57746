"""Conformal calibration of the multiplier of a ``mean +- kappa * std`` band."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .._errors import DataError
from ._calibration import ConformalCalibration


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


def _max_scores(s: np.ndarray, mu: np.ndarray, sd: np.ndarray, *, n_keep: int) -> np.ndarray:
    """``max |s - mu| / sd`` over all axes after the first ``n_keep``; NaN where no entry is finite.

    The one definition of the band score, used by :func:`calibrate_band` (one score per sample) and by
    the online per-lead calibration (one score per sample and lead). ``s``, ``mu`` and ``sd`` are float
    arrays of one shape; NaN in ``s`` marks a missing entry.

    Raises
    ------
    DataError
        If ``mu`` is not finite or ``sd`` is not finite and strictly positive.
    """
    if not np.all(np.isfinite(mu)):
        raise DataError("`mean` has NaN or infinite values.")
    if not np.all(np.isfinite(sd)) or np.any(sd <= 0):
        raise DataError("`std` must be finite and strictly positive everywhere; add a noise floor to it.")
    z = np.abs(s - mu) / sd
    flat = z.reshape(z.shape[:n_keep] + (-1,))
    valid = np.isfinite(flat).any(axis=-1)
    # NaN entries are missing observations; an infinite entry still counts, as np.nanmax counts it.
    top = np.max(np.where(np.isnan(flat), -np.inf, flat), axis=-1, initial=-np.inf)
    return np.where(valid, top, np.nan)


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
    scores = _max_scores(s, mu, sd, n_keep=1)
    if np.any(np.isnan(scores)):
        raise DataError("A calibration sample has no valid observation; drop it.")
    cal = ConformalCalibration.from_scores(scores, delta)
    return BandCalibration(kappa=cal.threshold, delta=cal.delta, scores=cal.scores, rank=cal.rank)
