"""Options of the physics forecasts."""

from __future__ import annotations

from dataclasses import dataclass

from .._errors import ConfigError
from .._validate import check_fraction, check_int, check_positive

__all__ = ["ForecastConfig"]


@dataclass(frozen=True, kw_only=True)
class ForecastConfig:
    """Options of the physics forecasts.

    Parameters
    ----------
    grid : int
        Nodes of the method-of-lines grid (including the fixed ends). The discrete dispersion error of
        mode n is ``(n pi / (grid - 1))^2 / 24``: 0.07 % for mode 1 and 0.3 % for mode 2 at 25 nodes.
    samples : int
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
        Tolerances of the adaptive integrator. At 1e-4 and 1e-7 (0.1 um) a 0.5 s forecast of a recorded
        spring differs from one at 1e-8 by under 1 um, three orders below the camera's noise, at about
        half the cost of 1e-6: where the damping leaves the grid's fast modes ringing (viscous), tighter
        tolerances spend most of their steps resolving those.
    seed : int
        Seed of the samples and state draws.
    process_noise : bool
        Add to the std of :func:`forecast_model` the model error that grows with lead time, learned from
        the model's residuals on the history (:meth:`GPdPHSForecaster.learn_process_noise`).
    observation_noise : bool
        Estimate the state with the camera's noise the model's field GP found (white plus shared by each
        frame) rather than white noise alone (moving-horizon estimator; models that do not carry it use
        white noise).
    progress : bool
        Show a progress bar over ensemble members on stderr.
    """

    grid: int = 25
    samples: int = 16
    state_window: int = 40
    estimator: str = "mhe"
    mhe_modes: int = 6
    state_uncertainty: bool = True
    rtol: float = 1e-4
    atol: float = 1e-7
    seed: int = 0
    process_noise: bool = True
    observation_noise: bool = True
    progress: bool = False

    def __post_init__(self) -> None:
        check_int(self.grid, "grid", minimum=3)
        check_int(self.samples, "samples", minimum=2, reason="(for a standard deviation)")
        if self.estimator not in ("mhe", "field-gp"):
            raise ConfigError(f"`estimator` must be 'mhe' or 'field-gp'; got {self.estimator!r}.")
        check_int(self.mhe_modes, "mhe_modes", minimum=1)
        check_int(self.state_window, "state_window", minimum=5, reason="frames")
        check_fraction(self.rtol, "rtol")
        check_positive(self.atol, "atol")
        check_int(self.seed, "seed", minimum=0)
        for name in ("process_noise", "observation_noise", "state_uncertainty", "progress"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"`{name}` must be True or False; got {getattr(self, name)!r}.")
