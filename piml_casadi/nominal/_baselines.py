"""Forecasting baselines built on the nominal LSTM: ``nominal-lstm`` and ``lstm-retrained``.

Both are plain forecasting objects with the scikit-learn shape used by the evaluation protocol
(the paper's protocol): ``fit(train_field)`` returns self, ``predict(n_steps)`` forecasts the ``n_steps``
frames that follow the last training frame (causal: only training frames are used), in metres, on the
training field's own positions ``z``. The LSTM forecasts 5 frames at a time and is rolled out
autoregressively for longer horizons.

- ``nominal-lstm``: the shipped nominal model as is (no retraining), the predictor the conformal monitor
  watches.
- ``lstm-retrained``: the paper's retrained-LSTM comparison: a copy of the nominal network fine-tuned
  (all weights, Adam, seeded) on every full window of the training frames of the new data.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from .._errors import ConfigError, DataError
from .._validate import check_fraction, check_int
from ..conformal import sliding_windows
from ..field import DeflectionField
from ..forecast import Forecast
from ._model import NominalLSTM
from ._shipped import load_nominal

__all__ = ["NominalLSTMForecaster", "RetrainConfig", "RetrainedLSTMForecaster", "BASELINES", "make_baseline"]


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run single-window LSTM calls on one torch thread (restored after).

    One window is far too small to split: on a shared two-core machine the default thread pool made
    each call about 25 times slower (measured 21 ms against 0.8 ms), and spin-waited against the numpy
    work of other forecasters in a planner's loop.
    """
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(old)


class NominalLSTMForecaster:
    """``nominal-lstm``: forecasts with the nominal LSTM, without retraining.

    Parameters
    ----------
    model : NominalLSTM, optional
        Default: the shipped model (:func:`load_nominal`).

    Attributes
    ----------
    model_ : NominalLSTM
        The network used for forecasting (set by :meth:`fit`).
    train_ : DeflectionField
        The training field the forecast continues.
    """

    name = "nominal-lstm"

    def __init__(self, model: NominalLSTM | None = None) -> None:
        self.model = model

    def _base(self) -> NominalLSTM:
        return self.model if self.model is not None else load_nominal()

    def fit(self, train: DeflectionField) -> NominalLSTMForecaster:
        """Remember ``train`` (the model is not changed); returns self.

        Raises
        ------
        DataError
            If ``train`` has fewer frames than the model's history or fewer than 3 points.
        """
        base = self._base()
        _check_train(base, train)
        self.model_ = base
        self.train_ = train
        return self

    def predict(self, n_steps: int) -> np.ndarray:
        """Forecast the ``n_steps`` frames after the training frames, shape (n_steps, N) [m].

        Raises
        ------
        DataError
            If :meth:`fit` was not called or the last history frames are masked.
        """
        if not hasattr(self, "model_"):
            raise DataError(f"Call fit(train_field) before predict() on {type(self).__name__}.")
        return self.model_.forecast(self.train_, n_steps)

    def forecast(self, history: DeflectionField, times: np.ndarray) -> Forecast:
        """Forecast at ``times`` after the last frame of ``history`` (the package's Forecaster interface).

        The network rolls out the frames from the last ``n_history`` frames of ``history`` up to the last
        of ``times`` (at the field's frame rate); between frames the forecast is linear in time, starting
        from the last observed frame. A point forecast: ``std`` is None.

        Raises
        ------
        DataError
            If :meth:`fit` was not called, ``times`` do not lie after the last frame, or the recent frames
            are masked.
        """
        if not hasattr(self, "model_"):
            raise DataError(f"Call fit(train_field) before forecast() on {type(self).__name__}.")
        times = np.asarray(times, dtype=float)
        t_last = float(history.t[-1])
        if times.ndim != 1 or times.size == 0 or times[0] <= t_last or np.any(np.diff(times) <= 0):
            raise DataError("Forecast `times` must be increasing and after the last frame of `history`.")
        fps = history.fps or 1.0 / float(np.median(np.diff(history.t)))
        n_steps = max(1, int(math.ceil((times[-1] - t_last) * fps - 1e-9)))
        window = history.select_frames(max(0, history.n_frames - self.model_.n_history))
        with one_torch_thread():
            frames = self.model_.forecast(window, n_steps)  # (n_steps, N)
        t_frames = t_last + np.arange(0, n_steps + 1) / fps
        all_frames = np.vstack([history.last_complete_frame()[None], frames])
        mean = np.stack([np.interp(times, t_frames, all_frames[:, j]) for j in range(history.n_points)], axis=1)
        return Forecast(t=times, z=history.z.copy(), mean=mean, std=None, method=self.name)


def _check_train(model: NominalLSTM, train: DeflectionField) -> None:
    if not isinstance(train, DeflectionField):
        raise DataError(f"`train` must be a DeflectionField; got {type(train).__name__}.")
    if train.n_points < 3:
        raise DataError(f"The training field has {train.n_points} points; the LSTM needs at least 3.")
    if train.n_frames < model.n_history:
        raise DataError(f"The training field has {train.n_frames} frames; the LSTM needs at least {model.n_history}.")


@dataclass(frozen=True, kw_only=True)
class RetrainConfig:
    """Fine-tuning of ``lstm-retrained``.

    Parameters
    ----------
    epochs : int
        Passes over the training windows.
    learning_rate : float
        Adam step.
    batch_size : int
    seed : int
        Seed of the batch order.
    """

    epochs: int = 200
    learning_rate: float = 1e-3
    batch_size: int = 64
    seed: int = 0

    def __post_init__(self) -> None:
        check_int(self.epochs, "epochs", minimum=1)
        check_int(self.batch_size, "batch_size", minimum=1)
        check_int(self.seed, "seed", minimum=0)
        check_fraction(self.learning_rate, "learning_rate")


class RetrainedLSTMForecaster(NominalLSTMForecaster):
    """``lstm-retrained``: the nominal architecture fine-tuned on the training frames of the new data.

    Parameters
    ----------
    model : NominalLSTM, optional
        Starting point (default: the shipped model); it is copied, never modified.
    config : RetrainConfig, optional

    Attributes
    ----------
    model_ : NominalLSTM
        The fine-tuned copy.
    losses_ : list of float
        Mean training loss per epoch (scaled units).
    """

    name = "lstm-retrained"

    def __init__(self, model: NominalLSTM | None = None, config: RetrainConfig | None = None) -> None:
        super().__init__(model)
        self.config = config or RetrainConfig()

    def fit(self, train: DeflectionField) -> RetrainedLSTMForecaster:
        """Fine-tune a copy of the network on every full window of ``train``; returns self.

        Raises
        ------
        DataError
            If ``train`` has no window of ``n_history + n_horizon`` valid frames.
        """
        base = self._base()
        _check_train(base, train)
        model = base.copy()
        hist, fut = sliding_windows(model.prepare(train), model.n_history, model.n_horizon)
        ok = np.all(np.isfinite(hist), axis=(1, 2)) & np.all(np.isfinite(fut), axis=(1, 2))
        if not ok.any():
            raise DataError(
                f"The training field has no window of {model.n_history + model.n_horizon} fully valid frames to retrain on."
            )
        x = torch.as_tensor(hist[ok] / model.scale, dtype=torch.float32)
        y = torch.as_tensor(fut[ok] / model.scale, dtype=torch.float32)
        cfg = self.config
        rng = np.random.default_rng(cfg.seed)
        net = model.net
        opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate)
        losses: list[float] = []
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            net.train()
            for _ in range(cfg.epochs):
                order = rng.permutation(x.shape[0])
                total = 0.0
                for b in range(0, x.shape[0], cfg.batch_size):
                    idx = torch.as_tensor(order[b : b + cfg.batch_size])
                    loss = torch.mean((net(x[idx]) - y[idx]) ** 2)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    total += float(loss.detach()) * idx.numel()
                losses.append(total / x.shape[0])
            net.eval()
        model.meta = dict(model.meta, retrained={"windows": int(ok.sum()), "config": cfg.__dict__.copy(), "final_loss": losses[-1]})
        self.model_ = model
        self.train_ = train
        self.losses_ = losses
        return self


#: Baselines by the name ``evaluate --methods`` uses.
BASELINES = {"nominal-lstm": NominalLSTMForecaster, "lstm-retrained": RetrainedLSTMForecaster}


def make_baseline(name: str, *, model_dir: str | os.PathLike[str] | None = None) -> NominalLSTMForecaster:
    """A baseline by name (``"nominal-lstm"`` or ``"lstm-retrained"``), with the model from ``model_dir``.

    Raises
    ------
    ConfigError
        On an unknown name.
    """
    if name not in BASELINES:
        raise ConfigError(f"Unknown baseline {name!r}; choose one of {sorted(BASELINES)}.")
    model = load_nominal(model_dir) if model_dir is not None else None
    return BASELINES[name](model)
