"""A split-conformal band for the nominal LSTM's forecasts at a planner's nodes, on in-distribution data.

A planner that flies the nominal LSTM while its conformal monitor says "in distribution" needs a band
around the LSTM's forecast that holds for the stick the model was trained on, seen through the camera.
:class:`CalibratedNominalForecaster` forecasts like the MPC demo's LSTM forecaster (the network rolled out
from the last ``n_history`` frames, linear in time between frames, a cubic spline along ``z`` to the
nodes) and calibrates a band on simulated stick trajectories of the model's data set D0 (the stick
configuration recorded in the model's metadata), observed with the camera's white noise and scored
against the clean stick.

Calibration, in two disjoint parts of the calibration trajectories:

1. scale: the first third of the trajectories, several forecast origins each; ``scale_[k, j]`` is the
   root-mean-square error at lead ``k`` and node ``j`` (at least ``floor``);
2. conformal: every other trajectory gives one forecast from one origin and one score, the largest
   ``|mean - truth| / scale_`` over the leads and nodes; ``kappa_`` is the conformal (1 - delta)
   quantile of these scores, the ``ceil((n + 1)(1 - delta))``-th smallest of ``n``.

A forecast origin is a time ``t_now`` drawn uniformly between the last history frame of the first
possible window and the last time whose horizon fits in a D0 trajectory, independent of the frame
times; the history is the frames at or before ``t_now`` and the forecast times are
``t_now + dt * (1 .. horizon)``, as a planner forecasts at its control times.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import numpy as np
from scipy.interpolate import CubicHermiteSpline, CubicSpline

from .._errors import ConfigError, DataError
from .._validate import check_fraction, check_int, check_nonnegative, check_positive
from ..field import DeflectionField
from ..forecast import Forecast
from ..forecast._protocol import at_positions
from ._baselines import NominalLSTMForecaster, one_torch_thread
from ._model import NominalLSTM
from ._shipped import load_nominal

__all__ = ["CalibratedNominalForecaster"]

#: Forecast origins per trajectory of the scale part (its trajectories give no conformal score).
_SCALE_ORIGINS = 5


class CalibratedNominalForecaster:
    """The nominal LSTM's forecast at the nodes, with a split-conformal band calibrated in distribution.

    Guarantee. Let a fresh forecast be made as in the calibration: a stick trajectory of the model's data
    set D0 (independent of the calibration trajectories) observed with white noise of std ``noise_std``,
    an origin ``t_now`` uniform over the calibration range, the frames up to ``t_now`` as history and the
    times ``t_now + dt * (1 .. horizon)``. Then, marginally over the calibration trajectories and the
    fresh forecast,

        P( |mean - truth| <= kappa_ * std  at every lead and every node ) >= 1 - delta,

    where ``truth`` is the clean stick. The guarantee is per forecast (one event covering all its leads
    and nodes), not conditional on the trajectory, the origin or the calibration draw (the coverage given
    the calibration draw is Beta distributed around 1 - delta, with standard deviation about
    ``sqrt(delta (1 - delta) / n)`` for ``n`` conformal scores). It holds only in distribution: for the
    stick seen through that camera, while the monitor does not declare out of distribution.

    Parameters
    ----------
    z_nodes : array_like, shape (n_nodes,)
        Planner nodes [m], distances from the pivot, within ``[0, length]`` of the model's stick.
    model : NominalLSTM, optional
        Default: the shipped model (:func:`load_nominal`).
    horizon : int
        Leads per forecast (>= 1): the planner's control steps.
    dt : float
        Control step [s] (> 0).
    delta : float
        Miscoverage level, in (0, 1).
    noise_std : float
        White observation noise [m] of the calibration trajectories (the camera's, >= 0).
    n_trajectories : int
        Calibration trajectories: a third (at least one) estimate the scale, the others give one
        conformal score each; there must be at least ``(1 - delta) / delta`` of those.
    seed : int, optional
        Base seed of the calibration trajectories and origins (:func:`piml_casadi.sim.stick_dataset`'s
        derivation); default the model's recorded calibration seed. The model's training and validation
        seeds are refused.
    floor : float
        Smallest ``std`` [m] (> 0): the pivot does not move, and a zero scale would make a score infinite.
    n_points : int, optional
        Points the camera observes along the stick, evenly spaced from the pivot to the tip (>= 3;
        default the model's). The calibration trajectories are observed at these points, as the planner's
        history is: the noise of fewer points, resampled to the model's grid, is correlated along the stick.

    Attributes
    ----------
    kappa_ : float
        Conformal quantile of the scores: the planner flies ``mean +- kappa_ * std``.
    scale_ : numpy.ndarray, shape (horizon, n_nodes)
        Typical error [m] per lead and node, at least ``floor``; ``std`` of a forecast.
    scores_ : numpy.ndarray, shape (n,)
        Conformal scores, sorted.
    n_scale_forecasts_ : int
        Forecasts the scale was estimated from.
    stick_config_ : dict
        The stick configuration of the calibration trajectories (without seed and duration).

    Raises
    ------
    ConfigError
        On a bad argument (named in the message).
    """

    name = "nominal-lstm-calibrated"

    def __init__(
        self,
        z_nodes: Any,
        model: NominalLSTM | None = None,
        *,
        horizon: int = 20,
        dt: float = 0.01,
        delta: float = 0.05,
        noise_std: float = 0.001,
        n_trajectories: int = 600,
        seed: int | None = None,
        floor: float = 1e-6,
        n_points: int | None = None,
    ) -> None:
        z = np.asarray(z_nodes, dtype=float)
        if z.ndim != 1 or z.size == 0 or not np.all(np.isfinite(z)):
            raise ConfigError(f"`z_nodes` must be a non-empty 1-D array of finite positions [m]; got shape {z.shape}.")
        if model is not None and not isinstance(model, NominalLSTM):
            raise ConfigError(f"`model` must be a NominalLSTM or None; got {type(model).__name__}.")
        self.z_nodes = z
        self.model = model
        self.horizon = check_int(horizon, "horizon", minimum=1)
        self.dt = check_positive(dt, "dt", unit="s")
        self.delta = check_fraction(delta, "delta")
        self.noise_std = check_nonnegative(noise_std, "noise_std", unit="m")
        self.n_trajectories = check_int(n_trajectories, "n_trajectories", minimum=2)
        self.seed = None if seed is None else check_int(seed, "seed", minimum=0)
        self.floor = check_positive(floor, "floor", unit="m")
        self.n_points = None if n_points is None else check_int(n_points, "n_points", minimum=3)
        n_conf = self.n_trajectories - self._n_scale()
        if (n_conf + 1) * (1.0 - self.delta) > n_conf:
            need = math.ceil((1.0 - self.delta) / self.delta)
            raise ConfigError(
                f"`n_trajectories` = {self.n_trajectories} leaves {n_conf} conformal scores, too few for delta = "
                f"{self.delta} (the quantile would be infinite); give at least {need + max(1, need // 2)}."
            )

    # ------------------------------------------------------------------ calibration
    def _n_scale(self) -> int:
        return max(1, self.n_trajectories // 3)

    def _stick(self, model: NominalLSTM) -> dict[str, Any]:
        from ..sim import StickConfig

        recorded = dict(model.meta.get("training", {}).get("stick_config") or {})
        known = set(StickConfig.__dataclass_fields__) - {"seed", "duration", "n_points", "noise_std"}
        base = {k: v for k, v in recorded.items() if k in known}
        n = model.n_points if self.n_points is None else self.n_points
        d = asdict(StickConfig(**base, n_points=n, noise_std=self.noise_std))
        d.pop("seed")
        return d

    def calibrate(self) -> CalibratedNominalForecaster:
        """Estimate the scale and the conformal quantile on simulated in-distribution forecasts; returns self.

        Nothing is stored: the calibration runs where the forecaster is built (at the start of a demo).
        Its cost is simulating the ``n_trajectories`` stick trajectories (each only as long as its
        forecasts need); the LSTM runs once per rollout step on all forecasts together.

        Raises
        ------
        ConfigError
            If the nodes lie outside the stick, the horizon does not fit in a D0 trajectory, or the seed is
            one of the model's training or validation seeds.
        """
        from ..sim import StickConfig, simulate_stick

        model = self.model if self.model is not None else load_nominal()
        stick = self._stick(model)
        length = float(stick["length"])
        if self.z_nodes.min() < -1e-12 * length or self.z_nodes.max() > length * (1 + 1e-12):
            raise ConfigError(f"`z_nodes` must lie on the stick, within [0, {length:g}] m from the pivot.")
        seeds = model.meta.get("training", {}).get("dataset_seeds", {})
        seed = self.seed
        if seed is None:
            seed = model.meta.get("calibration", {}).get("dataset_seed")
            if seed is None:
                raise ConfigError("The model's metadata records no calibration seed; pass `seed`.")
            seed = int(seed)
        if seed in {seeds.get("train"), seeds.get("validation")}:
            raise ConfigError(f"`seed` = {seed} is one of the model's training or validation seeds; choose another.")
        fps = float(stick["fps"])
        span = self.horizon * self.dt
        t_lo = (model.n_history - 1) / fps
        t_hi = StickConfig(**stick).duration - span
        if t_hi <= t_lo:
            raise ConfigError(
                f"A horizon of {span:g} s does not fit in the {stick['duration']:g} s stick trajectories after "
                f"{model.n_history} history frames; shorten `horizon` or `dt`."
            )
        n_scale = self._n_scale()
        children = np.random.SeedSequence(seed).spawn(self.n_trajectories)
        traj_seeds = [int(c.generate_state(1, dtype=np.uint64)[0] >> np.uint64(11)) for c in children]
        rng = np.random.default_rng([seed, 7])
        cfg = dict(stick)
        cfg.pop("duration")
        groups: list[tuple[DeflectionField, np.ndarray]] = []
        for i, s in enumerate(traj_seeds):
            t_now = rng.uniform(t_lo, t_hi, size=_SCALE_ORIGINS if i < n_scale else 1)
            # Only as long as its forecasts need: the motion of a seed does not depend on the duration.
            f = simulate_stick(StickConfig(**cfg, duration=float(t_now.max()) + span + 2.0 / fps, seed=s))
            groups.append((f, t_now))
        mean, truth = self._batch(model, groups)
        err = np.abs(mean - truth)  # (B, horizon, n_nodes)
        n_scale_fc = n_scale * _SCALE_ORIGINS
        scale = np.sqrt(np.mean(err[:n_scale_fc] ** 2, axis=0))
        self.scale_ = np.maximum(scale, self.floor)
        scores = np.sort((err[n_scale_fc:] / self.scale_).max(axis=(1, 2)))
        rank = math.ceil((scores.size + 1) * (1.0 - self.delta))
        self.kappa_ = float(scores[rank - 1])
        self.scores_ = scores
        self.n_scale_forecasts_ = n_scale_fc
        self.stick_config_ = stick
        self.model_ = model
        self.lstm_ = NominalLSTMForecaster(model)
        return self

    def _batch(
        self, model: NominalLSTM, groups: Sequence[tuple[DeflectionField, np.ndarray]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Forecasts and clean truth at the nodes, (B, horizon, n_nodes), for origins ``t_now`` of stick fields.

        The operations of :meth:`forecast`, batched: the last ``n_history`` frames at or before each origin,
        the network rolled out, linear in time from the last observed frame, the cubic spline along ``z``
        (linear in the data, so applied as a matrix). The truth is the clean stick ``z sin(theta)``, with
        ``theta`` interpolated between frames by the cubic Hermite spline of the recorded angle and angular
        velocity.
        """
        h = model.n_history
        fps = float(groups[0][0].fps)
        leads = self.dt * np.arange(1, self.horizon + 1)
        hist, anchor, t_last, t_now, truth = [], [], [], [], []
        for f, times in groups:
            frames = model.prepare(f)
            prov = f.meta["provenance"]
            theta = CubicHermiteSpline(f.t, prov["theta_rad"], prov["omega_rad_s"])
            for t in np.atleast_1d(times):
                k = int(math.floor(t * fps + 1e-9))
                hist.append(frames[k - h + 1 : k + 1])
                anchor.append(f.s[k])
                t_last.append(k / fps)
                t_now.append(t)
                truth.append(np.sin(theta(t + leads))[:, None] * (self.z_nodes - f.z[0])[None, :])
        x = np.stack(hist)  # (B, h, N), span-normalised
        t_now_a, t_last_a = np.asarray(t_now), np.asarray(t_last)
        n_steps = int(max(1, math.ceil(float(np.max(t_now_a + leads[-1] - t_last_a)) * fps - 1e-9)))
        buf = [x]
        made = 0
        with one_torch_thread():
            while made < n_steps:
                nxt = model.predict(np.concatenate(buf, axis=1)[:, -h:])
                buf.append(nxt)
                made += nxt.shape[1]
        f0 = groups[0][0]
        z_grid = model.model_z(f0)
        # Back from the model's grid to the observed points (NominalLSTM.forecast), linear in the data.
        if f0.n_points == z_grid.size and np.allclose(f0.z, z_grid, rtol=0, atol=1e-12 * f0.length):
            back = np.eye(z_grid.size)
        else:
            back = CubicSpline(z_grid, np.eye(z_grid.size), axis=0, bc_type="natural")(f0.z).T  # (N, n_obs)
        rolled = np.concatenate(buf, axis=1)[:, h : h + n_steps] * f0.length @ back
        # The last observed frame, then the forecast (NominalLSTMForecaster.forecast's time interpolation).
        frames = np.concatenate([np.stack(anchor)[:, None], rolled], axis=1)
        pos = (t_now_a[:, None] + leads[None, :] - t_last_a[:, None]) * fps  # fractional frame index, (B, H)
        i0 = np.clip(np.floor(pos).astype(int), 0, n_steps - 1)
        w = (pos - i0)[..., None]
        rows = np.arange(x.shape[0])[:, None]
        obs = (1.0 - w) * frames[rows, i0] + w * frames[rows, i0 + 1]
        spline = at_positions(f0.z, np.eye(f0.n_points), self.z_nodes)  # (n_obs, n_nodes): row j, basis j
        return obs @ spline, np.stack(truth)

    # ------------------------------------------------------------------ forecasting
    def forecast(self, history: DeflectionField, times: Any) -> Forecast:
        """The LSTM's forecast at the nodes with ``std = scale_`` per lead (fly ``mean +- kappa_ * std``).

        Parameters
        ----------
        history : DeflectionField
            The frames seen up to the current time ``t_now``.
        times : array_like, shape (T,)
            ``t_now + dt * (1 .. T)`` with ``T <= horizon``: the leads the band was calibrated for.

        Returns
        -------
        Forecast
            ``mean`` and ``std`` of shape (T, n_nodes) at ``z_nodes``; ``info`` holds ``kappa`` and ``delta``.

        Raises
        ------
        DataError
            If :meth:`calibrate` was not called, or ``times`` are not on the calibrated grid of control
            steps after the last frame of ``history``.
        """
        if not hasattr(self, "kappa_"):
            raise DataError(f"Call calibrate() before forecast() on {type(self).__name__}.")
        t = np.asarray(times, dtype=float)
        if t.ndim != 1 or t.size == 0 or t.size > self.horizon:
            raise DataError(f"`times` must be 1-D with 1 to {self.horizon} control times; got shape {t.shape}.")
        if not np.allclose(np.diff(t), self.dt, rtol=0, atol=1e-9 + 1e-9 * abs(t[0])):
            raise DataError(f"`times` must be spaced by the calibrated control step dt = {self.dt:g} s.")
        if t[0] - self.dt < float(history.t[-1]) - 1e-9:
            raise DataError("`times[0] - dt` (the current time) must not lie before the last frame of `history`.")
        f = self.lstm_.fit(history).forecast(history, t)
        mean = at_positions(f.z, f.mean, self.z_nodes)
        std = self.scale_[: t.size].copy()
        return Forecast(t=f.t, z=self.z_nodes.copy(), mean=mean, std=std, method=self.name,
                        info={"kappa": self.kappa_, "delta": self.delta})
