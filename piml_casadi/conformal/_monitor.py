"""The conformal OOD monitor: its settings, the monitor and the result of monitoring a field."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._errors import ConfigError, DataError
from ..field import DeflectionField
from ._calibration import ConformalCalibration
from ._misc import _ro
from ._predictor import WindowPredictor
from ._rules import _check_delta
from ._scores import Reduce, calibration_scores, sliding_windows, window_scores
from ._stream import MonitorStream
from ._switch import SwitchCalibration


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
