"""Windows of a stream and their nonconformity scores, and the scores of calibration fields."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from .._errors import ConfigError, DataError
from ..field import DeflectionField
from ._predictor import WindowPredictor

Reduce = Literal["max", "mean"]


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
