"""The export's options (:class:`ExportConfig`) and result (:class:`ExportedModel`), and the names it uses."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from .._errors import ConfigError
from .._validate import check_fraction, check_int, check_positive

__all__ = ["ExportConfig", "ExportedModel", "FUNCTION_NAMES", "MANIFEST_SCHEMA", "MANIFEST_VERSION"]

FUNCTION_NAMES = ("hamiltonian", "hamiltonian_var", "energy", "rhs", "step", "rollout", "forecast", "deflection_at")
MANIFEST_SCHEMA = "piml-casadi/export"
MANIFEST_VERSION = 1
SampleForm = Literal["chebyshev", "exact"]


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
        Compact polynomial samples (default; fast, approximation measured) or the exact closed-form
        samples (slow: for checks).
    cheb_max_degree : int
        Highest total degree the Chebyshev rule may pick.
    cheb_tol : float
        Target relative RMS gradient error of the Chebyshev samples on the data region.
    region_margin : float
        The fit region is the bounding box of the model's data points widened by this fraction of its
        span on each side.
    parametric : bool
        If True, ``hamiltonian``, ``energy``, ``rhs``, ``step`` and ``rollout`` take the mean's expansion
        weights as an extra input ``w`` (2n x 1) instead of baking them in, for online updates without
        rebuilding; the fitted values are in the manifest (``parameters.w``).
    anchor : tuple of float
        World coordinates [m] of the left fixed end, used by ``deflection_at``.
    angle : float
        Direction [rad] of the chord from the left to the right end in world coordinates; deflection is
        along the chord's left normal ``(-sin a, cos a)``.
    """

    horizon: int = 50
    dt: float = 0.005
    grid: int = 20
    samples: int = 16
    seed: int = 0
    sample_form: SampleForm = "chebyshev"
    cheb_max_degree: int = 12
    cheb_tol: float = 1e-6
    region_margin: float = 0.1
    parametric: bool = False
    anchor: tuple[float, float] = (0.0, 0.0)
    angle: float = 0.0

    def __post_init__(self) -> None:
        for name, minimum, maximum, reason in (
            ("horizon", 1, None, ""),
            ("grid", 3, None, "(two fixed ends and an interior node)"),
            ("samples", 2, None, "(an ensemble std needs two members)"),
            ("seed", 0, None, ""),
            ("cheb_max_degree", 2, 30, ""),
        ):
            value = check_int(getattr(self, name), name, minimum=minimum, maximum=maximum, reason=reason)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "dt", check_positive(self.dt, "dt", unit="seconds"))
        if self.sample_form not in ("chebyshev", "exact"):
            raise ConfigError(f"`sample_form` must be 'chebyshev' or 'exact'; got {self.sample_form!r}.")
        check_fraction(self.cheb_tol, "cheb_tol")
        if not (0 <= self.region_margin <= 10):
            raise ConfigError(f"`region_margin` must be in [0, 10]; got {self.region_margin}.")
        anchor = tuple(float(a) for a in self.anchor)
        if len(anchor) != 2 or not all(map(math.isfinite, anchor)) or not math.isfinite(self.angle):
            raise ConfigError(f"`anchor` must be two finite numbers and `angle` finite; got {self.anchor}, {self.angle}.")
        object.__setattr__(self, "anchor", anchor)
        object.__setattr__(self, "angle", float(self.angle))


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
        Fixed standard-normal draws ``xi_k``: sample ``k`` of ``forecast`` starts from
        ``x0 + x0_chol xi_k``, the mean member from ``x0``.
    """

    functions: dict[str, ca.Function]
    manifest: dict[str, Any]
    mean_density: Any = None
    samples: list = field(default_factory=list)
    exact_samples: list = field(default_factory=list)
    state_draws: np.ndarray | None = None

    def __getitem__(self, name: str) -> ca.Function:
        return self.functions[name]
