"""Forecasting baselines the GP-dPHS is compared with (``piml-casadi evaluate --methods``).

- ``linear-wave``: the linear string ``h = p^2/2 + T q^2/2`` with learned tension ``T``, damping ``c``
  (structural or viscous, whichever fits better) and body force, fitted by trajectory matching on the
  training frames (least squares of the simulated against the observed deflection, jointly with the
  initial state's first modes). Its forecast starts from the same causal state estimate as GP-dPHS.
- ``vanilla-gp``: the field GP on s(t, z) extrapolated in time (the paper's GP baseline).
- ``dmd``: dynamic mode decomposition with time-delay embedding (PyDMD's ``HankelDMD``), fitted on the
  training frames and run forward: what a purely data-driven user would pick.
- ``hold-last``: the last complete frame held (nothing to fit): what a planner without a model assumes.

Each baseline has ``fit(train)`` returning ``self`` and ``forecast(history, times) -> Forecast``.
"""

from __future__ import annotations

import numpy as np

from ._errors import ConfigError, DataError
from .field import DeflectionField
from .forecast import Forecast, ForecastConfig, at_positions, forecast_density
from .gp import FieldGP, fit_linear_string
from .pde import LinearDensity, StringPDE

__all__ = ["HankelDMDForecaster", "HoldLast", "LinearDensity", "LinearWave", "VanillaGP"]


class LinearWave:
    """Linear damped string fitted by trajectory matching.

    Parameters
    ----------
    grid : int
        Method-of-lines nodes.
    n_modes : int
        Sine modes of the initial deflection and velocity corrected jointly with ``T, c, force``.
    config : ForecastConfig, optional
        Options of the forecast (state estimator window, grid, tolerances).

    Attributes
    ----------
    tension_, c_, force_ : float
    damping_ : str
    length_ : float
        Span between the fixed ends [m].
    rms_ : float
        RMS residual of the trajectory fit on the training frames [m].
    structures_ : dict
        The fit of each damping structure: ``{"viscous": {"tension", "c", "force", "rms"}, "structural":
        {...}}``; the one of smaller ``rms`` is kept.
    """

    def __init__(self, *, grid: int = 31, n_modes: int = 4, config: ForecastConfig | None = None) -> None:
        if n_modes < 1:
            raise ConfigError(f"`n_modes` must be >= 1; got {n_modes}.")
        self.grid = grid
        self.n_modes = n_modes
        self.config = config or ForecastConfig(grid=grid)

    def fit(self, train: DeflectionField) -> LinearWave:
        """Fit ``T``, ``c``, force and the damping structure on the training frames; returns ``self``."""
        if train.n_frames < 10:
            raise DataError(f"linear-wave needs at least 10 training frames; got {train.n_frames}.")
        fits = fit_linear_string(train, grid=self.grid, n_modes=self.n_modes, state_window=self.config.state_window)
        self.structures_ = {k: f.to_dict() for k, f in fits.items()}
        best = min(fits.values(), key=lambda f: f.rms)
        self.damping_, self.tension_, self.c_, self.force_, self.rms_ = (best.damping, best.tension, best.c,
                                                                          best.force, best.rms)
        self.length_ = train.span_length
        return self

    def pde(self, grid: int | None = None) -> StringPDE:
        """The fitted linear string as a method-of-lines model (``grid`` default: the forecast's)."""
        if not hasattr(self, "tension_"):
            raise ConfigError("LinearWave is not fitted; call `fit(train)` first.")
        return StringPDE(LinearDensity(self.tension_), grid=grid or self.config.grid, length=self.length_,
                         damping=self.damping_, c=self.c_, force=self.force_)

    def forecast(self, history: DeflectionField, times: np.ndarray) -> Forecast:
        """Point forecast from the causal state estimate (``std`` None)."""
        if not hasattr(self, "tension_"):
            raise ConfigError("LinearWave is not fitted; call `fit(train)` first.")
        return forecast_density([LinearDensity(self.tension_)], history, times, damping=self.damping_, c=self.c_,
                                force=self.force_, config=self.config, method="linear-wave")


class VanillaGP:
    """The field GP on s(t, z) fitted on the training frames and extrapolated in time."""

    def fit(self, train: DeflectionField) -> VanillaGP:
        """Fit the field GP; returns ``self``."""
        self.gp_ = FieldGP().fit(train)
        return self

    def forecast(self, history: DeflectionField, times: np.ndarray) -> Forecast:
        """Posterior mean and standard deviation at ``times`` (conditioned on the training frames)."""
        if not hasattr(self, "gp_"):
            raise ConfigError("VanillaGP is not fitted; call `fit(train)` first.")
        mean, var = self.gp_.predict_grid(times, history.z, return_var=True)
        return Forecast(t=np.asarray(times, float), z=history.z.copy(), mean=mean, std=np.sqrt(var),
                        noise_var=self.gp_.noise_var_, method="vanilla-gp")


class HankelDMDForecaster:
    """Dynamic mode decomposition with time-delay embedding (PyDMD ``HankelDMD``).

    Parameters
    ----------
    delays : int
        Time-delay embedding depth ``d``.
    svd_rank : int
        Truncation rank (0 lets PyDMD choose by the optimal hard threshold).
    """

    def __init__(self, *, delays: int = 20, svd_rank: int = 8) -> None:
        self.delays = delays
        self.svd_rank = svd_rank

    def fit(self, train: DeflectionField) -> HankelDMDForecaster:
        """Fit on the training frames (interior points; masked entries linearly interpolated in time)."""
        try:
            from pydmd import HankelDMD
        except ImportError as exc:  # pragma: no cover - dev dependency
            raise ConfigError("The `dmd` baseline needs PyDMD: pip install 'piml-casadi[dev]'.") from exc
        if train.n_frames <= 2 * self.delays:
            raise DataError(f"dmd needs more than {2 * self.delays} training frames; got {train.n_frames}.")
        S = train.s.copy()
        for j in range(train.n_points):  # DMD needs complete snapshots; fill gaps in time per point
            m = train.mask[:, j]
            S[:, j] = np.interp(train.t, train.t[m], train.s[m, j]) if m.any() else 0.0
        self.dt_ = float(np.median(np.diff(train.t)))
        self.t_last_ = float(train.t[-1])
        self.n_train_ = train.n_frames
        # Points that never move (the fixed ends) carry no dynamics and make the snapshot matrix
        # singular; they are held at their training mean.
        self.moving_ = S.std(axis=0) > 1e-12 * max(1.0, float(np.abs(S).max()))
        self.static_ = S.mean(axis=0)
        self.dmd_ = HankelDMD(svd_rank=self.svd_rank, d=self.delays, exact=True)
        self.dmd_.fit(S[:, self.moving_].T)
        return self

    def forecast(self, history: DeflectionField, times: np.ndarray) -> Forecast:
        """Run the fitted DMD forward to ``times`` (rounded to whole frames after the training window)."""
        if not hasattr(self, "dmd_"):
            raise ConfigError("HankelDMDForecaster is not fitted; call `fit(train)` first.")
        times = np.asarray(times, dtype=float)
        steps = np.rint((times - self.t_last_) / self.dt_).astype(int) + self.n_train_ - 1
        self.dmd_.dmd_time["tend"] = int(steps.max())
        rec = np.real(self.dmd_.reconstructed_data).T  # (frames, moving points)
        mean = np.repeat(self.static_[None], times.size, axis=0)
        mean[:, self.moving_] = rec[steps]
        return Forecast(t=times, z=history.z.copy(), mean=mean, std=None, method="dmd")


class HoldLast:
    """The last complete frame held at every forecast time, std 0.

    Parameters
    ----------
    z_out : array_like, optional
        Output positions [m] (default: the history's own).
    """

    name = "hold-last"

    def __init__(self, z_out: np.ndarray | None = None) -> None:
        self.z_out = None if z_out is None else np.asarray(z_out, dtype=float)

    def fit(self, train: DeflectionField) -> HoldLast:
        """Nothing to learn; returns ``self``."""
        return self

    def forecast(self, history: DeflectionField, times: np.ndarray) -> Forecast:
        """The last complete frame of ``history`` at every time in ``times``."""
        times = np.asarray(times, dtype=float)
        z = history.z.copy() if self.z_out is None else self.z_out
        s = at_positions(history.z, history.last_complete_frame(), z)
        mean = np.repeat(s[None], times.size, axis=0)
        return Forecast(t=times, z=z, mean=mean, std=np.zeros_like(mean), method=self.name)
