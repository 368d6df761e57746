"""Conformal calibration of a forecaster's band on frames observed before the forecasts are used."""

from __future__ import annotations

import numpy as np

from .._errors import ConfigError, DataError
from ..conformal import calibrate_band
from ..field import DeflectionField
from ._protocol import Forecaster, at_positions

__all__ = ["calibrate_kappa"]


def calibrate_kappa(
    forecaster: Forecaster,
    observed: DeflectionField,
    *,
    first_origin: int,
    last_target: int,
    horizon: int,
    dt: float,
    delta: float = 0.05,
    stride: int = 1,
    targets: DeflectionField | None = None,
) -> tuple[float, int]:
    """Conformal ``kappa`` of a forecaster's bands on frames observed before the robot starts.

    Each forecast origin ``i`` (every ``stride``-th frame from ``first_origin``) forecasts, from frames
    ``<= i``, the planner's horizon times ``t_i + dt * (1 .. horizon)``; the targets are ``targets``
    (default: the observed frames; pass them denoised, :func:`piml_casadi.motion.denoised`, to score the motion
    rather than the camera's noise) up to
    frame ``last_target`` (exclusive), linearly interpolated to those times and resampled to the
    forecast's positions. Returns ``(kappa, K)``, K the number of origins.

    Raises
    ------
    DataError
        If fewer than 2 origins fit in the window.

    Notes
    -----
    The windows of one trajectory overlap, so they are not exchangeable as :func:`calibrate_band` assumes:
    the guarantee ``P(miss) <= delta`` is then approximate. Interpolating the targets between frames
    (4.4 ms apart) errs by at most ``|s_tt| dt^2 / 8 = 1e-4 m`` on a 70 mm, 4 Hz swing, a tenth of the
    observation noise; it also averages two noisy frames, so the noise part of the band is conservative.
    """
    span = horizon * dt
    t_stop = observed.t[last_target - 1]
    origins = [i for i in range(first_origin, last_target, stride) if observed.t[i] + span <= t_stop + 1e-12]
    if len(origins) < 2:
        raise DataError(
            f"Only {len(origins)} calibration origins fit between frame {first_origin} and {last_target} with a "
            f"{span:.3f} s horizon; lengthen the observation window."
        )
    tgt = observed if targets is None else targets
    if tgt.n_frames != observed.n_frames or not np.allclose(tgt.t, observed.t):
        raise DataError("`targets` must have the frames (times) of `observed`.")
    filled = np.nan_to_num(tgt.s)
    O, M, S = [], [], []
    for i in origins:
        times = observed.t[i] + dt * np.arange(1, horizon + 1)
        fc = forecaster.forecast(observed.select_frames(0, i + 1), times)
        if fc.std is None:
            raise ConfigError(f"`{getattr(forecaster, 'name', type(forecaster).__name__)}` gives point forecasts "
                              "(no std); a band's kappa needs a forecaster with a std.")
        if not (np.all(np.isfinite(fc.mean)) and np.all(np.isfinite(fc.std))):
            continue  # a diverged forecast cannot be scored; it lowers K (reported)
        obs = at_positions(tgt.z, filled, fc.z)
        obs[~tgt.mask.all(axis=1)] = np.nan
        O.append(np.stack([np.interp(times, tgt.t, obs[:, j]) for j in range(obs.shape[1])], axis=1))
        M.append(fc.mean)
        S.append(fc.std)
    if len(O) < 2:
        raise DataError(f"Only {len(O)} of {len(origins)} calibration forecasts are finite; the model diverges.")
    band = calibrate_band(np.array(O), np.array(M), np.array(S), delta=delta)
    return float(band.kappa), len(O)
