"""Training of the nominal LSTM on the stick data set D0, with held-out validation, test and calibration sets.

Four disjoint, seeded sets of stick trajectories (:func:`piml_casadi.sim.stick_dataset`) are drawn with
base seeds ``seed``, ``seed + 1``, ``seed + 2`` and ``seed + 3``: training, validation (loss curve),
conformal calibration (never seen in training), held-out test (the error recorded in the metadata).
Every window of ``n_history + n_horizon`` consecutive frames of a training trajectory is a training
sample.

The model is built for a camera (``TrainConfig.camera_noise``, white noise on the observed points): the
calibration and test trajectories are observed through it, so that its monitor holds a stick seen with that
noise in distribution; the training inputs can be observed with noise too (``train_noise``) while the
targets stay clean. The calibration scores (one window per calibration trajectory at a seeded uniform offset, and
every window's score of each calibration trajectory for the stream-level switch calibration) are
computed once here and stored in ``<name>_calibration.npz`` beside the weights, so that monitoring
starts without any forecasting.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .._errors import ConfigError, DataError
from .._io import atomic_write_with
from .._validate import check_fraction, check_int, check_nonnegative, check_positive
from ..conformal import SwitchCalibration, calibration_scores, sliding_windows, window_scores
from ..field import DeflectionField
from ._model import FORMAT_NAME, LSTMConfig, NominalLSTM, sha256_file

__all__ = ["TrainConfig", "TrainResult", "train_nominal", "stack_frames", "heldout_error", "CALIBRATION_SUFFIX"]

CALIBRATION_SUFFIX = "_calibration.npz"
#: Run lengths whose switch statistics are stored with the model.
_RUN_LENGTHS = (1, 2, 3, 4, 5)


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """What :func:`train_nominal` does.

    Parameters
    ----------
    n_trajectories : int
        Training trajectories. The default 221 trajectories of 453 frames (2 s at 226 fps) give 100,113
        frames of 100 points, the size of the paper's D0.
    n_validation, n_calibration, n_test : int
        Held-out trajectories for the loss curve, the conformal calibration (>= 1) and the recorded
        held-out error. The false-alarm rate given one calibration set is random, Beta(K + 1 - k, k)
        distributed around at most delta; with the default K = 5000 its standard deviation at delta = 0.01 is
        0.0014 (0.003 with K = 1000, where a measured draw gave 0.02), and 5000 streams support a
        switch_delta down to 2e-4.
    epochs : int
        Passes over all training windows.
    batch_size : int
    learning_rate : float
        Initial Adam step; a cosine schedule takes it down to 1% over the epochs.
    seed : int
        Seed of everything: data sets, initialisation, batch order and calibration offsets.
    threads : int
        torch intra-op threads during training (1 is fastest on a shared 2-core machine).
    lstm : LSTMConfig
        Architecture.
    stick : dict
        Overrides of :class:`piml_casadi.sim.StickConfig` for all four sets (default: none; ``seed``,
        ``n_points`` and ``noise_std`` are set by this configuration).
    camera_noise : float
        Standard deviation [m] of the white observation noise of the camera the model is built for
        (:attr:`piml_casadi.sim.StickConfig.noise_std`): the calibration and held-out test trajectories are
        observed with it, so that a stick seen through that camera is in distribution for the monitor. The
        default 1 mm is the simulated camera of the MPC demo and bounds the tracker noise of the recordings.
        The noise is white at the model's ``n_points``: a camera that sees fewer points, resampled to the
        model's grid, gives noise correlated along the stick, which this calibration does not cover.
    train_noise : float or None
        Observation noise [m] of the training and validation inputs (noise augmentation); the targets are
        the clean frames, so the network learns to forecast the stick's motion from noisy frames. None
        (default) uses ``camera_noise``; 0 trains on clean frames.
    calibration_duration : float
        Length [s] of the calibration trajectories: the switch's false-alarm bound covers that many seconds
        of monitoring from the first frame (default 3 s, an MPC demo episode).
    """

    n_trajectories: int = 221
    n_validation: int = 20
    n_calibration: int = 5000
    n_test: int = 20
    epochs: int = 20
    batch_size: int = 512
    learning_rate: float = 2e-3
    seed: int = 0
    threads: int = 1
    lstm: LSTMConfig = field(default_factory=LSTMConfig)
    stick: dict = field(default_factory=dict)
    camera_noise: float = 0.001
    train_noise: float | None = None
    calibration_duration: float = 3.0

    def __post_init__(self) -> None:
        check_int(self.n_trajectories, "n_trajectories", minimum=1)
        check_int(self.n_validation, "n_validation", minimum=1)
        check_int(self.n_calibration, "n_calibration", minimum=1)
        check_int(self.n_test, "n_test", minimum=1)
        check_int(self.epochs, "epochs", minimum=1)
        check_int(self.batch_size, "batch_size", minimum=1)
        check_int(self.seed, "seed", minimum=0)
        check_int(self.threads, "threads", minimum=1)
        check_fraction(self.learning_rate, "learning_rate")
        if not isinstance(self.lstm, LSTMConfig):
            raise ConfigError("`lstm` must be an LSTMConfig.")
        if not isinstance(self.stick, dict):
            raise ConfigError(f"`stick` must be a dict of StickConfig fields; got {type(self.stick).__name__}.")
        if {"seed", "n_points", "noise_std"} & set(self.stick):
            raise ConfigError("`stick` may not override `seed`, `n_points` or `noise_std` (set by the training "
                              "config: use `camera_noise` / `train_noise` for the observation noise).")
        object.__setattr__(self, "stick", dict(self.stick))
        object.__setattr__(self, "camera_noise", check_nonnegative(self.camera_noise, "camera_noise", unit="m"))
        if self.train_noise is not None:
            object.__setattr__(self, "train_noise", check_nonnegative(self.train_noise, "train_noise", unit="m"))
        object.__setattr__(
            self, "calibration_duration", check_positive(self.calibration_duration, "calibration_duration", unit="s")
        )

    @property
    def training_noise(self) -> float:
        """Observation noise of the training inputs [m]: ``train_noise``, or ``camera_noise`` if None."""
        return self.camera_noise if self.train_noise is None else float(self.train_noise)

    def calibration_stick(self) -> dict[str, Any]:
        """Stick overrides of the calibration trajectories (camera noise, calibration duration)."""
        return dict(self.stick, noise_std=self.camera_noise, duration=self.calibration_duration)

    def dataset_seeds(self) -> dict[str, int]:
        """Base seeds of the four trajectory sets."""
        return {"train": self.seed, "validation": self.seed + 1, "calibration": self.seed + 2, "test": self.seed + 3}

    def calibration_window_seed(self) -> int:
        """Seed of the calibration windows' offsets."""
        return self.seed + 4


@dataclass(frozen=True, eq=False)
class TrainResult:
    """Outcome of :func:`train_nominal`.

    Attributes
    ----------
    model : NominalLSTM
    weights_path, meta_path, calibration_path : Path
    train_losses, validation_losses : list of float
        Per-epoch mean training loss and validation loss (MSE in the network's scaled units).
    heldout : dict
        Held-out test errors (see :func:`heldout_error`).
    seconds : dict
        Wall time of the phases.
    """

    model: NominalLSTM
    weights_path: Path
    meta_path: Path
    calibration_path: Path
    train_losses: list[float]
    validation_losses: list[float]
    heldout: dict[str, Any]
    seconds: dict[str, float]


def _dataset(n: int, seed: int, n_points: int, stick: dict) -> list[DeflectionField]:
    from ..sim import stick_dataset  # the simulator is only needed for training

    return stick_dataset(n_trajectories=n, seed=seed, n_points=n_points, **stick)


def stack_frames(model: NominalLSTM, fields: list[DeflectionField]) -> np.ndarray:
    """Prepared frames of equally long fields, shape (n_fields, T, n_points).

    Raises
    ------
    DataError
        If the fields differ in length or have masked entries.
    """
    arrs = [model.prepare(f) for f in fields]
    if len({a.shape for a in arrs}) != 1:
        raise DataError("Training fields must all have the same number of frames.")
    out = np.stack(arrs)
    if not np.all(np.isfinite(out)):
        raise DataError("Training fields have masked entries; the nominal model trains on full frames.")
    return out


def heldout_error(
    model: NominalLSTM, fields: list[DeflectionField], *, truth: list[DeflectionField] | None = None
) -> dict[str, float]:
    """Errors of the model over every window of ``fields`` (span-normalised units).

    Parameters
    ----------
    model : NominalLSTM
    fields : list of DeflectionField
        The observed fields the model forecasts from.
    truth : list of DeflectionField, optional
        Frames the forecasts are scored against, one per field with the same shape (for example the
        clean fields of noisy observations); default ``fields``.

    Returns
    -------
    dict
        ``rmse`` (over all windows, steps and points), ``nmse`` (mean squared error divided by the
        variance of the observed frames), ``mean_score`` (mean window score, max over steps of the
        per-step RMS), ``windows`` (count).
    """
    h, w = model.n_history, model.n_horizon
    if truth is not None and len(truth) != len(fields):
        raise DataError(f"`truth` has {len(truth)} fields for {len(fields)} observed fields; give one per field.")
    err2, obs, scores = [], [], []
    for i, f in enumerate(fields):
        hist, fut = sliding_windows(model.prepare(f), h, w)
        if truth is not None:
            _, fut = sliding_windows(model.prepare(truth[i]), h, w)
        pred = model.predict(hist)
        err2.append(((pred - fut) ** 2).ravel())
        obs.append(fut.ravel())
        scores.append(window_scores(pred, fut))
    e, o, s = np.concatenate(err2), np.concatenate(obs), np.concatenate(scores)
    return {
        "rmse": float(np.sqrt(e.mean())),
        "nmse": float(e.mean() / np.var(o)),
        "mean_score": float(s.mean()),
        "windows": int(s.size),
    }


def _gather(frames: torch.Tensor, idx: np.ndarray, span: int) -> torch.Tensor:
    traj = torch.as_tensor(idx[:, 0])
    start = torch.as_tensor(idx[:, 1])
    t = start[:, None] + torch.arange(span)[None, :]
    return frames[traj[:, None], t]  # (B, span, N)


def check_model_dir(out_dir: str | os.PathLike[str], name: str = "nominal_lstm") -> Path:
    """Check, before any training, that the model files may be written into ``out_dir``; return it as a Path.

    Training replaces ``<name>.pt``, ``<name>.json`` and ``<name>_calibration.npz`` only when they are an
    earlier training result (the metadata file is a nominal-LSTM metadata file); any other file of those
    names is the user's and is never overwritten.

    Raises
    ------
    ConfigError
        If ``out_dir`` is not an existing, writable directory, or holds files of those names that training
        did not write.
    """
    out = Path(out_dir)
    if not out.is_dir() or not os.access(out, os.W_OK):
        raise ConfigError(f"`out_dir` `{out}` must be an existing, writable directory; create it first.")
    meta_path = out / f"{name}.json"
    targets = [out / f"{name}.pt", meta_path, out / f"{name}{CALIBRATION_SUFFIX}"]
    existing = [p.name for p in targets if p.exists() or p.is_symlink()]
    if existing and not _is_training_result(meta_path):
        raise ConfigError(f"`{out}` already holds {', '.join(existing)}, which are not an earlier nominal-model "
                          f"training result; choose another directory or move them away.")
    return out


def _is_training_result(meta_path: Path) -> bool:
    """True if ``meta_path`` is a regular file holding the metadata :meth:`NominalLSTM.save` writes."""
    if meta_path.is_symlink() or not meta_path.is_file():
        return False
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == FORMAT_NAME and isinstance(meta.get("training"), dict)


def train_nominal(
    config: TrainConfig | None = None,
    *,
    out_dir: str | os.PathLike[str],
    name: str = "nominal_lstm",
    progress: bool = True,
) -> TrainResult:
    """Train the nominal LSTM on D0, calibrate the conformal scores, and write the model files.

    Parameters
    ----------
    config : TrainConfig, optional
    out_dir : path-like
        Existing, writable directory for ``<name>.pt``, ``<name>.json`` and ``<name>_calibration.npz``.
    name : str
        File stem.
    progress : bool
        Show tqdm progress bars on stderr.

    Returns
    -------
    TrainResult

    Raises
    ------
    ConfigError
        If ``out_dir`` is not a writable directory or the configuration is invalid.
    """
    cfg = config or TrainConfig()
    out = check_model_dir(out_dir, name)
    seeds = cfg.dataset_seeds()
    lc = cfg.lstm
    span = lc.n_history + lc.n_horizon
    old_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    seconds: dict[str, float] = {}
    try:
        t0 = time.perf_counter()
        train_f = _dataset(cfg.n_trajectories, seeds["train"], lc.n_points, cfg.stick)
        val_f = _dataset(cfg.n_validation, seeds["validation"], lc.n_points, cfg.stick)
        probe = NominalLSTM(lc)
        frames_np = stack_frames(probe, train_f)
        noisy = dict(cfg.stick, noise_std=cfg.training_noise)
        # Inputs seen through the camera, targets clean: the same seeds give the same motion.
        inputs_np = frames_np if cfg.training_noise == 0 else stack_frames(
            probe, _dataset(cfg.n_trajectories, seeds["train"], lc.n_points, noisy))
        if frames_np.shape[1] < span:
            raise DataError(f"Stick trajectories have {frames_np.shape[1]} frames; a window needs {span}.")
        scale = float(np.std(frames_np))
        if not scale > 0:
            raise DataError("The training frames have zero variance; check the stick configuration.")
        val_np = stack_frames(probe, val_f)
        val_in_np = val_np if cfg.training_noise == 0 else stack_frames(
            probe, _dataset(cfg.n_validation, seeds["validation"], lc.n_points, noisy))
        seconds["data"] = time.perf_counter() - t0

        t1 = time.perf_counter()
        model = NominalLSTM(lc, scale=scale, seed=cfg.seed)
        net = model.net
        frames = torch.as_tensor(frames_np / scale, dtype=torch.float32)
        inputs = frames if inputs_np is frames_np else torch.as_tensor(inputs_np / scale, dtype=torch.float32)
        val = torch.as_tensor(val_np / scale, dtype=torch.float32)
        val_in = val if val_in_np is val_np else torch.as_tensor(val_in_np / scale, dtype=torch.float32)
        n_win = frames_np.shape[1] - span + 1
        all_idx = np.stack(np.meshgrid(np.arange(frames_np.shape[0]), np.arange(n_win), indexing="ij"), -1).reshape(-1, 2)
        val_idx = np.stack(np.meshgrid(np.arange(val_np.shape[0]), np.arange(val_np.shape[1] - span + 1), indexing="ij"), -1).reshape(-1, 2)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate)
        steps_per_epoch = math.ceil(all_idx.shape[0] / cfg.batch_size)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs * steps_per_epoch, eta_min=0.01 * cfg.learning_rate)
        rng = np.random.default_rng(cfg.seed)
        train_losses: list[float] = []
        val_losses: list[float] = []
        bar = tqdm(range(cfg.epochs), desc="train nominal LSTM", unit="epoch", disable=not progress)
        for _ in bar:
            net.train()
            order = rng.permutation(all_idx.shape[0])
            total = 0.0
            for b in range(steps_per_epoch):
                idx = all_idx[order[b * cfg.batch_size : (b + 1) * cfg.batch_size]]
                pred = net(_gather(inputs, idx, span)[:, : lc.n_history])
                loss = torch.mean((pred - _gather(frames, idx, span)[:, lc.n_history :]) ** 2)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total += float(loss.detach()) * idx.shape[0]
            train_losses.append(total / all_idx.shape[0])
            net.eval()
            with torch.no_grad():
                vl = 0.0
                for b in range(0, val_idx.shape[0], 8192):
                    vi = val_idx[b : b + 8192]
                    pred = net(_gather(val_in, vi, span)[:, : lc.n_history])
                    vl += float(torch.sum(torch.mean((pred - _gather(val, vi, span)[:, lc.n_history :]) ** 2, dim=(1, 2))))
                val_losses.append(vl / val_idx.shape[0])
            bar.set_postfix(train=f"{train_losses[-1]:.3g}", val=f"{val_losses[-1]:.3g}")
        net.eval()
        seconds["training"] = time.perf_counter() - t1

        t2 = time.perf_counter()
        test_stick = dict(cfg.stick, noise_std=cfg.camera_noise)
        test_f = _dataset(cfg.n_test, seeds["test"], lc.n_points, test_stick)
        heldout = heldout_error(model, test_f)
        if cfg.camera_noise > 0:
            clean = heldout_error(model, test_f, truth=_dataset(cfg.n_test, seeds["test"], lc.n_points, cfg.stick))
            heldout.update({f"{k}_clean_truth": v for k, v in clean.items() if k != "windows"})
        cal_f = _dataset(cfg.n_calibration, seeds["calibration"], lc.n_points, cfg.calibration_stick())
        per_window, streams = calibration_scores(
            model, tqdm(cal_f, desc="calibration scores", unit="traj", disable=not progress),
            reduce="max", seed=cfg.calibration_window_seed(),
        )
        if len({s.size for s in streams}) != 1:
            raise DataError("Calibration trajectories differ in length.")
        n_checks = int(streams[0].size)
        run_stats = np.stack(
            [SwitchCalibration.from_streams(streams, run_length=m, delta=0.5).statistics for m in _RUN_LENGTHS]
        )
        seconds["calibration"] = time.perf_counter() - t2
    finally:
        torch.set_num_threads(old_threads)

    cal_path = atomic_write_with(
        out / f"{name}{CALIBRATION_SUFFIX}",
        lambda f: np.savez_compressed(
            f, window_scores=per_window, run_lengths=np.asarray(_RUN_LENGTHS), run_statistics=run_stats
        ),
    )
    stick_cfg = _stick_config_dict(lc.n_points, cfg.stick)
    cal_stick = _stick_config_dict(lc.n_points, cfg.calibration_stick())
    model.meta = {
        "description": "Nominal 10-in-5-out LSTM trained on the pendulum-stick data set D0 (piml_casadi.sim.stick_dataset).",
        "training": {
            "data": "piml_casadi.sim.stick_dataset",
            "stick_config": stick_cfg,
            "camera_noise_m": cfg.camera_noise,
            "input_noise_m": cfg.training_noise,
            "noise": "inputs seen with white Gaussian noise of std input_noise_m on every point but the pivot "
            "(StickConfig.noise_std, same seeds as the clean targets); targets clean",
            "dataset_seeds": seeds,
            "seed": cfg.seed,
            "n_trajectories": cfg.n_trajectories,
            "frames": int(frames_np.shape[0] * frames_np.shape[1]),
            "frames_per_trajectory": int(frames_np.shape[1]),
            "windows": int(all_idx.shape[0]),
            "n_validation": cfg.n_validation,
            "epochs": cfg.epochs,
            "batch_size": cfg.batch_size,
            "optimizer": "Adam",
            "learning_rate": cfg.learning_rate,
            "schedule": "cosine annealing per step to 1% of the initial rate",
            "loss": "mean squared error of the scaled forecast (s / L / scale)",
            "threads": cfg.threads,
            "torch_version": torch.__version__,
            "final_train_loss": train_losses[-1],
            "final_validation_loss": val_losses[-1],
            "train_losses": train_losses,
            "validation_losses": val_losses,
            "seconds": {k: round(v, 2) for k, v in seconds.items()},
        },
        "heldout": dict(heldout, n_trajectories=cfg.n_test, dataset_seed=seeds["test"], noise_std_m=cfg.camera_noise,
                        units="span-normalised s / L; against the noisy observed frames, *_clean_truth against the clean ones"),
        "calibration": {
            "file": cal_path.name,
            "sha256": sha256_file(cal_path),
            "n_trajectories": cfg.n_calibration,
            "dataset_seed": seeds["calibration"],
            "window_seed": cfg.calibration_window_seed(),
            "stick_config": cal_stick,
            "noise_std_m": cfg.camera_noise,
            "windows_per_trajectory": n_checks,
            "switch_horizon": n_checks,
            "score": "max over the forecast steps of the per-step RMS error over the points (span-normalised)",
            "reduce": "max",
            "contents": "window_scores (K,): the score of one window per calibration trajectory at a seeded "
            "uniform offset; run_lengths (M,) = 1..5 and run_statistics (M, K), sorted per row: for each run length "
            "m the stream statistic max_t min(R_t-m+1..R_t) of each calibration trajectory over all its "
            "windows_per_trajectory checks (the switch calibration); other run lengths need recompute",
        },
        "normalisation": {},
    }
    wpath, mpath = model.save(out, name)
    return TrainResult(
        model=model,
        weights_path=wpath,
        meta_path=mpath,
        calibration_path=cal_path,
        train_losses=train_losses,
        validation_losses=val_losses,
        heldout=heldout,
        seconds=seconds,
    )


def _stick_config_dict(n_points: int, overrides: dict) -> dict[str, Any]:
    from ..sim import StickConfig

    d = asdict(StickConfig(n_points=n_points, **overrides))
    d.pop("seed", None)
    return d
