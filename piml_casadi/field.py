"""The deflection field: the one data type the pipeline passes along.

A :class:`DeflectionField` holds times ``t`` [s], the observed positions ``z`` along the obstacle [m], the
positions of its two fixed ends ``span`` [m] (in the coordinates of ``z``, enclosing it), the transverse
deflection ``s[t, z]`` [m] (positive up), a boolean validity mask of the same shape, and metadata (fps,
units, source, free-form provenance).

Two lengths, two kinds of consumer:

- ``length = z[-1] - z[0]``, the *observed* extent: what a model of the observations alone reads (the
  nominal LSTM normalises by it and resamples within it);
- ``span_length = span[1] - span[0]``, the distance between the fixed ends: what the physics reads (the
  string's length, its sine modes, its nodes, all measured from ``span[0]``).

By default ``span = (z[0], z[-1])``: the first and last positions are the fixed ends, and the two
lengths are equal. A field that observes only part of the obstacle (a spring clamped outside the
camera's image) has a wider span, and no column for the ends.

File format (``.npz``, readable by any tool with numpy)::

    t     float64 (T,)      strictly increasing times [s]
    z     float64 (N,)      strictly increasing positions along the obstacle [m]
    s     float64 (T, N)    deflection [m], positive up; entries where mask is False are NaN
    mask  bool    (T, N)    True where s is a valid observation
    span  float64 (2,)      positions of the fixed ends [m], span[0] <= z[0] and z[-1] <= span[1]
    meta  str     ()        JSON object: {"schema_version": 2, "fps": float|null,
                            "units": {"t": "s", "z": "m", "s": "m"}, "source": str, "provenance": {...}}

A file of schema version 1 (no ``span``) is read with ``span = (z[0], z[-1])``, which is what it meant.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from ._errors import DataError, FieldError, FieldFileError
from ._io import atomic_write_with

__all__ = ["DeflectionField", "SCHEMA_VERSION", "nmse"]

SCHEMA_VERSION = 2
#: Schema versions :meth:`DeflectionField.load` reads (1: no ``span``, the end positions are the fixed ends).
_READABLE_VERSIONS = (1, 2)
_UNITS = {"t": "s", "z": "m", "s": "m"}


def _as_real_array(value: Any, name: str) -> np.ndarray:
    """``value`` as a float array, or a FieldError naming the argument (never a numpy traceback)."""
    if np.iscomplexobj(value):
        raise FieldError(f"`{name}` must be real; got complex values.")
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise FieldError(f"`{name}` must be an array of numbers ({exc}).") from None


def _json_default(obj: Any) -> Any:
    """Convert numpy scalars and arrays in metadata to plain JSON values."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def _check_span(span: Any, z: np.ndarray) -> tuple[float, float]:
    """``span`` as two floats enclosing ``z`` (default ``(z[0], z[-1])``), or a FieldError saying what is wrong."""
    if span is None:
        return float(z[0]), float(z[-1])
    a = _as_real_array(span, "span")
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise FieldError(f"`span` must be two finite positions (first fixed end, second fixed end) [m]; got {span!r}.")
    lo, hi = float(a[0]), float(a[1])
    # Round-off of positions computed from the ends (a linspace between them) must not count as outside.
    tol = 1e-12 * max(1.0, abs(lo), abs(hi))
    if not (lo <= z[0] + tol and z[-1] <= hi + tol):
        raise FieldError(
            f"`span` ({lo:.6g}, {hi:.6g}) must enclose the positions z = [{z[0]:.6g}, {z[-1]:.6g}]: the fixed ends "
            "lie at or beyond the first and last position; give the ends in the coordinates of `z`."
        )
    return min(lo, float(z[0])), max(hi, float(z[-1]))


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class DeflectionField:
    """Deflection of a flexible obstacle over time and along its length.

    Parameters
    ----------
    t : array_like, shape (T,)
        Strictly increasing sample times [s].
    z : array_like, shape (N,)
        Strictly increasing observed positions along the obstacle [m].
    s : array_like, shape (T, N)
        Transverse deflection [m], positive up. Entries outside ``mask`` are ignored (stored as NaN).
    mask : array_like of bool, shape (T, N), optional
        True where ``s`` is a valid observation. Default: where ``s`` is finite.
    meta : mapping, optional
        Metadata: ``fps`` (float or None), ``source`` (str) and any JSON-serialisable ``provenance``.
    span : (float, float), optional
        Positions of the two fixed ends [m], in the coordinates of ``z``: ``span[0] <= z[0]`` and
        ``z[-1] <= span[1]``. Default ``(z[0], z[-1])``: the end positions are the fixed ends.

    Raises
    ------
    FieldError
        On wrong shapes, non-monotonic axes, non-finite valid entries, non-serialisable metadata, or a
        span that is not two finite numbers enclosing ``z``.

    Notes
    -----
    The arrays are copied and made read-only, so a field never aliases or modifies its inputs.
    """

    t: np.ndarray
    z: np.ndarray
    s: np.ndarray
    mask: np.ndarray = None  # type: ignore[assignment]
    meta: Mapping[str, Any] = field(default_factory=dict)
    span: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        t, z, s = (_as_real_array(getattr(self, name), name) for name in ("t", "z", "s"))
        if t.ndim != 1 or t.size < 1:
            raise FieldError(f"`t` must be a non-empty 1-D array of times; got shape {t.shape}.")
        if z.ndim != 1 or z.size < 2:
            raise FieldError(f"`z` must be a 1-D array of at least 2 positions; got shape {z.shape}.")
        if not np.all(np.isfinite(t)) or not np.all(np.isfinite(z)):
            raise FieldError("`t` and `z` must be finite.")
        if np.any(np.diff(t) <= 0):
            raise FieldError("`t` must be strictly increasing; sort the frames or drop duplicates.")
        if np.any(np.diff(z) <= 0):
            raise FieldError("`z` must be strictly increasing (from one fixed end to the other).")
        if s.shape != (t.size, z.size):
            raise FieldError(f"`s` must have shape (len(t), len(z)) = {(t.size, z.size)}; got {s.shape}.")
        if self.mask is None:
            mask = np.isfinite(s)
        else:
            mask = np.asarray(self.mask)
            if mask.shape != s.shape:
                raise FieldError(f"`mask` must have the shape of `s` {s.shape}; got {mask.shape}.")
            if mask.dtype != bool:
                raise FieldError(f"`mask` must be boolean; got dtype {mask.dtype}.")
            if not np.all(np.isfinite(s[mask])):
                raise FieldError("`s` has NaN or infinite values where `mask` is True; mask them out.")
        s = np.where(mask, s, np.nan)
        if not isinstance(self.meta, Mapping):
            raise FieldError(f"`meta` must be a mapping (dict); got {type(self.meta).__name__}.")
        meta = dict(self.meta)
        fps = meta.get("fps")
        if fps is not None:
            if isinstance(fps, bool) or not isinstance(fps, (int, float, np.integer, np.floating)):
                raise FieldError(f"`meta['fps']` must be a positive number or None; got {fps!r}.")
            if not (np.isfinite(fps) and float(fps) > 0):
                raise FieldError(f"`meta['fps']` must be a positive number or None; got {fps!r}.")
        meta["fps"] = None if fps is None else float(fps)
        meta.setdefault("source", "unknown")
        meta.setdefault("provenance", {})
        if not isinstance(meta["provenance"], Mapping):
            raise FieldError(f"`meta['provenance']` must be a mapping; got {type(meta['provenance']).__name__}.")
        meta["units"] = dict(_UNITS)
        try:
            # A JSON round trip deep-copies the metadata (no aliasing of the caller's nested dicts) and makes
            # it exactly what save/load will give back (tuples become lists, numpy scalars plain numbers).
            meta = json.loads(json.dumps(meta, default=_json_default))
        except (TypeError, ValueError) as exc:
            raise FieldError(f"`meta` must be JSON-serialisable: {exc}.") from None
        span = _check_span(self.span, z)
        object.__setattr__(self, "t", _readonly(t))
        object.__setattr__(self, "z", _readonly(z))
        object.__setattr__(self, "s", _readonly(s))
        object.__setattr__(self, "mask", _readonly(mask))
        object.__setattr__(self, "meta", meta)
        object.__setattr__(self, "span", span)

    # ------------------------------------------------------------------ properties
    @property
    def n_frames(self) -> int:
        """Number of frames T."""
        return int(self.t.size)

    @property
    def n_points(self) -> int:
        """Number of positions N along the obstacle."""
        return int(self.z.size)

    @property
    def fps(self) -> float | None:
        """Frame rate [1/s] from the metadata, or None when not known."""
        return self.meta.get("fps")

    @property
    def length(self) -> float:
        """Observed extent ``z[-1] - z[0]`` [m], between the first and last position (not the fixed ends:
        see :attr:`span_length`)."""
        return float(self.z[-1] - self.z[0])

    @property
    def span_length(self) -> float:
        """Length between the fixed ends, ``span[1] - span[0]`` [m]: the obstacle's length for the physics."""
        return float(self.span[1] - self.span[0])

    @property
    def observes_ends(self) -> bool:
        """Whether the first and last positions are the fixed ends (``span == (z[0], z[-1])``)."""
        return self.span == (float(self.z[0]), float(self.z[-1]))

    @property
    def duration(self) -> float:
        """Time between the first and last frame [s]."""
        return float(self.t[-1] - self.t[0])

    @property
    def frame_numbers(self) -> np.ndarray:
        """Frame numbers in the source's own numbering (``meta['provenance']['frames']``, else 0..T-1)."""
        frames = self.meta.get("provenance", {}).get("frames")
        if frames is not None and len(frames) == self.n_frames:
            return np.asarray(frames, dtype=int)
        return np.arange(self.n_frames)

    @property
    def pinned(self) -> np.ndarray:
        """Positions whose every valid value is exactly 0 (bool, (N,)): fixed ends put in by construction.

        The deflection is measured from the chord through the ends (``import_points`` with
        ``ends="recording"`` or ``"frame"``), or a field of an older format holds the clamps as columns:
        such a column is a boundary condition, not a measurement, and a model of the noise should not be
        fitted to it. Never-observed positions and a field that is zero everywhere give False.
        """
        seen = self.mask.any(axis=0)
        pinned = np.all(np.where(self.mask, self.s == 0.0, True), axis=0) & seen
        return pinned if not pinned[seen].all() else np.zeros_like(pinned)

    def without_pinned(self) -> DeflectionField:
        """This field with its :attr:`pinned` positions masked (itself if there are none).

        What a noise model is fitted to: GP-dPHS's field GP and the MPC demo's denoised truth.
        """
        pinned = self.pinned
        return self.replace(mask=self.mask & ~pinned[None, :]) if pinned.any() else self

    def with_fixed_ends(self) -> DeflectionField:
        """This field with a column of zeros at each fixed end it has no column for (itself if it has both).

        The ends' zeros are valid in every frame with a valid entry. What a fit that should know the
        boundary condition reads (the field GP of an initial state, which would otherwise extrapolate to
        the ends): a field whose end positions are the fixed ends carries the same information.
        """
        lo, hi = self.span
        add_lo, add_hi = lo < float(self.z[0]), hi > float(self.z[-1])
        if not (add_lo or add_hi):
            return self
        seen = self.mask.any(axis=1, keepdims=True)
        zeros = np.where(seen, 0.0, np.nan)
        z, s, mask = [self.z], [self.s], [self.mask]
        if add_lo:
            z, s, mask = [[lo], *z], [zeros, *s], [seen, *mask]
        if add_hi:
            z, s, mask = [*z, [hi]], [*s, zeros], [*mask, seen]
        return self.replace(z=np.concatenate(z), s=np.concatenate(s, axis=1), mask=np.concatenate(mask, axis=1))

    def __repr__(self) -> str:
        return (
            f"DeflectionField(frames={self.n_frames}, points={self.n_points}, fps={self.fps}, "
            f"length={self.length:.4g} m, span=({self.span[0]:.4g}, {self.span[1]:.4g}) m, masked={int((~self.mask).sum())}, source={self.meta['source']!r})"
        )

    # ------------------------------------------------------------------ derived fields
    def replace(self, **changes: Any) -> DeflectionField:
        """Return a new field with some of ``t``, ``z``, ``s``, ``mask``, ``meta``, ``span`` replaced.

        The span is kept unless replaced; new positions ``z`` must then lie within it (a
        :class:`FieldError` otherwise).
        """
        args = {"t": self.t, "z": self.z, "s": self.s, "mask": self.mask, "meta": self.meta, "span": self.span}
        unknown = set(changes) - set(args)
        if unknown:
            raise TypeError(f"replace() got unexpected fields {sorted(unknown)}.")
        args.update(changes)
        return DeflectionField(**args)

    def last_complete_frame(self) -> np.ndarray:
        """The deflection of the last frame with every position observed, shape ``(N,)`` (a copy).

        Raises
        ------
        DataError
            If no frame is complete.
        """
        ok = np.flatnonzero(self.mask.all(axis=1))
        if ok.size == 0:
            raise DataError("No complete frame observed yet; a frame with every position unmasked is needed.")
        return np.array(self.s[ok[-1]], dtype=float)

    def layout_key(self, mask: np.ndarray | None = None) -> tuple:
        """What fixes a fit's linear algebra on this field whatever its values, as a hashable key: the
        frame times relative to the first (to a nanosecond), the positions, the span and the valid
        entries (``mask``, default the field's own). Estimators that keep the factorisation of the last
        window compare keys to reuse it."""
        m = self.mask if mask is None else np.asarray(mask, dtype=bool)
        return (np.round((self.t - self.t[0]) * 1e9).astype(np.int64).tobytes(), self.z.tobytes(),
                tuple(float(v) for v in self.span), m.tobytes())

    def select_frames(self, start: int | None = None, stop: int | None = None, step: int = 1) -> DeflectionField:
        """Frames ``start:stop:step`` by position (0-based, Python slice semantics).

        Raises
        ------
        DataError
            If the selection is empty.
        """
        if step < 1:
            raise DataError(f"`step` must be >= 1; got {step}.")
        idx = np.arange(self.n_frames)[slice(start, stop, step)]
        if idx.size == 0:
            raise DataError(
                f"Frame selection {start}:{stop}:{step} is empty for a field of {self.n_frames} frames."
            )
        meta = dict(self.meta)
        prov = dict(meta.get("provenance", {}))
        prov["frames"] = self.frame_numbers[idx].tolist()
        meta["provenance"] = prov
        return self.replace(t=self.t[idx], s=self.s[idx], mask=self.mask[idx], meta=meta)

    def split(self, train_frac: float) -> tuple[DeflectionField, DeflectionField]:
        """Split into the first ``train_frac`` of the frames (train) and the rest (test).

        Raises
        ------
        DataError
            If ``train_frac`` is not in (0, 1) or either part would have fewer than 2 frames.
        """
        if not (0.0 < float(train_frac) < 1.0):
            raise DataError(f"`train_frac` must be in (0, 1); got {train_frac}.")
        n_train = int(round(train_frac * self.n_frames))
        if n_train < 2 or self.n_frames - n_train < 1:
            raise DataError(
                f"A field of {self.n_frames} frames is too short to split at {train_frac}: "
                "each part needs frames (train at least 2); use more frames."
            )
        return self.select_frames(0, n_train), self.select_frames(n_train, None)

    def resample_z(self, z_new: int | np.ndarray) -> DeflectionField:
        """Resample along z by a cubic spline per frame (not-a-knot ends: exact for cubic polynomials).

        Parameters
        ----------
        z_new : int or array_like
            Number of evenly spaced positions between the ends, or the positions themselves (within
            ``[z[0], z[-1]]``).

        Notes
        -----
        A frame is resampled from its valid entries only; a new position is masked when it lies outside
        the span of the valid entries or the frame has fewer than 2 valid entries (nothing is invented
        beyond the data).
        """
        if np.isscalar(z_new):
            n = int(z_new)  # type: ignore[arg-type]
            if n < 2:
                raise DataError(f"Need at least 2 positions to resample; got {n}.")
            zn = np.linspace(self.z[0], self.z[-1], n)
        else:
            zn = np.asarray(z_new, dtype=float)
            if zn.ndim != 1 or zn.size < 2 or np.any(np.diff(zn) <= 0):
                raise DataError("`z_new` must be a strictly increasing 1-D array of at least 2 positions.")
            tol = 1e-12 * max(1.0, abs(self.length))
            if zn[0] < self.z[0] - tol or zn[-1] > self.z[-1] + tol:
                raise DataError("`z_new` must lie within the field's span [z[0], z[-1]].")
        s_new = np.full((self.n_frames, zn.size), np.nan)
        for i in range(self.n_frames):
            m = self.mask[i]
            if m.sum() < 2:
                continue
            zi, si = self.z[m], self.s[i, m]
            if zi.size == 2:
                vals = np.interp(zn, zi, si)
            else:
                # not-a-knot, not natural: a natural spline forces s'' = 0 at the ends of the valid span,
                # which is wrong wherever that span is not the fixed ends, and errs O(h^2) there.
                vals = CubicSpline(zi, si, bc_type="not-a-knot")(zn)
            inside = (zn >= zi[0] - 1e-12) & (zn <= zi[-1] + 1e-12)
            s_new[i, inside] = vals[inside]
        return self.replace(z=zn, s=s_new, mask=np.isfinite(s_new))  # the span is kept

    # ------------------------------------------------------------------ file format
    def save(self, path: str | os.PathLike[str], *, extra_arrays: Mapping[str, np.ndarray] | None = None) -> Path:
        """Write the field to ``path`` (``.npz``) atomically and return the path.

        ``extra_arrays`` are stored beside the field's own (a forecast's ``std``, for example); readers
        of the field ignore them.
        """
        meta = dict(self.meta, schema_version=SCHEMA_VERSION)
        arrays = {"t": self.t, "z": self.z, "s": self.s, "mask": self.mask, "span": np.asarray(self.span, dtype=float),
                  "meta": np.array(json.dumps(meta))}
        clash = set(extra_arrays or {}) & set(arrays)
        if clash:
            raise FieldError(f"`extra_arrays` may not replace the field's own arrays {sorted(clash)}.")
        arrays.update(extra_arrays or {})
        return atomic_write_with(path, lambda f: np.savez_compressed(f, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> DeflectionField:
        """Read a field written by :meth:`save`.

        Raises
        ------
        FieldFileError
            If the file is missing, not an npz, lacks an array, or has an unknown schema version.

        Notes
        -----
        A file of schema version 1 has no ``span`` and is read with the default span ``(z[0], z[-1])``.
        """
        path = Path(path)
        if not path.is_file():
            raise FieldFileError(f"Field file `{path}` does not exist.")
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = {"t", "z", "s", "mask", "meta"} - set(data.files)
                if missing:
                    raise FieldFileError(f"`{path}` is not a deflection field: missing arrays {sorted(missing)}.")
                arrays = {k: data[k] for k in ("t", "z", "s", "mask")}
                span = data["span"] if "span" in data.files else None
                meta = json.loads(str(data["meta"]))
        except FieldFileError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
            raise FieldFileError(f"`{path}` is damaged or not an .npz deflection field ({exc}).") from None
        if not isinstance(meta, dict):
            raise FieldFileError(f"`{path}`: `meta` must be a JSON object.")
        version = meta.pop("schema_version", None)
        if isinstance(version, bool) or version not in _READABLE_VERSIONS:
            raise FieldFileError(
                f"`{path}` has schema_version {version!r}; this version of piml_casadi reads "
                f"{' and '.join(map(str, _READABLE_VERSIONS))}."
            )
        if version >= 2 and span is None:
            raise FieldFileError(f"`{path}` is not a deflection field: missing array ['span'] (schema_version {version}).")
        try:
            return cls(t=arrays["t"], z=arrays["z"], s=arrays["s"], mask=arrays["mask"].astype(bool), meta=meta,
                       span=None if version < 2 else span)
        except FieldError as exc:
            raise FieldFileError(f"`{path}` holds an invalid field: {exc}") from None


def nmse(
    forecast: np.ndarray | DeflectionField,
    observed: DeflectionField | np.ndarray,
    mask: np.ndarray | None = None,
) -> float:
    """Normalised mean squared error ``mean((forecast - observed)^2) / var(observed)``.

    Over the valid entries (finite observations, i.e. the field's mask, and ``mask`` when given) of the
    test frames and points, against the raw observations (the paper's protocol). ``var`` is the population
    variance over the same entries, so forecasting the observations' mean gives exactly 1.

    Raises
    ------
    DataError
        If shapes differ, no entry is valid, or the observations have zero variance.
    """
    obs = observed.s if isinstance(observed, DeflectionField) else np.asarray(observed, dtype=float)
    f = forecast.s if isinstance(forecast, DeflectionField) else np.asarray(forecast, dtype=float)
    if f.shape != obs.shape:
        raise DataError(f"forecast shape {f.shape} differs from observed shape {obs.shape}.")
    m = np.isfinite(obs)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != obs.shape or mask.dtype != bool:
            raise DataError(f"`mask` must be a boolean array of shape {obs.shape}; got {mask.dtype} {mask.shape}.")
        m = m & mask
    if not np.all(np.isfinite(f[m])):
        raise DataError("forecast has NaN or infinite values where observations are valid.")
    if not m.any():
        raise DataError("No valid entry to score: every observation is masked.")
    var = float(np.var(obs[m]))
    if var <= 0:
        raise DataError("Observed deflection has zero variance; NMSE is undefined.")
    return float(np.mean((f[m] - obs[m]) ** 2) / var)
