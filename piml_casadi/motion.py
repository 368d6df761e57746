"""What the observed frames say about an obstacle's motion, for a planner that must clear it.

:func:`denoised` is the motion without the camera's noise (the field GP's posterior mean at the frames);
:func:`recent_motion` is the same, causal and cheap, at one time from the last few frames (what a planner
scores its earlier forecasts against in flight), and :class:`RecentMotion` the same for a loop that asks
every control step;
:func:`observed_motion_bounds` bounds its speed near each node and its slope, which a planner's padding for
motion between its collision points needs.
"""

from __future__ import annotations

import numpy as np

from ._errors import DataError
from .field import DeflectionField
from .gp import FieldGP

__all__ = ["RecentMotion", "denoised", "observed_motion_bounds", "recent_motion"]


def denoised(field: DeflectionField, *, return_var: bool = False
             ) -> DeflectionField | tuple[DeflectionField, np.ndarray]:
    """The field GP's posterior mean of a field at its own frames and positions: the motion without noise.

    A recording's tracked points carry about 3 mm of noise shared by each frame (the field GP's frame
    noise; camera or tracker, not the spring), which no forecast can or should predict. Columns that are
    identically zero (fixed ends) are held at zero and not fitted. With ``return_var`` also the posterior
    variance of the motion (frames, points) [m^2]: what is left of the estimate's own error, which a
    score against it must allow for (zero at the fixed ends).
    """
    s, var = FieldGP().fit(field.without_pinned()).predict_grid(field.t, field.z, return_var=True)
    s[:, field.pinned] = 0.0
    var[:, field.pinned] = 0.0
    out = field.replace(s=s, mask=np.ones_like(field.mask))
    return (out, var) if return_var else out


def recent_motion(history: DeflectionField, t: float, z: np.ndarray, *, field_gp: FieldGP,
                  window: int = 20, return_var: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """The motion at time ``t`` and positions ``z`` from the last ``window`` frames of ``history``.

    The posterior mean of a field GP with the hyperparameters of ``field_gp`` (fitted once, on earlier
    frames of the same obstacle), conditioned on the recent frames only: no optimisation, about a
    millisecond, and nothing after the last frame is read. Take ``t`` a little before the last frame
    (a control step, say): at the last frame itself the estimate is one-sided and noisier. Fixed ends
    (columns identically zero, or the field's ``span`` ends) give 0; other positions outside the observed
    ones give NaN. With
    ``return_var`` also the estimate's posterior variance at ``z`` [m^2] (0 at the fixed ends), which a
    score of a forecast against it must allow for. A loop that asks every control step keeps a
    :class:`RecentMotion` instead, which gives the same and reuses the factorisation.

    Raises
    ------
    DataError
        If the recent frames are all masked, or ``t`` lies outside them.
    """
    return RecentMotion(field_gp, z, window=window)(history, t, return_var=return_var)


class RecentMotion:
    """:func:`recent_motion` at fixed positions, for a loop that asks every control step.

    The field GP is conditioned afresh only when the window's design changes: its frame times
    relative to its first frame (to a nanosecond), its valid entries, its positions and fixed ends.
    While frames arrive at a steady rate with the same mask, each call reconditions the GP of the
    previous design on the new values (:meth:`~piml_casadi.gp.FieldGP.recondition`): the same
    estimate as :func:`recent_motion`, without factorising anything.

    Parameters
    ----------
    field_gp : FieldGP
        A fitted field GP of the obstacle, whose hyperparameters are used.
    z : ndarray
        Positions of the estimate [m].
    window : int
        Frames conditioned on (the last ones of the history).
    """

    def __init__(self, field_gp: FieldGP, z: np.ndarray, *, window: int = 20) -> None:
        self.field_gp = field_gp
        self.z = np.asarray(z, dtype=float)
        self.window = int(window)
        self._hp = field_gp.hyperparameters()
        self._key: tuple | None = None
        self._gp: FieldGP | None = None
        self._outside = self._pinned = np.zeros(self.z.size, dtype=bool)

    def __call__(self, history: DeflectionField, t: float, *, return_var: bool = False
                 ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """The motion at time ``t`` from the last ``window`` frames of ``history`` (see
        :func:`recent_motion`, which documents the outputs and errors)."""
        n = history.n_frames
        recent = history if n <= self.window else history.select_frames(n - self.window, None)
        if not recent.mask.any():
            raise DataError("The most recent frames are all masked; no motion can be estimated.")
        if not (recent.t[0] - 1e-12 <= t <= recent.t[-1] + 1e-12):
            raise DataError(f"t = {t} lies outside the recent frames [{recent.t[0]}, {recent.t[-1]}]; the estimate "
                            "interpolates, it does not forecast.")
        pinned_cols = recent.pinned
        measured_mask = recent.mask & ~pinned_cols[None, :]
        key = (recent.layout_key(measured_mask), pinned_cols.tobytes())
        if key == self._key:  # set with the GP it keys
            gp = self._gp.recondition(recent.s, t0=float(recent.t[0]))
        else:
            measured = recent.without_pinned()
            gp = FieldGP(self.field_gp.config).fit(measured, hyperparameters=self._hp)
            seen = recent.z[measured.mask.any(axis=0)]
            self._outside = (self.z < seen[0] - 1e-12) | (self.z > seen[-1] + 1e-12)
            ends = np.append(recent.z[pinned_cols], recent.span)
            self._pinned = np.isin(np.round(self.z, 12), np.round(ends, 12))
            self._key = key
        self._gp = gp
        out, var = (a[0] for a in gp.predict_grid([t], self.z, return_var=True))
        out[self._outside], var[self._outside] = np.nan, np.nan
        out[self._pinned], var[self._pinned] = 0.0, 0.0
        return (out, var) if return_var else out


def observed_motion_bounds(field: DeflectionField, z_nodes: np.ndarray) -> tuple[np.ndarray, float]:
    """Speed bound near each node [m/s] and slope bound ``max |ds/dz|`` of a complete field's frames.

    The speed near node ``j`` is the largest frame-to-frame speed of the field's points from the last one
    at or before node ``j - 1`` to the first one at or after node ``j + 1``: it bounds the speed of the
    curve (interpolated between the points) near node ``j``, which the planner's padding at ``j`` needs.
    Pass a denoised field (:func:`denoised`), or the differences of noise dominate (3 mm frame noise at
    226 fps is 0.9 m/s).

    Raises
    ------
    DataError
        If the field has fewer than 2 frames or 2 points, or masked entries.
    """
    if field.n_frames < 2 or field.z.size < 2:
        raise DataError("Need at least 2 frames of 2 points to bound the obstacle's motion.")
    if not bool(field.mask.all()):
        raise DataError("The field must be complete to bound the obstacle's motion; denoise or fill it first.")
    speed = np.abs(np.diff(field.s, axis=0) / np.diff(field.t)[:, None]).max(axis=0)  # per point
    slope = float(np.abs(np.diff(field.s, axis=1) / np.diff(field.z)[None, :]).max())
    z = np.asarray(z_nodes, dtype=float)
    first = np.clip(np.searchsorted(field.z, np.r_[z[0], z[:-1]] + 1e-12, side="right") - 1, 0, None)
    last = np.searchsorted(field.z, np.r_[z[1:], z[-1]] - 1e-12, side="left")
    per_node = np.array([speed[i : j + 1].max() for i, j in zip(first, np.minimum(last, speed.size - 1))])
    return per_node, slope
