"""The paper's nominal data set D0: a rigid stick swinging as a noisy pendulum.

The paper trains its nominal 10-in-5-out LSTM on "the oscillatory motion of a rigid body governed by
near-linear dynamics" with "Gaussian white noise introduced to the angular velocity", each sample "100
discrete points along the rigid body". This module simulates that: a rigid stick pivoted at one end,

    d theta = omega dt,    d omega = -(g / l) sin(theta) dt + sigma dW,

released from rest at a random angle, observed at ``n_points`` points along the stick.

What "deflection" means for a stick. A deflection field measures the transverse displacement of a
slender body from its rest line. For the stick the rest line is its hanging (vertical) position through
the pivot; a point at distance ``z`` along the stick from the pivot is displaced perpendicular to that
line by

    s(t, z) = z sin(theta(t)),

positive towards positive ``theta``. So ``z`` runs from the pivot (``s = 0``, the one fixed end) to the
free tip (``s = length sin theta``), and the field has the same units and, with the defaults, the same
scale as the spring: a 0.4191 m stick swinging up to 0.17 rad moves its tip by up to about 70 mm, the
spring's peak deflection. (Measuring the deflection from the chord between the two ends, as the import of
recordings does for a string fixed at both ends, would give zero for a rigid stick.)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from .._errors import ConfigError
from ..field import DeflectionField
from .._validate import check_int, check_nonnegative, check_number, check_positive
from ._string import DEFAULT_LENGTH, _normalise

__all__ = ["StickConfig", "simulate_stick", "stick_dataset", "stick_angles"]


@dataclass(frozen=True, kw_only=True)
class StickConfig:
    """Configuration of :func:`simulate_stick`.

    Parameters
    ----------
    n_points : int
        Observed points along the stick, evenly spaced from the pivot to the tip (>= 2; the paper uses 100).
    fps : float
        Frame rate [1/s]. The paper does not state D0's rate; 226, the camera's rate, makes D0 frames
        directly comparable with the recordings the nominal predictor is applied to.
    duration : float
        Time of the last frame [s]; frames at ``k / fps`` for ``k = 0 .. floor(duration * fps)``.
    length : float
        Length of the stick [m] (the span of the observed points).
    gravity : float
        Gravitational acceleration ``g`` [m/s^2].
    pendulum_length : float or None
        Length ``l`` of the equivalent simple pendulum in ``theta'' = -(g/l) sin theta`` [m]. None uses
        ``2/3 length``, that of a uniform stick pivoted at its end (moment of inertia ``m L^2 / 3``,
        gravity torque ``m g (L/2) sin theta``), about 0.94 Hz for the default length.
    max_angle : float
        Largest initial angle [rad], in (0, pi/2). The initial angle's magnitude is drawn uniformly from
        ``[max_angle / 4, max_angle]`` with a random sign, so every trajectory visibly swings; the default
        0.17 rad keeps the motion near-linear (``sin theta`` within 0.5% of ``theta``).
    angular_velocity_noise : float
        Intensity ``sigma`` of the white noise on the angular velocity [rad s^-3/2]: over a time ``dt``
        the noise adds a Gaussian of standard deviation ``sigma sqrt(dt)`` to ``omega``.
    substeps : int
        Integrator steps per frame (>= 1); see :func:`stick_angles`.
    noise_std : float
        Standard deviation of the white Gaussian observation noise [m] added to the observed deflection
        of every point but the pivot (the fixed end, known exactly as the string's clamped ends are), a
        camera's tracking noise. The default 0 observes the stick exactly.
    seed : int
        Seed of the initial angle, the angular-velocity noise and the observation noise (non-negative).

    Raises
    ------
    ConfigError
        If any value is out of range.
    """

    n_points: int = 100
    fps: float = 226.0
    duration: float = 2.0
    length: float = DEFAULT_LENGTH
    gravity: float = 9.81
    pendulum_length: float | None = None
    max_angle: float = 0.17
    angular_velocity_noise: float = 0.05
    substeps: int = 20
    noise_std: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        _normalise(self, "n_points", check_int(self.n_points, "n_points", minimum=2))
        for name in ("fps", "duration", "length", "gravity"):
            _normalise(self, name, check_positive(getattr(self, name), name))
        if self.pendulum_length is None:
            _normalise(self, "pendulum_length", 2.0 * self.length / 3.0)
        _normalise(self, "pendulum_length", check_positive(self.pendulum_length, "pendulum_length"))
        _normalise(self, "max_angle", check_number(self.max_angle, "max_angle", low=0.0, high=math.pi / 2))
        _normalise(
            self, "angular_velocity_noise", check_nonnegative(self.angular_velocity_noise, "angular_velocity_noise")
        )
        _normalise(self, "substeps", check_int(self.substeps, "substeps", minimum=1))
        _normalise(self, "noise_std", check_nonnegative(self.noise_std, "noise_std"))
        _normalise(self, "seed", check_int(self.seed, "seed", minimum=0))

    @property
    def n_frames(self) -> int:
        """Number of frames, ``floor(duration * fps) + 1``."""
        return int(math.floor(self.duration * self.fps + 1e-9)) + 1

    @property
    def angular_frequency(self) -> float:
        """Small-angle angular frequency ``sqrt(g / l)`` [rad/s]."""
        return math.sqrt(self.gravity / self.pendulum_length)

    def times(self) -> np.ndarray:
        """Frame times ``k / fps`` [s]."""
        return np.arange(self.n_frames) / float(self.fps)


def stick_angles(config: StickConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """Angle and angular velocity at the frame times, and the initial angle.

    The SDE is integrated with ``substeps`` steps per frame of the splitting
    "half kick, drift, half kick, noise kick" (velocity Verlet for the deterministic pendulum, which is
    symplectic and second order, followed by the exact increment ``sigma sqrt(h) xi`` of the noise on
    omega). With the default 20 substeps at 226 fps the step is 2.2e-4 s, ``omega h ~ 1e-3``, so the
    deterministic error over a trajectory is around 1e-7 rad, far below the noise.

    Returns
    -------
    theta, omega : ndarray (T,)
        Angle [rad] and angular velocity [rad/s] at the frame times.
    theta0 : float
        The initial angle [rad] (released from rest).
    """
    rng = np.random.default_rng(config.seed)
    theta0 = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.25 * config.max_angle, config.max_angle))
    n = config.n_frames
    m = config.substeps
    h = 1.0 / (config.fps * m)
    k = config.gravity / config.pendulum_length
    kicks = config.angular_velocity_noise * math.sqrt(h) * rng.standard_normal((n - 1, m))
    theta = np.empty(n)
    omega = np.empty(n)
    th, om = theta0, 0.0
    theta[0], omega[0] = th, om
    for i in range(n - 1):
        for j in range(m):
            om -= 0.5 * h * k * math.sin(th)
            th += h * om
            om -= 0.5 * h * k * math.sin(th)
            om += kicks[i, j]
        theta[i + 1], omega[i + 1] = th, om
    return theta, omega, theta0


def simulate_stick(config: StickConfig | None = None, **overrides: object) -> DeflectionField:
    """Simulate one D0 trajectory: the noisy pendulum stick observed along its length.

    Parameters
    ----------
    config : StickConfig, optional
        The configuration; default ``StickConfig()``.
    **overrides
        Fields of :class:`StickConfig` to change. When ``length`` changes and ``pendulum_length`` is not
        given, a default ``pendulum_length`` is re-derived for it.

    Returns
    -------
    DeflectionField
        ``s[t, z] = z sin(theta(t))`` (plus the observation noise, if ``noise_std > 0``) at ``n_points``
        positions from the pivot (``z = 0``) to the tip, source ``"simulate:stick"``; the provenance holds the configuration, the initial angle and the
        angle and angular velocity at every frame.

    Raises
    ------
    ConfigError
        On an invalid configuration or an unknown override.

    Examples
    --------
    >>> f = simulate_stick(duration=0.1, seed=3)
    >>> f.s.shape
    (23, 100)
    """
    config = _resolve(config, overrides)
    theta, omega, theta0 = stick_angles(config)
    z = np.linspace(0.0, config.length, config.n_points)
    s = np.sin(theta)[:, None] * z[None, :]
    if config.noise_std > 0:
        # Its own stream, so the motion of a seed does not depend on whether it is observed with noise.
        noise = np.random.default_rng([config.seed, 1]).normal(0.0, config.noise_std, size=s.shape)
        noise[:, 0] = 0.0
        s = s + noise
    meta = {
        "fps": float(config.fps),
        "source": "simulate:stick",
        "provenance": {
            "config": asdict(config),
            "model": "theta'' = -(g/l) sin(theta) + sigma * white noise on omega; s = z sin(theta)",
            "observation_noise": (
                f"white Gaussian, std {config.noise_std:g} m, on every point but the pivot"
                if config.noise_std > 0 else "none"
            ),
            "initial_angle_rad": theta0,
            "angular_frequency_rad_s": config.angular_frequency,
            "theta_rad": theta.tolist(),
            "omega_rad_s": omega.tolist(),
        },
    }
    return DeflectionField(t=config.times(), z=z, s=s, meta=meta)


def stick_dataset(*, n_trajectories: int, seed: int = 0, **config_overrides: object) -> list[DeflectionField]:
    """A D0 data set: independent stick trajectories with seeds derived from ``seed``.

    Trajectory ``i`` uses the seed drawn from child ``i`` of ``numpy.random.SeedSequence(seed)``, so the
    data set is deterministic for a given ``seed``, trajectories are statistically independent, and the
    first ``k`` trajectories do not depend on ``n_trajectories``.

    Parameters
    ----------
    n_trajectories : int
        Number of trajectories (>= 1).
    seed : int
        Base seed (non-negative).
    **config_overrides
        Fields of :class:`StickConfig` other than ``seed`` (which is the base seed above).

    Returns
    -------
    list of DeflectionField
        One field per trajectory, each with its own random initial angle and noise.

    Raises
    ------
    ConfigError
        On a bad count, seed or override.
    """
    check_int(n_trajectories, "n_trajectories", minimum=1)
    check_int(seed, "seed", minimum=0)
    base = _resolve(None, config_overrides)
    children = np.random.SeedSequence(seed).spawn(n_trajectories)
    # 53-bit seeds stay exact in any JSON reader.
    seeds = [int(c.generate_state(1, dtype=np.uint64)[0] >> np.uint64(11)) for c in children]
    fields = asdict(base)
    return [simulate_stick(StickConfig(**dict(fields, seed=s))) for s in seeds]


def _resolve(config: StickConfig | None, overrides: dict) -> StickConfig:
    if config is None:
        config = StickConfig()
    elif not isinstance(config, StickConfig):
        raise ConfigError(f"`config` must be a StickConfig; got {type(config).__name__}.")
    if not overrides:
        return config
    unknown = set(overrides) - set(StickConfig.__dataclass_fields__)
    if unknown:
        raise ConfigError(f"Unknown StickConfig fields {sorted(unknown)}; see help(StickConfig).")
    fields = asdict(config)
    if (
        "length" in overrides
        and "pendulum_length" not in overrides
        and math.isclose(config.pendulum_length, 2.0 * config.length / 3.0)
    ):
        fields["pendulum_length"] = None  # the default was in use: re-derive it from the new length
    fields.update(overrides)
    return StickConfig(**fields)
