"""The export's options (:class:`ExportConfig`) and result (:class:`ExportedModel`), and the names it uses."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from .._errors import ConfigError
from .._validate import check_fraction, check_int, check_number, check_positive

__all__ = ["ExportConfig", "ExportedModel", "FUNCTION_NAMES", "MANIFEST_SCHEMA", "MANIFEST_VERSION"]

FUNCTION_NAMES = ("hamiltonian", "hamiltonian_var", "energy", "rhs", "step", "rollout", "forecast", "deflection_at",
                  "deflection_stage", "estimate")
MANIFEST_SCHEMA = "piml-casadi/export"
MANIFEST_VERSION = 1
SampleForm = Literal["chebyshev", "exact"]
StdForm = Literal["sampled", "linearised"]


@dataclass(frozen=True, kw_only=True)
class ExportConfig:
    """Options of :func:`export_functions`.

    Parameters
    ----------
    horizon : int
        Number N of future steps in ``rollout`` and ``forecast`` (>= 1).
    dt : float
        Step [s] of the fixed-step integrator in ``rollout`` and ``forecast`` (``step`` takes its own).
    grid : int
        Number M of grid nodes, fixed ends included (>= 3).
    samples : int
        Number K of pathwise sample densities in the forecast ensemble (>= 2, so that a std exists).
    seed : int
        Seed of the sample draw (non-negative; the ensemble is fixed at export time).
    sample_form : {"chebyshev", "exact"}
        Compact samples (default; fast, approximation measured): each member a Chebyshev polynomial in
        ``p`` times cubic splines in ``q`` (:class:`ChebyshevSplineDensity`), or the exact closed-form
        samples (slow: for checks).
    cheb_max_degree : int
        Highest degree in ``p`` the rule may pick.
    cheb_tol : float
        Target relative RMS gradient error of the compact samples on the data region.
    spline_max_knots : int
        Most knots in ``q`` the rule may pick (>= 16); the coefficient tables, not the work per
        evaluation, grow with the knots.
    region_margin : float
        The fit region is the bounding box of the model's data points widened by this fraction of its
        span on each side.
    parametric : bool
        If True, ``hamiltonian``, ``energy``, ``rhs``, ``step`` and ``rollout`` take the mean's expansion
        weights as an extra input ``w`` (2n x 1) instead of baking them in, for online updates without
        rebuilding; the fitted values are in the manifest (``parameters.w``).
    state_std : {"sampled", "linearised"}
        How ``forecast`` carries the initial-state covariance ``x0_chol x0_chol^T`` into its std.
        ``"sampled"``: sample ``k`` starts from ``x0 + x0_chol xi_k`` (fixed draws, centred so that they
        average to zero), the spread of the ensemble holds both the model's and the state's
        uncertainty. ``"linearised"``: every sample starts from ``x0`` and the state's variance is added,
        carried along the mean trajectory by the step's Jacobian, ``L_{j+1} = (d step / d x) L_j``
        (exact for a linear model, no sampling error), as the package's own forecaster does.
    anchor : tuple of float
        World coordinates [m] of the left fixed end, used by ``deflection_at`` and ``deflection_stage``:
        two numbers (in the plane ``Z = 0``) or three.
    angle : float
        Direction [rad] of the chord from the left to the right end, about the world Z axis: the chord
        runs along ``t = (cos a, sin a, 0)``.
    roll : float
        Rotation [rad] of the deflection direction about the chord: the deflection is along
        ``n = (-sin a cos r, cos a cos r, sin r)`` (``r = 0``: the chord's left normal in the XY plane).
    stage_points : int
        Number P of positions ``deflection_stage`` queries at once (its input ``z`` is P x 1).
    window : int
        Frames W that ``estimate`` reads (the most recent ones), as the moving-horizon estimator's window.
    estimate_modes : int
        Sine modes of deflection and of velocity that ``estimate`` fits (at most ``grid - 2``: more
        alias on the grid).
    frame_dt : float, optional
        Interval [s] between the frames given to ``estimate`` (evenly spaced); default ``dt``.
    observed_z : tuple of float, optional
        Positions [m] along the obstacle at which the frames given to ``estimate`` are observed, in the
        observations' coordinates (strictly increasing); default the grid nodes ``z0 + z``.
    z0 : float
        Position of the left fixed end in the observations' coordinates [m].
    observation_noise : bool
        ``estimate`` weighs the camera's noise the model's field GP found (white plus shared by each
        frame) when it computes the covariance, as the package's forecaster does; False (or a model that
        does not carry it): white noise of the variance of the fit's residuals.
    """

    horizon: int = 50
    dt: float = 0.005
    grid: int = 20
    samples: int = 16
    seed: int = 0
    sample_form: SampleForm = "chebyshev"
    cheb_max_degree: int = 12
    cheb_tol: float = 1e-6
    spline_max_knots: int = 1024
    region_margin: float = 0.1
    parametric: bool = False
    state_std: StdForm = "sampled"
    anchor: tuple[float, ...] = (0.0, 0.0, 0.0)
    angle: float = 0.0
    roll: float = 0.0
    stage_points: int = 1
    window: int = 40
    estimate_modes: int = 6
    frame_dt: float | None = None
    observed_z: tuple[float, ...] | None = None
    z0: float = 0.0
    observation_noise: bool = True

    def __post_init__(self) -> None:
        for name, minimum, maximum, reason in (
            ("horizon", 1, None, ""),
            ("grid", 3, None, "(two fixed ends and an interior node)"),
            ("samples", 2, None, "(an ensemble std needs two members)"),
            ("seed", 0, None, ""),
            ("cheb_max_degree", 2, 30, ""),
            ("spline_max_knots", 16, 1 << 16, ""),
            ("window", 5, None, "(frames)"),
            ("stage_points", 1, None, ""),
            ("estimate_modes", 1, None, ""),
        ):
            value = check_int(getattr(self, name), name, minimum=minimum, maximum=maximum, reason=reason)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "dt", check_positive(self.dt, "dt", unit="seconds"))
        if self.sample_form not in ("chebyshev", "exact"):
            raise ConfigError(f"`sample_form` must be 'chebyshev' or 'exact'; got {self.sample_form!r}.")
        check_fraction(self.cheb_tol, "cheb_tol")
        if not (0 <= self.region_margin <= 10):
            raise ConfigError(f"`region_margin` must be in [0, 10]; got {self.region_margin}.")
        if self.state_std not in ("sampled", "linearised"):
            raise ConfigError(f"`state_std` must be 'sampled' or 'linearised'; got {self.state_std!r}.")
        anchor = tuple(float(a) for a in self.anchor)
        if len(anchor) not in (2, 3) or not all(map(math.isfinite, anchor)):
            raise ConfigError(f"`anchor` must be two or three finite numbers (world X, Y[, Z] in m); got {self.anchor}.")
        object.__setattr__(self, "anchor", anchor + (0.0,) * (3 - len(anchor)))
        for name in ("angle", "roll", "z0"):
            object.__setattr__(self, name, check_number(getattr(self, name), name))
        if self.frame_dt is not None:
            object.__setattr__(self, "frame_dt", check_positive(self.frame_dt, "frame_dt", unit="seconds"))
        if self.observed_z is not None:
            z = np.asarray(self.observed_z, dtype=float).ravel()
            if z.size < 2 or not np.all(np.isfinite(z)) or np.any(np.diff(z) <= 0):
                raise ConfigError("`observed_z` must be at least two finite, strictly increasing positions [m]; "
                                  f"got {self.observed_z}.")
            object.__setattr__(self, "observed_z", tuple(z.tolist()))
        if not isinstance(self.observation_noise, bool):
            raise ConfigError(f"`observation_noise` must be True or False; got {self.observation_noise!r}.")

    @property
    def pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World anchor, chord direction ``t`` and deflection direction ``n`` (unit 3-vectors, orthogonal)."""
        a, r = self.angle, self.roll
        tangent = np.array([math.cos(a), math.sin(a), 0.0])
        normal = np.array([-math.sin(a) * math.cos(r), math.cos(a) * math.cos(r), math.sin(r)])
        return np.array(self.anchor), tangent, normal


@dataclass(frozen=True, eq=False)
class ExportedModel:
    """The exported CasADi functions and their manifest.

    Attributes
    ----------
    functions : dict of str to casadi.Function
        One function per name in :data:`FUNCTION_NAMES`.
    manifest : dict
        JSON-serialisable description: inputs, outputs, shapes, units, grid, model hash, graph sizes,
        measured approximation errors (what :func:`write_export` writes as ``manifest.json``).
    mean_density : object
        The density of ``forecast``'s mean member (the posterior mean, as a :class:`ChebyshevDensity` or
        exactly), for reference computations.
    samples : list
        The sample densities whose spread gives ``forecast``'s std (:class:`ChebyshevDensity` or the
        exact samples).
    exact_samples : list
        The exact pathwise samples they stand for.
    state_draws : ndarray (n_state, K)
        Fixed standard-normal draws ``xi_k``, centred (each row averages to zero): with ``state_std =
        "sampled"`` sample ``k`` of ``forecast`` starts from ``x0 + x0_chol xi_k``, the mean member from ``x0``.
    files : dict of str to str
        Further files of the export directory, name to text (the OCP-tool bundle: an acados-style model
        and a do-mpc template, which build their models from the ``.casadi`` files).
    """

    functions: dict[str, ca.Function]
    manifest: dict[str, Any]
    mean_density: Any = None
    samples: list = field(default_factory=list)
    exact_samples: list = field(default_factory=list)
    state_draws: np.ndarray | None = None
    files: dict[str, str] = field(default_factory=dict)

    def __getitem__(self, name: str) -> ca.Function:
        return self.functions[name]
