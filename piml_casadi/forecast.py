"""Forecasts of a deflection field with uncertainty, from any energy density or a fitted GP-dPHS.

Causal state estimation: the initial state at the forecast start comes from a field GP fitted on the
most recent ``state_window`` frames of the history only (nothing after the forecast start is read). Its
joint posterior of ``(s, s_t)`` at the last frame gives both the state and its covariance. The same
estimator serves every physics-based method compared (:mod:`piml_casadi.evaluate`).

Uncertainty: an ensemble of pathwise sample Hamiltonians (:meth:`GPdPHS.sample`), each paired with an
initial state drawn from the estimator's posterior, is integrated with the method-of-lines solver; the
forecast mean and standard deviation are the ensemble's, per time and point. The band for *observations*
adds the field GP's noise variance (:attr:`Forecast.predictive_std`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from dataclasses import dataclass, field as dc_field

import numpy as np
from scipy.interpolate import CubicSpline
from tqdm.auto import tqdm

from ._errors import ConfigError, DataError
from .field import DeflectionField
from .gp import FieldGP, FieldGPConfig, GPdPHS
from .pde import StringPDE

__all__ = [
    "Forecast", "ForecastConfig", "MovingHorizonEstimator", "StateEstimate", "estimate_state", "estimate_state_mhe",
    "forecast_density",
    "forecast_model",
]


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


@dataclass(frozen=True, eq=False)
class StateEstimate:
    """Causal estimate of the string's state at time ``t``.

    Attributes
    ----------
    t : float
        Time of the estimate [s] (the last frame of the history, unless asked for later).
    z : ndarray (M,)
        Positions of the estimate [m].
    s, v : ndarray (M,)
        Posterior means of deflection [m] and velocity [m/s].
    cov : ndarray (2M, 2M)
        Joint posterior covariance of ``(s, v)``.
    noise_var : float
        Observation noise variance the estimator learned [m^2].
    state_cov : ndarray (n_state, n_state) or None
        Covariance of the model's state (from :class:`MovingHorizonEstimator`).
    x : ndarray (n_state,) or None
        The model's state (from :class:`MovingHorizonEstimator`).
    """

    t: float
    z: np.ndarray
    s: np.ndarray
    v: np.ndarray
    cov: np.ndarray
    noise_var: float
    state_cov: np.ndarray | None = None
    x: np.ndarray | None = None

    def draw(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` joint draws of ``(s, v)``, each (n, M)."""
        m = self.z.size
        w, V = np.linalg.eigh(self.cov)
        root = V * np.sqrt(np.clip(w, 0.0, None))
        d = rng.standard_normal((n, 2 * m)) @ root.T
        return self.s + d[:, :m], self.v + d[:, m:]


@dataclass(frozen=True, eq=False)
class Forecast:
    """A forecast of deflection at times ``t`` and positions ``z``.

    Attributes
    ----------
    t : ndarray (T,)
    z : ndarray (N,)
    mean : ndarray (T, N)
        Forecast mean [m].
    std : ndarray (T, N) or None
        Standard deviation of the forecast of the true deflection [m]; None for point forecasts.
    noise_var : float
        Observation noise variance to add for a band around *observations* [m^2].
    method : str
    info : dict
        Method-specific details (for example the number of failed ensemble members).
    """

    t: np.ndarray
    z: np.ndarray
    mean: np.ndarray
    std: np.ndarray | None
    noise_var: float = 0.0
    method: str = ""
    info: dict = dc_field(default_factory=dict)

    @property
    def predictive_std(self) -> np.ndarray | None:
        """Standard deviation of a new observation: ``sqrt(std^2 + noise_var)`` (None without std)."""
        return None if self.std is None else np.sqrt(self.std**2 + self.noise_var)

    def to_field(self, meta: dict | None = None) -> DeflectionField:
        """The forecast mean as a :class:`DeflectionField`."""
        return DeflectionField(t=self.t, z=self.z, s=self.mean, meta=meta or {"source": f"forecast:{self.method}"})

    def save(self, path: str | os.PathLike[str], meta: dict | None = None) -> Path:
        """Write the forecast as a deflection-field file (the mean) with extra arrays ``std`` and
        ``predictive_std`` (NaN for point forecasts); :meth:`DeflectionField.load` reads its mean."""
        f = self.to_field(meta)
        nan = np.full_like(self.mean, np.nan)
        extra = {"std": nan if self.std is None else self.std,
                 "predictive_std": nan if self.std is None else self.predictive_std}
        return f.save(path, extra_arrays=extra)


def estimate_state(
    history: DeflectionField, z: np.ndarray, *, window: int = 60, field_gp_config: FieldGPConfig | None = None
) -> StateEstimate:
    """Estimate ``(s, s_t)`` at the last frame of ``history`` from its most recent ``window`` frames.

    Raises
    ------
    DataError
        If the history has fewer than 5 frames or its recent frames are all masked.
    """
    if history.n_frames < 5:
        raise DataError(f"State estimation needs at least 5 observed frames; got {history.n_frames}.")
    recent = history.select_frames(max(0, history.n_frames - window), None)
    if not recent.mask.any():
        raise DataError("The most recent frames are all masked; no state can be estimated.")
    gp = FieldGP(field_gp_config).fit(recent)
    t = float(history.t[-1])
    mean, cov = gp.joint_posterior(t, np.asarray(z, dtype=float), [(0, 0), (1, 0)])
    m = len(z)
    return StateEstimate(t=t, z=np.asarray(z, dtype=float), s=mean[:m], v=mean[m:], cov=cov, noise_var=gp.noise_var_)


def _equilibrium_and_jacobian(pde: StringPDE) -> tuple[np.ndarray, np.ndarray]:
    """Equilibrium ``x_eq`` (``rhs = 0``, by Newton from rest) and the Jacobian of ``rhs`` there.

    The Jacobian comes from central differences evaluated as one batched call of ``rhs``.
    """
    n = pde.n_state
    x = np.zeros(n)

    def jac(x: np.ndarray) -> np.ndarray:
        eps = 1e-6 * max(1.0, float(np.abs(x).max()))
        E = np.eye(n) * eps
        return ((pde.rhs(0.0, x + E) - pde.rhs(0.0, x - E)) / (2 * eps)).T

    for _ in range(4):  # the equilibrium (static sag under the body force) is near rest: Newton converges fast
        J = jac(x)
        x = x - np.linalg.lstsq(J, pde.rhs(0.0, x), rcond=None)[0]
    return x, jac(x)


class MovingHorizonEstimator:
    """Moving-horizon estimate of a string's state with a model linearised about its equilibrium.

    Built once per model (equilibrium, Jacobian and its eigendecomposition, the modal basis); each
    :meth:`estimate` is then one small linear least-squares problem, fast enough for every control step.

    Parameters
    ----------
    pde : StringPDE
        The model; its grid holds the estimate.
    window : int
        Most recent frames the estimate fits.
    n_modes : int
        Sine modes of deflection and of velocity the estimate corrects.
    z0 : float
        Position of the model's first node in the observations' coordinates [m].

    Notes
    -----
    The trajectory over the window is ``x(t) = x_eq + exp(A (t - t_a)) (x_a0 + B theta)``, ``t_a`` the
    window's first frame, ``A`` the Jacobian at the equilibrium ``x_eq``, ``B`` the sine modes of
    deflection and velocity, ``x_a0`` an initial guess (the field GP's estimate at ``t_a``, or zero).
    ``theta`` is the linear least-squares fit to the valid observations; its covariance is the
    least-squares one (residual variance times ``(H^T H)^-1``), carried to any later time by the same
    linear flow (:meth:`deflection_std`).
    """

    def __init__(self, pde: StringPDE, *, window: int = 40, n_modes: int = 6, z0: float = 0.0) -> None:
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 5:
            raise ConfigError(f"`window` must be an integer >= 5 frames; got {window!r}.")
        if isinstance(n_modes, bool) or not isinstance(n_modes, (int, np.integer)) or n_modes < 1:
            raise ConfigError(f"`n_modes` must be an integer >= 1; got {n_modes!r}.")
        self.pde, self.window, self.n_modes, self.z0 = pde, int(window), int(n_modes), float(z0)
        self.nodes = pde.z + self.z0
        self.x_eq_, A = _equilibrium_and_jacobian(pde)
        self._w, V = np.linalg.eig(A)
        self._V, self._Vinv = V, np.linalg.inv(V)
        modes = np.sin(np.pi * np.outer(np.arange(1, n_modes + 1), pde.z / pde.length))
        self.basis_ = np.concatenate([pde.state_from_deflection(modes, np.zeros_like(modes)),
                                      pde.state_from_deflection(np.zeros_like(modes), modes)])  # (2K, n_state)
        self._D = _deflection_matrix(pde)  # deflection at the nodes from the state (cumulative strain)
        self._P = np.zeros((pde.n_points, pde.n_state))  # velocity at the nodes (= e_p = p)
        self._P[1:-1, : pde.n_points - 2] = np.eye(pde.n_points - 2)
        self._obs_map: tuple[bytes, np.ndarray] | None = None

    def _flow_matrices(self, taus: np.ndarray) -> np.ndarray:
        """``exp(A tau)`` for each tau, shape (T, n_state, n_state) (real part: A is real)."""
        e = np.exp(np.multiply.outer(np.asarray(taus, dtype=float), self._w))  # (T, n)
        return np.einsum("ij,tj,jk->tik", self._V, e, self._Vinv).real

    def _observation_matrix(self, z_obs: np.ndarray) -> np.ndarray:
        key = np.asarray(z_obs, dtype=float).tobytes()
        if self._obs_map is None or self._obs_map[0] != key:
            interp = CubicSpline(self.nodes, np.eye(self.nodes.size), axis=0)(z_obs)  # (N_obs, grid)
            self._obs_map = (key, interp @ self._D)
        return self._obs_map[1]

    def estimate(self, history: DeflectionField, *, at: float | None = None,
                 initial: str = "field-gp") -> StateEstimate:
        """Estimate ``(s, s_t)`` at time ``at`` (default: the last frame) from the recent frames.

        Parameters
        ----------
        history : DeflectionField
            Observed frames (only the last ``window`` are read).
        at : float, optional
            Time of the estimate, at or after the last frame [s] (a short prediction by the linear flow).
        initial : {"field-gp", "zero"}
            Initial guess ``x_a0`` at the window's first frame: a field GP fitted on the window (its
            hyperparameters learned each call: about 0.1 s), or the equilibrium (the modal fit alone: a
            millisecond).

        Returns
        -------
        StateEstimate
            With ``state_cov``, the covariance of the model state, for :meth:`deflection_std`.

        Raises
        ------
        DataError
            If the history is too short or too sparsely observed, or ``at`` precedes its last frame.
        """
        if initial not in ("field-gp", "zero"):
            raise ConfigError(f"`initial` must be 'field-gp' or 'zero'; got {initial!r}.")
        if history.n_frames < 5:
            raise DataError(f"State estimation needs at least 5 observed frames; got {history.n_frames}.")
        recent = history.select_frames(max(0, history.n_frames - self.window), None)
        if recent.mask.sum() < 4 * self.n_modes:
            raise DataError("Too few valid observations in the recent frames for a moving-horizon estimate.")
        t_last = float(recent.t[-1])
        t_b = t_last if at is None else float(at)
        if t_b < t_last - 1e-12:
            raise DataError(f"`at` = {t_b} precedes the last observed frame ({t_last}); the estimate is causal.")
        pde, ta = self.pde, float(recent.t[0])
        if initial == "field-gp":
            gp = FieldGP().fit(recent)
            s_a = gp.predict_grid([ta], self.nodes)[0]
            v_a = gp.predict_grid([ta], self.nodes, dt=1)[0]
            x_a0 = pde.state_from_deflection(s_a, v_a) - self.x_eq_
        else:
            x_a0 = np.zeros(pde.n_state)
        C = self._observation_matrix(recent.z)
        F = self._flow_matrices(np.concatenate([recent.t - ta, [t_b - ta]]))  # frames, then the estimate time
        CF = C @ F[:-1]  # (W, N_obs, n_state)
        # Points at the fixed ends (a zero row of C) say nothing about the state; counting them would
        # shrink the residual variance's degrees of freedom estimate.
        m = recent.mask & (np.abs(C).sum(axis=1) > 0)[None, :]
        H = (CF @ self.basis_.T)[m]  # valid observations x 2K
        r = (recent.s - C @ self.x_eq_ - CF @ x_a0)[m]
        theta, *_ = np.linalg.lstsq(H, r, rcond=None)
        dof = max(1, r.size - theta.size)
        sigma2 = float(np.sum((r - H @ theta) ** 2) / dof)
        cov_theta = sigma2 * np.linalg.pinv(H.T @ H)
        x_b = self.x_eq_ + F[-1] @ (x_a0 + theta @ self.basis_)
        Phi_b = F[-1] @ self.basis_.T  # (n_state, 2K)
        state_cov = Phi_b @ cov_theta @ Phi_b.T
        G = np.vstack([self._D, self._P])
        cov = G @ state_cov @ G.T
        return StateEstimate(t=t_b, z=self.nodes, s=self._D @ x_b, v=self._P @ x_b, cov=0.5 * (cov + cov.T),
                             noise_var=sigma2, state_cov=0.5 * (state_cov + state_cov.T), x=x_b)

    def deflection_std(self, estimate: StateEstimate, lead_times: np.ndarray) -> np.ndarray:
        """Std of the deflection at the nodes ``lead_times`` after the estimate, carried by the linear flow.

        Returns
        -------
        ndarray (n_points, len(lead_times))
            ``sqrt(diag(D exp(A tau) Sigma exp(A tau)^T D^T))``, ``Sigma`` the estimate's ``state_cov``.
        """
        if estimate.state_cov is None:
            raise DataError("The estimate carries no state covariance; make it with MovingHorizonEstimator.estimate.")
        lead = np.asarray(lead_times, dtype=float)
        if np.any(lead < 0):
            raise DataError("Lead times must be >= 0 (after the estimate).")
        M = self._D @ self._flow_matrices(lead)  # (T, n_points, n_state)
        var = np.einsum("tij,jk,tik->it", M, estimate.state_cov, M)
        return np.sqrt(np.maximum(var, 0.0))


def estimate_state_mhe(
    history: DeflectionField, pde: StringPDE, *, window: int = 40, n_modes: int = 6, z0: float = 0.0
) -> StateEstimate:
    """Moving-horizon estimate of ``(s, s_t)`` at the last frame with the model ``pde``, linearised.

    One call of :class:`MovingHorizonEstimator` with the field GP's initial guess (see there); build the
    estimator once instead when estimating repeatedly with the same model.
    """
    return MovingHorizonEstimator(pde, window=window, n_modes=n_modes, z0=z0).estimate(history)


def _deflection_matrix(pde: StringPDE) -> np.ndarray:
    """Matrix mapping a state to the deflection at the nodes (linear: cumulative strain)."""
    return pde.deflection(np.eye(pde.n_state)).T


def _check_times(history: DeflectionField, times: np.ndarray) -> np.ndarray:
    times = np.asarray(times, dtype=float)
    if times.ndim != 1 or times.size < 1 or np.any(np.diff(times) <= 0):
        raise DataError("Forecast `times` must be a non-empty, strictly increasing 1-D array.")
    if times[0] <= history.t[-1]:
        raise DataError("Forecast `times` must lie after the last observed frame (causal forecast).")
    return times


def _integrate(pde: StringPDE, s0: np.ndarray, v0: np.ndarray, t0: float, times: np.ndarray,
               cfg: ForecastConfig) -> tuple[np.ndarray, bool]:
    x0 = pde.state_from_deflection(s0, v0)
    sol = pde.solve(x0, np.concatenate([[t0], times]), rtol=cfg.rtol, atol=cfg.atol)
    return sol.s[1:], sol.success


def forecast_density(
    densities: Sequence[object],
    history: DeflectionField,
    times: np.ndarray,
    *,
    damping: str,
    c: float,
    force: float = 0.0,
    z_out: np.ndarray | None = None,
    config: ForecastConfig | None = None,
    method: str = "physics",
) -> Forecast:
    """Forecast with one or more energy densities (an ensemble when several), from a causal state estimate.

    Parameters
    ----------
    densities : sequence
        Objects with ``grad(p, q)`` (and ``h``); one gives a point forecast (``std`` None, unless the state
        uncertainty is drawn), several an ensemble.
    history : DeflectionField
        Observed frames up to the forecast start.
    times : array_like
        Absolute forecast times, after the last observed frame.
    damping, c, force :
        Damping structure, coefficient and body force of the dPHS.
    z_out : array_like, optional
        Output positions (default: the history's).
    config : ForecastConfig, optional
    method : str
        Name recorded in the result.
    """
    cfg = config or ForecastConfig()
    times = _check_times(history, times)
    length = history.length
    z0 = float(history.z[0])
    nodes = np.linspace(0.0, length, cfg.grid)
    if cfg.estimator == "mhe":
        # The estimator linearises the model being evaluated: the ensemble's first member (the mean
        # density for a point forecast).
        pde0 = StringPDE(densities[0], n_points=cfg.grid, length=length, damping=damping, c=c, force=force)
        state = estimate_state_mhe(history, pde0, window=cfg.state_window, n_modes=cfg.mhe_modes, z0=z0)
    else:
        state = estimate_state(history, nodes + z0, window=cfg.state_window)
    rng = np.random.default_rng(cfg.seed)
    n = len(densities)
    if n > 1 and cfg.state_uncertainty:
        s0s, v0s = state.draw(n, rng)
    else:
        s0s, v0s = np.repeat(state.s[None], n, 0), np.repeat(state.v[None], n, 0)
    members, failed = [], 0
    for i in tqdm(range(n), desc=f"forecast {method}", disable=not cfg.progress or n == 1, leave=False):
        pde = StringPDE(densities[i], n_points=cfg.grid, length=length, damping=damping, c=c, force=force)
        s, ok = _integrate(pde, s0s[i], v0s[i], state.t, times, cfg)
        if ok and np.all(np.isfinite(s)):
            members.append(s)
        else:
            failed += 1
    if not members:
        raise DataError(f"Every one of the {n} forecast members failed to integrate; the model is unstable here.")
    z_out = history.z if z_out is None else np.asarray(z_out, dtype=float)
    S = CubicSpline(nodes + z0, np.stack(members), axis=2)(z_out)  # (K, T, N)
    mean = S.mean(axis=0)
    std = S.std(axis=0, ddof=1) if S.shape[0] > 1 else None
    return Forecast(t=times, z=z_out, mean=mean, std=std, noise_var=state.noise_var, method=method,
                    info={"members": len(members), "failed_members": failed, "state_t": state.t})


def forecast_model(
    model: GPdPHS,
    history: DeflectionField,
    times: np.ndarray,
    *,
    z_out: np.ndarray | None = None,
    config: ForecastConfig | None = None,
    mean_only: bool = False,
) -> Forecast:
    """Forecast a fitted :class:`GPdPHS`: an ensemble of sample Hamiltonians, or the posterior mean only.

    Returns
    -------
    Forecast
        ``mean`` and ``std`` of the deflection per time and point (``std`` None with ``mean_only``).
    """
    cfg = config or ForecastConfig()
    model._check_fitted()
    if abs(history.length - model.length_) > 1e-6 * model.length_:
        raise DataError(
            f"The history spans {history.length:.6g} m but the model was fitted on {model.length_:.6g} m; "
            "forecast a recording of the same obstacle."
        )
    densities = [model.mean_] if mean_only else model.sample(cfg.n_samples, seed=cfg.seed)
    return forecast_density(densities, history, times, damping=model.damping_, c=model.c_, force=model.force_,
                            z_out=z_out, config=cfg, method="gp-dphs-mean" if mean_only else "gp-dphs")
