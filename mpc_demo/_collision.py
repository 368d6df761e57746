"""Collision check of the robot's path against the obstacle's true polyline.

The robot's path between two fine time steps is a straight segment, the obstacle at a time step is the
polyline through its true node positions; their distance is the exact segment-to-segment distance
(closest points by clamped parameters, Ericson, *Real-Time Collision Detection*, section 5.1.9). The
robot collides when that distance is below its radius.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piml_casadi import DataError

__all__ = ["segment_distance", "path_clearance", "ClearanceResult"]

_EPS = 1e-15


def segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Distance between segments ``[p0, p1]`` and ``[q0, q1]`` (broadcast over leading axes).

    Parameters
    ----------
    p0, p1, q0, q1 : array_like, shape (..., 3)
        Segment end points; degenerate segments (points) are allowed.

    Returns
    -------
    numpy.ndarray, shape (...)
        The minimum distance between a point of the first and a point of the second segment.
    """
    p0, p1, q0, q1 = (np.asarray(a, dtype=float) for a in (p0, p1, q0, q1))
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = np.sum(d1 * d1, axis=-1)
    e = np.sum(d2 * d2, axis=-1)
    f = np.sum(d2 * r, axis=-1)
    c = np.sum(d1 * r, axis=-1)
    b = np.sum(d1 * d2, axis=-1)
    a, e, f, c, b = np.broadcast_arrays(a, e, f, c, b)
    denom = a * e - b * b
    # Parameter on the first segment for the closest points of the infinite lines (0 when parallel or
    # degenerate), clamped to the segment; then the best parameter on the second for it, clamped, and the
    # first re-solved for that clamped point.
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > _EPS * np.maximum(a * e, _EPS), np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = np.where(e > _EPS, (b * s + f) / np.where(e > _EPS, e, 1.0), 0.0)
        s_lo = np.where(a > _EPS, np.clip(-c / np.where(a > _EPS, a, 1.0), 0.0, 1.0), 0.0)
        s_hi = np.where(a > _EPS, np.clip((b - c) / np.where(a > _EPS, a, 1.0), 0.0, 1.0), 0.0)
    s = np.where(t < 0.0, s_lo, np.where(t > 1.0, s_hi, s))
    s = np.where(e > _EPS, s, s_lo)  # second segment is a point: project it on the first
    t = np.clip(t, 0.0, 1.0)
    cp = p0 + s[..., None] * d1
    cq = q0 + t[..., None] * d2
    return np.linalg.norm(cp - cq, axis=-1)


@dataclass(frozen=True, eq=False)
class ClearanceResult:
    """Result of :func:`path_clearance`.

    Attributes
    ----------
    clearance : numpy.ndarray (T - 1,)
        Distance between each robot path segment and the obstacle polyline minus the robot radius [m].
    min_clearance : float
        Smallest clearance over the path [m]; negative means a collision.
    collided : bool
        Whether any clearance is negative.
    first_collision_time : float or None
        Start time of the first colliding segment [s].
    """

    clearance: np.ndarray
    min_clearance: float
    collided: bool
    first_collision_time: float | None


def path_clearance(times: np.ndarray, robot: np.ndarray, obstacle: np.ndarray, radius: float) -> ClearanceResult:
    """Clearance of a robot path against a moving polyline obstacle at fine time steps.

    Parameters
    ----------
    times : array_like (T,)
        Fine time steps [s].
    robot : array_like (T, 3)
        Robot centre at those times [m]; consecutive positions are joined by straight segments.
    obstacle : array_like (T, J, 3)
        True obstacle node positions at those times [m]; nodes are joined into a polyline.
    radius : float
        Robot radius [m].

    Returns
    -------
    ClearanceResult

    Raises
    ------
    DataError
        On inconsistent shapes or fewer than 2 time steps or obstacle nodes.

    Notes
    -----
    Segment ``i`` of the robot's path is checked against the obstacle at the later of its two times and at
    the earlier one (the smaller distance counts), so the obstacle's own motion within a step enters only
    through the step length: at a step ``dt`` with obstacle speed ``v`` the check can miss at most
    ``v dt / 2`` of penetration (0.75 mm at 1.5 m/s and 1 ms).
    """
    times = np.asarray(times, dtype=float)
    robot = np.asarray(robot, dtype=float)
    obstacle = np.asarray(obstacle, dtype=float)
    if times.ndim != 1 or times.size < 2:
        raise DataError("`times` must have at least 2 fine time steps.")
    if robot.shape != (times.size, 3):
        raise DataError(f"`robot` must have shape ({times.size}, 3); got {robot.shape}.")
    if obstacle.ndim != 3 or obstacle.shape[0] != times.size or obstacle.shape[2] != 3 or obstacle.shape[1] < 2:
        raise DataError(f"`obstacle` must have shape ({times.size}, J >= 2, 3); got {obstacle.shape}.")
    p0 = robot[:-1, None, :]
    p1 = robot[1:, None, :]
    d = np.inf * np.ones(times.size - 1)
    for obs in (obstacle[:-1], obstacle[1:]):
        dist = segment_distance(p0, p1, obs[:, :-1, :], obs[:, 1:, :])
        d = np.minimum(d, dist.min(axis=1))
    clearance = d - float(radius)
    hit = np.nonzero(clearance < 0.0)[0]
    return ClearanceResult(
        clearance=clearance,
        min_clearance=float(clearance.min()),
        collided=bool(hit.size),
        first_collision_time=float(times[hit[0]]) if hit.size else None,
    )
