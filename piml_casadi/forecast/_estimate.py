"""Causal state estimates of a string: the field GP's posterior, or a moving-horizon estimate with the model."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from .._errors import ConfigError, DataError
from .._validate import check_int
from ..field import DeflectionField
from ..gp import FieldGP, FieldGPConfig
from ..pde import StringPDE, sine_modes
from ._result import StateEstimate

__all__ = ["MovingHorizonEstimator", "equilibrium_and_jacobian", "estimate_state", "estimate_state_mhe"]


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


def equilibrium_and_jacobian(pde: StringPDE, *, rtol: float = 1e-9, max_iter: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Equilibrium ``x_eq`` (``rhs = 0``, by Newton from rest) and the Jacobian of ``rhs`` there.

    Newton steps (least squares: the Jacobian is singular along the conserved sum of strains) run until
    ``max |rhs(x)|`` is at most ``rtol`` times its value at rest (or 1, if that is smaller). The Jacobian
    comes from central differences evaluated as one batched call of ``rhs``.

    Raises
    ------
    DataError
        If Newton does not meet the tolerance within ``max_iter`` steps: the model has no equilibrium near
        rest (a density whose stiffness vanishes or turns negative there).
    """
    n = pde.n_state
    x = np.zeros(n)

    def jac(x: np.ndarray) -> np.ndarray:
        eps = 1e-6 * max(1.0, float(np.abs(x).max()))
        E = np.eye(n) * eps
        return ((pde.rhs(0.0, x + E) - pde.rhs(0.0, x - E)) / (2 * eps)).T

    r = pde.rhs(0.0, x)
    tol = rtol * max(1.0, float(np.abs(r).max()))
    for _ in range(max_iter):
        if float(np.abs(r).max()) <= tol:
            return x, jac(x)
        x = x - np.linalg.lstsq(jac(x), r, rcond=None)[0]
        r = pde.rhs(0.0, x)
    if float(np.abs(r).max()) <= tol:
        return x, jac(x)
    raise DataError(
        f"No equilibrium found near rest: after {max_iter} Newton steps the largest |rhs| is "
        f"{float(np.abs(r).max()):.3g} (tolerance {tol:.3g}); the model's stiffness may vanish near zero strain, "
        "so refit it on more frames."
    )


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
        window = check_int(window, "window", minimum=5, reason="frames")
        n_modes = check_int(n_modes, "n_modes", minimum=1)
        self.pde, self.window, self.n_modes, self.z0 = pde, window, n_modes, float(z0)
        self.nodes = pde.z + self.z0
        self.x_eq_, A = equilibrium_and_jacobian(pde)
        self._w, V = np.linalg.eig(A)
        self._V, self._Vinv = V, np.linalg.inv(V)
        modes = sine_modes(pde.z, (0.0, pde.length), n_modes)
        self.basis_ = np.concatenate([pde.state_from_deflection(modes, np.zeros_like(modes)),
                                      pde.state_from_deflection(np.zeros_like(modes), modes)])  # (2K, n_state)
        self._D = _deflection_matrix(pde)  # deflection at the nodes from the state (cumulative strain)
        self._P = np.zeros((pde.grid, pde.n_state))  # velocity at the nodes (= e_p = p)
        self._P[1:-1, : pde.grid - 2] = np.eye(pde.grid - 2)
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
