"""Soft colour segmentation: a smooth 0..255 membership score of an HSV colour range.

A hard ``cv2.inRange`` mask quantises the band's edges to whole pixels; a score that ramps across the
thresholds keeps the anti-aliased edge pixels' partial membership, so that a centroid of the score is
sub-pixel. The score is the product of three per-channel memberships, each a lookup table applied by
``cv2.LUT`` (no Python loop over pixels).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .._errors import ConfigError
from .._validate import check_positive

__all__ = ["ColourRange", "DEFAULT_RED"]


def _check_triplet(name: str, value: tuple[int, int, int]) -> tuple[int, int, int]:
    try:
        vals = tuple(int(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"`{name}` must be three integers H,S,V; got {value!r}.") from None
    if len(vals) != 3 or any(float(v) != float(w) for v, w in zip(vals, value)):
        raise ConfigError(f"`{name}` must be three integers H,S,V; got {value!r}.")
    h, s, v = vals
    if not (0 <= h <= 179 and 0 <= s <= 255 and 0 <= v <= 255):
        raise ConfigError(
            f"`{name}` = {value!r} is out of range: OpenCV HSV has H in 0..179 and S, V in 0..255."
        )
    return vals  # type: ignore[return-value]


@dataclass(frozen=True, kw_only=True)
class ColourRange:
    """An HSV colour range in OpenCV's convention (H in 0..179, S and V in 0..255).

    Parameters
    ----------
    lower, upper : (int, int, int)
        Bounds ``(H, S, V)``. When ``lower[0] > upper[0]`` the hue range wraps through 0 (red: for
        example H from 170 up to 179 and from 0 up to 10).
    hue_ramp, sat_ramp, val_ramp : float
        Width of the soft transition at each bound (hue units, 8-bit levels). The membership is 0.5 at
        the bound itself, so ``score >= 128`` is the hard ``inRange`` mask.

    Notes
    -----
    The default is saturated red: the recordings' red spans hue 0 and 180, and shading varies the value
    much more than the saturation, so the value bound is low.
    """

    lower: tuple[int, int, int] = (170, 90, 40)
    upper: tuple[int, int, int] = (10, 255, 255)
    hue_ramp: float = 6.0
    sat_ramp: float = 80.0
    val_ramp: float = 30.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "lower", _check_triplet("lower", self.lower))
        object.__setattr__(self, "upper", _check_triplet("upper", self.upper))
        for name in ("hue_ramp", "sat_ramp", "val_ramp"):
            check_positive(getattr(self, name), name)
        if self.lower[1] > self.upper[1] or self.lower[2] > self.upper[2]:
            raise ConfigError(
                f"HSV range {self.lower}..{self.upper}: the lower S and V must not exceed the upper ones "
                "(only the hue may wrap through 0)."
            )
        object.__setattr__(self, "_lut", self._build_lut())

    @property
    def wraps(self) -> bool:
        """True when the hue range wraps through 0 (lower hue above upper hue)."""
        return self.lower[0] > self.upper[0]

    def _build_lut(self) -> np.ndarray:
        levels = np.arange(256, dtype=float)
        # Hue: signed circular distance into the range (positive inside), on OpenCV's 0..179 circle.
        h = np.minimum(levels, 179.0)
        lo, hi = float(self.lower[0]), float(self.upper[0])
        to_lo, to_hi = np.mod(h - lo, 180.0), np.mod(hi - h, 180.0)
        inside = to_lo <= np.mod(hi - lo, 180.0)
        signed = np.where(inside, np.minimum(to_lo, to_hi), -np.minimum(np.mod(lo - h, 180.0), np.mod(h - hi, 180.0)))
        hue = np.clip(0.5 + signed / self.hue_ramp, 0.0, 1.0)
        if np.mod(hi - lo, 180.0) >= 178.0:
            hue = np.ones_like(h)  # the whole hue circle

        def band(lo_b: float, hi_b: float, ramp: float) -> np.ndarray:
            up = np.clip(0.5 + (levels - lo_b) / ramp, 0.0, 1.0) if lo_b > 0 else np.ones_like(levels)
            down = np.clip(0.5 + (hi_b - levels) / ramp, 0.0, 1.0) if hi_b < 255 else np.ones_like(levels)
            return np.minimum(up, down)

        sat = band(self.lower[1], self.upper[1], self.sat_ramp)
        val = band(self.lower[2], self.upper[2], self.val_ramp)
        lut = np.stack([hue, sat, val], axis=-1)
        return np.round(lut * 255.0).astype(np.uint8).reshape(256, 1, 3)

    def score(self, bgr: np.ndarray) -> np.ndarray:
        """Membership score of each pixel, uint8 0..255 (255: fully inside the range).

        Parameters
        ----------
        bgr : ndarray, shape (H, W, 3), uint8
            A BGR image (as OpenCV decodes video).
        """
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        m = cv2.LUT(hsv, self._lut)  # type: ignore[attr-defined]
        h, s, v = cv2.split(m)
        return cv2.multiply(cv2.multiply(h, s, scale=1.0 / 255.0), v, scale=1.0 / 255.0)

    def mask(self, bgr: np.ndarray) -> np.ndarray:
        """Hard mask (uint8 0/255): the pixels whose score is at least one half."""
        return np.where(self.score(bgr) >= 128, np.uint8(255), np.uint8(0))


DEFAULT_RED = ColourRange()
