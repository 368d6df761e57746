"""Options of the physics forecasts."""

from __future__ import annotations

from dataclasses import dataclass

from .._errors import ConfigError

__all__ = ["ForecastConfig"]


@dataclass(frozen=True, kw_only=True)
class ForecastConfig:
    """Options of the physics forecasts.

    Parameters
    ----------
    grid : int
        Nodes of the method-of-lines grid (including the fixed ends). The discrete dispersion error of
        mode n is ``(n pi / (grid - 1))^2 / 24``: 0.07 % for mode 1 and 0.3 % for mode 2 at 25 nodes.
    n_samples : int
        Ensemble size (sample Hamiltonians, each with its own initial-state draw).
    state_window : int
        Frames (the most recent ones) the causal state estimator sees.
    estimator : {"mhe", "field-gp"}
        ``"mhe"``: moving-horizon estimate with the model being evaluated, linearised about its
        equilibrium (least squares of the model's trajectory over the window against the observations,
        the initial state in ``mhe_modes`` sine modes of deflection and velocity, started from the field
        GP's estimate). ``"field-gp"``: the field GP's posterior of ``(s, s_t)`` at the last frame.
    mhe_modes : int
        Sine modes of deflection and of velocity the moving-horizon estimate corrects.
    state_uncertainty : bool
        Draw each member's initial state from the estimator's posterior (else all start at its mean).
    rtol, atol : float
        Tolerances of the adaptive integrator.
    seed : int
        Seed of the samples and state draws.
    progress : bool
        Show a progress bar over ensemble members on stderr.
    """

    grid: int = 25
    n_samples: int = 16
    state_window: int = 40
    estimator: str = "mhe"
    mhe_modes: int = 6
    state_uncertainty: bool = True
    rtol: float = 1e-6
    atol: float = 1e-9
    seed: int = 0
    progress: bool = False

    def __post_init__(self) -> None:
        if self.grid < 3:
            raise ConfigError(f"`grid` must be >= 3; got {self.grid}.")
        if self.n_samples < 2:
            raise ConfigError(f"`n_samples` must be >= 2 for a standard deviation; got {self.n_samples}.")
        if self.estimator not in ("mhe", "field-gp"):
            raise ConfigError(f"`estimator` must be 'mhe' or 'field-gp'; got {self.estimator!r}.")
        if self.mhe_modes < 1:
            raise ConfigError(f"`mhe_modes` must be >= 1; got {self.mhe_modes}.")
        if self.state_window < 5:
            raise ConfigError(f"`state_window` must be >= 5 frames; got {self.state_window}.")
        if not (0 < self.rtol < 1 and self.atol > 0):
            raise ConfigError("`rtol` must be in (0, 1) and `atol` positive.")
