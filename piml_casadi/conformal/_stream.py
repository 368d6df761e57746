"""The stateful stream view of a monitor and its per-window verdict."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .._errors import DataError

if TYPE_CHECKING:
    from ._monitor import ConformalMonitor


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
