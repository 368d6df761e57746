"""Causal state estimates of a string: the field GP's posterior, or a moving-horizon estimate with the model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from .._errors import ConfigError, DataError
from .._validate import check_int, check_nonnegative, check_positive
from ..field import DeflectionField
from ..gp import FieldGP, FieldGPConfig
from ..pde import StringPDE, sine_modes
from ._result import StateEstimate

__all__ = ["MovingHorizonEstimator", "ObservationNoise", "equilibrium_and_jacobian", "estimate_state",
           "estimate_state_mhe", "fundamental_mode"]


@dataclass(frozen=True, kw_only=True)
class ObservationNoise:
    """The camera's noise on a frame of tracked points, as the field GP models it.

    A point at ``z_i`` of a frame carries ``white_var`` of its own and shares ``frame_var`` with the
    other points of the frame, correlated as ``exp(-(z_i - z_j)^2 / 2 l^2)``, ``l = frame_lengthscale``;
    frames are independent. Camera shake and a whole-curve tracking offset look like this: averaging the
    points of one frame does not remove it, so a white-noise model that treats the 20 points of a frame
    as 20 independent looks understates how little a few frames say about the state.

    Parameters
    ----------
    white_var, frame_var : float
        Variances [m^2], ``white_var > 0``, ``frame_var >= 0``.
    frame_lengthscale : float
        Correlation length of the frame noise along the obstacle [m].
    """

    white_var: float
    frame_var: float = 0.0
    frame_lengthscale: float = 1.0

    def __post_init__(self) -> None:
        check_positive(self.white_var, "white_var", unit="m^2")
        check_nonnegative(self.frame_var, "frame_var", unit="m^2")
        check_positive(self.frame_lengthscale, "frame_lengthscale", unit="m")

    @classmethod
    def from_model(cls, model: object) -> ObservationNoise | None:
        """The noise of the field GP a fitted GP-dPHS learned from (None if the model does not carry it)."""
        fn = getattr(model, "field_noise_", None)
        if not fn:
            return None
        return cls(white_var=float(fn["noise_var"]), frame_var=float(fn["frame_noise_var"]),
                   frame_lengthscale=float(fn["lengthscale_z"]))

    @property
    def point_var(self) -> float:
        """Variance of one point's noise: ``white_var + frame_var`` [m^2]."""
        return self.white_var + self.frame_var

    def covariance(self, z: np.ndarray) -> np.ndarray:
        """Covariance of the noise of one frame's points at ``z``."""
        z = np.asarray(z, dtype=float)
        d2 = (z[:, None] - z[None, :]) ** 2
        return self.frame_var * np.exp(-0.5 * d2 / self.frame_lengthscale**2) + self.white_var * np.eye(z.size)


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
    gp = FieldGP(field_gp_config).fit(recent.with_fixed_ends())  # the ends' zeros: no extrapolation to them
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


def fundamental_mode(pde: StringPDE) -> tuple[float, float]:
    """Frequency [Hz] and decay rate [1/s] of the slowest oscillating mode of ``pde`` about its equilibrium.

    From the eigenvalues ``-sigma +- i omega`` of the Jacobian at the equilibrium
    (:func:`equilibrium_and_jacobian`), the pair with the smallest ``omega > 0``: ``omega / 2 pi`` and
    ``sigma``, the decay rate of that mode's amplitude. Unlike the damping coefficient it means the same
    for every damping structure (a viscous ``c`` gives ``sigma = c / 2``, a structural one
    ``c k_1^2 / 2`` with ``k_1`` the mode's wavenumber), so fits of different structures compare by it.

    Raises
    ------
    DataError
        If the model has no equilibrium near rest, or no mode oscillates (an overdamped model).
    """
    _, jac = equilibrium_and_jacobian(pde)
    lam = np.linalg.eigvals(jac)
    osc = lam[lam.imag > 1e-9 * max(1.0, float(np.abs(lam).max()))]
    if osc.size == 0:
        raise DataError("The model has no oscillating mode about its equilibrium (overdamped); there is no "
                        "fundamental frequency to report.")
    slowest = osc[np.argmin(osc.imag)]
    return float(slowest.imag / (2 * np.pi)), float(-slowest.real)


@dataclass(frozen=True)
class _Design:
    """What a moving-horizon estimate needs besides the observed values (:meth:`MovingHorizonEstimator._design`)."""

    C: np.ndarray  # observations from the state
    CF: np.ndarray  # (W, N_obs, n_state): C exp(A tau_f)
    m: np.ndarray  # valid entries that say something about the state
    H: np.ndarray  # the least-squares matrix over them
    HtH_inv: np.ndarray
    frames: list  # (frame, L^-1 of its noise block, its rows of H), with a noise model
    sandwich: np.ndarray | None  # (H^T H)^-1 H^T R H (H^T H)^-1, with a noise model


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
    noise : ObservationNoise, optional
        The camera's noise (white plus shared by each frame); default: white noise of a variance the fit
        estimates from its residuals.

    Notes
    -----
    The trajectory over the window is ``x(t) = x_eq + exp(A (t - t_a)) (x_a0 + B theta)``, ``t_a`` the
    window's first frame, ``A`` the Jacobian at the equilibrium ``x_eq``, ``B`` the sine modes of
    deflection and velocity, ``x_a0`` an initial guess (the field GP's estimate at ``t_a``, or zero).
    ``theta`` is the linear least-squares fit to the valid observations. With ``noise``, its covariance is
    the least-squares estimate's true one under that noise, ``(H^T H)^-1 H^T R H (H^T H)^-1`` with ``R``
    block diagonal, one block per frame (:meth:`ObservationNoise.covariance`), times
    ``s = max(1, chi^2 / dof)`` of the residuals whitened by ``R``, so a window the model explains worse
    than the noise allows widens the estimate instead of being ignored. (The estimate itself stays the
    ordinary least-squares one: weighting by ``R^-1`` made the forecasts of the shared recordings
    worse.) Without ``noise`` the covariance is
    the residual variance times ``(H^T H)^-1``, as for white noise. The covariance is carried to any later time
    by the same linear flow (:meth:`deflection_std`).
    """

    def __init__(self, pde: StringPDE, *, window: int = 40, n_modes: int = 6, z0: float = 0.0,
                 noise: ObservationNoise | None = None) -> None:
        window = check_int(window, "window", minimum=5, reason="frames")
        n_modes = check_int(n_modes, "n_modes", minimum=1)
        if noise is not None and not isinstance(noise, ObservationNoise):
            raise ConfigError(f"`noise` must be an ObservationNoise or None; got {type(noise).__name__}.")
        self.pde, self.window, self.n_modes, self.z0 = pde, window, n_modes, float(z0)
        self.noise = noise
        self._noise_cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self._response_cache: dict[bytes, np.ndarray] = {}  # process_response per lead grid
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
        self._last_design: tuple[tuple, _Design] | None = None

    def _flow_matrices(self, taus: np.ndarray) -> np.ndarray:
        """``exp(A tau)`` for each tau, shape (T, n_state, n_state) (real part: A is real)."""
        e = np.exp(np.multiply.outer(np.asarray(taus, dtype=float), self._w))  # (T, n)
        # V diag(e_t) V^-1 as one batched matrix product (a three-operand einsum loops without BLAS).
        return ((self._V[None, :, :] * e[:, None, :]) @ self._Vinv).real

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
            gp = FieldGP().fit(recent.with_fixed_ends())  # the ends' zeros: no extrapolation to them
            s_a = gp.predict_grid([ta], self.nodes)[0]
            v_a = gp.predict_grid([ta], self.nodes, dt=1)[0]
            x_a0 = pde.state_from_deflection(s_a, v_a) - self.x_eq_
        else:
            x_a0 = np.zeros(pde.n_state)
        d = self._design(recent)
        r_all = recent.s - d.C @ self.x_eq_ - d.CF @ x_a0
        r = r_all[d.m]
        theta, *_ = np.linalg.lstsq(d.H, r, rcond=None)
        dof = max(1, r.size - theta.size)
        if self.noise is None:
            sigma2 = float(np.sum((r - d.H @ theta) ** 2) / dof)
            cov_theta = sigma2 * d.HtH_inv
        else:
            # The least-squares estimate's covariance under noise shared by the points of a frame (the
            # frames independent): (H^T H)^-1 (sum_f H_f^T R_f H_f) (H^T H)^-1, scaled up when the
            # whitened residuals exceed what that noise allows.
            chi2 = 0.0
            for f, Li, Hf in d.frames:
                chi2 += float(np.sum((Li @ (r_all[f][d.m[f]] - Hf @ theta)) ** 2))
            cov_theta = max(1.0, chi2 / dof) * d.sandwich
            sigma2 = self.noise.point_var
        F_b = self._flow_matrices([t_b - ta])[0]
        x_b = self.x_eq_ + F_b @ (x_a0 + theta @ self.basis_)
        Phi_b = F_b @ self.basis_.T  # (n_state, 2K)
        state_cov = Phi_b @ cov_theta @ Phi_b.T
        G = np.vstack([self._D, self._P])
        cov = G @ state_cov @ G.T
        return StateEstimate(t=t_b, z=self.nodes, s=self._D @ x_b, v=self._P @ x_b, cov=0.5 * (cov + cov.T),
                             noise_var=sigma2, state_cov=0.5 * (state_cov + state_cov.T), x=x_b)

    def _design(self, recent: DeflectionField) -> _Design:
        """The parts of the least-squares problem that do not depend on the observed values.

        They depend on the window's frame times relative to its first one (to a nanosecond), the
        observed positions and the valid entries, which repeat from one control step to the next at a
        steady frame rate: the last design is kept and reused while they do.
        """
        key = recent.layout_key()
        if self._last_design is not None and self._last_design[0] == key:
            return self._last_design[1]
        C = self._observation_matrix(recent.z)
        CF = C @ self._flow_matrices(recent.t - float(recent.t[0]))  # (W, N_obs, n_state)
        # Points at the fixed ends (a zero row of C) say nothing about the state; counting them would
        # shrink the residual variance's degrees of freedom estimate.
        m = recent.mask & (np.abs(C).sum(axis=1) > 0)[None, :]
        H_all = CF @ self.basis_.T  # (W, N_obs, 2K)
        H = H_all[m]
        HtH_inv = np.linalg.pinv(H.T @ H)
        frames, sandwich = [], None
        if self.noise is not None:
            meat = np.zeros((H.shape[1], H.shape[1]))
            for f in range(recent.n_frames):
                if m[f].any():
                    R, Li = self._frame_noise(recent.z, m[f])
                    Hf = H_all[f][m[f]]
                    meat += Hf.T @ R @ Hf
                    frames.append((f, Li, Hf))
            sandwich = HtH_inv @ meat @ HtH_inv
        design = _Design(C=C, CF=CF, m=m, H=H, HtH_inv=HtH_inv, frames=frames, sandwich=sandwich)
        self._last_design = (key, design)
        return design

    def _frame_noise(self, z_obs: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The noise covariance ``R`` of one frame's valid points and ``L^-1`` (``L L^T = R``), cached per mask."""
        key = np.asarray(z_obs, dtype=float).tobytes() + np.asarray(valid).tobytes()
        if key not in self._noise_cache:
            R = self.noise.covariance(np.asarray(z_obs, dtype=float)[valid])
            self._noise_cache[key] = (R, np.linalg.inv(np.linalg.cholesky(R)))
        return self._noise_cache[key]

    def process_response(self, lead_times: np.ndarray) -> np.ndarray:
        """Deflection variance at the nodes from a unit white force on the string, ``lead_times`` on.

        The force acts on the momentum of every interior node, independently, with unit intensity
        [1 / s per unit of momentum squared]; the deflection variance after ``tau`` under the linear flow
        is ``diag(D P(tau) D^T)`` with ``P(tau) = int_0^tau exp(A u) G G^T exp(A u)^T du``, in closed form
        on the eigenvectors of ``A``: ``[V^-1 G G^T V^-H]_ij (exp(l_ij tau) - 1) / l_ij``,
        ``l_ij = w_i + conj(w_j)`` (``tau`` where ``l_ij = 0``). It grows like ``tau^3`` at first (a
        force moves the string through its velocity) and then about linearly (a random walk of the
        modes' amplitudes and phases), which is how a forecast's error from unmodelled forces grows.

        Returns
        -------
        ndarray (n_points, len(lead_times))
        """
        lead = np.asarray(lead_times, dtype=float)
        if np.any(lead < 0):
            raise DataError("Lead times must be >= 0 (after the estimate).")
        # A function of the lead times alone, asked for the same grid at every forecast: computed once.
        key = lead.tobytes() + str(lead.shape).encode()
        if key not in self._response_cache:
            self._response_cache[key] = self._process_response(lead)
        return self._response_cache[key].copy()

    def _process_response(self, lead: np.ndarray) -> np.ndarray:
        ni = self.pde.grid - 2
        Vg = self._Vinv[:, :ni]  # V^-1 G, G the momentum rows
        B = Vg @ Vg.conj().T
        lam = self._w[:, None] + self._w[None, :].conj()
        small = np.abs(lam) < 1e-12
        safe = np.where(small, 1.0, lam)
        Phi = np.where(small[None], lead[:, None, None], np.expm1(safe[None] * lead[:, None, None]) / safe[None])
        DV = self._D @ self._V  # (n_points, n)
        var = np.einsum("ai,tij,aj->at", DV, B[None] * Phi, DV.conj()).real
        return np.maximum(var, 0.0)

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
        var = np.sum((M @ estimate.state_cov) * M, axis=2).T  # diag(M Sigma M^T) per lead, (n_points, T)
        return np.sqrt(np.maximum(var, 0.0))


def estimate_state_mhe(
    history: DeflectionField, pde: StringPDE, *, window: int = 40, n_modes: int = 6, z0: float = 0.0,
    noise: ObservationNoise | None = None,
) -> StateEstimate:
    """Moving-horizon estimate of ``(s, s_t)`` at the last frame with the model ``pde``, linearised.

    One call of :class:`MovingHorizonEstimator` with the field GP's initial guess (see there); build the
    estimator once instead when estimating repeatedly with the same model.
    """
    return MovingHorizonEstimator(pde, window=window, n_modes=n_modes, z0=z0, noise=noise).estimate(history)


def _deflection_matrix(pde: StringPDE) -> np.ndarray:
    """Matrix mapping a state to the deflection at the nodes (linear: cumulative strain)."""
    return pde.deflection(np.eye(pde.n_state)).T
