"""The nominal 10-frames-in, 5-frames-out LSTM predictor and its file format.

Normalisation (the same for every input, so the stick-trained model sees spring data on the same scale):

1. a field whose point count differs from the model's ``n_points`` is resampled along ``z`` to
   ``n_points`` evenly spaced positions between its ends (cubic spline per frame,
   :meth:`DeflectionField.resample_z`; a field with the right count but uneven spacing is resampled too);
2. the deflection is divided by the field's span ``L = z[-1] - z[0]`` (dimensionless ``s / L``);
3. inside the network the span-normalised deflection is divided by a fixed ``scale`` (the standard
   deviation of ``s / L`` over the training frames, stored with the weights).

The network reads ``n_history`` frames, runs a single- or multi-layer LSTM over them, and maps the last
hidden state linearly to the ``n_horizon`` next frames as increments over the last observed frame.

Files: ``<name>.pt`` is a plain ``state_dict`` (tensors only, loaded with ``torch.load(weights_only=True)``,
so loading executes no code), ``<name>.json`` the metadata with the architecture, normalisation, training
record and the SHA-256 of the ``.pt`` file, which is checked before the weights are read. Every problem
with these files is a :class:`~piml_casadi._errors.ModelFileError` of one line that names the file and
ends with what to do (retrain, or point ``PIML_MODEL_DIR`` at a valid model).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import reprlib
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.interpolate import CubicSpline

from .._errors import ConfigError, DataError, ModelFileError
from .._io import atomic_write_bytes, atomic_write_text
from .._validate import check_int, check_positive
from ..field import DeflectionField

__all__ = ["LSTMConfig", "NominalLSTM", "FORMAT_NAME", "FORMAT_VERSION", "MODEL_DIR_ENV", "sha256_file"]

FORMAT_NAME = "piml_casadi.nominal_lstm"
FORMAT_VERSION = 1
MODEL_DIR_ENV = "PIML_MODEL_DIR"
_REMEDY = f"retrain with `piml-casadi train-nominal --out DIR` or point {MODEL_DIR_ENV} at a valid model directory"


def _file_error(problem: str) -> ModelFileError:
    """A :class:`ModelFileError` of one line: ``problem`` (which names the file), then what to do."""
    return ModelFileError(f"{problem}; {_REMEDY}.")


def _entry(meta: dict[str, Any], mpath: Path, key: str, kind: type | tuple[type, ...], what: str) -> Any:
    """The metadata entry at the dotted ``key``, checked to be a ``kind`` (never a bool).

    Raises
    ------
    ModelFileError
        Naming the file and the entry, if it is missing or of another type.
    """
    value: Any = meta
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            raise _file_error(f"`{mpath}` has no entry `{key}`")
        value = value[part]
    # bool is an int subclass, but `"hidden": true` is a damaged file, not one hidden unit
    if isinstance(value, bool) or not isinstance(value, kind):
        raise _file_error(f"`{mpath}`: entry `{key}` must be {what}; got {reprlib.repr(value)}")
    return value


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True, kw_only=True)
class LSTMConfig:
    """Architecture of the nominal LSTM.

    Parameters
    ----------
    n_points : int
        Points per frame the network reads (fields are resampled along z to this count; >= 3).
    n_history : int
        Frames in (the paper: 10).
    n_horizon : int
        Frames out (the paper: 5).
    hidden : int
        LSTM hidden size.
    layers : int
        Stacked LSTM layers.
    """

    n_points: int = 100
    n_history: int = 10
    n_horizon: int = 5
    hidden: int = 64
    layers: int = 1

    def __post_init__(self) -> None:
        check_int(self.n_points, "n_points", minimum=3)
        check_int(self.n_history, "n_history", minimum=1)
        check_int(self.n_horizon, "n_horizon", minimum=1)
        check_int(self.hidden, "hidden", minimum=1)
        check_int(self.layers, "layers", minimum=1)


class _Net(torch.nn.Module):
    """LSTM over the history, linear head to the increments of the next frames."""

    def __init__(self, cfg: LSTMConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.lstm = torch.nn.LSTM(cfg.n_points, cfg.hidden, cfg.layers, batch_first=True)
        self.head = torch.nn.Linear(cfg.hidden, cfg.n_horizon * cfg.n_points)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, h, N) scaled -> (B, w, N) scaled
        out, _ = self.lstm(x)
        inc = self.head(out[:, -1]).view(x.shape[0], self.cfg.n_horizon, self.cfg.n_points)
        return x[:, -1:, :] + inc


class NominalLSTM:
    """The nominal predictor: a :class:`~piml_casadi.conformal.WindowPredictor` over span-normalised frames.

    Parameters
    ----------
    config : LSTMConfig
        Architecture.
    scale : float
        Internal scale of the span-normalised deflection (> 0).
    state_dict : mapping, optional
        Weights; default: a fresh seeded initialisation (``seed``).
    seed : int
        Seed of the initialisation when no weights are given.
    meta : dict, optional
        Metadata (training record); kept with the model and written by :meth:`save`.

    Attributes
    ----------
    n_points, n_history, n_horizon : int
    meta : dict
    """

    def __init__(
        self,
        config: LSTMConfig | None = None,
        *,
        scale: float = 1.0,
        state_dict: dict[str, torch.Tensor] | None = None,
        seed: int = 0,
        meta: dict[str, Any] | None = None,
    ) -> None:
        self.config = config or LSTMConfig()
        self.scale = check_positive(scale, "scale")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            self.net = _Net(self.config).to(torch.float32)
        if state_dict is not None:
            self._load_state(state_dict, "the given state_dict")
        self.net.eval()
        self.meta: dict[str, Any] = dict(meta or {})

    # ------------------------------------------------------------------ WindowPredictor
    @property
    def n_points(self) -> int:
        """Points per frame the network reads."""
        return self.config.n_points

    @property
    def n_history(self) -> int:
        """Frames in."""
        return self.config.n_history

    @property
    def n_horizon(self) -> int:
        """Frames out."""
        return self.config.n_horizon

    def model_z(self, field: DeflectionField) -> np.ndarray:
        """The model's ``n_points`` evenly spaced positions over ``field``'s span [m]."""
        return np.linspace(field.z[0], field.z[-1], self.n_points)

    def prepare(self, field: DeflectionField) -> np.ndarray:
        """Span-normalised frames on the model's grid, shape (T, n_points); NaN where masked.

        Raises
        ------
        DataError
            If the field has fewer than 3 points.
        """
        if not isinstance(field, DeflectionField):
            raise DataError(f"Expected a DeflectionField; got {type(field).__name__}.")
        if field.n_points < 3:
            raise DataError(
                f"The field has {field.n_points} points along z; the nominal model needs at least 3 to "
                "resample its shape. Import the recording with more points."
            )
        zm = self.model_z(field)
        if field.n_points != self.n_points or not np.allclose(field.z, zm, rtol=0, atol=1e-12 * field.length):
            field = field.resample_z(zm)
        return np.asarray(field.s, dtype=float) / field.length

    def predict(self, history: np.ndarray) -> np.ndarray:
        """Forecast ``n_horizon`` span-normalised frames from ``n_history`` frames.

        Parameters
        ----------
        history : array_like, shape (B, n_history, n_points) or (n_history, n_points)

        Returns
        -------
        numpy.ndarray, shape (B, n_horizon, n_points) or (n_horizon, n_points)

        Raises
        ------
        DataError
            On a wrong shape or non-finite entries.
        """
        x = np.asarray(history, dtype=float)
        single = x.ndim == 2
        if single:
            x = x[None]
        if x.ndim != 3 or x.shape[1:] != (self.n_history, self.n_points):
            raise DataError(
                f"`history` must have shape (B, {self.n_history}, {self.n_points}); got {np.shape(history)}."
            )
        if not np.all(np.isfinite(x)):
            raise DataError("`history` has NaN or infinite values (masked entries); the LSTM needs full frames.")
        out = np.empty((x.shape[0], self.n_horizon, self.n_points))
        with torch.no_grad():
            for i in range(0, x.shape[0], 8192):
                xb = torch.as_tensor(x[i : i + 8192] / self.scale, dtype=torch.float32)
                out[i : i + 8192] = self.net(xb).double().numpy() * self.scale
        return out[0] if single else out

    # ------------------------------------------------------------------ forecasting fields
    def forecast(self, field: DeflectionField, n_steps: int) -> np.ndarray:
        """Forecast the ``n_steps`` frames after ``field``'s last frame, autoregressively, in metres.

        The forecast is on ``field``'s own positions ``z`` (cubic spline back from the model grid).

        Raises
        ------
        DataError
            If the field has fewer than ``n_history`` frames, masked entries in them, or < 3 points.
        """
        check_int(n_steps, "n_steps", minimum=1)
        frames = self.prepare(field)
        if frames.shape[0] < self.n_history:
            raise DataError(
                f"Need at least {self.n_history} frames to forecast; the field has {frames.shape[0]}."
            )
        buf = list(frames[-self.n_history :])
        out: list[np.ndarray] = []
        while len(out) < n_steps:
            nxt = self.predict(np.stack(buf[-self.n_history :]))
            out.extend(nxt)
            buf.extend(nxt)
        pred = np.stack(out[:n_steps]) * field.length
        zm = self.model_z(field)
        if field.n_points == self.n_points and np.allclose(field.z, zm, rtol=0, atol=1e-12 * field.length):
            return pred
        return CubicSpline(zm, pred, axis=1, bc_type="natural")(field.z)

    # ------------------------------------------------------------------ files
    def state_dict(self) -> dict[str, torch.Tensor]:
        """A copy of the network's weights."""
        return {k: v.detach().clone() for k, v in self.net.state_dict().items()}

    def _state_problem(self, state: Any, what: str) -> str | None:
        """Why ``state`` cannot be this network's weights (starting with ``what``), or None if it can.

        Names, shapes and finiteness are compared here rather than left to ``load_state_dict``, whose
        message spans several lines and would not fit the one-line errors.
        """
        if not isinstance(state, dict) or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
        ):
            return f"{what} is not a state dict of tensors"
        expected = self.net.state_dict()
        arch = f"the architecture {asdict(self.config)}"
        missing, unexpected = sorted(expected.keys() - state.keys()), sorted(state.keys() - expected.keys())
        if missing or unexpected:
            names = ", ".join(f"{label} {keys[:3]}" for label, keys in (("missing", missing), ("unexpected", unexpected)) if keys)
            return f"{what} does not match {arch}: {names}"
        for key, ref in expected.items():
            got = state[key]
            if got.shape != ref.shape:
                return f"{what} does not match {arch}: `{key}` has shape {tuple(got.shape)}, not {tuple(ref.shape)}"
            if not got.is_floating_point() or not bool(torch.isfinite(got).all()):
                return f"{what} has non-finite or non-float values in `{key}`"
        return None

    def _load_state(self, state: Any, what: str, *, from_file: bool = False) -> None:
        problem = self._state_problem(state, what)
        if problem is not None:
            # retraining is the remedy for a file, not for a state dict passed in by the caller
            raise _file_error(problem) if from_file else ModelFileError(f"{problem}.")
        self.net.load_state_dict(state, strict=True)

    def copy(self) -> NominalLSTM:
        """An independent copy (weights, scale and metadata)."""
        return NominalLSTM(self.config, scale=self.scale, state_dict=self.state_dict(), meta=json.loads(json.dumps(self.meta)))

    def save(self, directory: str | os.PathLike[str], name: str = "nominal_lstm") -> tuple[Path, Path]:
        """Write ``<name>.pt`` (state dict) and ``<name>.json`` (metadata with the weights' SHA-256) atomically.

        Returns
        -------
        (weights_path, meta_path)
        """
        d = Path(directory)
        buf = io.BytesIO()
        torch.save(self.state_dict(), buf)
        data = buf.getvalue()
        wpath = atomic_write_bytes(d / f"{name}.pt", data)
        meta = dict(self.meta)
        meta.update(
            format=FORMAT_NAME,
            format_version=FORMAT_VERSION,
            architecture=dict(
                asdict(self.config),
                type="LSTM",
                output="increments over the last history frame, linear head on the last hidden state",
                parameters=int(sum(p.numel() for p in self.net.parameters())),
            ),
            weights={"file": wpath.name, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)},
        )
        norm = dict(meta.get("normalisation", {}))
        norm.update(
            scale=self.scale,
            deflection="s / L with L = z[-1] - z[0], the field's span; the network reads (s / L) / scale",
            resample="fields with another point count (or uneven z) are resampled along z to n_points evenly "
            "spaced positions by a natural cubic spline (DeflectionField.resample_z)",
        )
        meta["normalisation"] = norm
        mpath = atomic_write_text(d / f"{name}.json", json.dumps(meta, indent=2) + "\n")
        self.meta = meta
        return wpath, mpath

    @classmethod
    def load(cls, directory: str | os.PathLike[str], name: str = "nominal_lstm") -> NominalLSTM:
        """Load a model written by :meth:`save`, checking format, hash and shapes.

        Raises
        ------
        ModelFileError
            If a file is missing, the metadata is damaged or of another format, the weights' hash differs
            from the recorded one, or the weights do not fit the recorded architecture.
        """
        d = Path(directory)
        mpath, wpath = d / f"{name}.json", d / f"{name}.pt"
        if not mpath.is_file():
            raise _file_error(f"Model metadata `{mpath}` does not exist")
        try:
            meta = json.loads(mpath.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as exc:  # ValueError covers JSON and UTF-8 decoding
            raise _file_error(f"`{mpath}` is damaged or not JSON ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            raise _file_error(f"`{mpath}` is not nominal-LSTM metadata (format {FORMAT_NAME!r} expected)")
        version = _entry(meta, mpath, "format_version", int, "an integer")
        if version != FORMAT_VERSION:
            raise _file_error(f"`{mpath}` has format_version {version}; this version reads {FORMAT_VERSION}")
        arch = {f.name: _entry(meta, mpath, f"architecture.{f.name}", int, "an integer") for f in fields(LSTMConfig)}
        scale = _entry(meta, mpath, "normalisation.scale", (int, float), "a number")
        expected = _entry(meta, mpath, "weights.sha256", str, "a hex string")
        try:  # the values' ranges, checked by the constructors
            model = cls(LSTMConfig(**arch), scale=scale, meta=meta)
        except ConfigError as exc:
            raise _file_error(f"`{mpath}`: {str(exc).rstrip('.')}") from None
        if not wpath.is_file():
            raise _file_error(f"Weights file `{wpath}` does not exist (metadata `{mpath}` refers to it)")
        try:
            actual = sha256_file(wpath)
        except OSError as exc:
            raise _file_error(f"Weights file `{wpath}` cannot be read ({exc})") from None
        if actual != expected:
            raise _file_error(
                f"Weights file `{wpath}` has SHA-256 {actual[:12]}..., but its metadata records {expected[:12]}...: "
                "the file is damaged or belongs to another model"
            )
        try:
            state = torch.load(wpath, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many types on damaged files (pickle, zip, runtime)
            # torch's own message is several lines and suggests weights_only=False, which would run the
            # file's code: only the exception type is kept.
            raise _file_error(
                f"Weights file `{wpath}` cannot be read as a state dict of tensors ({type(exc).__name__})"
            ) from None
        model._load_state(state, f"Weights file `{wpath}`", from_file=True)
        return model
