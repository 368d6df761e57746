"""Ground-truth simulator of the nonlinear damped string.

The string has unit mass density, fixed ends at ``z = 0`` and ``z = L`` and the energy density

    h(p, q) = p^2 / 2 + T (sqrt(1 + q^2) - 1) + b q^4 / 4,

the exact elastic energy of a string under tension ``T`` that stretches when it deflects (the geometric
nonlinearity; softening in the stress ``T q / sqrt(1 + q^2)``) plus an optional quartic stiffening ``b``.
It is released from rest in a smoothed triangular shape, as the recorded spring is pulled down at a point
and let go, integrated on a fine staggered grid (:class:`piml_casadi.pde.StringPDE`) with a tight adaptive
integrator, sampled at the camera frame rate, interpolated to the observed points and observed with
Gaussian noise. Because the density is known, a learned Hamiltonian can be compared with the truth.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
from scipy.interpolate import CubicSpline

from .._errors import ConfigError, DataError
from .._validate import check_fraction, check_int, check_nonnegative, check_number, check_positive
from ..field import DeflectionField
from ..pde import DAMPING_STRUCTURES, StringPDE

__all__ = [
    "StringDensity",
    "StringConfig",
    "StringSimulation",
    "simulate_string",
    "default_damping",
    "pluck_shape",
    "DEFAULT_LENGTH",
    "DEFAULT_TENSION",
    "DEFAULT_HALF_LIFE",
]

#: Distance between the fixed ends of the recorded spring [m] (the shared recordings' spring).
DEFAULT_LENGTH = 0.4191
#: Tension per unit density [m^2/s^2] giving the recorded spring's fundamental of 4.0 Hz:
#: the linear wave speed is sqrt(T), so f1 = sqrt(T) / (2 L) and T = (2 L f1)^2.
DEFAULT_TENSION = (2.0 * DEFAULT_LENGTH * 4.0) ** 2
#: Time in which the first mode's amplitude halves with the default damping [s]. The first proper
#: orthogonal mode of the recordings (frames 102 onwards, 20 points) decays with a Hilbert-envelope
#: half-life of 0.95 s (rightdown) and 1.22 s (leftdown).
DEFAULT_HALF_LIFE = 1.1


def _normalise(obj: object, name: str, value: object) -> None:
    """Store a validated value as a plain Python number (JSON-serialisable provenance)."""
    object.__setattr__(obj, name, value)


def default_damping(damping: str, *, length: float = DEFAULT_LENGTH, half_life: float = DEFAULT_HALF_LIFE) -> float:
    """Damping coefficient that halves the first mode's amplitude in ``half_life`` seconds.

    For small damping the amplitude of mode ``n`` decays as ``exp(-gamma_n t)`` with
    ``gamma_n = c k_n^2 / 2`` for structural damping (``k_n = n pi / L``) and ``gamma_n = c / 2`` for
    viscous damping, so ``c = 2 ln 2 / (half_life k_1^2)`` or ``c = 2 ln 2 / half_life``.

    Parameters
    ----------
    damping : {"viscous", "structural"}
        Damping structure.
    length : float
        Distance between the fixed ends [m].
    half_life : float
        Time in which the first mode's amplitude halves [s].

    Returns
    -------
    float
        The coefficient ``c`` (m^2/s for structural, 1/s for viscous damping).
    """
    if damping not in DAMPING_STRUCTURES:
        raise ConfigError(f"`damping` must be one of {DAMPING_STRUCTURES}; got {damping!r}.")
    check_positive(length, "length")
    check_positive(half_life, "half_life")
    gamma = math.log(2.0) / half_life
    if damping == "viscous":
        return 2.0 * gamma
    return 2.0 * gamma / (math.pi / length) ** 2


@dataclass(frozen=True, kw_only=True)
class StringDensity:
    """Energy density of the nonlinear string, ``h = p^2/2 + T (sqrt(1+q^2) - 1) + b q^4/4``.

    Parameters
    ----------
    tension : float
        Tension per unit mass density ``T`` [m^2/s^2] (> 0); the small-amplitude wave speed is sqrt(T).
    stiffening : float
        Quartic stiffening coefficient ``b`` [m^2/s^2] (>= 0).

    Notes
    -----
    ``h`` is convex in ``p`` and, for ``b >= 0``, in ``q`` (``d2h/dq2 = T (1+q^2)^(-3/2) + 3 b q^2 > 0``),
    so the energy is a norm-like function of the state and the string is stable. With ``b = 0`` the
    stress grows more slowly than linearly in the strain, so large oscillations are slower than small
    ones (softening); a large enough ``b`` reverses that.
    """

    tension: float = DEFAULT_TENSION
    stiffening: float = 0.0

    def __post_init__(self) -> None:
        _normalise(self, "tension", check_positive(self.tension, "tension"))
        _normalise(self, "stiffening", check_nonnegative(self.stiffening, "stiffening"))

    def h(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Energy density at each ``(p, q)`` (broadcasting numpy arrays)."""
        p = np.asarray(p, dtype=float)
        q = np.asarray(q, dtype=float)
        # sqrt(1+q^2) - 1 written as q^2 / (sqrt(1+q^2) + 1) to avoid cancellation at small q.
        return 0.5 * p**2 + self.tension * q**2 / (np.sqrt(1.0 + q**2) + 1.0) + 0.25 * self.stiffening * q**4

    def grad(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Partial derivatives ``(dh/dp, dh/dq) = (p, T q / sqrt(1+q^2) + b q^3)``, each of the broadcast shape."""
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        return p.copy(), self.tension * q / np.sqrt(1.0 + q**2) + self.stiffening * q**3

    def hessian(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Second derivatives ``(d2h/dp2, d2h/dpdq, d2h/dq2)``, each of the broadcast shape of p and q."""
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        hqq = self.tension * (1.0 + q**2) ** -1.5 + 3.0 * self.stiffening * q**2
        return np.ones_like(p), np.zeros_like(p), hqq

    @property
    def wave_speed(self) -> float:
        """Small-amplitude wave speed ``sqrt(T)`` [m/s]."""
        return math.sqrt(self.tension)

    def linear_frequency(self, length: float, mode: int = 1) -> float:
        """Small-amplitude, undamped frequency of mode ``n`` of a string of ``length``: ``n sqrt(T) / (2 L)`` [Hz]."""
        return mode * self.wave_speed / (2.0 * length)


@dataclass(frozen=True, kw_only=True)
class StringConfig:
    """Configuration of :func:`simulate_string`.

    Parameters
    ----------
    n_points : int
        Observed positions along the string, evenly spaced and including the two fixed ends (>= 3).
    fps : float
        Frame rate of the observations [1/s]; the recordings use 226.
    duration : float
        Time from release to the last frame [s]; frames are at ``k / fps`` for
        ``k = 0 .. floor(duration * fps)``.
    length : float
        Distance between the fixed ends [m].
    tension, stiffening : float
        Parameters of the true :class:`StringDensity`. The default tension gives a 4.0 Hz fundamental on
        the default length, like the recorded spring.
    damping : {"structural", "viscous"}
        Damping structure; the recordings favour structural damping.
    c : float or None
        Damping coefficient (>= 0; 0 conserves energy). None picks :func:`default_damping` for the
        damping structure and length: the first mode's amplitude halves in ``DEFAULT_HALF_LIFE`` = 1.1 s,
        as in the recordings.
    pluck_at : float
        Where the string is pulled, as a fraction of the length (strictly between 0 and 1).
    amplitude : float
        Signed peak initial deflection [m]; negative means pulled down, like the recordings.
    pluck_width : float
        Smoothing of the kink at the pluck point, as a fraction of the length: the triangle is convolved
        with a Gaussian of this standard deviation (0 keeps the sharp kink). In [0, 0.25].
    noise_std : float
        Standard deviation of the Gaussian observation noise [m] added to the interior points (the fixed
        ends are exactly zero, as in imported recordings, which measure deflection from the chord).
    fine_points : int
        Nodes of the fine simulation grid (>= n_points and >= 5).
    rtol, atol : float
        Tolerances of the adaptive integrator (DOP853). With the defaults the integrator's error is
        below 1e-8 m (measured against rtol 1e-12 over 1 s: 3.7e-9 m), five orders below the 1 mm noise.
    seed : int
        Seed of the observation noise (non-negative); the clean field does not depend on it.

    Raises
    ------
    ConfigError
        If any value is out of range.
    """

    n_points: int = 20
    fps: float = 226.0
    duration: float = 1.0
    length: float = DEFAULT_LENGTH
    tension: float = DEFAULT_TENSION
    stiffening: float = 0.0
    damping: Literal["structural", "viscous"] = "structural"
    c: float | None = None
    pluck_at: float = 0.7
    amplitude: float = -0.07
    pluck_width: float = 0.05
    noise_std: float = 0.001
    fine_points: int = 101
    rtol: float = 1e-9
    atol: float = 1e-11
    seed: int = 0

    def __post_init__(self) -> None:
        _normalise(self, "n_points", check_int(self.n_points, "n_points", minimum=3))
        _normalise(self, "fine_points", check_int(self.fine_points, "fine_points", minimum=5))
        if self.fine_points < self.n_points:
            raise ConfigError(
                f"`fine_points` ({self.fine_points}) must be >= `n_points` ({self.n_points}): the fine grid "
                "must resolve at least the observed points."
            )
        for name in ("fps", "duration", "length", "tension"):
            _normalise(self, name, check_positive(getattr(self, name), name))
        _normalise(self, "stiffening", check_nonnegative(self.stiffening, "stiffening"))
        if self.damping not in DAMPING_STRUCTURES:
            raise ConfigError(f"`damping` must be one of {DAMPING_STRUCTURES}; got {self.damping!r}.")
        if self.c is None:
            _normalise(self, "c", default_damping(self.damping, length=self.length))
        _normalise(self, "c", check_nonnegative(self.c, "c"))
        _normalise(self, "pluck_at", check_fraction(self.pluck_at, "pluck_at"))
        _normalise(self, "amplitude", check_number(self.amplitude, "amplitude"))
        if abs(self.amplitude) > self.length:
            raise ConfigError(
                f"`amplitude` ({self.amplitude} m) must not exceed the length ({self.length} m) in magnitude."
            )
        _normalise(
            self, "pluck_width", check_number(self.pluck_width, "pluck_width", low=0.0, high=0.25, closed="lowhigh")
        )
        _normalise(self, "noise_std", check_nonnegative(self.noise_std, "noise_std"))
        for name in ("rtol", "atol"):
            _normalise(self, name, check_fraction(getattr(self, name), name))
        _normalise(self, "seed", check_int(self.seed, "seed", minimum=0))

    @property
    def density(self) -> StringDensity:
        """The true energy density."""
        return StringDensity(tension=self.tension, stiffening=self.stiffening)

    @property
    def n_frames(self) -> int:
        """Number of frames, ``floor(duration * fps) + 1``."""
        return int(math.floor(self.duration * self.fps + 1e-9)) + 1

    def times(self) -> np.ndarray:
        """Frame times ``k / fps`` [s]."""
        return np.arange(self.n_frames) / float(self.fps)


@dataclass(frozen=True, eq=False)
class StringSimulation:
    """Result of :func:`simulate_string`.

    Attributes
    ----------
    field : DeflectionField
        Noisy observations at ``n_points`` positions (ends included) and ``fps``.
    clean : DeflectionField
        The same field without noise.
    energy : ndarray (T,)
        Discrete energy of the fine-grid solution at each frame [J per unit density].
    dissipation : ndarray (T,)
        Dissipated power of the fine-grid solution at each frame (``dH/dt = -dissipation``).
    density : StringDensity
        The true energy density.
    pde : StringPDE
        The fine-grid discretization that was integrated.
    states : ndarray (T, 2 fine_points - 3)
        Fine-grid states ``(p interior nodes, q cells)`` at each frame, in :class:`StringPDE` layout.
    config : StringConfig
        The configuration (with ``c`` resolved).
    nfev : int
        Right-hand-side evaluations the integrator used.
    """

    field: DeflectionField
    clean: DeflectionField
    energy: np.ndarray
    dissipation: np.ndarray
    density: StringDensity
    pde: StringPDE
    states: np.ndarray
    config: StringConfig
    nfev: int


def pluck_shape(z: np.ndarray, *, length: float, pluck_at: float, amplitude: float, width: float) -> np.ndarray:
    """Smoothed triangle: the string pulled to ``amplitude`` at ``pluck_at * length``.

    The sharp triangle (zero at both ends, ``amplitude`` at the pluck point) is convolved with a Gaussian of
    standard deviation ``width * length`` applied to its odd periodic extension, i.e. its sine-series
    coefficients are multiplied by ``exp(-(n pi width)^2 / 2)``; this keeps the ends exactly zero and the
    shape smooth. The result is rescaled so its extreme value is exactly ``amplitude``.
    """
    z = np.asarray(z, dtype=float)
    a = pluck_at
    u = z / length
    if width == 0.0:
        shape = np.where(u <= a, u / a, (1.0 - u) / (1.0 - a))
        return amplitude * shape
    # Terms beyond exp(-(n pi w)^2/2) < 1e-17 do not change a double.
    n_max = int(min(20000, math.ceil(9.0 / (math.pi * width))))
    n = np.arange(1, n_max + 1)
    b = 2.0 * np.sin(n * np.pi * a) / (n**2 * np.pi**2 * a * (1.0 - a)) * np.exp(-0.5 * (n * np.pi * width) ** 2)
    shape = np.sin(np.pi * np.outer(u, n)) @ b
    # Rescale on a dense grid so the peak is the requested amplitude wherever z is sampled.
    ud = np.linspace(0.0, 1.0, 4001)
    peak = np.abs(np.sin(np.pi * np.outer(ud, n)) @ b).max()
    return amplitude * shape / peak


def simulate_string(config: StringConfig | None = None, **overrides: object) -> StringSimulation:
    """Simulate the nonlinear damped string released from a pulled shape.

    Parameters
    ----------
    config : StringConfig, optional
        The configuration; default ``StringConfig()``.
    **overrides
        Fields of :class:`StringConfig` to change (``simulate_string(duration=0.5)``). When ``damping``
        or ``length`` changes and ``c`` is not given, a default ``c`` is re-derived for them.

    Returns
    -------
    StringSimulation
        Fields ``field`` (noisy), ``clean``, ``energy``, ``dissipation``, ``density``, ``pde``,
        ``states``, ``config``, ``nfev``.

    Raises
    ------
    ConfigError
        On an invalid configuration or an unknown override.
    DataError
        If the integrator fails.

    Notes
    -----
    The string is integrated with DOP853 (an explicit 8th-order adaptive Runge-Kutta method) on
    ``fine_points`` nodes with ``rtol``/``atol`` from the config; dense output at the frame times avoids
    any step-size dependence of the sampling. The discretization error of the fine grid on the first
    mode's frequency is about ``(pi / (fine_points - 1))^2 / 24`` relative (4e-5 for 101 nodes); against
    a 401-node grid the default 101-node run differs by at most 3e-5 m over 1 s (second order in dz, so
    that is also about its distance from the continuous string), 3% of the 1 mm noise. The cubic-spline
    interpolation to the observed points adds an error of order ``dz^4 s''''``, below 1e-5 m.

    The observed field's metadata has source ``"simulate:string"`` and its provenance holds the full
    configuration and the true density parameters.

    Examples
    --------
    >>> sim = simulate_string(duration=0.2, n_points=10)
    >>> sim.field.s.shape
    (46, 10)
    """
    if config is None:
        config = StringConfig()
    if overrides:
        unknown = set(overrides) - set(StringConfig.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"Unknown StringConfig fields {sorted(unknown)}; see help(StringConfig).")
        fields = asdict(config)
        if (
            "c" not in overrides
            and {"damping", "length"} & set(overrides)
            and math.isclose(config.c, default_damping(config.damping, length=config.length))
        ):
            fields["c"] = None  # the default c was in use: re-derive it for the new structure or length
        fields.update(overrides)
        config = StringConfig(**fields)
    elif not isinstance(config, StringConfig):
        raise ConfigError(f"`config` must be a StringConfig; got {type(config).__name__}.")

    density = config.density
    pde = StringPDE(density, grid=config.fine_points, length=config.length, damping=config.damping, c=config.c)
    s0 = pluck_shape(
        pde.z, length=config.length, pluck_at=config.pluck_at, amplitude=config.amplitude, width=config.pluck_width
    )
    x0 = pde.state_from_deflection(s0)
    t = config.times()
    sol = pde.solve(x0, t, method="DOP853", rtol=config.rtol, atol=config.atol)
    if not sol.success or not np.all(np.isfinite(sol.x)):
        raise DataError(f"The string simulation failed: {sol.message}. Loosen `rtol`/`atol` or shorten `duration`.")

    z_out = np.linspace(0.0, config.length, config.n_points)
    s_clean = CubicSpline(pde.z, sol.s, axis=1)(z_out)
    s_clean[:, 0] = 0.0
    s_clean[:, -1] = 0.0  # exactly fixed ends (the spline already gives ~1e-17)
    rng = np.random.default_rng(config.seed)
    noise = rng.normal(0.0, config.noise_std, size=s_clean.shape) if config.noise_std > 0 else np.zeros_like(s_clean)
    noise[:, [0, -1]] = 0.0
    s_noisy = s_clean + noise

    cfg = asdict(config)
    meta = {
        "fps": float(config.fps),
        "source": "simulate:string",
        "provenance": {
            "config": cfg,
            "density": {
                "form": "p^2/2 + tension*(sqrt(1+q^2)-1) + stiffening*q^4/4",
                "tension": float(config.tension),
                "stiffening": float(config.stiffening),
            },
            "damping": {"structure": config.damping, "c": float(config.c)},
            "linear_f1_hz": density.linear_frequency(config.length),
            "integrator": {"method": "DOP853", "rtol": config.rtol, "atol": config.atol, "nfev": sol.nfev},
        },
    }
    clean_meta = dict(meta, provenance=dict(meta["provenance"], noise="none"))
    field = DeflectionField(t=t, z=z_out, s=s_noisy, meta=meta)
    clean = DeflectionField(t=t, z=z_out, s=s_clean, meta=clean_meta)
    return StringSimulation(
        field=field,
        clean=clean,
        energy=pde.energy(sol.x),
        dissipation=pde.dissipation(sol.x),
        density=density,
        pde=pde,
        states=sol.x,
        config=config,
        nfev=sol.nfev,
    )
