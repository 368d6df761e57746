"""GP-dPHS: one Gaussian process on the energy density h(p, q), constrained by the string's dPHS.

Form used: the **discrete operator form**. Derivative data come from a
:class:`FieldGP` on s(t, z): at ``n_slices`` times and ``n_nodes`` evenly spaced positions (the
paper's augmentation ``N_e >> N_z``) we take the closed-form posterior means

    p = s_t,  q = s_z,  p_t = s_tt,  q_t = s_tz,

reconstructed in the leading sine modes of the fixed-end span (``GPdPHSConfig.modal_share``).
The GP on ``h`` has the prior mean of a linear string, ``p^2 / 2 + T q^2 / 2``, with ``T`` learned.

At each interior node the dPHS with second-order central differences ``D`` reads

    q_t = D e_p,       p_t = D e_q + c S e_p,

with ``e = grad h(p, q)`` at the nodes and ``S = -I`` (viscous damping, ``(R e)_p = c e_p``) or
``S = d2/dz2`` (structural damping, ``(R e)_p = -c d2/dz2 e_p``). With ``h ~ GP(0, k_SE)`` the gradients
at all nodes are jointly Gaussian with the gradient-gradient kernel ``d_x d_x'^T k``, so the data are
``y = M(c) g + noise`` and ``Cov(y) = M K_gg M^T + Sigma``: the physics-informed kernel
``(J - R) d_x k d_x'^T (J - R)^T`` in discrete form. Why this form: it needs only second derivatives of
``k`` (the local form needs fourth), it uses the same operator as the forecasting solver, and ``c``
enters ``M`` linearly, so it can be one more kernel hyperparameter learned by the marginal likelihood
(``GPdPHSConfig.dissipation="evidence"``); by default it is held at the value of the linear string
fitted to the training frames' trajectories, which also chooses the structure (see the config).
``Sigma`` is the field GP's posterior covariance of the derived values (its marginal variances, or with
``GPdPHSConfig.data_covariance="joint"`` their dense joint covariance) plus a learned noise per equation.

With the joint covariance the rows are projected onto the subspace the data live in: per slice, the
``q_t``, ``p_t`` and kinematic rows are replaced by their coordinates ``Q_i^T`` in an orthonormal basis
``Q_i`` of the node values the modal data can take (:func:`~piml_casadi.gp._data.row_bases`; two sine
modes give six coordinates per slice instead of 56 node values), so the data are the modal
coefficients with their joint covariance and the model is ``Q^T M g + noise``; the gauge row is kept.
Why: the modal data lie exactly in the kept modes and their covariance says so, while ``D e_q`` of a
nonlinear ``e_q`` has components outside them; on the node values only the white noise per group could
take those, and that contradiction decided the evidence (length scales on their bounds, ``c`` near
1e-4 on the simulated string). In the coordinates those components are simply not observed, which is
what the data say: with structural damping the fit on the simulated string (seeds 0-2, 30 x 20) gives
``c`` = 0.024 / 0.020 / 0.023 (true 0.0224), and on seeds 0 and 1 a gradient posterior about 2.4 times
wider than the independent one. Chosen over a correlated discrepancy on the node rows (not tried) as
the smaller change that removes the contradiction itself; it is not the default (see
``GPdPHSConfig.data_covariance``). With ``"independent"`` (or a nodal basis, which spans its rows) the
projection is the identity.

Hyperparameters (``sigma_f2``, the two length scales, the noise levels, ``T``, the body force and, with
``dissipation="evidence"``, ``c = exp(log c) >= 0``; ``c >= 0`` keeps the model passive) minimise the negative log
marginal likelihood with L-BFGS (scipy) with the analytic gradient of the evidence, jitter on the
diagonal.

Posterior (with ``M`` the design's rows, projected or not: the mean, variances, samples and model
files all use the same design): ``alpha = C^-1 y``, ``beta = M^T alpha``; the mean density is the closed-form expansion
``mu_h(x) = sum_i k(x, x_i) (x - x_i)^T Lambda^-1 beta_i`` (:class:`SEGradientExpansion`), its
variance ``sigma_f2 - k_hy C^-1 k_hy^T`` with ``k_hy = M d_x' k(x, X)``. Pathwise samples
``h0 + k_hy C^-1 (y - eps - M grad h0(X))`` with ``h0`` a random-Fourier-feature prior draw and
``eps ~ N(0, Sigma)`` are again closed form (:class:`SampleDensity`). ``h`` is identified up to an additive constant.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import cho_solve
from threadpoolctl import threadpool_limits

from .._errors import ConfigError, DataError
from ..field import DeflectionField
from ..pde import DAMPING_STRUCTURES, StringPDE
from ._data import DerivativeData
from ._design import INIT_KEYS, Design, StructureFit, build_design, fit_structure, grad_cross
from ._dphs_config import GPdPHSConfig
from ._expansion import RandomFourierFunction, SampleDensity, SEGradientExpansion
from ._field_gp import FieldGP
from ._string_fit import fit_linear_string
from ._optimizer import OptimizerStatus, warn_if_not_converged

__all__ = ["GPdPHS"]


def _init_dict(init: object) -> dict:
    """The warm start of :meth:`GPdPHS.fit` as a dict of :data:`INIT_KEYS` (checked)."""
    if init is None:
        return {}
    if isinstance(init, GPdPHS):
        if not hasattr(init, "mean_"):
            raise ConfigError("`init` must be a fitted GPdPHS (call `fit` first) or a dict of hyperparameters.")
        return {"sigma_f2": init.sigma_f2_, "lengthscales": init.lengthscales_, "noise_var": init.noise_var_,
                "force": init.force_, "tension": init.prior_tension_}
    if not isinstance(init, dict):
        raise ConfigError(f"`init` must be a fitted GPdPHS or a dict of hyperparameters; got {type(init).__name__}.")
    unknown = set(init) - set(INIT_KEYS)
    if unknown:
        raise ConfigError(f"`init` has unknown keys {sorted(unknown)}; use some of {', '.join(INIT_KEYS)}.")
    sizes = {"lengthscales": 2, "noise_var": 3}
    for key, value in init.items():
        v = np.asarray(value, dtype=float).ravel()
        if v.size != sizes.get(key, 1) or not np.all(np.isfinite(v)):
            raise ConfigError(f"`init[{key!r}]` must be {sizes.get(key, 1)} finite number(s); got {value!r}.")
        if key != "force" and np.any(v <= 0) and not (key == "tension" and v[0] == 0):
            raise ConfigError(f"`init[{key!r}]` must be positive; got {value!r}.")
    return dict(init)


class GPdPHS:
    """Gaussian-process distributed port-Hamiltonian model of a string-like obstacle.

    Parameters
    ----------
    config : GPdPHSConfig, optional
        Options; see :class:`GPdPHSConfig`.

    Attributes
    ----------
    damping_ : str
        Selected damping structure.
    c_ : float
        Learned damping coefficient (>= 0).
    evidence_ : dict
        ``{structure: {"nll": ..., "c": ...}}`` for every structure whose evidence was optimised (with
        ``dissipation="trajectory"`` the selected one only).
    trajectory_fit_ : dict or None
        With ``dissipation="trajectory"``: ``{structure: {"tension", "c", "force", "rms"}}``, the linear
        string's trajectory fit of each structure considered (the selected one has the smallest ``rms``
        and gives ``c_``); None otherwise.
    sigma_f2_, lengthscales_, noise_var_ :
        Learned kernel hyperparameters (``lengthscales_ = (l_p, l_q)``, ``noise_var_ = (q_t, p_t, v)``:
        one noise variance per equation group).
    force_ : float
        Learned constant body force in the momentum balance (an acceleration [m/s^2]).
    prior_tension_ : float
        Tension ``T`` of the prior mean (0 for ``prior_mean="zero"``).
    nll_ : float
        Negative log marginal likelihood of the selected structure at the optimum.
    optimizer_success_ : bool
        Whether L-BFGS converged for the selected structure. When it did not (for any structure fitted)
        :meth:`fit` warns with :class:`~piml_casadi.gp.ConvergenceWarning`; a stop at ``max_iter`` is a
        non-convergence too. Not stored in model files.
    optimizer_message_ : str
        The optimiser's reason for stopping, for the selected structure. Not stored in model files.
    optimizer_iterations_ : int
        L-BFGS iterations run for the selected structure. Not stored in model files.
    jitter_ : float
        Absolute jitter added to the Gram diagonal.
    mean_ : SEGradientExpansion
        Posterior-mean energy density (closed form).
    field_gp_ : FieldGP
        The field GP that supplied the derivative data. Not stored in model files.
    length_ : float
        Length of the obstacle between its fixed ends [m] (the training field's ``span_length``).
    z0_ : float
        Position of the first fixed end in the training field's coordinates [m] (``span[0]``).
    data_ : DerivativeData
        The derivative data the model was conditioned on. Not stored in model files.
    field_noise_ : dict
        The field GP's noise, for a state estimator that reads the same kind of measurements:
        ``{"noise_var": ..., "frame_noise_var": ..., "lengthscale_z": ...}`` (floats): the white noise
        variance per observation [m^2], the variance of the frame noise [m^2] (0 when it was not
        learned) and the spatial length scale [m] of the field GP, which the frame noise shares
        (``frame_noise_var exp(-dz^2 / 2 lengthscale_z^2)`` within one frame, white in time).
    provenance_ : dict
        Only on a model read by :func:`~piml_casadi.gp.load_model`: the provenance given to
        :func:`~piml_casadi.gp.save_model`.

    Notes
    -----
    A model read by :func:`~piml_casadi.gp.load_model` has every attribute above (``field_noise_`` too) but
    ``field_gp_`` and
    ``data_``, which need the training field, and the ``optimizer_*`` attributes, which describe the fit
    rather than the model; it predicts, samples and exports exactly as the fitted one.
    """

    def __init__(self, config: GPdPHSConfig | None = None) -> None:
        self.config = config or GPdPHSConfig()

    # ------------------------------------------------------------------ fitting
    def fit(self, field: DeflectionField, *, field_gp: FieldGP | None = None,
            init: GPdPHS | dict | None = None) -> GPdPHS:
        """Learn the posterior over ``h`` (and ``c``, and the damping structure) from a field.

        Parameters
        ----------
        field : DeflectionField
            Training frames.
        field_gp : FieldGP, optional
            An already fitted field GP of ``field`` (saves refitting it).
        init : GPdPHS or dict, optional
            Warm start of the evidence optimisation: a fitted GPdPHS (of the same obstacle, its
            ``sigma_f2_``, ``lengthscales_``, ``noise_var_``, ``force_`` and ``prior_tension_``) or a dict
            with some of these keys (without the trailing underscore: ``sigma_f2``, ``lengthscales``,
            ``noise_var``, ``force``, ``tension``). The optimiser starts there (clipped into the bounds of
            the data's start, which stay as they are) and, given enough iterations, ends at the optimum a
            cold start finds when both start in its basin. ``c`` and the damping structure are not taken
            from it; with ``config.trajectory_prior`` other than ``"none"`` neither are the tension and
            the body force (they come from the trajectory fit).

        Returns
        -------
        GPdPHS
            ``self``.

        Raises
        ------
        ConfigError
            If ``init`` is neither a fitted GPdPHS nor a dict of known, finite (and, but for ``force``,
            positive) hyperparameters.
        DataError
            If the field has too few frames for the configuration, or a covariance matrix is not positive
            definite.

        Warns
        -----
        ConvergenceWarning
            If L-BFGS did not converge for a damping structure (or for the field GP, when it is fitted
            here); see ``optimizer_success_``.
        """
        self._init = _init_dict(init)
        with threadpool_limits(1):  # BLAS threads oversubscribe badly when the other core is busy
            statuses = self._fit(field, field_gp)
        # Every structure fitted is reported: with damping="auto" the rejected one's evidence decided the
        # choice, so its optimum matters as much as the selected one's.
        for s, status in statuses.items():
            chosen = "" if s == self.damping_ else ", not selected"
            warn_if_not_converged(status, f"The GP-dPHS hyperparameter fit ({s} damping{chosen})",
                                  "GPdPHSConfig.max_iter", self.config.max_iter, stacklevel=2)
        return self

    def _fit(self, field: DeflectionField, field_gp: FieldGP | None) -> dict[str, OptimizerStatus]:
        cfg = self.config
        if field.n_frames < 2 * cfg.edge_frames + cfg.n_slices // 2 + 2:
            raise DataError(
                f"GP-dPHS needs more frames than {field.n_frames} for {cfg.n_slices} slices with "
                f"{cfg.edge_frames} edge frames; give more training frames or lower `n_slices`."
            )
        # Pinned columns (fixed ends by construction) are a boundary condition, not measurements: fitted,
        # they contradict the frame noise (exactly zero there) and bias the strain next to the ends, which
        # the forecast is most sensitive to (on the shared recordings the learned tension dropped by half).
        measured = field.without_pinned()
        self.field_gp_ = field_gp if field_gp is not None else FieldGP(cfg.field_gp).fit(measured)
        gp = self.field_gp_
        self.field_noise_ = {"noise_var": float(gp.noise_var_),
                             # the 1e-300 floor of the optimiser stands for "no frame noise"
                             "frame_noise_var": float(gp.frame_noise_var_) if gp.frame_noise_var_ > 1e-200 else 0.0,
                             "lengthscale_z": float(gp.lengthscales_[1])}
        # The physics lives between the fixed ends (the span), which a field may observe only part of.
        lo, hi = field.span
        self.length_ = field.span_length
        self.z0_ = lo
        e = cfg.edge_frames
        t_sl = np.linspace(field.t[e], field.t[field.n_frames - 1 - e], cfg.n_slices)
        margin = cfg.end_margin * field.span_length
        seen = field.z[measured.mask.any(axis=0)]  # derivative data only where the field GP interpolates
        z_n = np.linspace(max(lo + margin, seen[0]), min(hi - margin, seen[-1]), cfg.n_nodes)
        self.data_ = DerivativeData.from_field_gp(self.field_gp_, t_sl, z_n, span=(lo, hi),
                                                  modal_share=cfg.modal_share)
        structures = DAMPING_STRUCTURES if cfg.damping == "auto" else (cfg.damping,)
        if cfg.dissipation == "trajectory":
            reuse = gp.hyperparameters() if cfg.trajectory_field_gp == "reuse" else None
            traj = fit_linear_string(field, grid=cfg.trajectory_grid, structures=structures,
                                     field_gp_hyperparameters=reuse)
            self.trajectory_fit_ = {s: f.to_dict() for s, f in traj.items()}
            best = min(traj, key=lambda s: traj[s].rms)
            hold: tuple[str, ...] = ()
            if cfg.trajectory_prior != "none":
                self._init = {**self._init, "tension": traj[best].tension, "force": traj[best].force}
                hold = ("tension", "force") if cfg.trajectory_prior == "held" else ()
            fits = {best: self._fit_structure(best, c=traj[best].c, hold=hold)}
        else:
            self.trajectory_fit_ = None
            fits = {s: self._fit_structure(s) for s in structures}
            best = min(fits, key=lambda s: fits[s].nll)
        self.evidence_ = {s: {"nll": f.nll, "c": f.c} for s, f in fits.items()}
        self._set_posterior(best, fits[best])
        return {s: f.status for s, f in fits.items()}

    def _design(self, damping: str, slices: np.ndarray, **kwargs: object) -> Design:
        """:func:`~piml_casadi.gp._design.build_design` on this model's derivative data and configuration."""
        return build_design(self.data_, damping, slices, joint=self.config.data_covariance == "joint", **kwargs)

    def _fit_structure(self, damping: str, c: float | None = None, hold: tuple[str, ...] = ()) -> StructureFit:
        """Optimise the evidence of ``damping`` (with ``c`` given, the damping is held there; so are the
        hyperparameters named in ``hold``, at the warm start's values)."""
        return fit_structure(self.data_, self.config, damping, c, init=getattr(self, "_init", None), hold=hold)

    def _set_posterior(self, damping: str, fit: StructureFit) -> None:
        th = fit.theta
        self.damping_ = damping
        self.c_ = fit.c
        self.sigma_f2_ = float(np.exp(th[0]))
        self.lengthscales_ = (float(np.exp(th[1])), float(np.exp(th[2])))
        self.noise_var_ = tuple(float(v) for v in np.exp(th[4:7]))
        self.force_ = float(-th[7])
        post, des = fit.post, fit.design
        self.prior_tension_ = float(post["tension"])
        self.nll_ = fit.nll
        self.jitter_ = float(des.jitter)
        self.optimizer_success_ = fit.status.success
        self.optimizer_message_ = fit.status.message
        self.optimizer_iterations_ = fit.status.iterations
        self._M = post["M"].toarray()
        self._X = des.X
        self._y = post["resid"]  # data minus body force and prior mean: what the GP residual explains
        self._noise_diag = des.var + np.append(self.noise_var_, des.gauge_var)[des.groups]
        self._data_factor = des.factor
        # What rebuilds the data factor (the model file stores these rather than the factor itself).
        d = self.data_
        if self.config.data_covariance == "joint":
            self._coef_cov, self._basis, self._coef_index = d.coef_cov, d.basis, tuple(d.coef_index)
        else:
            self._coef_cov, self._basis, self._coef_index = np.zeros((0, 0)), np.zeros((3, d.z.size, 0)), (0, 1, 0)
        self._L = post["L"]
        beta = (self._M.T @ post["alpha"]).reshape(-1, 2)
        self.mean_ = SEGradientExpansion(centres=self._X.copy(), weights=beta,
                                         lengthscales=np.array(self.lengthscales_), sigma_f2=self.sigma_f2_,
                                         quadratic=self._quadratic())

    def _quadratic(self) -> np.ndarray:
        """Curvatures ``(a_p, a_q)`` of the prior mean (zero for the zero-mean GP)."""
        return np.array([1.0, self.prior_tension_]) if self.prior_tension_ > 0 else np.zeros(2)

    def _solve(self, b: np.ndarray) -> np.ndarray:
        return cho_solve((self._L, True), b)

    # ------------------------------------------------------------------ posterior
    def _check_fitted(self) -> None:
        if not hasattr(self, "mean_"):
            raise ConfigError("This GPdPHS is not fitted yet; call `fit(field)` first.")

    def h_mean(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Posterior mean of the energy density (up to a constant)."""
        self._check_fitted()
        return self.mean_.h(p, q)

    def grad_mean(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gradient ``(e_p, e_q)`` of the posterior-mean density, in closed form."""
        self._check_fitted()
        return self.mean_.grad(p, q)

    def _k_hg(self, x: np.ndarray) -> np.ndarray:
        """``Cov(h(x_m), g)`` for the stacked gradients g at the data points: (m, 2n)."""
        inv_l2 = 1.0 / np.asarray(self.lengthscales_) ** 2
        r = x[:, None, :] - self._X[None, :, :]
        k = self.sigma_f2_ * np.exp(-0.5 * np.einsum("mnd,d->mn", r * r, inv_l2))
        return (r * inv_l2 * k[..., None]).reshape(x.shape[0], -1)

    def h_cov(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Posterior covariance matrix of ``h`` at the points ``(p_m, q_m)`` (flattened)."""
        self._check_fitted()
        x = np.stack([np.ravel(p), np.ravel(q)], axis=1).astype(float)
        inv_l2 = 1.0 / np.asarray(self.lengthscales_) ** 2
        r = x[:, None, :] - x[None, :, :]
        prior = self.sigma_f2_ * np.exp(-0.5 * np.einsum("abd,d->ab", r * r, inv_l2))
        from scipy.linalg import solve_triangular

        V = solve_triangular(self._L, self._M @ self._k_hg(x).T, lower=True)
        return prior - V.T @ V

    def h_var(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Posterior variance of ``h`` at each ``(p, q)`` (broadcast)."""
        self._check_fitted()
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        x = np.stack([p.ravel(), q.ravel()], axis=1)
        from scipy.linalg import solve_triangular

        out = np.empty(x.shape[0])
        for a in range(0, x.shape[0], 512):
            V = solve_triangular(self._L, self._M @ self._k_hg(x[a : a + 512]).T, lower=True)
            out[a : a + 512] = self.sigma_f2_ - np.sum(V * V, axis=0)
        return np.clip(out, 0.0, None).reshape(p.shape)

    def _grad_reduction(self, x: np.ndarray) -> np.ndarray:
        """``L^-1 M Cov(g(X), g(x))``: the whitened covariance of the data with the gradients at ``x``, (rows, 2m)."""
        from scipy.linalg import solve_triangular

        K = grad_cross(x, self._X, self.sigma_f2_, np.asarray(self.lengthscales_))  # (2m, 2n)
        return solve_triangular(self._L, self._M @ K.T, lower=True)

    def grad_cov(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Joint posterior covariance of the gradient ``(e_p, e_q)`` of ``h`` at the points ``(p_m, q_m)``.

        Parameters
        ----------
        p, q : array_like
            Points (broadcast, then flattened).

        Returns
        -------
        ndarray (2m, 2m)
            Interleaved per point: ``e_p`` of point 0, ``e_q`` of point 0, ``e_p`` of point 1, ...

        Notes
        -----
        ``Cov = K_gg(x, x) - K_gg(x, X) M^T C^-1 M K_gg(X, x)`` with ``K_gg`` the gradient-gradient SE kernel.
        The prior mean (the linear string with the learned tension) is a fixed function and adds nothing.
        """
        self._check_fitted()
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        x = np.stack([p.ravel(), q.ravel()], axis=1)
        prior = grad_cross(x, x, self.sigma_f2_, np.asarray(self.lengthscales_))
        V = self._grad_reduction(x)
        cov = prior - V.T @ V
        return 0.5 * (cov + cov.T)

    def grad_var(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior variances of the gradient ``(e_p, e_q)`` of ``h`` at each ``(p, q)``, in closed form.

        Parameters
        ----------
        p, q : array_like
            Points (broadcast).

        Returns
        -------
        var_p, var_q : ndarray
            Of the broadcast shape of ``p`` and ``q``: the diagonal of :meth:`grad_cov`, the prior
            ``sigma_f2 / l_p^2`` and ``sigma_f2 / l_q^2`` less the reduction by the data.
        """
        self._check_fitted()
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        x = np.stack([p.ravel(), q.ravel()], axis=1)
        prior = self.sigma_f2_ / np.asarray(self.lengthscales_) ** 2
        out = np.empty((x.shape[0], 2))
        for a in range(0, x.shape[0], 256):
            V = self._grad_reduction(x[a : a + 256])
            out[a : a + 256] = prior - np.sum(V * V, axis=0).reshape(-1, 2)
        out = np.clip(out, 0.0, None)
        return out[:, 0].reshape(p.shape), out[:, 1].reshape(p.shape)

    def sample(self, n: int, *, seed: int = 0) -> list[SampleDensity]:
        """``n`` deterministic sample densities by pathwise conditioning (seeded).

        Each sample is ``h0 + k_hy C^-1 (y - eps - M grad h0(X))`` with ``h0`` an RFF prior draw and
        ``eps ~ N(0, Sigma_data + diag(noise))`` drawn as ``F xi_1 + sqrt(diag(noise)) xi_2`` with ``F`` the
        factor of the data covariance; every sample is a closed-form function, and their mean converges to the
        posterior mean at the Monte Carlo rate ``1 / sqrt(n)``.
        """
        self._check_fitted()
        if n < 1:
            raise ConfigError(f"`n` must be >= 1; got {n}.")
        rng = np.random.default_rng(seed)
        F = self.config.n_features
        ls = np.asarray(self.lengthscales_)
        out = []
        for _ in range(n):
            prior = RandomFourierFunction(
                omega=rng.standard_normal((F, 2)) / ls, phase=rng.uniform(0, 2 * np.pi, F),
                coef=rng.standard_normal(F), amplitude=math.sqrt(2 * self.sigma_f2_ / F),
            )
            _, g0 = prior.values_and_grads(self._X)
            eps = (self._data_factor @ rng.standard_normal(self._data_factor.shape[1])
                   + rng.standard_normal(self._y.size) * np.sqrt(self._noise_diag))
            w = self._M.T @ self._solve(self._y - eps - self._M @ g0.ravel())
            corr = SEGradientExpansion(centres=self._X.copy(), weights=w.reshape(-1, 2),
                                       lengthscales=ls.copy(), sigma_f2=self.sigma_f2_, quadratic=self._quadratic())
            out.append(SampleDensity(prior=prior, correction=corr))
        return out

    def pde(self, grid: int, density: object | None = None) -> StringPDE:
        """The method-of-lines model driven by the posterior mean (or another ``density``)."""
        self._check_fitted()
        return StringPDE(density if density is not None else self.mean_, grid=grid,
                         length=self.length_, damping=self.damping_, c=self.c_, force=self.force_)
