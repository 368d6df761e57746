"""Sub-pixel centreline of a band seen in an image, measured across a chord.

Coordinates: image ``(x, y)`` with x to the right and y down, pixel centres at integers. A chord from
end 1 to end 2 defines ``u`` (distance along the chord from end 1, pixels) and ``v`` (distance from the
chord, pixels, positive to the left of the direction end 1 -> end 2 as seen on screen: "up" for a chord
running left to right).

The tracker's measurement (:func:`measure_scanlines`) gathers, with a nearest-pixel ``cv2.remap``, a
strip of ``2K + 1`` whole pixels along each image column (row, for a chord closer to vertical) around a
prior curve (the previous frame's centreline). In each column the centroid of a soft colour score is
the band's centre: the coil is a projected helix seen side on, so its band is symmetric about the
centreline. The centres are then expressed in chord coordinates, and per sample position along the
chord a weighted local quadratic fit over the columns within one diameter (:func:`fit_samples`)
averages out the coil's stripes without the bias a plain average has on a curved band.
:func:`measure_columns` does the same across the chord itself (bilinear sampling), for locating the
ends. For an open-pitch coil the column centroids follow the wire, which zig-zags about the axis with
the turn spacing; :func:`fit_samples` then fits the axis through the zig-zag (harmonics of the spacing)
over two turns. The fixed ends are found from the same columns (:mod:`._ends`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .._errors import DataError
from ._segment import ColourRange

__all__ = [
    "Chord",
    "ColumnProfile",
    "measure_columns",
    "measure_scanlines",
    "fit_samples",
    "coarse_mask",
    "mask_centres",
    "coarse_curve",
    "extent_within",
    "strip_maps",
]


@dataclass(frozen=True)
class Chord:
    """The straight line between the two fixed ends (image coordinates, pixels)."""

    p1: np.ndarray
    p2: np.ndarray

    def __post_init__(self) -> None:
        p1 = np.asarray(self.p1, dtype=float).reshape(2)
        p2 = np.asarray(self.p2, dtype=float).reshape(2)
        if not (np.all(np.isfinite(p1)) and np.all(np.isfinite(p2))) or np.hypot(*(p2 - p1)) < 4.0:
            raise DataError(f"The ends {p1.tolist()} and {p2.tolist()} must be finite and at least 4 pixels apart.")
        object.__setattr__(self, "p1", p1)
        object.__setattr__(self, "p2", p2)

    @property
    def length(self) -> float:
        """Distance between the ends [px]."""
        return float(np.hypot(*(self.p2 - self.p1)))

    @property
    def eu(self) -> np.ndarray:
        """Unit vector from end 1 to end 2."""
        return (self.p2 - self.p1) / self.length

    @property
    def ev(self) -> np.ndarray:
        """Unit normal, 90 degrees counter-clockwise on screen from ``eu`` (up for a left-to-right chord)."""
        eu = self.eu
        return np.array([eu[1], -eu[0]])

    def to_image(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Image points ``(..., 2)`` of chord coordinates ``u, v``."""
        u = np.asarray(u, dtype=float)[..., None]
        v = np.asarray(v, dtype=float)[..., None]
        return self.p1 + u * self.eu + v * self.ev

    def to_chord(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Chord coordinates ``(u, v)`` of image points ``xy`` of shape ``(..., 2)``."""
        d = np.asarray(xy, dtype=float) - self.p1
        return d @ self.eu, d @ self.ev


@dataclass(frozen=True)
class ColumnProfile:
    """Per-column result of :func:`measure_columns` (one column per pixel along the chord).

    Attributes
    ----------
    u : ndarray (n,)
        Column positions along the chord [px].
    v : ndarray (n,)
        Centroid across the chord [px] (NaN where the column holds no score).
    mass : ndarray (n,)
        Sum of the score across the column divided by 255: the band's visible extent [px].
    """

    u: np.ndarray
    v: np.ndarray
    mass: np.ndarray


def strip_maps(chord: Chord, u: np.ndarray, base: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(-half, half + 1, dtype=np.float32)[:, None]
    vv = base.astype(np.float32)[None, :] + k
    eu, ev = chord.eu.astype(np.float32), chord.ev.astype(np.float32)
    ux = (np.float32(chord.p1[0]) + u.astype(np.float32) * eu[0])[None, :]
    uy = (np.float32(chord.p1[1]) + u.astype(np.float32) * eu[1])[None, :]
    return ux + vv * ev[0], uy + vv * ev[1]


def measure_columns(
    frame: np.ndarray,
    chord: Chord,
    u: np.ndarray,
    v_prior: np.ndarray,
    half: int,
    colour: ColourRange,
    *,
    band_half: np.ndarray | None = None,
    blur: bool = True,
) -> ColumnProfile:
    """Centroid of the colour score across the chord in each column of a strip around ``v_prior``.

    Parameters
    ----------
    frame : ndarray (H, W, 3) uint8
        BGR image.
    chord : Chord
        The chord.
    u : ndarray (n,)
        Column positions along the chord [px].
    v_prior : ndarray (n,)
        Centre of the strip in each column [px] (the expected centreline).
    half : int
        Half height of the strip [px]: the band must lie within ``v_prior +- half``.
    colour : ColourRange
        What counts as the obstacle's colour.
    band_half : ndarray (n,), optional
        Half extent of the band across the chord [px]. When given, a second pass keeps only the score
        within ``band_half + 2`` of each column's first centroid, which drops other objects of the same
        colour that entered the strip.
    blur : bool
        Smooth each column of the strip with a 3-tap Gaussian across the chord before scoring (reduces
        the sensor noise; symmetric, so it does not move a centroid; never across columns, whose rows
        are offset from each other).

    Returns
    -------
    ColumnProfile
    """
    base = np.rint(v_prior).astype(np.int32)
    mx, my = strip_maps(chord, u, base, half)
    strip = cv2.remap(frame, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    if blur:
        strip = cv2.GaussianBlur(strip, (1, 3), 0)
    w = colour.score(strip).astype(np.float32)
    k = np.arange(-half, half + 1, dtype=np.float32)
    m0 = w.sum(axis=0)
    m1 = k @ w
    with np.errstate(invalid="ignore", divide="ignore"):
        c = m1 / m0
    if band_half is not None:
        keep = np.abs(k[:, None] - np.nan_to_num(c)[None, :]) <= (band_half + 2.0)[None, :]
        w = w * keep
        m0 = w.sum(axis=0)
        m1 = k @ w
        with np.errstate(invalid="ignore", divide="ignore"):
            c = m1 / m0
    c = np.where(m0 > 0, c, np.nan)
    return ColumnProfile(u=u, v=base + c.astype(float), mass=m0.astype(float) / 255.0)


def measure_scanlines(
    frame: np.ndarray,
    scan: np.ndarray,
    prior: np.ndarray,
    half: int,
    colour: ColourRange,
    *,
    vertical: bool,
    band_half: np.ndarray | None = None,
    blur: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Centroid of the colour score along image columns (or rows) in a strip around ``prior``.

    The fast path of the tracker: the strip is gathered with nearest-pixel ``cv2.remap`` from whole
    pixels (no interpolation), one image column per integer ``scan`` position (image rows when
    ``vertical``, for a chord closer to vertical than to horizontal).

    Parameters
    ----------
    frame : ndarray (H, W, 3) uint8
    scan : ndarray of int (n,)
        Image columns (rows when ``vertical``) to measure.
    prior : ndarray (n,)
        Expected centre, an image row (column when ``vertical``) per scan line.
    half : int
        Half height of the strip [px].
    colour : ColourRange
    vertical : bool
        Scan image rows instead of columns.
    band_half : ndarray (n,), optional
        Half extent of the band along each scan line; enables the second pass that keeps only the score
        within ``band_half + 2`` of the first centroid.
    blur : bool
        3-tap Gaussian along each scan line before scoring.

    Returns
    -------
    centre : ndarray (n,)
        Centroid (image row, or column when ``vertical``), NaN where the scan line holds no score.
    mass : ndarray (n,)
        Score sum / 255: the band's extent along the scan line [px].
    """
    base = np.rint(prior).astype(np.float32)
    kf = np.arange(-half, half + 1, dtype=np.float32)
    across = base[None, :] + kf[:, None]
    along = _along_map(scan, half)
    if vertical:
        strip = cv2.remap(frame, across, along, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    else:
        strip = cv2.remap(frame, along, across, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    if blur:
        strip = cv2.GaussianBlur(strip, (1, 3), 0)
    w = colour.score(strip).astype(np.float32)
    m0, m1, m2 = _moment_rows(kf) @ w
    with np.errstate(invalid="ignore", divide="ignore"):
        c = m1 / m0
        var = m2 / m0 - c * c
    if band_half is not None:
        # Score beyond the band (another object of the colour in the strip) shows as a spread larger
        # than a uniform band's (extent^2 / 12, plus the soft edges); only those lines get a second pass.
        ext = m0 / 255.0
        bad = np.nonzero(np.nan_to_num(var) > ext * ext / 12.0 * 1.3 + 1.0)[0]
        if bad.size:
            wb = w[:, bad]
            keep = np.abs(kf[:, None] - c[bad][None, :]) <= (band_half[bad] + 2.0)[None, :]
            wb = wb * keep
            m0b = wb.sum(axis=0)
            with np.errstate(invalid="ignore", divide="ignore"):
                c[bad] = (kf @ wb) / m0b
            m0[bad] = m0b
    c = np.where(m0 > 0, c, np.nan)
    return base + c.astype(float), m0.astype(float) / 255.0


_ALONG_CACHE: dict[tuple[int, int, int, int], np.ndarray] = {}


def _moment_rows(kf: np.ndarray) -> np.ndarray:
    """Rows (1, k, k^2): one matrix product gives a strip's zeroth, first and second moments."""
    return np.stack([np.ones_like(kf), kf, kf * kf])


def _along_map(scan: np.ndarray, half: int) -> np.ndarray:
    """The constant coordinate of each scan line, repeated over the strip's rows (cached, read-only)."""
    key = (int(scan[0]), int(scan[-1]), int(scan.size), int(half))
    m = _ALONG_CACHE.get(key)
    if m is None:
        if len(_ALONG_CACHE) > 64:
            _ALONG_CACHE.clear()
        m = np.ascontiguousarray(np.broadcast_to(scan.astype(np.float32)[None, :], (2 * half + 1, scan.size)))
        m.setflags(write=False)
        _ALONG_CACHE[key] = m
    return m


def fit_samples(
    u: np.ndarray,
    v: np.ndarray,
    weight: np.ndarray,
    valid: np.ndarray,
    u_samples: np.ndarray,
    window: float,
    *,
    min_valid_fraction: float = 0.8,
    u_range: tuple[float, float] | None = None,
    period: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Centreline at ``u_samples`` from per-column centroids by a weighted local quadratic fit.

    Each sample uses the columns with ``|u - c| <= window / 2`` around a centre ``c`` that equals the
    sample's position, shifted inwards near the ends of ``u_range`` (default: the span of ``u``) so that
    the window stays inside. A sample is valid only when at least ``min_valid_fraction`` of the columns
    in its window are valid and there are valid columns on both sides of it (for a shifted window at
    an end: anywhere in it), so nothing is extrapolated across a gap; or, next to a gap, when the band
    is seen at the sample (at least half of the columns within a quarter window are valid) and half of
    its window is valid: the fit is then one-sided, from the side that is seen.

    With ``period`` (an open coil's turn spacing along the chord), the centroids zig-zag about the
    axis: the fit adds the first three harmonics of the period (the wire's thickness and the axis's
    slope make the zig-zag of the centroids differ from a sinusoid) and the intercept of the polynomial
    is the axis. A window of two periods is expected. A sample is then valid where the obstacle is seen
    at it and at least ``min_valid_fraction`` of its window is: next to an occluder the fit is
    one-sided, over the turns that are visible.

    Parameters
    ----------
    u, v : ndarray (n,)
        Column positions along the chord (increasing) and centroids across it [px].
    weight : ndarray (n,)
        Weight of each column (its score mass).
    valid : ndarray of bool (n,)
    u_samples : ndarray (m,)
        Where to evaluate the centreline [px].
    window : float
        Width of each fit's window along the chord [px].
    min_valid_fraction : float
        Valid columns a window needs.
    u_range : (float, float), optional
        Where the windows may lie (default: the span of ``u``).
    period : float, optional
        Turn spacing of an open coil along the chord [px]: fit the axis through the zig-zag.

    Returns
    -------
    v_samples : ndarray (m,)
        Centreline across the chord [px] (NaN where not valid).
    valid_samples : ndarray of bool (m,)
    """
    n = u.size
    lo_u, hi_u = (float(u[0]), float(u[-1])) if u_range is None else u_range
    hw = 0.5 * float(window)
    centre = np.clip(u_samples, lo_u + hw, hi_u - hw)
    uu = np.maximum.accumulate(u)
    i0 = np.searchsorted(uu, centre - hw, side="left")
    i1 = np.searchsorted(uu, centre + hw, side="right")
    width = int(max(1, np.max(i1 - i0)))
    idx = i0[:, None] + np.arange(width)[None, :]
    inwin = idx < i1[:, None]
    idx = np.minimum(idx, n - 1)
    d = (u[idx] - u_samples[:, None]) / max(hw, 1.0)
    ok = valid[idx] & inwin
    wgt = np.where(ok, weight[idx], 0.0)
    vv = np.where(ok, v[idx], 0.0)
    count = np.maximum(inwin.sum(axis=1), 1)
    frac = ok.sum(axis=1) / count
    cols = [np.ones_like(d), d, d * d]
    du = u[idx] - u_samples[:, None]
    # Seen: at least half of the columns within a quarter window of the sample are valid.
    near = inwin & (np.abs(du) <= 0.25 * window)
    seen = (ok & near).sum(axis=1) >= 0.5 * np.maximum(near.sum(axis=1), 1)
    if period is None:
        shifted = np.abs(centre - u_samples) > 1e-9
        left = (ok & (d <= 0)).any(axis=1) | shifted
        right = (ok & (d >= 0)).any(axis=1) | shifted
        good = (frac >= min_valid_fraction) & left & right & (ok.sum(axis=1) >= 3)
        # Next to a gap (an occluder's edge) a sample the band is seen at is fitted from one side.
        good |= seen & (frac >= 0.5) & (ok.sum(axis=1) >= 3)
    else:
        good = (frac >= min_valid_fraction) & seen & (ok.sum(axis=1) >= 10)
        phase = (2.0 * np.pi / period) * du
        cols += [f(h * phase) for h in (1.0, 2.0, 3.0) for f in (np.sin, np.cos)]
    # Weighted least squares of v on (1, d, d^2[, harmonics]); the intercept is the value at the sample.
    X = np.stack(cols, axis=-1)
    WX = (wgt[..., None] * X).transpose(0, 2, 1)
    A = WX @ X
    b = (WX @ vv[..., None])[..., 0]
    out = np.full(u_samples.size, np.nan)
    if good.any():
        Ag = A[good] + 1e-9 * np.eye(X.shape[-1])[None]
        sol = np.linalg.solve(Ag, b[good][..., None])[..., 0]
        out[good] = sol[:, 0]
    return out, good & np.isfinite(out)


def coarse_mask(frame: np.ndarray, colour: ColourRange, *, min_area: int = 30) -> np.ndarray:
    """Cleaned hard mask of the colour at half resolution (for acquisition; 4 times fewer pixels).

    ``min_area`` is in full-resolution pixels.
    """
    h, w = frame.shape[:2]
    small = cv2.resize(frame, (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA)
    return clean_mask(colour.score(small), min_area=max(4, min_area // 4))


def mask_centres(mask_small: np.ndarray, *, vertical: bool) -> np.ndarray:
    """Centre of a half-resolution mask in each of its columns (rows when ``vertical``).

    Returns the points ``(x, y)`` in full-resolution image coordinates, shape (n, 2), only for the
    columns (rows) that hold mask pixels.
    """
    m = (mask_small > 0).astype(np.float32)
    if vertical:
        m0 = m.sum(axis=1)
        m1 = m @ np.arange(m.shape[1], dtype=np.float32)
    else:
        m0 = m.sum(axis=0)
        m1 = np.arange(m.shape[0], dtype=np.float32) @ m
    idx = np.nonzero(m0 > 0)[0]
    c = m1[idx] / m0[idx]
    # A half-resolution pixel i covers full-resolution pixels 2i and 2i + 1: its centre is 2i + 0.5.
    along, across = 2.0 * idx + 0.5, 2.0 * c + 0.5
    return np.stack([across, along], axis=-1) if vertical else np.stack([along, across], axis=-1)


def coarse_curve(points: np.ndarray, chord: Chord, u: np.ndarray) -> np.ndarray | None:
    """Interpolate points (image coordinates) into a curve ``v(u)`` across the chord; None if too few."""
    if len(points) < 5:
        return None
    pu, pv = chord.to_chord(points)
    order = np.argsort(pu, kind="stable")
    return np.interp(u, pu[order], pv[order])


def largest_components(
    mask: np.ndarray, *, keep_fraction: float = 0.15, min_area: int = 30, min_elongation: float = 4.0
) -> np.ndarray:
    """Binary mask of the elongated connected components at least ``keep_fraction`` of the largest one's area.

    A component is elongated when its bounding box is at least ``min_elongation`` times longer than
    wide, or it fills less than a quarter of its bounding box (a thin band at an angle). Compact blobs
    of the colour (a cup, a patch of clothing) are dropped; the obstacle, or its pieces between
    occluders, are kept.
    """
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return np.zeros_like(mask)
    w = stats[1:, cv2.CC_STAT_WIDTH].astype(float)
    h = stats[1:, cv2.CC_STAT_HEIGHT].astype(float)
    areas = stats[1:, cv2.CC_STAT_AREA].astype(float)
    elongated = (np.maximum(w, h) >= min_elongation * np.minimum(w, h)) | (areas < 0.25 * w * h)
    elongated &= areas >= min_area
    if not elongated.any():
        return np.zeros_like(mask)
    big = float(areas[elongated].max())
    keep = np.zeros(n, np.uint8)
    keep[1:][elongated & (areas >= keep_fraction * big)] = 255
    return keep[labels]


def clean_mask(score: np.ndarray, *, min_area: int = 30) -> np.ndarray:
    """Hard mask of a score image: threshold at one half, open (3 x 3), keep the large elongated components.

    The opening removes specks of noise. When the components it leaves hold less than half of what
    the unopened mask's hold, the obstacle itself is about as thin as the kernel (the wire of an open
    coil: a thin one vanishes, a thicker one falls apart into its turns, each too short to keep), and
    the unopened mask is used.
    """
    mask = np.where(score >= 128, np.uint8(255), np.uint8(0))
    kept = largest_components(cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)), min_area=min_area)
    raw = largest_components(mask, min_area=min_area)
    return kept if 2 * cv2.countNonZero(kept) >= cv2.countNonZero(raw) else raw


def extent_within(extent: np.ndarray, typical: float, low: float, high: float = np.inf) -> np.ndarray:
    """Columns whose colour extent lies within ``[low, high]`` times the ``typical`` one.

    Each of a column's two soft edges may move by half a pixel (noise, compression, what lies behind:
    a red wire's anti-aliased edge over a cyan background loses its hue and drops out of the score), so a
    pixel of slack is added to the fractions; it matters for a thin wire only.
    """
    return (extent >= low * typical - 1.0) & (extent <= high * typical + 1.0)


