"""Frame-by-frame measurement of an obstacle's axis along a fixed chord."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ._centreline import Chord, coarse_mask, extent_within, fit_samples, mask_centres, measure_scanlines
from ._coil import CoilScale, box_axis
from ._segment import ColourRange

if TYPE_CHECKING:
    from ._extract import ExtractConfig

__all__ = ["CentrelineTracker"]


class CentrelineTracker:
    """Frame-by-frame centreline measurement along a fixed chord.

    Parameters
    ----------
    chord : Chord
        The line between the fixed ends (coordinates of the frames given to :meth:`process`).
    diameter_px : float
        The obstacle's apparent diameter [px].
    n_points : int
        Sample positions from end 1 to end 2.
    colour : ColourRange
        The obstacle's colour.
    config : ExtractConfig
        Validity thresholds.
    scale : CoilScale, optional
        The obstacle's scales (:func:`~piml_casadi.vision._coil.coil_scale`); default: a band of extent
        ``diameter_px``. With a turn spacing (an open coil) the strip follows the axis and spans the
        coil's envelope, each column's extent is checked against the wire's, and the axis is fitted
        through the zig-zag over two turns around each position.

    Notes
    -----
    The tracker keeps the previous centreline (the axis) and its velocity as the prior for the next
    frame; call :meth:`process` on the frames in order.
    """

    def __init__(
        self,
        chord: Chord,
        diameter_px: float,
        n_points: int,
        colour: ColourRange,
        config: ExtractConfig,
        *,
        scale: CoilScale | None = None,
    ):
        self.chord = chord
        self.scale = scale if scale is not None else CoilScale.band_of(float(diameter_px))
        self.diameter = self.scale.envelope
        self.band = self.scale.band
        self.period = self.scale.period
        self.colour = colour
        self.config = config
        # Scan image columns for a chord closer to horizontal, image rows otherwise.
        self.vertical = abs(chord.eu[1]) > abs(chord.eu[0])
        ax = 1 if self.vertical else 0
        lo, hi = sorted((chord.p1[ax], chord.p2[ax]))
        self.scan = np.arange(int(math.ceil(lo)), int(math.floor(hi)) + 1)
        self._scan_f = self.scan.astype(float)
        self.u_samples = np.linspace(0.0, chord.length, n_points)
        self.window = max(5.0, self.diameter) if self.period is None else 2.0 * self.period
        # The turn spacing along the scanned image axis.
        self._period_scan = None if self.period is None else self.period * abs(float(chord.eu[ax]))
        self._prior: np.ndarray | None = None
        self._velocity = np.zeros(self.scan.size)
        self._margin = self.band
        self.min_area = max(10, int(0.5 * self.band * self.band))

    def _points(self, cross: np.ndarray) -> np.ndarray:
        if self.vertical:
            return np.stack([cross, self._scan_f], axis=-1)
        return np.stack([self._scan_f, cross], axis=-1)

    def _acquire(self, frame: np.ndarray) -> np.ndarray | None:
        pts = mask_centres(coarse_mask(frame, self.colour, min_area=self.min_area), vertical=self.vertical)
        ax = 1 if self.vertical else 0
        if len(pts) < 0.1 * self.scan.size:
            return None
        order = np.argsort(pts[:, ax], kind="stable")
        prior = np.interp(self._scan_f, pts[order, ax], pts[order, 1 - ax])
        if self._period_scan is not None:
            prior = box_axis(self._scan_f, prior, np.ones_like(prior), self._period_scan)
        return prior

    def _axis_prior(self, centre: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next frame's prior at every scan line, and where it rests on measured columns.

        For an open coil the centres are averaged over a turn; only where most of the turn was measured
        (and it lies between the ends) is that average the axis: across a gap it leans towards the turns
        on one side.
        """
        if self._period_scan is None:
            return np.interp(self._scan_f, self._scan_f[valid], centre[valid]), valid
        p = self._period_scan
        f = self._scan_f
        # A column missing from a turn would break the cancellation: bridge it from its neighbours;
        # a turn is trusted when most of it was measured.
        axis = box_axis(f, np.interp(f, f[valid], centre[valid]), np.ones(f.size), p)
        ok = np.isfinite(axis)
        whole = box_axis(f, valid.astype(float), np.ones(valid.size), p) >= 0.8
        inner = (f >= f[0] + 0.5 * p) & (f <= f[-1] - 0.5 * p)
        trusted = whole & ok & inner
        if trusted.sum() < 2:
            trusted = ok
        return np.interp(self._scan_f, self._scan_f[trusted], axis[trusted]), trusted

    def process(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Measure one frame.

        Returns
        -------
        v : ndarray (N,)
            Centreline across the chord at the sample positions [px], NaN where masked.
        valid : ndarray of bool (N,)
        points : ndarray (n_scan, 2)
            Per-scan-line centre in image coordinates (NaN where not valid), for drawing.
        """
        acquired = False
        if self._prior is None:
            prior = self._acquire(frame)
            if prior is None:
                n = self.u_samples.size
                return np.full(n, np.nan), np.zeros(n, bool), np.full((self.scan.size, 2), np.nan)
            self._velocity[:] = 0.0
            self._margin = self.band
            acquired = True
        else:
            prior = self._prior + self._velocity
        if self._period_scan is None:
            slope = np.gradient(prior, self._scan_f)
        else:
            # The axis's slope over a turn: a leftover kink of the prior must not widen the strip.
            h = 0.5 * self._period_scan
            f = self._scan_f
            slope = (np.interp(f + h, f, prior) - np.interp(f - h, f, prior)) / (2.0 * h)
        envelope_half = 0.5 * self.diameter * np.sqrt(1.0 + np.clip(slope, -4.0, 4.0) ** 2)
        half = int(math.ceil(float(envelope_half.max()) + self._margin + 2.0))
        # The second pass that drops other objects of the colour keeps a band's extent around each
        # column's centroid; a wire's extent in a column depends on its slope, so an open coil has none.
        centre, mass = measure_scanlines(
            frame, self.scan, prior, half, self.colour, vertical=self.vertical,
            band_half=envelope_half if self.period is None else None,
        )
        fin = np.isfinite(centre)
        if fin.sum() >= 0.2 * self.scan.size:
            slope = np.gradient(np.interp(self._scan_f, self._scan_f[fin], centre[fin]), self._scan_f)
        sec = np.sqrt(1.0 + np.clip(slope, -4.0, 4.0) ** 2)
        extent = mass / sec
        inside = np.abs(centre - np.rint(prior)) + 0.5 * self.band * sec <= half - 0.5
        valid = (
            fin
            & inside
            & extent_within(extent, self.band, self.config.min_extent, self.config.max_extent)
        )
        xy = self._points(np.where(fin, centre, prior))
        u, v = self.chord.to_chord(xy)
        order = np.argsort(u, kind="stable") if np.any(np.diff(u) < 0) else slice(None)
        v_s, ok_s = fit_samples(
            u[order], v[order], mass[order], valid[order], self.u_samples, self.window,
            u_range=(0.0, self.chord.length), period=self.period,
            min_valid_fraction=0.8 if self.period is None else 0.6,
        )
        if valid.mean() >= 0.5:
            new, trusted = self._axis_prior(centre, valid)
            if not acquired and self._prior is not None:
                err = np.abs(new - prior)[trusted]
                self._margin = float(np.clip(3.0 * np.max(err) + 3.0, 4.0, 0.3 * self.chord.length))
                self._velocity = np.where(trusted, new - self._prior, 0.0)
            else:
                self._velocity[:] = 0.0
                self._margin = max(4.0, 0.5 * self.band)
            # A long run of invalid scan lines was bridged by a straight line: widen the search there.
            runs = np.diff(np.concatenate([[0], (~valid).astype(np.int8), [0]]))
            starts, stops = np.nonzero(runs == 1)[0], np.nonzero(runs == -1)[0]
            if starts.size:
                self._margin = max(self._margin, 0.15 * float(np.max(stops - starts)))
            self._prior = new
        else:
            self._prior = None
        xy[~valid] = np.nan
        return np.where(ok_s, v_s, np.nan), ok_s, xy
