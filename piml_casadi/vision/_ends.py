"""Where an obstacle's fixed ends are, and its scales, found in the first frames.

Per frame (:func:`find_ends`): the rough ends of the colour's mask along its principal axis give a
provisional chord; along it the redness of each column ramps up at each end, the end lying where it is
half-way, and across it the end is where the axis next to it, straight at a fixed end, meets it (for an
open coil with the wire's zig-zag fitted alongside, :func:`axis_at_end`). Several frames' estimates
are combined by their medians (:func:`combine_ends`); with given ends, the scales are measured along
the given chord (:func:`scale_along`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ._centreline import Chord, coarse_curve, coarse_mask, extent_within, mask_centres, measure_columns, strip_maps
from ._coil import CoilScale, coil_scale
from ._segment import ColourRange

__all__ = ["find_ends", "axis_at_end", "rough_ends", "combine_ends", "median_scale", "scale_along"]


def rough_ends(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The two ends of an elongated mask: the extremes along its principal axis.

    Returns ``(p1, p2)`` (in the mask's pixel coordinates) ordered left to right (top to bottom for a
    near-vertical obstacle), or None when the mask is empty or not elongated.
    """
    pts = cv2.findNonZero(mask)
    if pts is None or len(pts) < 10:
        return None
    xy = pts.reshape(-1, 2).astype(float)
    mean = xy.mean(axis=0)
    d = xy - mean
    cov = d.T @ d / len(d)
    evals, evecs = np.linalg.eigh(cov)
    if evals[1] <= 4.0 * max(evals[0], 1e-9):
        return None
    axis = evecs[:, 1]
    if abs(axis[0]) >= abs(axis[1]):
        axis = axis * np.sign(axis[0])
    else:
        axis = axis * np.sign(axis[1])
    t = d @ axis
    lo, hi = t.min(), t.max()
    p1 = xy[t <= lo + 1.5].mean(axis=0)
    p2 = xy[t >= hi - 1.5].mean(axis=0)
    return p1, p2


def axis_at_end(u: np.ndarray, v: np.ndarray, ok: np.ndarray, ui: float, side: int, *, start: float,
                stop: float, period: float | None = None, harmonics: int = 3) -> float | None:
    """Where the axis next to a fixed end at ``u = ui`` meets it: a robust straight-line fit.

    Next to a fixed end the axis is straight (a string's curvature vanishes there), so the column
    centroids at distances ``d`` in ``[start, stop]`` from the end are fitted by ``a + b d``; for an
    open coil (a turn spacing ``period``) the wire winds around that axis, and a Fourier series of
    ``harmonics`` harmonics of the spacing is fitted alongside. The axis at the end is ``a``. Only the
    columns that hold the obstacle are used (no gap is bridged), and the fit is made robust by
    iteratively reweighted least squares with Tukey's biweight (scale: 4.685 times the residuals'
    median absolute deviation / 0.6745), so that columns whose centroid a background of another colour
    pulled aside weigh little or nothing.

    Parameters
    ----------
    u : ndarray (n,)
        Column positions along the chord [px].
    v : ndarray (n,)
        Per-column centroids across the chord [px].
    ok : ndarray of bool (n,)
        Columns that hold the obstacle.
    ui : float
        Position of the end along the chord [px].
    side : int
        0 for the end at the start of ``u`` (the obstacle lies at ``u > ui``), 1 for the other.
    start, stop : float
        The fitted stretch, as distances from the end [px].
    period : float, optional
        Turn spacing of an open coil along the chord [px].
    harmonics : int
        Harmonics of the zig-zag in the model (the centroid of a thick wire's crossing is not a pure
        sinusoid); unused without ``period``.

    Returns
    -------
    float or None
        The axis across the chord at the end [px]; None with fewer than three columns per coefficient
        (five for the line alone).
    """
    d = (u - ui) if side == 0 else (ui - u)
    sel = ok & np.isfinite(v) & (d >= start) & (d <= stop)
    ds, vs = d[sel], v[sel]
    scale_d = max(stop - start, 1.0)
    cols = [np.ones_like(ds), ds / scale_d]
    if period is not None:
        k = 2.0 * np.pi / period
        for h in range(1, harmonics + 1):
            cols += [np.cos(h * k * ds), np.sin(h * k * ds)]
    n_min = max(5, 3 * len(cols))
    if ds.size < n_min:
        return None
    A = np.stack(cols, axis=1)
    w = np.ones(ds.size)
    coef = np.zeros(len(cols))
    for _ in range(10):
        sw = np.sqrt(w)
        coef = np.linalg.lstsq(A * sw[:, None], vs * sw, rcond=None)[0]
        r = vs - A @ coef
        # A floor of 0.05 px on the spread: a noise-free fit would otherwise weigh everything out.
        spread = 4.685 * max(float(np.median(np.abs(r - np.median(r)))) / 0.6745, 0.05)
        w_new = np.clip(1.0 - (r / spread) ** 2, 0.0, None) ** 2
        if np.count_nonzero(w_new) < n_min or np.allclose(w_new, w, atol=1e-6):
            break
        w = w_new
    return float(coef[0])


def find_ends(
    frame: np.ndarray,
    colour: ColourRange,
    *,
    blur: bool = True,
    min_area: int = 30,
    min_extent: float = 0.7,
) -> tuple[np.ndarray, np.ndarray, CoilScale] | None:
    """Locate the two ends of the band in one frame with sub-pixel accuracy.

    The rough ends (extremes of the cleaned half-resolution mask along its principal axis) define a
    provisional chord, extended a little beyond each end. Along it, each column's summed redness
    ``max(R - (G + B) / 2, 0)`` (linear in the coverage of a pixel mixing the band with a background
    without red) ramps
    from the background's level to the band's at each end; the end lies where it is half-way (linear
    interpolation between columns). Across the chord, each end is where a straight line fitted robustly
    to the column centroids next to it meets it (:func:`axis_at_end`): a string's curvature vanishes at
    a fixed end. For an open coil (:func:`~piml_casadi.vision._coil.coil_scale` finds a turn spacing),
    the line is fitted together with the wire's zig-zag about it, and the level the redness ramps to is
    the one just inside the cut, since a wire's redness per column changes with its slope within a turn.
    The columns used hold at least ``min_extent`` of the typical extent (:func:`extent_within`). Two
    rounds.

    Returns
    -------
    (p1, p2, scale) or None
        The ends (image coordinates) and the obstacle's scales (:class:`CoilScale`), or None when the
        frame shows no elongated band of the colour.
    """
    mask = coarse_mask(frame, colour, min_area=min_area)
    ends = rough_ends(mask)
    if ends is None:
        return None
    p1, p2 = 2.0 * ends[0] + 0.5, 2.0 * ends[1] + 0.5
    vertical = abs(p2[1] - p1[1]) > abs(p2[0] - p1[0])
    points = mask_centres(mask, vertical=vertical)
    area = 4.0 * float(np.count_nonzero(mask))
    diameter = None
    scale = None
    for _ in range(2):
        chord = Chord(p1, p2)
        ext = 8.0 if diameter is None else max(8.0, 0.5 * diameter)
        u = np.arange(-ext, chord.length + ext + 0.5, 1.0)
        prior = coarse_curve(points, chord, u)
        if prior is None:
            return None
        thick = area / max(chord.length, 1.0)
        half = int(np.ceil(1.5 * thick + 4.0))
        prof = measure_columns(frame, chord, u, prior, half, colour, blur=blur)
        fin = np.isfinite(prof.v)
        if fin.sum() < 10:
            return None
        slope = np.gradient(np.interp(u, u[fin], prof.v[fin]), u)
        extent = prof.mass / np.sqrt(1.0 + np.clip(slope, -5, 5) ** 2)
        scale = coil_scale(u, prof.v, extent)
        if scale is None or not np.isfinite(scale.band) or scale.band < 1.0:
            return None
        diameter = scale.band
        # Redness R - (G + B) / 2 is linear in the colour, so across an end the column sums of the
        # bilinearly sampled strip ramp linearly with the pixel coverage, unlike the (saturating) score.
        # Clipped at zero: a background of the opposite hue (cyan: -200 a pixel) next to the end would
        # otherwise set the ramp's foot; over grey or any background without red it stays linear.
        base = np.rint(prior).astype(np.int32)
        mx, my = strip_maps(chord, u, base, half)
        strip = cv2.remap(frame, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
        red = np.maximum(strip[:, :, 2] - 0.5 * (strip[:, :, 0] + strip[:, :, 1]), 0.0)
        k = np.arange(-half, half + 1, dtype=np.float32)[:, None]
        centre = np.interp(u, u[fin], prof.v[fin]) - base
        band = np.abs(k - centre[None, :]) <= 0.5 * diameter * np.sqrt(1.0 + slope**2)[None, :] + 2.0
        r_sum = (red * band).sum(axis=0)
        new = []
        for side in (0, 1):
            order = np.arange(u.size) if side == 0 else np.arange(u.size)[::-1]
            e = extent[order]
            above = np.nonzero(e >= 0.5 * diameter)[0]
            if above.size == 0 or above[0] < 3:
                return None
            i0 = above[0]
            r = r_sum[order]
            n_ref = max(3, int(round(0.5 * diameter)))
            outside = float(np.median(r[max(0, i0 - 2 - n_ref) : i0 - 2]))
            if scale.period is None:
                inside = float(np.median(r[i0 + 2 : i0 + 2 + n_ref]))
            else:
                # A wire's red sum per column grows with its slope, which changes within a turn: the
                # level it ramps to at the cut is the line through the few columns just inside, at the
                # first column that holds the wire.
                idx = np.arange(i0 + 2, min(r.size, i0 + 2 + max(3, int(round(scale.period / 8.0)))))
                if idx.size < 3:
                    return None
                inside = float(np.polyval(np.polyfit(idx, r[idx], 1), i0))
            level = 0.5 * (inside + outside)
            if not inside > outside:
                return None
            hits = np.nonzero(r[i0 - 2 : i0 + 3] >= level)[0]
            j = max(1, i0 - 2 + int(hits[0])) if hits.size else i0
            r0, r1 = r[j - 1], r[j]
            frac = float(np.clip((level - r0) / max(r1 - r0, 1e-9), 0.0, 1.0))
            ui = u[order[j - 1]] + (u[order[j]] - u[order[j - 1]]) * frac
            holds = np.isfinite(prof.v) & extent_within(extent, diameter, min_extent)
            if scale.period is None:
                # Over the next two diameters inwards, from two pixels off the end (that column mixes
                # the band with the clamp).
                v_end = axis_at_end(u, prof.v, holds, ui, side, start=2.0, stop=2.0 + max(10.0, 2.0 * diameter))
            else:
                # Over two and a half turns, from a pixel off the end (a wire is thin).
                v_end = axis_at_end(u, prof.v, holds, ui, side, start=1.0, stop=2.5 * scale.period + 1.0,
                                    period=scale.period)
            if v_end is None:
                return None
            new.append(chord.to_image(ui, v_end))
        p1, p2 = new
    return p1, p2, scale  # type: ignore[return-value]  # set in the first round


def median_scale(scales: list[CoilScale]) -> CoilScale:
    """Median of per-frame scales; a turn spacing when most frames found one."""
    periods = [s.period for s in scales if s.period is not None]
    return CoilScale(
        envelope=float(np.median([s.envelope for s in scales])),
        band=float(np.median([s.band for s in scales])),
        period=float(np.median(periods)) if 2 * len(periods) > len(scales) else None,
    )


def combine_ends(estimates: list[tuple[np.ndarray, np.ndarray, CoilScale]]) -> tuple[np.ndarray, np.ndarray, CoilScale]:
    """The fixed ends and scales from per-frame estimates: their medians (:func:`median_scale`)."""
    p1 = np.median(np.stack([e[0] for e in estimates]), axis=0)
    p2 = np.median(np.stack([e[1] for e in estimates]), axis=0)
    return p1, p2, median_scale([e[2] for e in estimates])


def scale_along(frame: np.ndarray, chord: Chord, colour: ColourRange) -> CoilScale | None:
    """Scales of the obstacle along a given chord (for user-given ends)."""
    mask = coarse_mask(frame, colour)
    u = np.arange(0.0, chord.length, 1.0)
    prior = coarse_curve(mask_centres(mask, vertical=abs(chord.eu[1]) > abs(chord.eu[0])), chord, u)
    if prior is None:
        return None
    thick = 4.0 * float(np.count_nonzero(mask)) / max(chord.length, 1.0)
    prof = measure_columns(frame, chord, u, prior, int(math.ceil(1.5 * thick + 6.0)), colour)
    vf = np.isfinite(prof.v)
    if vf.sum() < 0.3 * u.size:
        return None
    slope = np.gradient(np.interp(u, u[vf], prof.v[vf]), u)
    ext = prof.mass / np.sqrt(1.0 + np.clip(slope, -4.0, 4.0) ** 2)
    inner = (u > 0.2 * chord.length) & (u < 0.8 * chord.length) & vf
    if inner.sum() < 5:
        return None
    return coil_scale(u, prof.v, ext)
