"""Scenario template: the world geometry, the robot's limits and the obstacle's true motion.

World frame: the obstacle's plane is ``y = 0``. Node ``j`` of the obstacle, at position ``z_j`` along its
rest line with deflection ``s_j``, is at the world point ``end0 + z_j * chord_dir + s_j * up``. Two
obstacles:

- ``"string"`` (the default; also the replayed recordings): fixed ends on the x axis, symmetric about the
  origin, ``chord_dir`` +x, ``up`` +z; it swings up and down across the corridor.
- ``"stick"``: the nominal model's own world (the pendulum of ``piml-casadi simulate stick``), hanging from
  a pivot above the corridor, ``chord_dir`` -z, ``up`` +x; it swings sideways across the corridor. A
  point at distance ``z`` from the pivot moves by ``z sin(theta)`` perpendicular to the rest line (the
  deflection field's geometry; the rotating stick's points lie within ``z (1 - cos theta)`` of it, 6 mm at
  the tip for the data set's largest angle, 0.17 rad).
 The robot flies from a
start at ``y < 0`` to a goal at ``y > 0`` inside a box-shaped corridor (a window in a wall, or the gap of
a frame the cable is strung across) so that it cannot fly around the swept region and has to time its
passage through it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from piml_casadi import ConfigError, DataError, DeflectionField, StringConfig, import_points, simulate_string
from piml_casadi.sim import StickConfig, simulate_stick
from piml_casadi.motion import denoised

__all__ = [
    "RobotConfig",
    "ScenarioConfig",
    "ObstacleTruth",
    "Episode",
    "obstacle_world_points",
    "OBSTACLES",
    "simulated_episode",
    "stick_episode",
    "recording_episode",
    "recording_windows",
]

_LENGTH = 0.4191
#: Obstacle kinds of a scenario (see the module notes).
OBSTACLES = ("string", "stick")
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0  # step of the recording windows' starts (fraction of the span)


def _vec3(name: str, value: object) -> tuple[float, float, float]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"`{name}` must be three numbers (x, y, z); got {value!r}.") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"`{name}` must be three finite numbers (x, y, z); got {value!r}.")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _seed(seed: object) -> int:
    """An episode seed as an int; ConfigError unless it is a non-negative integer."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"`seed` must be a non-negative integer; got {seed!r}.")
    return int(seed)


def _episode_seed(seed: object, t_obs: object, t_run: object, horizon_s: object) -> int:
    """A simulated episode's seed as an int, its durations checked (ConfigError)."""
    for name, value in (("t_obs", t_obs), ("t_run", t_run), ("horizon_s", horizon_s)):
        _positive(name, value)
    return _seed(seed)


def _positive(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"`{name}` must be a positive number; got {value!r}.")
    if not (math.isfinite(float(value)) and float(value) > 0):
        raise ConfigError(f"`{name}` must be a positive number; got {value!r}.")
    return float(value)


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    """The robot: a ball of radius ``radius`` with 3D double-integrator dynamics.

    Parameters
    ----------
    radius : float
        Robot radius r [m].
    v_max : float
        Bound on the speed |v| [m/s].
    a_max : float
        Bound on each acceleration component (the control) [m/s^2].
    """

    radius: float = 0.03
    v_max: float = 1.0
    a_max: float = 8.0

    def __post_init__(self) -> None:
        for name in ("radius", "v_max", "a_max"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))


@dataclass(frozen=True, kw_only=True)
class ScenarioConfig:
    """World geometry and the task.

    Parameters
    ----------
    obstacle : {"string", "stick"}
        The obstacle's kind and so its placement (see the module notes).
    length : float
        Distance between the string's fixed ends [m], at ``x = -length/2`` and ``x = +length/2``; or the
        stick's length from its pivot to its tip.
    pivot : (x, 0, z)
        The stick's pivot [m] (unused for the string); it must lie in the obstacle's plane ``y = 0``. The
        default hangs the stick over the middle of the corridor with its tip 0.12 m below it, so that the
        corridor's heights are swept at 0.26 to 0.34 m from the pivot (up to 58 mm to each side).
    start, goal : (x, y, z)
        Robot start and goal [m]; the start must lie at ``y < 0`` and the goal at ``y > 0``, each more than
        ``robot.radius + clear_of_plane`` from the obstacle's plane ``y = 0``.
    box_lower, box_upper : (x, y, z)
        Corridor the robot must stay in [m] (centre position bounds); start and goal must lie inside.
    clear_of_plane : float
        Extra distance the start and goal keep from the obstacle's plane [m], so that the goal is not in
        the swept region at the end of any horizon.
    goal_tolerance : float
        The goal counts as reached within this distance [m].
    robot : RobotConfig
        Robot radius and limits.

    Raises
    ------
    ConfigError
        If a value is out of range, the start or goal is outside the corridor or in the swept region.
    """

    obstacle: str = "string"
    length: float = _LENGTH
    pivot: tuple[float, float, float] = (0.08, 0.0, 0.30)
    start: tuple[float, float, float] = (0.08, -0.25, 0.0)
    goal: tuple[float, float, float] = (0.08, 0.25, 0.0)
    box_lower: tuple[float, float, float] = (0.0, -0.3, -0.04)
    box_upper: tuple[float, float, float] = (0.16, 0.3, 0.04)
    clear_of_plane: float = 0.02
    goal_tolerance: float = 0.02
    robot: RobotConfig = field(default_factory=RobotConfig)

    def __post_init__(self) -> None:
        if self.obstacle not in OBSTACLES:
            raise ConfigError(f"`obstacle` must be one of {', '.join(OBSTACLES)}; got {self.obstacle!r}.")
        object.__setattr__(self, "length", _positive("length", self.length))
        for name in ("start", "goal", "box_lower", "box_upper", "pivot"):
            object.__setattr__(self, name, _vec3(name, getattr(self, name)))
        object.__setattr__(self, "clear_of_plane", _positive("clear_of_plane", self.clear_of_plane))
        object.__setattr__(self, "goal_tolerance", _positive("goal_tolerance", self.goal_tolerance))
        if not isinstance(self.robot, RobotConfig):
            raise ConfigError(f"`robot` must be a RobotConfig; got {type(self.robot).__name__}.")
        if self.pivot[1] != 0.0:
            raise ConfigError(f"`pivot` must lie in the obstacle's plane y = 0; got y = {self.pivot[1]}.")
        lo, hi = np.array(self.box_lower), np.array(self.box_upper)
        if np.any(hi <= lo):
            raise ConfigError("`box_upper` must exceed `box_lower` in every coordinate.")
        margin = self.robot.radius + self.clear_of_plane
        for name in ("start", "goal"):
            p = np.array(getattr(self, name))
            if np.any(p < lo) or np.any(p > hi):
                raise ConfigError(
                    f"`{name}` {tuple(p)} is outside the corridor [{tuple(lo)}, {tuple(hi)}]; move it inside "
                    "or widen `box_lower`/`box_upper`."
                )
        if self.start[1] > -margin:
            raise ConfigError(
                f"`start` must lie on the near side of the obstacle's plane, y <= -{margin:.3g} m (robot radius + "
                f"`clear_of_plane`); got y = {self.start[1]}."
            )
        if self.goal[1] < margin:
            raise ConfigError(
                f"`goal` y = {self.goal[1]} lies in the obstacle's swept region (|y| < {margin:.3g} m = robot radius "
                "+ `clear_of_plane`): it could be occupied at the end of the horizon. Put it at y >= "
                f"{margin:.3g} m."
            )

    @property
    def end0(self) -> np.ndarray:
        """World position of the obstacle's first fixed end (z = 0 along the rest line): the string's left
        end or the stick's pivot."""
        if self.obstacle == "stick":
            return np.array(self.pivot)
        return np.array([-0.5 * self.length, 0.0, 0.0])

    @property
    def chord_dir(self) -> np.ndarray:
        """Unit vector along the rest line, from ``end0`` to the other end (the stick's tip)."""
        return np.array([0.0, 0.0, -1.0]) if self.obstacle == "stick" else np.array([1.0, 0.0, 0.0])

    @property
    def up(self) -> np.ndarray:
        """Unit vector of positive deflection."""
        return np.array([1.0, 0.0, 0.0]) if self.obstacle == "stick" else np.array([0.0, 0.0, 1.0])


def obstacle_world_points(scenario: ScenarioConfig, z: np.ndarray, s: np.ndarray) -> np.ndarray:
    """World points ``end0 + z_j chord_dir + s_j up`` of obstacle nodes, shape ``s.shape + (3,)``."""
    z = np.asarray(z, dtype=float)
    s = np.asarray(s, dtype=float)
    return scenario.end0 + z[..., None] * scenario.chord_dir + s[..., None] * scenario.up


@dataclass(frozen=True, eq=False)
class ObstacleTruth:
    """The obstacle's true motion, queried at any time by linear interpolation between its frames.

    Attributes
    ----------
    field : DeflectionField
        Complete (unmasked) frames of the true deflection, times from the episode's clock.

    Notes
    -----
    Linear interpolation in time between frames ``dt`` apart errs by at most ``max|s_tt| dt^2 / 8``: for a
    70 mm, 4 Hz swing (``|s_tt| <= 44 m/s^2``) that is 4e-6 m at the simulator's 1130 fps and 1.1e-4 m at a
    recording's 226 fps.
    """

    field: DeflectionField

    def __post_init__(self) -> None:
        if not bool(self.field.mask.all()):
            raise DataError("The true obstacle motion must have no masked entries; fill or drop those frames.")

    def at(self, times: np.ndarray, z: np.ndarray | None = None) -> np.ndarray:
        """True deflection at ``times`` (clipped to the recorded span), shape ``(len(times), len(z))``."""
        f = self.field
        times = np.clip(np.atleast_1d(np.asarray(times, dtype=float)), f.t[0], f.t[-1])
        i = np.clip(np.searchsorted(f.t, times, side="right") - 1, 0, f.n_frames - 2)
        w = ((times - f.t[i]) / (f.t[i + 1] - f.t[i]))[:, None]
        s = (1.0 - w) * f.s[i] + w * f.s[i + 1]
        if z is None:
            return s
        return CubicSpline(f.z, s, axis=1)(np.asarray(z, dtype=float))


@dataclass(frozen=True, eq=False)
class Episode:
    """One episode: what the camera sees and how the obstacle really moves.

    Attributes
    ----------
    observed : DeflectionField
        Every camera frame of the episode (the closed loop reveals them causally).
    truth : ObstacleTruth
        The true motion, for the oracle and the collision check.
    t_start : float
        Time the robot starts [s]; frames before it are the observation window.
    t_end : float
        Last time the truth covers [s].
    label : str
        Where the episode comes from.
    camera : DeflectionField or None
        The frames as the camera sees them when it does not see the whole obstacle (a recording's positions
        inside the image; ``observed`` adds the fixed ends outside it); None: ``observed``. The nominal
        model's monitor reads these.
    """

    observed: DeflectionField
    truth: ObstacleTruth
    t_start: float
    t_end: float
    label: str
    camera: DeflectionField | None = None


def simulated_episode(
    seed: int,
    *,
    t_obs: float = 0.8,
    t_run: float = 2.0,
    horizon_s: float = 0.2,
    fps: float = 226.0,
    oversample: int = 5,
    n_points: int = 21,
) -> Episode:
    """An episode with the nonlinear simulated string (a density the model is not told), fresh noise.

    The seed draws the pluck point (0.55 to 0.8 of the length), the amplitude (70 to 100 mm, pulled down),
    the quartic stiffening (0 to 10 m^2/s^2, against a tension of 11.2: a frequency shift the learned
    ``h`` has to capture) and the
    noise (1 mm). The truth is the clean field at ``oversample * fps``; the camera sees every
    ``oversample``-th frame with noise.

    Raises
    ------
    ConfigError
        On a negative seed or non-positive durations.
    """
    seed = _episode_seed(seed, t_obs, t_run, horizon_s)
    rng = np.random.default_rng([seed, 6])
    cfg = StringConfig(
        n_points=n_points,
        fps=fps * oversample,
        duration=t_obs + t_run + horizon_s + 0.05,
        pluck_at=float(rng.uniform(0.55, 0.8)),
        amplitude=-float(rng.uniform(0.07, 0.10)),
        stiffening=float(rng.uniform(0.0, 10.0)),
        noise_std=0.001,
        seed=int(rng.integers(2**31 - 1)),
        rtol=1e-8,
        atol=1e-10,
    )
    sim = simulate_string(cfg)
    observed = sim.field.select_frames(step=oversample)
    observed = observed.replace(meta=dict(observed.meta, fps=float(fps)))
    return Episode(observed=observed, truth=ObstacleTruth(sim.clean), t_start=t_obs,
                   t_end=float(sim.clean.t[-1]), label=f"sim seed {seed}")


def stick_episode(
    seed: int,
    *,
    t_obs: float = 0.8,
    t_run: float = 2.0,
    horizon_s: float = 0.2,
    fps: float = 226.0,
    oversample: int = 5,
    n_points: int = 100,
    noise_std: float = 0.001,
) -> Episode:
    """An episode with the swinging stick of the nominal data set D0 (the nominal model's own world).

    The pendulum is D0's (:class:`piml_casadi.sim.StickConfig` defaults: released from rest at 0.04 to
    0.17 rad, white noise on its angular velocity), integrated with the same step (D0's 20 steps per frame
    at 226 fps); the seed draws the release and the noise. The truth is the clean field at
    ``oversample * fps``; the camera sees every ``oversample``-th frame at D0's ``n_points`` (100) with
    ``noise_std`` of white noise at every point but the pivot (the simulated string's camera: 1 mm). The
    nominal model's monitor is calibrated for that camera; seen at 21 points the resampled noise is
    correlated along the stick, which the calibration does not cover, and nearly every such stick is
    declared out of distribution.

    Raises
    ------
    ConfigError
        On a negative seed or non-positive durations.
    """
    seed = _episode_seed(seed, t_obs, t_run, horizon_s)
    if not (isinstance(noise_std, (int, float)) and math.isfinite(noise_std) and noise_std >= 0):
        raise ConfigError(f"`noise_std` must be a number >= 0 [m]; got {noise_std!r}.")
    rng = np.random.default_rng([seed, 7])
    substeps = max(1, round(StickConfig().substeps / oversample))
    clean = simulate_stick(StickConfig(n_points=n_points, fps=fps * oversample, substeps=substeps,
                                       duration=t_obs + t_run + horizon_s + 0.05, seed=int(rng.integers(2**31 - 1))))
    frames = clean.select_frames(step=oversample)
    noise = rng.normal(0.0, noise_std, size=frames.s.shape)
    noise[:, 0] = 0.0  # the pivot does not move
    meta = dict(frames.meta, fps=float(fps), provenance=dict(frames.meta["provenance"], camera_noise_std=noise_std))
    observed = frames.replace(s=frames.s + noise, meta=meta)
    return Episode(observed=observed, truth=ObstacleTruth(clean), t_start=t_obs, t_end=float(clean.t[-1]),
                   label=f"stick seed {seed}")


def _fill_masked(field: DeflectionField) -> DeflectionField:
    """Fill masked entries: in time per position, and in z where a position is never seen.

    Positions seen in some frames are interpolated linearly in time. Positions never seen (between a
    fitted clamp outside the image and the first tracked point) are interpolated linearly in z in each
    frame between their nearest seen neighbours (a clamp holds 0): the taut spring's shape there.
    """
    s = np.array(field.s, dtype=float)
    seen = field.mask.any(axis=0)
    if seen.sum() < 2:
        raise DataError("Fewer than two positions of the recording are ever observed; import it with other options.")
    for j in np.flatnonzero(seen):
        ok = field.mask[:, j]
        if not ok.all():
            s[~ok, j] = np.interp(field.t[~ok], field.t[ok], s[ok, j])
    for i in range(field.n_frames):
        s[i, ~seen] = np.interp(field.z[~seen], field.z[seen], s[i, seen])
    return field.replace(s=s, mask=np.ones_like(field.mask))


def recording_windows(path: str | Path, *, first_frame: int = 102) -> DeflectionField:
    """The recording from ``first_frame`` on (after the hand releases the spring), masked entries filled.

    The positions are those the camera sees, and the fixed ends are the fitted clamps outside the image, the
    field's span (``import_points(..., ends="fit")``, the package's default): the tracked ends at the image
    border move with the spring. :func:`recording_episode` adds the clamps for the planner.

    Raises
    ------
    RecordingError
        If the file is not a tracked-points recording.
    """
    return _fill_masked(import_points(path, frames=(first_frame, None), n_points=21, ends="fit"))


def _window_start(seed: int, n_starts: int) -> int:
    """Start frame of seed ``seed``'s window among ``n_starts`` possible ones (module function for tests)."""
    return min(n_starts - 1, int(math.floor((seed * _GOLDEN) % 1.0 * n_starts)))


def recording_episode(
    recording: DeflectionField,
    seed: int,
    *,
    t_obs: float = 0.8,
    t_run: float = 2.0,
    horizon_s: float = 0.2,
) -> Episode:
    """An episode replaying a window of a recording; the seed picks where the window starts.

    Seed ``s`` starts the window at the fraction ``frac(s * golden ratio)`` of the possible starts (a Weyl
    sequence): consecutive seeds give distinct windows spread evenly over the recording. (Independent
    random starts repeated 2 of 20 windows on rightdown and 1 on leftdown.)

    The camera sees the recording as it is (``Episode.camera``: the observed positions); the planner's
    forecasters read it with the clamps added as columns of zeros (``Episode.observed``,
    :meth:`DeflectionField.with_fixed_ends`: the planner's nodes run from one clamp to the other), and the
    truth the flight is checked against is that field without its noise
    (:func:`piml_casadi.motion.denoised`, the field GP's posterior mean over the window).

    Raises
    ------
    DataError
        If the recording is shorter than the observation window plus the run and one horizon.
    ConfigError
        On a negative or non-integer seed.
    """
    need = t_obs + t_run + horizon_s
    if recording.duration < need:
        raise DataError(
            f"The recording spans {recording.duration:.2f} s; an episode needs {need:.2f} s (observation window "
            f"{t_obs} s + run {t_run} s + horizon {horizon_s} s). Use a longer recording or shorten `t_obs`/`t_run`."
        )
    seed = _seed(seed)
    fps = recording.fps or 1.0 / float(np.median(np.diff(recording.t)))
    n_need = int(math.ceil(need * fps)) + 2
    first = _window_start(seed, recording.n_frames - n_need + 1)
    window = recording.select_frames(first, first + n_need)
    window = window.replace(t=window.t - window.t[0])
    full = window.with_fixed_ends()
    return Episode(observed=full, truth=ObstacleTruth(denoised(full)), t_start=t_obs, t_end=float(window.t[-1]),
                   label=f"{recording.meta.get('source', 'recording')} from frame {int(window.frame_numbers[0])}",
                   camera=None if full is window else window)
