"""The coil scale: how a spring's colour is laid out along and across its axis, found from the data.

A closed-pitch coil (turns touching), a cable or a hose shows as a band: in each column across the
chord the colour's centroid is the axis. An open-pitch coil shows as a helix of wire with gaps: seen
side on, the wire's centre projects to a curve that zig-zags about the axis with the spacing of the
turns, so a column's centroid is the wire's, up to the coil's radius off the axis. The pattern is
periodic along the chord: averaged over exactly one turn it cancels, whatever its shape.

:func:`coil_scale` tells the two apart from one frame's per-column centroids: the zig-zag shows as an
oscillation of the centroids whose autocorrelation has a clear peak at the turn spacing, with an
amplitude that is large against the band's own extent across the chord.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CoilScale", "coil_scale", "box_axis"]


@dataclass(frozen=True)
class CoilScale:
    """Scales of the obstacle's appearance [px], measured in a frame.

    Attributes
    ----------
    envelope : float
        Outer extent across the chord: the coil's apparent diameter (a band's extent).
    band : float
        Typical extent of the colour in one column across the chord, corrected for its slope (for an
        open coil, the wire's thickness): the reference a column's extent is checked against.
    period : float or None
        Spacing of the turns along the chord when the column centroids zig-zag with it (an open coil);
        None for a band.
    """

    envelope: float
    band: float
    period: float | None = None

    @classmethod
    def band_of(cls, diameter: float) -> CoilScale:
        """The scale of a plain band of extent ``diameter`` (a closed coil, a cable)."""
        return cls(envelope=float(diameter), band=float(diameter), period=None)


def _autocorrelation(x: np.ndarray, max_lag: int) -> np.ndarray:
    x = x - x.mean()
    n = x.size
    spec = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(spec * np.conj(spec))[: max_lag + 1]
    ac /= np.arange(n, n - max_lag - 1, -1)  # unbiased: each lag averages its own number of pairs
    return ac / max(float(ac[0]), 1e-12)


def _peak(ac: np.ndarray, j: int) -> float:
    """Sub-sample position of a local maximum at ``j`` (parabola through three lags)."""
    if 0 < j < ac.size - 1:
        a, b, c = ac[j - 1], ac[j], ac[j + 1]
        den = a - 2.0 * b + c
        if den < 0:
            return j + 0.5 * (a - c) / den
    return float(j)


def box_axis(u: np.ndarray, v: np.ndarray, weight: np.ndarray, period: float) -> np.ndarray:
    """Weighted moving average of ``v`` over exactly one ``period`` along ``u`` (a uniform grid).

    Over a whole turn the zig-zag of an open coil averages out, so this is the axis up to the
    curvature of the axis over one turn; NaN where the window holds no weight.
    """
    step = float(u[1] - u[0]) if u.size > 1 else 1.0
    w = np.where(np.isfinite(v), weight, 0.0)
    wv = np.where(w > 0, w * np.nan_to_num(v), 0.0)
    # Cumulative sums as piecewise-linear integrals, read at the window's fractional bounds.
    c0 = np.concatenate([[0.0], np.cumsum(w)])
    c1 = np.concatenate([[0.0], np.cumsum(wv)])
    edges = np.arange(u.size + 1) - 0.5
    half = 0.5 * period / step
    pos = np.arange(u.size, dtype=float)
    lo, hi = pos - half, pos + half
    m0 = np.interp(hi, edges, c0) - np.interp(lo, edges, c0)
    m1 = np.interp(hi, edges, c1) - np.interp(lo, edges, c1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(m0 > 1e-9 * max(float(c0[-1]), 1e-12), m1 / m0, np.nan)


def coil_scale(u: np.ndarray, v: np.ndarray, extent: np.ndarray) -> CoilScale | None:
    """The obstacle's scales from one frame's per-column centroids ``v`` and extents along the chord.

    Parameters
    ----------
    u : ndarray (n,)
        Column positions along the chord, a uniform grid [px].
    v : ndarray (n,)
        Centroid across the chord per column [px], NaN where the column holds no colour.
    extent : ndarray (n,)
        The colour's extent across the chord per column, corrected for the slope [px].

    Returns
    -------
    CoilScale or None
        None when too few columns hold the colour.

    Notes
    -----
    Less their average over a tenth of the chord (the axis's bending), the centroids are dominated by
    the zig-zag for an open coil and by noise otherwise. A turn spacing is accepted when their
    autocorrelation first swings below minus one half (a real oscillation) and its first peak after
    that lies above one half, and when the zig-zag it implies is larger than the band's extent across
    the chord (a band's centroid wanders far less than its own width). The spacing is refined from the
    furthest of the peaks at its multiples, then by the drift of the zig-zag's phase along the axis
    (a correction of at most 5 %; a larger one is not taken).
    """
    fin = np.isfinite(v) & np.isfinite(extent) & (extent > 0)
    if fin.sum() < 20:
        return None
    n = u.size
    inner = fin & (u > u[0] + 0.1 * (u[-1] - u[0])) & (u < u[-1] - 0.1 * (u[-1] - u[0]))
    band = float(np.median(extent[inner] if inner.sum() >= 10 else extent[fin]))
    vi = np.interp(np.arange(n), np.nonzero(fin)[0], v[fin])
    sel = np.nonzero(inner)[0]
    if sel.size < 40:
        return CoilScale.band_of(band)
    seg = vi[sel[0] : sel[-1] + 1]
    max_lag = seg.size // 3
    # High-pass: the centroids less their average over a tenth of the chord (the axis's bending).
    grid = np.arange(seg.size, dtype=float)
    ac = _autocorrelation(seg - box_axis(grid, seg, np.ones(seg.size), max(3.0, 0.1 * n)), max_lag)
    neg = np.nonzero(ac < -0.5)[0]
    if neg.size == 0:
        return CoilScale.band_of(band)
    j0 = int(neg[0])
    # The first peak after the dip, not the highest: over a clean zig-zag every multiple of the turn
    # spacing peaks about as high, and the highest may be the seventh.
    peaks = np.nonzero((ac[j0 + 1 : -1] >= ac[j0:-2]) & (ac[j0 + 1 : -1] >= ac[j0 + 2 :]) & (ac[j0 + 1 : -1] > 0.5))[0]
    if peaks.size == 0:
        return CoilScale.band_of(band)
    j = j0 + 1 + int(peaks[0])
    if j >= max_lag:
        return CoilScale.band_of(band)
    step = float(u[1] - u[0])
    lag = _peak(ac, j)
    # Refine from the peaks near the multiples of the first one.
    for m in range(2, 1 + int(max_lag // max(lag, 1.0))):
        jm = int(round(m * lag))
        lo_j, hi_j = max(1, jm - 2), min(max_lag, jm + 3)
        if hi_j <= lo_j:
            break
        jj = lo_j + int(np.argmax(ac[lo_j:hi_j]))
        if ac[jj] < 0.5:
            break
        lag = _peak(ac, jj) / m
    period = lag * step
    w = fin.astype(float)
    for _ in range(3):
        refined = _refine_period(u, vi, w, inner, period)
        # The drift corrects a spacing read off whole lags by a fraction of a column per turn; a larger
        # change means the demodulated phase did not follow the zig-zag.
        if abs(refined - period) > 0.05 * period:
            break
        period = refined
    axis = box_axis(u, vi, w, period)
    r = (vi - axis)[inner]
    r = r[np.isfinite(r)]
    if r.size < 10:
        return CoilScale.band_of(band)
    amplitude = float(np.sqrt(2.0) * np.std(r))
    if amplitude < band:
        return CoilScale.band_of(band)
    # The wire's centre sweeps the axis +- amplitude (a sinusoid's rms is its amplitude / sqrt 2).
    return CoilScale(envelope=2.0 * amplitude + band, band=band, period=float(period))


def _refine_period(u: np.ndarray, v: np.ndarray, w: np.ndarray, inner: np.ndarray, period: float) -> float:
    """Correct a turn spacing by the drift of the zig-zag's phase along the chord.

    Demodulated at the trial spacing, the zig-zag's phase drifts linearly along the chord at the rate
    the trial wave number is off by; the drift is the slope of the unwrapped phase (averaged over a
    turn), fitted over the inner columns.
    """
    k = 2.0 * np.pi / period
    r = v - box_axis(u, v, w, period)
    z = np.where(np.isfinite(r), r, 0.0) * np.exp(-1j * k * u)
    zs = box_axis(u, z.real, w, period) + 1j * box_axis(u, z.imag, w, period)
    ok = inner & np.isfinite(zs) & (np.abs(zs) > 0)
    if ok.sum() < 10:
        return period
    phase = np.unwrap(np.angle(zs[ok]))
    rate = np.polyfit(u[ok], phase, 1)[0]
    k_new = k + rate
    return float(2.0 * np.pi / k_new) if k_new > 0 else period
