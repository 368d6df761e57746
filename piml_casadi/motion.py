"""What the observed frames say about an obstacle's motion, for a planner that must clear it.

:func:`denoised` is the motion without the camera's noise (the field GP's posterior mean at the frames);
:func:`observed_motion_bounds` bounds its speed near each node and its slope, which a planner's padding for
motion between its collision points needs.
"""

from __future__ import annotations

import numpy as np

from ._errors import DataError
from .field import DeflectionField
from .gp import FieldGP

__all__ = ["denoised", "observed_motion_bounds"]


def denoised(field: DeflectionField) -> DeflectionField:
    """The field GP's posterior mean of a field at its own frames and positions: the motion without noise.

    A recording's tracked points carry about 3 mm of noise shared by each frame (the field GP's frame
    noise; camera or tracker, not the spring), which no forecast can or should predict. Columns that are
    identically zero (fixed ends) are held at zero and not fitted.
    """
    s = FieldGP().fit(field.without_pinned()).predict_grid(field.t, field.z)
    s[:, field.pinned] = 0.0
    return field.replace(s=s, mask=np.ones_like(field.mask))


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
