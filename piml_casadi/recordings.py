"""Import real recordings: tracked centreline points of a spring, as a :class:`DeflectionField`.

The tracked-points format (the paper's public data release, ``aligned_center_points.mat``) is a MATLAB
v5 file with three arrays of equal length: ``x`` (image column), ``y`` (image row, grows downward) and
``z`` (0-based frame index). A frame holds a fixed number of tracked points (100 in the release), sorted
by ``x``, with duplicates.

Geometry of the import (see :func:`import_points`)::

    end A (left)  o----------------------------------o  end B (right)      chord, length L = length_m
                   \\__ u along the chord __/                              s = deflection perpendicular
                         centreline  ~~~~                                   to the chord, positive up

By default (``ends="fit"``) the fixed ends A and B are the clamps, fitted to the motion on the line
through the tracked ends (a spring clamped outside the image); with ``ends="recording"`` they are the
median, over all frames, of each frame's extreme (first and last de-duplicated) point. The chord A-B
defines the z axis (0 at A, L at B), ``px_per_m = |B - A| / length_m`` converts pixels to metres, and each
frame's centreline is resampled at N chord-evenly spaced positions: between the tracked extremes that
every frame reaches with ``ends="fit"`` (the field's ``span`` is then ``(0, L)``, beyond its positions),
from A to B otherwise.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import scipy.io
from scipy.interpolate import PchipInterpolator
from scipy.optimize import least_squares

from ._errors import ConfigError, RecordingError
from ._validate import check_fraction, check_int, check_positive
from .field import DeflectionField

__all__ = [
    "TrackedPoints", "read_points", "import_points", "shared_data_dir", "DEFAULT_FPS", "DEFAULT_LENGTH_M",
    "FIT_COVERAGE", "SHARED_DIR_ENV",
]

#: Frame rate of the shared recordings [1/s] (Blackfly S camera at 226 fps).
DEFAULT_FPS = 226.0
#: Length of the spring between its fixed ends [m] (41.91 cm).
DEFAULT_LENGTH_M = 0.4191
#: Environment variable naming the shared folder that holds ``data/pnp-piml`` (see :func:`shared_data_dir`).
SHARED_DIR_ENV = "PIML_SHARED_DIR"
# Largest image coordinate a recording may hold [px]: a million pixels is beyond any camera's frame.
_MAX_COORDINATE_PX = 1e6

EndsMode = Literal["recording", "frame", "fit"]


def shared_data_dir() -> Path | None:
    """The folder of the shared real recordings, ``<shared>/data/pnp-piml``, if it exists.

    It holds ``rightdown.mat`` and ``leftdown.mat`` (tracked points, see :func:`import_points`) and the
    paper's reference CSVs. The data are never copied into the repository or the package; tests and
    benchmarks that need them find them here, and skip them when this returns None.

    Returns
    -------
    pathlib.Path or None
        ``<shared>/data/pnp-piml``, where ``<shared>`` is the value of the environment variable
        ``PIML_SHARED_DIR`` (:data:`SHARED_DIR_ENV`) if it is set and not empty, else the folder
        ``shared`` beside the checkout when the package is imported from a checkout (a folder holding
        ``pyproject.toml`` and this package); None if that folder does not exist, or if the variable is
        unset and the package is installed rather than imported from a checkout.
    """
    env = os.environ.get(SHARED_DIR_ENV)
    if env:
        shared = Path(env)
    else:
        checkout = Path(__file__).resolve().parents[1]
        if not (checkout / "pyproject.toml").is_file():
            return None
        shared = checkout.parent / "shared"
    data = shared / "data" / "pnp-piml"
    return data if data.is_dir() else None


@dataclass(frozen=True, eq=False)
class TrackedPoints:
    """Raw tracked points of a recording, per frame, in pixels.

    Attributes
    ----------
    source : str
        Path of the file the points were read from.
    n_frames : int
        Number of frames of the recording, ``max(z) + 1`` (frames are numbered ``0 .. n_frames - 1``).
    points : tuple of ndarray
        ``points[k]`` is a float array of shape ``(m_k, 2)`` with columns ``(x, y)`` = (image column, image
        row) of frame ``k``, in file order; non-finite entries are dropped, duplicates kept. A frame with
        no entry in the file has shape ``(0, 2)``.
    """

    source: str
    n_frames: int
    points: tuple[np.ndarray, ...]

    def usable(self, frame: int) -> np.ndarray:
        """De-duplicated points of ``frame`` sorted by column then row, shape ``(m, 2)``."""
        p = self.points[frame]
        if p.shape[0] == 0:
            return p
        return np.unique(p, axis=0)

    def repeated_frames(self) -> np.ndarray:
        """Frame numbers whose points are identical to those of the previous frame.

        The shared recordings repeat about 40% of their frames exactly (a frame the tracker did not
        update), which matters for anything that differentiates in time.
        """
        rep = [
            k for k in range(1, self.n_frames)
            if self.points[k].shape[0] > 0
            and self.points[k].shape == self.points[k - 1].shape
            and np.array_equal(self.points[k], self.points[k - 1])
        ]
        return np.asarray(rep, dtype=int)


def read_points(path: str | os.PathLike[str]) -> TrackedPoints:
    """Read a tracked-points ``.mat`` file (arrays ``x``, ``y``, ``z``).

    Parameters
    ----------
    path : path-like
        MATLAB v5 file with equal-length numeric arrays ``x`` (column), ``y`` (row), ``z`` (0-based frame).

    Returns
    -------
    TrackedPoints
        The points grouped by frame.

    Raises
    ------
    RecordingError
        If the file is missing or not a MATLAB file, lacks one of ``x``/``y``/``z``, an array is not a
        vector of real numbers, the arrays differ in length or are empty, the frame indices are not
        non-negative integers or imply more frames than the file has points, or a finite coordinate
        lies beyond 10**6 px.

    Notes
    -----
    Rows may come in any order: they are grouped by frame with a stable sort, which keeps the file
    order within a frame. Non-finite coordinates are dropped (a point the tracker lost), but a finite
    one of astronomic size can only be damage, and it would overflow the geometry downstream.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"Recording `{path}` does not exist or is not a file.")
    try:
        data = scipy.io.loadmat(str(path))
    except Exception as exc:  # scipy raises several unrelated types (ValueError, MatReadError, OSError, ...)
        raise RecordingError(f"`{path}` is not a readable MATLAB .mat file ({type(exc).__name__}: {exc}).") from None
    missing = [k for k in ("x", "y", "z") if k not in data]
    if missing:
        found = sorted(k for k in data if not k.startswith("__"))
        raise RecordingError(
            f"`{path}` is not a tracked-points recording: missing array(s) {missing} (found {found}); "
            "it needs `x` (column), `y` (row) and `z` (frame index)."
        )
    arrays = {}
    for k in ("x", "y", "z"):
        a = np.asarray(data[k])
        if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
            raise RecordingError(f"`{path}`: array `{k}` must be real numbers; got dtype {a.dtype}.")
        # MATLAB stores a vector as one row (1, n) or one column (n, 1); a matrix would be flattened into
        # points that were never tracked.
        if sum(d > 1 for d in a.shape) > 1:
            raise RecordingError(
                f"`{path}`: array `{k}` must be a vector (one row or one column); got shape {a.shape}."
            )
        arrays[k] = a.astype(float).ravel()
    sizes = {k: v.size for k, v in arrays.items()}
    if len(set(sizes.values())) != 1:
        raise RecordingError(f"`{path}`: arrays `x`, `y`, `z` must have equal length; got {sizes}.")
    n_rows = sizes["z"]
    if n_rows == 0:
        raise RecordingError(f"`{path}`: the recording is empty (no tracked points).")
    fz = arrays["z"]
    if not np.all(np.isfinite(fz)) or np.any(fz < 0) or np.any(fz != np.round(fz)):
        raise RecordingError(f"`{path}`: `z` must hold non-negative integer frame indices.")
    # Every frame up to the largest index gets an entry, so the largest index sets what is allocated;
    # bounding it by the number of points keeps that proportional to the file.
    if fz.max() >= n_rows:
        raise RecordingError(
            f"`{path}`: frame index `z` goes up to {fz.max():.0f}, which makes {fz.max() + 1:.0f} frames from only "
            f"{n_rows} tracked points; the frame indices are damaged, re-export the recording."
        )
    for k in ("x", "y"):
        c = arrays[k]
        if np.any(np.abs(c[np.isfinite(c)]) > _MAX_COORDINATE_PX):
            raise RecordingError(
                f"`{path}`: array `{k}` holds a coordinate beyond {_MAX_COORDINATE_PX:.0e} px, outside any image; "
                "the points are damaged, re-export the recording."
            )
    xy = np.column_stack([arrays["x"], arrays["y"]])
    fz = fz.astype(np.int64)
    n_frames = int(fz.max()) + 1
    order = np.argsort(fz, kind="stable")  # keeps the file order within a frame
    bounds = np.searchsorted(fz[order], np.arange(n_frames + 1))
    points = []
    for k in range(n_frames):
        p = xy[order[bounds[k] : bounds[k + 1]]]
        p = p[np.all(np.isfinite(p), axis=1)]
        p.setflags(write=False)
        points.append(p)
    return TrackedPoints(source=str(path), n_frames=n_frames, points=tuple(points))


# Largest field an import builds (frames x points): 2**27 float64 values are 1 GiB, far above any
# recording (the shared ones give about 1200 x 100) and below what the machine holds.
_MAX_FIELD_ENTRIES = 2**27


def _check_options(n_points: int, fps: float, length_m: float, min_points: int, max_gap: float, ends: str) -> None:
    check_int(n_points, "n_points", minimum=3, reason="(both ends and one inside)")
    check_positive(fps, "fps", unit="frames per second")
    check_positive(length_m, "length_m", unit="metres")
    if min_points < 2:
        raise ConfigError(f"`min_points` must be >= 2; got {min_points!r}.")
    check_fraction(max_gap, "max_gap", closed="high")
    if ends not in ("recording", "frame", "fit"):
        raise ConfigError(f"`ends` must be 'recording', 'frame' or 'fit'; got {ends!r}.")


def _frame_range(frames: tuple[int | None, int | None] | None, n_frames: int) -> tuple[int, int]:
    try:
        a, b = (None, None) if frames is None else frames
    except (TypeError, ValueError):
        raise ConfigError(f"`frames` must be a pair (A, B) of frame numbers or None; got {frames!r}.") from None
    for v in (a, b):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer))):
            raise ConfigError(f"`frames` must hold integers or None; got {frames!r}.")
    a = 0 if a is None else int(a)
    b = n_frames if b is None else int(b)
    if a < 0 or b > n_frames or b <= a:
        raise ConfigError(
            f"Frame range {a}:{b} is outside the recording, which has frames 0..{n_frames - 1}; "
            f"give A:B with 0 <= A < B <= {n_frames}."
        )
    return a, b


def _recording_ends(rec: TrackedPoints, min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Median over frames of each frame's first and last de-duplicated point (the fixed ends)."""
    firsts, lasts = [], []
    for k in range(rec.n_frames):
        p = rec.usable(k)
        if p.shape[0] >= min_points:
            firsts.append(p[0])
            lasts.append(p[-1])
    if not firsts:
        raise RecordingError(
            f"`{rec.source}`: no frame has {min_points} or more distinct points; cannot locate the ends."
        )
    return np.median(np.asarray(firsts), axis=0), np.median(np.asarray(lasts), axis=0)


def _fitted_clamps(
    rec: TrackedPoints, a: np.ndarray, b: np.ndarray, frames: range, min_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Clamp positions on the chord line through ``a`` and ``b``, fitted to the motion's first mode.

    The tracked end points need not be the clamps (a spring clamped outside the image ends at the image
    border). Over the given frames the deflection ``v(u)`` along the chord is sampled inside the visible
    span; its first principal spatial mode is fitted by ``A sin(pi (u - u_a) / (u_b - u_a))``, the
    fundamental of a string fixed at ``u_a`` and ``u_b``, which are returned as image points.
    """
    chord = b - a
    length_px = float(np.hypot(*chord))
    e = chord / length_px
    up = np.array([e[1], -e[0]])
    grid = np.linspace(0.05, 0.95, 60) * length_px
    rows = []
    for k in frames:
        p = rec.usable(int(k))
        if p.shape[0] < min_points:
            continue
        u, v = (p - a) @ e, (p - a) @ up
        u, idx = np.unique(u, return_index=True)
        if u.size >= min_points:
            rows.append(np.interp(grid, u, v[idx]))
    if len(rows) < 3:
        raise RecordingError(f"`{rec.source}`: too few usable frames to fit the clamp positions.")
    V = np.asarray(rows)
    mode = np.linalg.svd(V - V.mean(axis=0), full_matrices=False)[2][0]
    mode = mode * np.sign(mode[np.argmax(np.abs(mode))])

    def resid(th: np.ndarray) -> np.ndarray:
        return th[2] * np.sin(np.pi * (grid - th[0]) / (th[1] - th[0])) - mode

    th = least_squares(resid, [0.0, length_px, float(np.abs(mode).max())]).x
    u_a, u_b = float(th[0]), float(th[1])
    if not (u_a < grid[0] and u_b > grid[-1]):
        raise RecordingError(
            f"`{rec.source}`: the fitted clamps ({u_a:.0f}, {u_b:.0f} px along the chord) do not enclose the "
            "tracked points; use `ends='recording'`."
        )
    return a + u_a * e, a + u_b * e


def _chord_coordinates(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chord coordinate ``u`` [px] and upward deflection ``v`` [px] of the points ``p`` on the chord ``a``-``b``."""
    chord = b - a
    e = chord / float(np.hypot(*chord))
    up = np.array([e[1], -e[0]])  # perpendicular with a negative row component: up in the image
    rel = p - a
    return rel @ e, rel @ up


def _observed_extent(rec: TrackedPoints, a: np.ndarray, b: np.ndarray, frames: np.ndarray, min_points: int,
                     coverage: float) -> tuple[float, float]:
    """Chord interval [px] that the tracked points of at least ``coverage`` of the usable ``frames`` cover.

    Per frame with ``min_points`` or more distinct points, its points cover ``[min u, max u]``; the
    interval returned is ``[q(min u), q'(max u)]`` with ``q`` the ``coverage`` quantile of the first ends
    and ``q'`` the ``1 - coverage`` quantile of the last ones, so each of its two ends lies inside the
    points of at least that share of the frames.
    """
    lo, hi = [], []
    for k in frames:
        p = rec.usable(int(k))
        if p.shape[0] < min_points:
            continue
        u, _ = _chord_coordinates(p, a, b)
        lo.append(u.min())
        hi.append(u.max())
    if not lo:
        raise RecordingError(f"`{rec.source}`: no selected frame has {min_points} or more distinct points.")
    u_lo, u_hi = float(np.quantile(lo, coverage)), float(np.quantile(hi, 1.0 - coverage))
    if not u_hi > u_lo:
        raise RecordingError(
            f"`{rec.source}`: the tracked points of the selected frames share no common stretch of the chord; "
            "select more frames or use `ends='recording'`."
        )
    return u_lo, u_hi


def _resample_frame(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, u_nodes: np.ndarray, min_points: int, max_gap_px: float,
    *, fixed_ends: bool = True,
) -> np.ndarray:
    """Deflection [px, positive up] at the chord positions ``u_nodes`` [px], NaN where not observed.

    With ``fixed_ends`` the end nodes are the fixed ends: 0 by definition; otherwise every node is a
    measured one. A measured node is NaN when it lies outside the span of the frame's points or inside
    a gap between consecutive points wider than ``max_gap_px``.
    """
    out = np.full(u_nodes.size, np.nan)
    if p.shape[0] < min_points:
        return out
    u, v = _chord_coordinates(p, a, b)
    # Several points can share a chord coordinate (a vertical run of pixels): average them so that the
    # centreline is a function of u.
    u_unique, inverse = np.unique(u, return_inverse=True)
    v_mean = np.bincount(inverse, weights=v) / np.bincount(inverse)
    if u_unique.size < min_points:
        return out
    inner = u_nodes[1:-1] if fixed_ends else u_nodes
    if u_unique.size >= 3:
        vals = PchipInterpolator(u_unique, v_mean, extrapolate=False)(inner)
    else:  # two distinct points (min_points == 2): a straight segment
        vals = np.interp(inner, u_unique, v_mean, left=np.nan, right=np.nan)
    j = np.searchsorted(u_unique, inner)
    j = np.clip(j, 1, u_unique.size - 1)
    gap = u_unique[j] - u_unique[j - 1]
    vals[gap > max_gap_px] = np.nan
    if not fixed_ends:
        return vals
    out[1:-1] = vals
    out[0] = out[-1] = 0.0
    return out


#: Share of the usable frames whose tracked points cover the observed positions of ``ends="fit"``: all of
#: them, so that every usable frame is complete (the nominal LSTM and its monitor read complete frames
#: only). On the shared recordings the tails of the frames' extents are short: over 200-frame windows the
#: interval all frames cover is within 2 mm of the one 95 % of them cover.
FIT_COVERAGE = 1.0


def import_points(
    path: str | os.PathLike[str],
    *,
    frames: tuple[int | None, int | None] | None = None,
    n_points: int = 20,
    fps: float = DEFAULT_FPS,
    length_m: float = DEFAULT_LENGTH_M,
    ends: EndsMode = "fit",
    min_points: int = 5,
    max_gap: float = 0.25,
    mask_repeated: bool = False,
) -> DeflectionField:
    """Import a tracked-points recording as a deflection field.

    Parameters
    ----------
    path : path-like
        Tracked-points ``.mat`` file (see :func:`read_points`).
    frames : (A, B), optional
        Half-open frame range ``[A, B)`` in the recording's own numbering; either side may be None.
        Default: all frames. The paper's window of ``rightdown`` is ``(102, 301)``.
    n_points : int, default 20
        Number N of positions, evenly spaced along the chord. With ``ends="recording"`` or ``"frame"``
        from one end (z = 0) to the other (z = ``length_m``), both ends included; with ``ends="fit"``
        over the part of the chord the tracked points cover (see ``ends``).
    fps : float, default 226.0
        Frame rate [1/s]; frame k is at time ``t = k / fps`` (the recording's own clock).
    length_m : float, default 0.4191
        Length between the fixed ends [m]; sets the pixel scale ``px_per_m = |B - A| / length_m``.
    ends : {"fit", "recording", "frame"}, default "fit"
        Where the fixed ends are. ``"fit"``: the clamps on the line through the recording's ends (see
        ``"recording"``), placed where the fundamental mode fitted to the selected frames' motion vanishes
        (for an obstacle clamped outside the image); ``length_m`` is the clamp-to-clamp length, z is
        measured from the first clamp and the field's ``span`` is ``(0, length_m)``. Its N positions are
        observed ones only, evenly spaced from the first to the last chord position that the tracked points
        of every usable selected frame reach (:data:`FIT_COVERAGE`), so that each frame with at least
        ``min_points`` distinct points observes every position; there is no column for the clamps.
        ``"recording"``: one pair for the whole recording, the median over all its frames of each frame's
        first and last de-duplicated point (robust to the tracker's end points, which wander by 10 to
        30 px and jump by up to 80 px when the spring leaves the image edge); the end positions are these
        fixed ends, held at 0. ``"frame"``: each frame's own extreme points (the chord then tilts with the
        motion), the end positions likewise held at 0.
    min_points : int, default 5
        A frame with fewer distinct usable points is masked entirely.
    max_gap : float, default 0.25
        An inner position that falls in a gap between consecutive tracked points wider than this
        fraction of the length is masked (not interpolated across).
    mask_repeated : bool, default False
        Mask frames whose points repeat the previous frame's exactly (the tracker did not update them).

    Returns
    -------
    DeflectionField
        ``t`` [s], ``z`` [m], ``s`` [m] positive up, the mask and the ``span`` (the fixed ends in the
        coordinates of ``z``). With ``ends="recording"`` or ``"frame"`` the span is ``(0, length_m)`` =
        ``(z[0], z[-1])`` and the end positions hold 0 in every frame that is not masked; with
        ``ends="fit"`` the span is ``(0, length_m)`` and ``z`` lies strictly inside it.
        ``meta['provenance']`` records the source file and its SHA-256, the frame numbers, the ends in
        pixels, ``px_per_m``, the observed chord interval (``"observed_m"``, ``ends="fit"`` only), and the
        repeated frames.

    Raises
    ------
    RecordingError
        If the file cannot be read as a tracked-points recording (see :func:`read_points`).
    ConfigError
        If ``frames`` lies outside the recording or an option is out of range.

    Notes
    -----
    Per frame: drop non-finite points, de-duplicate, project the points on the chord (coordinate ``u``)
    and its upward normal (deflection ``v``; image rows grow downward, so up is towards smaller rows),
    average points that share a ``u``, and resample ``v(u)`` at the N chord positions with a monotone
    cubic (PCHIP) interpolant, which follows the tracked points without overshoot. Nothing is
    extrapolated: positions outside the span of a frame's points are masked.
    """
    _check_options(n_points, float(fps), float(length_m), int(min_points), float(max_gap), ends)
    rec = read_points(path)
    first, stop = _frame_range(frames, rec.n_frames)
    if ends in ("recording", "fit"):
        a_rec, b_rec = _recording_ends(rec, int(min_points))
        if not np.hypot(*(b_rec - a_rec)) > 0:
            raise RecordingError(f"`{rec.source}`: the two ends coincide; the chord has zero length.")
        if ends == "fit":
            a_rec, b_rec = _fitted_clamps(rec, a_rec, b_rec, range(first, stop), int(min_points))
        px_per_m = float(np.hypot(*(b_rec - a_rec))) / float(length_m)
    repeated = rec.repeated_frames()
    repeated_in = repeated[(repeated >= first) & (repeated < stop)]
    rep_set = set(repeated_in.tolist()) if mask_repeated else set()
    frame_numbers = np.arange(first, stop)
    if frame_numbers.size * int(n_points) > _MAX_FIELD_ENTRIES:
        raise ConfigError(
            f"`n_points` {n_points} over {frame_numbers.size} frames would make a field of "
            f"{frame_numbers.size * int(n_points):.3g} values (more than {_MAX_FIELD_ENTRIES:.3g}); import fewer "
            f"points or a shorter frame range."
        )
    if ends == "fit":
        u_lo, u_hi = _observed_extent(rec, a_rec, b_rec, frame_numbers, int(min_points), FIT_COVERAGE)
        # A hair inside, so that the round trip through metres cannot put an end node past a frame's points.
        pad = 1e-9 * (u_hi - u_lo)
        z = np.linspace(u_lo + pad, u_hi - pad, int(n_points)) / px_per_m
    else:
        z = np.linspace(0.0, float(length_m), int(n_points))
    s = np.full((frame_numbers.size, z.size), np.nan)
    scales = []
    for i, k in enumerate(frame_numbers):
        if k in rep_set:
            continue
        p = rec.usable(int(k))
        if ends == "frame":
            if p.shape[0] < min_points:
                continue
            a, b = p[0], p[-1]
            length_px = float(np.hypot(*(b - a)))
            if length_px <= 0:
                continue
            scale = length_px / float(length_m)
            scales.append(scale)
        else:
            a, b, scale = a_rec, b_rec, px_per_m
        s[i] = _resample_frame(p, a, b, z * scale, int(min_points), float(max_gap) * float(length_m) * scale,
                               fixed_ends=ends != "fit") / scale
    mask = np.isfinite(s)
    provenance = {
        "kind": "tracked-points",
        "file": Path(rec.source).name,
        "path": str(Path(rec.source).resolve()),
        "sha256": hashlib.sha256(Path(rec.source).read_bytes()).hexdigest(),
        "frames": frame_numbers.tolist(),
        "recording_frames": rec.n_frames,
        "ends": ends,
        "length_m": float(length_m),
        "interpolation": "pchip",
        "min_points": int(min_points),
        "max_gap": float(max_gap),
        "mask_repeated": bool(mask_repeated),
        "repeated_frames": repeated_in.tolist(),
    }
    if ends in ("recording", "fit"):
        provenance["ends_px"] = [a_rec.tolist(), b_rec.tolist()]
        provenance["px_per_m"] = px_per_m
    else:
        provenance["ends_px"] = None
        provenance["px_per_m"] = float(np.median(scales)) if scales else None
    if ends == "fit":
        provenance["observed_m"] = [float(z[0]), float(z[-1])]
        provenance["coverage"] = FIT_COVERAGE
    meta = {"fps": float(fps), "source": f"recording:{Path(rec.source).name}", "provenance": provenance}
    return DeflectionField(t=frame_numbers / float(fps), z=z, s=s, mask=mask, meta=meta, span=(0.0, float(length_m)))
