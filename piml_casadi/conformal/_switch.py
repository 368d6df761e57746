"""Stream-level calibration of the persistent decision (the model switch)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._errors import ConfigError, DataError
from ._misc import _ro
from ._rules import _as_scores, _check_delta, conformal_threshold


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


@dataclass(frozen=True, eq=False)
class SwitchCalibration:
    """Stream-level calibration of the persistent decision (see the :mod:`piml_casadi.conformal` docstring).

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
