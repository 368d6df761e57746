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

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares

from ._errors import ConfigError, DataError
from .field import DeflectionField
from .forecast import Forecast, ForecastConfig, at_positions, forecast_density
from .gp import FieldGP
from .pde import DAMPING_STRUCTURES, StringPDE, sine_modes

__all__ = ["HankelDMDForecaster", "HoldLast", "LinearDensity", "LinearWave", "VanillaGP"]


@dataclass(frozen=True)
class LinearDensity:
    """``h = p^2 / 2 + T q^2 / 2``: the linear string (unit mass density)."""

    tension: float

    def h(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Energy density at each ``(p, q)`` (broadcasting)."""
        return 0.5 * np.asarray(p, dtype=float) ** 2 + 0.5 * self.tension * np.asarray(q, dtype=float) ** 2

    def grad(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dh/dp, dh/dq) = (p, T q)``: new arrays of the broadcast shape of ``p`` and ``q``."""
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        return p.copy(), self.tension * q


def _linear_flow(pde: StringPDE) -> tuple[np.ndarray, np.ndarray]:
    """``A, b`` with ``rhs(x) = A x + b`` for a linear density."""
    b = pde.rhs(0.0, np.zeros(pde.n_state))
    A = (pde.rhs(0.0, np.eye(pde.n_state)) - b).T
    return A, b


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
    rms_ : float
        RMS residual of the trajectory fit on the training frames [m].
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
        L = train.length
        z0 = float(train.z[0])
        nodes = np.linspace(0.0, L, self.grid)
        first = train.select_frames(0, min(train.n_frames, self.config.state_window))
        gp = FieldGP().fit(first)
        s0 = gp.predict_grid([train.t[0]], nodes + z0)[0]
        v0 = gp.predict_grid([train.t[0]], nodes + z0, dt=1)[0]
        modes = sine_modes(nodes, (0.0, L), self.n_modes)  # (K, grid)
        interp = CubicSpline(nodes + z0, np.eye(self.grid), axis=0)(train.z)  # (N_obs, grid)
        t = train.t - train.t[0]
        obs, mask = train.s, train.mask
        # Initial tension from the dominant temporal frequency (mode 1: f = sqrt(T) / 2L).
        spec = np.abs(np.fft.rfft(np.where(mask, obs, 0.0) - 0, axis=0)).sum(axis=1)
        freqs = np.fft.rfftfreq(train.n_frames, float(np.median(np.diff(train.t))))
        f1 = freqs[1 + int(np.argmax(spec[1:]))]
        T0 = (2 * L * f1) ** 2
        best = None
        for damping in DAMPING_STRUCTURES:
            c0 = 1e-2 if damping == "structural" else 0.5

            def resid(th: np.ndarray, damping: str = damping) -> np.ndarray:
                T, c, force = np.exp(th[0]), np.exp(th[1]), th[2]
                pde = StringPDE(LinearDensity(T), grid=self.grid, length=L, damping=damping, c=c, force=force)
                A, b = _linear_flow(pde)
                s_init = s0 + th[3 : 3 + self.n_modes] @ modes
                v_init = v0 + th[3 + self.n_modes :] @ modes
                x0 = pde.state_from_deflection(s_init, v_init)
                w, V = np.linalg.eig(A)
                xe = np.linalg.lstsq(A, -b, rcond=None)[0]  # equilibrium (A is singular along sum(q))
                coef = np.linalg.solve(V, x0 - xe)
                X = (np.exp(np.outer(t, w)) * coef) @ V.T + xe
                S = pde.deflection(X.real) @ interp.T
                return (S - np.where(mask, obs, S))[mask]

            th0 = np.concatenate([[np.log(T0), np.log(c0), 0.0], np.zeros(2 * self.n_modes)])
            res = least_squares(resid, th0, method="lm", max_nfev=400)
            if best is None or res.cost < best[1].cost:
                best = (damping, res)
        damping, res = best
        self.damping_ = damping
        self.tension_ = float(np.exp(res.x[0]))
        self.c_ = float(np.exp(res.x[1]))
        self.force_ = float(res.x[2])
        self.rms_ = float(np.sqrt(2 * res.cost / max(1, int(mask.sum()))))
        return self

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
