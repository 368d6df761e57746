"""A Gaussian process on the deflection field s(t, z) with closed-form derivative posteriors.

ARD squared-exponential kernel ``k = sigma_f2 exp(-dt^2 / 2 l_t^2 - dz^2 / 2 l_z^2)`` plus two noise
terms, hyperparameters by maximising the marginal likelihood (L-BFGS in log space):

- white noise ``sigma_n2`` per observation (tracking noise of single points);
- *frame noise* ``sigma_w2 delta(t, t') exp(-dz^2 / 2 l_z^2)``: an error shared by all points of one frame
  and smooth along the obstacle, white in time. Camera shake, a whole-curve tracking offset and frame
  timing jitter (an error ``s_t(t, z) dt_k`` in frame ``k``) all look like this. Without it the only way
  for the GP to explain a frame-to-frame jitter of the whole curve is a time length scale of about one
  frame, which makes every time derivative noise; on the shared recordings that optimum wins.

The frame noise only enters the covariance of the observations; the posterior of ``s`` and its
derivatives is that of the smooth signal. The posterior mean and variance of any mixed derivative
``d^a/dt^a d^b/dz^b s`` come from the derivative kernels (:mod:`._se`), never from finite differences
of a gridded prediction.

When the field is complete (no masked entry) the Gram matrix is ``(K_t + sigma_w2 I) (x) K_z`` plus
white noise, and everything runs on the eigendecompositions of the two small factors: a 160 x 20
recording costs two eigendecompositions of 160 x 160 and 20 x 20 instead of a Cholesky of 3200 x 3200.
With masked entries the exact dense path (Cholesky on the valid entries) is used.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from .._errors import ConfigError, DataError
from ..field import DeflectionField
from ._optimizer import OptimizerStatus, warn_if_not_converged
from ._se import se_factor, se_prior_derivative_variance

__all__ = ["FieldGP", "FieldGPConfig"]


@dataclass(frozen=True, kw_only=True)
class FieldGPConfig:
    """Options of :class:`FieldGP`.

    Parameters
    ----------
    max_iter : int
        L-BFGS iterations for the hyperparameters.
    max_dense : int
        Largest number of valid observations the dense (masked) path accepts; beyond it the field is
        thinned in time, since an exact Cholesky of more costs seconds per likelihood evaluation.
    min_noise_ratio : float
        Lower bound of the noise variance relative to the data variance (keeps the problem well posed).
    frame_noise : bool
        Learn the frame noise (see the module notes); False fits white noise only.
    max_dropped_share : float
        Largest share of the valid observations that may be left out so that the rest forms a complete
        grid, which the exact Kronecker path fits in a fraction of a second instead of the dense path's
        tens of seconds: a position observed in only a few frames (at the edge of the tracked span) or
        a frame missing a point or two is dropped whole (see :func:`complete_grid`). 0 keeps every
        observation.
    gradient : {"numeric", "analytic"}
        Gradient of the evidence L-BFGS uses on a complete grid: finite differences (one evaluation per
        hyperparameter, two eigendecompositions each) or the closed form in the Kronecker eigenbasis
        (one evaluation per step; the masked path always uses finite differences). The default stays
        ``"numeric"``: the stored models and the benchmarks' figures were fitted with it, and the
        optimiser can stop at a slightly different point of a flat evidence with the other.
    """

    max_iter: int = 200
    max_dense: int = 2500
    min_noise_ratio: float = 1e-6
    frame_noise: bool = True
    max_dropped_share: float = 0.05
    gradient: str = "numeric"

    # How the evidence was searched, not what was fitted: a model file written before the option existed
    # was fitted with its default, so a file that lacks it loads with it.
    _ADDED_SEARCH_OPTIONS = ("gradient",)

    def __post_init__(self) -> None:
        if self.max_iter < 1:
            raise ConfigError(f"`max_iter` must be >= 1; got {self.max_iter}.")
        if self.max_dense < 10:
            raise ConfigError(f"`max_dense` must be >= 10; got {self.max_dense}.")
        if not (0 < self.min_noise_ratio < 1):
            raise ConfigError(f"`min_noise_ratio` must be in (0, 1); got {self.min_noise_ratio}.")
        if not (0 <= self.max_dropped_share < 1):
            raise ConfigError(f"`max_dropped_share` must be in [0, 1); got {self.max_dropped_share}.")
        if self.gradient not in ("numeric", "analytic"):
            raise ConfigError(f"`gradient` must be 'numeric' or 'analytic'; got {self.gradient!r}.")


def complete_grid(mask: np.ndarray, max_dropped: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of ``mask`` to keep so that the kept grid has no masked entry.

    Greedy: while masked entries remain, drop the row or column whose masked entries are the largest
    share of it (ties: the one with fewer valid entries), as long as at most ``max_dropped`` valid
    entries are dropped in all; otherwise nothing is dropped. Returns boolean keep masks (all True
    when the grid cannot be completed within the budget, or is complete already).
    """
    rows = np.ones(mask.shape[0], dtype=bool)
    cols = np.ones(mask.shape[1], dtype=bool)
    dropped = 0
    while True:
        sub = mask[np.ix_(rows, cols)]
        if sub.all() or not sub.any():
            break
        miss_r, miss_c = (~sub).sum(axis=1), (~sub).sum(axis=0)
        share_r, share_c = miss_r / sub.shape[1], miss_c / sub.shape[0]
        valid_r, valid_c = sub.shape[1] - miss_r, sub.shape[0] - miss_c
        i = int(np.lexsort((valid_r, -share_r))[0])
        j = int(np.lexsort((valid_c, -share_c))[0])
        take_row = (share_r[i], -valid_r[i]) >= (share_c[j], -valid_c[j])
        dropped += int(valid_r[i] if take_row else valid_c[j])
        if dropped > max_dropped:
            return np.ones(mask.shape[0], dtype=bool), np.ones(mask.shape[1], dtype=bool)
        if take_row:
            rows[np.flatnonzero(rows)[i]] = False
        else:
            cols[np.flatnonzero(cols)[j]] = False
    return rows, cols


def _given_theta(hyperparameters: dict) -> np.ndarray:
    """``log`` of given hyperparameters (see :meth:`FieldGP.fit`), each checked: a logarithm of zero or of a
    negative value would carry NaN into every kernel matrix."""
    try:
        lt, lz = hyperparameters["lengthscales"]
        values = {"lengthscales[0]": lt, "lengthscales[1]": lz, "sigma_f2": hyperparameters["sigma_f2"],
                  "noise_var": hyperparameters["noise_var"]}
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"`hyperparameters` must hold `lengthscales` (two numbers), `sigma_f2` and "
                          f"`noise_var`; {type(exc).__name__}: {exc}.") from None
    frame = hyperparameters.get("frame_noise_var", 0.0)
    for name, v in {**values, "frame_noise_var": frame}.items():
        ok = isinstance(v, (int, float, np.number)) and not isinstance(v, bool) and math.isfinite(v)
        if not ok or v < 0 or (v == 0 and name != "frame_noise_var"):
            bound = ">= 0" if name == "frame_noise_var" else "> 0"
            raise ConfigError(f"The given hyperparameter `{name}` must be a finite number {bound}; got {v!r}.")
    return np.log([float(lt), float(lz), float(values["sigma_f2"]), float(values["noise_var"]),
                   max(float(frame), 1e-300)])


class FieldGP:
    """GP regression of a deflection field with analytic derivative posteriors.

    Parameters
    ----------
    config : FieldGPConfig, optional
        Optimiser options.

    Attributes
    ----------
    lengthscales_ : tuple of float
        ``(l_t [s], l_z [m])``.
    sigma_f2_ : float
        Signal variance [m^2].
    noise_var_ : float
        Observation noise variance [m^2].
    frame_noise_var_ : float
        Variance of the frame noise [m^2] (see the module notes).
    log_marginal_likelihood_ : float
        Log evidence at the optimum.
    optimizer_success_ : bool or None
        Whether L-BFGS converged (None when the hyperparameters were given to :meth:`fit`). When it did
        not, :meth:`fit` warns with :class:`~piml_casadi.gp.ConvergenceWarning`; a stop at
        ``max_iter`` is a non-convergence too.
    optimizer_message_ : str or None
        The optimiser's reason for stopping (None when the hyperparameters were given).
    optimizer_iterations_ : int or None
        L-BFGS iterations run (None when the hyperparameters were given).
    """

    def __init__(self, config: FieldGPConfig | None = None) -> None:
        self.config = config or FieldGPConfig()

    # ------------------------------------------------------------------ fitting
    def fit(self, field: DeflectionField, *, hyperparameters: dict | None = None) -> FieldGP:
        """Learn hyperparameters (unless given) and condition on the valid entries of ``field``.

        Parameters
        ----------
        field : DeflectionField
            Observations.
        hyperparameters : dict, optional
            ``{"lengthscales": (l_t, l_z), "sigma_f2": ..., "noise_var": ..., "frame_noise_var": ...}``
            to skip the optimisation (``frame_noise_var`` may be left out: no frame noise).

        Returns
        -------
        FieldGP
            ``self``.

        Raises
        ------
        ConfigError
            If a given hyperparameter is not a positive finite number.
        DataError
            If the field has too few valid observations, or the kernel matrix of the observations is not
            positive definite for the hyperparameters.

        Warns
        -----
        ConvergenceWarning
            If L-BFGS did not converge (see ``optimizer_success_``).
        """
        if hyperparameters is None:
            with threadpool_limits(1):  # see GPdPHS.fit: BLAS threads oversubscribe on busy cores
                status = self._fit(field, hyperparameters)
        else:
            # Conditioning alone, which a planner does every control step: threadpoolctl's scan of the
            # loaded libraries (about 2 ms) would cost more than the conditioning itself.
            status = self._fit(field, hyperparameters)
        if status is not None:
            warn_if_not_converged(status, "The field GP's hyperparameter fit",
                                  "FieldGPConfig.max_iter (GPdPHSConfig.field_gp in a GP-dPHS)",
                                  self.config.max_iter, stacklevel=2)
        return self

    def _fit(self, field: DeflectionField, hyperparameters: dict | None) -> OptimizerStatus | None:
        if field.n_frames < 2:
            raise DataError("The field GP needs at least 2 frames.")
        n_valid = int(field.mask.sum())
        if n_valid < 4:
            raise DataError("The field GP needs at least 4 valid observations; every frame is masked.")
        self.t0_ = float(field.t[0])
        # Frames that are wholly masked (dropped or repeated frames) and positions never observed are
        # simply left out: the rest still forms a grid t x z, so the Kronecker path stays exact.
        rows = field.mask.any(axis=1)
        cols = field.mask.any(axis=0)  # positions never observed (beyond the tracked span) likewise
        keep_r, keep_c = complete_grid(field.mask[rows][:, cols], int(self.config.max_dropped_share * n_valid))
        rows[np.flatnonzero(rows)[~keep_r]] = False
        cols[np.flatnonzero(cols)[~keep_c]] = False
        mask = field.mask[rows][:, cols]
        self._design = (field.s.shape, rows, cols)  # what recondition() needs to read new values alike
        t = field.t[rows] - self.t0_
        z = field.z[cols]
        self.complete_ = bool(mask.all())
        n_valid = int(mask.sum())
        if not self.complete_ and n_valid > self.config.max_dense:
            raise DataError(
                f"{n_valid} valid observations with partly masked frames exceed `max_dense` = "
                f"{self.config.max_dense}; select fewer frames or resample to fewer points."
            )
        self._t, self._z = t, z
        y = np.where(mask, field.s[rows][:, cols], 0.0)
        var_y = float(np.var(y[mask]))
        if var_y <= 0:
            raise DataError("The field has zero variance; nothing to learn.")
        self._y, self._mask = y, mask
        if hyperparameters is None:
            theta0 = self._initial_theta(field, var_y)
            lo = np.log([1e-4 * max(field.duration, 1e-3), 1e-3 * field.length, 1e-6 * var_y,
                         self.config.min_noise_ratio * var_y, self.config.min_noise_ratio * var_y])
            hi = np.log([10 * max(field.duration, 1e-3), 10 * field.length, 1e3 * var_y, var_y, var_y])
            if not self.config.frame_noise:
                lo[4] = hi[4] = theta0[4] = np.log(1e-300)
            analytic = self.config.gradient == "analytic" and self.complete_
            res = minimize(self._nll_and_grad if analytic else self._nll, np.clip(theta0, lo, hi),
                           jac=analytic, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                           options={"maxiter": self.config.max_iter})
            theta = res.x
            status = OptimizerStatus.from_result(res)
        else:
            theta = _given_theta(hyperparameters)
            status = None
        self._condition(theta)
        self.log_marginal_likelihood_ = -float(self._nll(theta))
        self.optimizer_success_ = None if status is None else status.success
        self.optimizer_message_ = None if status is None else status.message
        self.optimizer_iterations_ = None if status is None else status.iterations
        return status

    def _initial_theta(self, field: DeflectionField, var_y: float) -> np.ndarray:
        # Dominant temporal frequency from the spectrum of the frame-mean-removed data: an SE length
        # scale near a sixth of the period fits a sinusoid well and starts L-BFGS in the right basin.
        s = np.where(field.mask, field.s, 0.0)
        dt = float(np.median(np.diff(field.t)))
        spec = np.abs(np.fft.rfft(s - s.mean(axis=0), axis=0)).sum(axis=1)
        freqs = np.fft.rfftfreq(field.n_frames, dt)
        f_dom = freqs[1 + int(np.argmax(spec[1:]))] if spec.size > 1 else 1.0 / max(field.duration, dt)
        lt = 1.0 / (6.0 * max(f_dom, 1e-6))
        return np.log([lt, field.length / 4, var_y, 1e-2 * var_y, 1e-2 * var_y])

    def _factors(self, theta: np.ndarray) -> tuple[float, float, float, float, float]:
        lt, lz, sf2, sn2, sw2 = np.exp(theta)
        return float(lt), float(lz), float(sf2), float(sn2), float(sw2)

    def _kron_spectrum(self, lt: float, lz: float, sf2: float, sn2: float, sw2: float):
        """Eigenvectors of both factors and the eigenvalues ``D`` of the Gram matrix (complete grid).

        Raises numpy's ``LinAlgError`` if an eigendecomposition fails; the callers turn it into what
        suits them (a rejected step in the optimisation, a :class:`DataError` in :meth:`_condition`).
        """
        Qt, Qz, D, _ = self._kron_parts(lt, lz, sf2, sn2, sw2)
        return Qt, Qz, D

    def _kron_parts(self, lt: float, lz: float, sf2: float, sn2: float, sw2: float):
        """:meth:`_kron_spectrum` and ``(K_t, C_z, lam_t, lam_z)``: the factors and their (clipped)
        eigenvalues, for the gradient."""
        Kt, Cz = sf2 * se_factor(self._t, self._t, lt), se_factor(self._z, self._z, lz)
        lam_t, Qt = np.linalg.eigh(Kt)
        lam_z, Qz = np.linalg.eigh(Cz)
        lam_t, lam_z = np.clip(lam_t, 0, None), np.clip(lam_z, 0, None)
        D = (lam_t + sw2)[:, None] * lam_z[None, :] + sn2
        return Qt, Qz, D, (Kt, Cz, lam_t, lam_z)

    def _nll(self, theta: np.ndarray) -> float:
        hyp = self._factors(theta)
        if self.complete_:
            try:
                Qt, Qz, D = self._kron_spectrum(*hyp)
            except np.linalg.LinAlgError:
                return 1e25  # as for a failed Cholesky below: L-BFGS backs off the step
            Yt = Qt.T @ self._y @ Qz
            return float(0.5 * np.sum(Yt**2 / D) + 0.5 * np.sum(np.log(D)) + 0.5 * D.size * np.log(2 * np.pi))
        K, yv = self._dense_gram(*hyp)
        try:
            L = np.linalg.cholesky(K)
        except np.linalg.LinAlgError:
            return 1e25
        a = np.linalg.solve(L, yv)
        return float(0.5 * a @ a + np.log(np.diag(L)).sum() + 0.5 * yv.size * np.log(2 * np.pi))

    def _nll_and_grad(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        """The complete grid's negative log evidence and its gradient in ``log(l_t, l_z, sf2, sn2, sw2)``.

        ``d nll = (tr(K^-1 dK) - a' dK a) / 2`` with ``K = (sf2 C_t + sw2 I) (x) C_z + sn2 I`` and
        ``a = K^-1 y``, each term evaluated in the eigenbases of the two factors (``A`` is ``a`` there,
        ``P = Q' dC Q`` a factor's derivative), where ``K`` is diagonal with entries ``D``.
        """
        lt, lz, sf2, sn2, sw2 = hyp = self._factors(theta)
        try:
            Qt, Qz, D, (Kt, Cz, lam_t, lam_z) = self._kron_parts(*hyp)
        except np.linalg.LinAlgError:
            return 1e25, np.zeros_like(theta)
        Yt = Qt.T @ self._y @ Qz
        W = 1.0 / D
        A = Yt * W
        nll = float(0.5 * np.sum(Yt * A) + 0.5 * np.sum(np.log(D)) + 0.5 * D.size * np.log(2 * np.pi))
        dt2 = (self._t[:, None] - self._t[None, :]) ** 2 / lt**2
        dz2 = (self._z[:, None] - self._z[None, :]) ** 2 / lz**2
        Pt = Qt.T @ (Kt * dt2) @ Qt  # d K_t / d log l_t
        Pz = Qz.T @ (Cz * dz2) @ Qz  # d C_z / d log l_z
        outer = (lam_t + sw2)[:, None]
        grad = np.array([
            np.sum(W * np.diag(Pt)[:, None] * lam_z[None, :]) - np.sum((Pt @ A) * (A * lam_z[None, :])),
            np.sum(W * outer * np.diag(Pz)[None, :]) - np.sum(((A * outer) @ Pz) * A),
            np.sum(W * lam_t[:, None] * lam_z[None, :]) - np.sum(A**2 * lam_t[:, None] * lam_z[None, :]),
            sn2 * (np.sum(W) - np.sum(A**2)),
            sw2 * (np.sum(W * lam_z[None, :]) - np.sum(A**2 * lam_z[None, :])),
        ])
        return nll, 0.5 * grad

    def _valid_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ti, zi = np.nonzero(self._mask)
        return self._t[ti], self._z[zi], self._y[ti, zi]

    def _dense_gram(self, lt: float, lz: float, sf2: float, sn2: float, sw2: float) -> tuple[np.ndarray, np.ndarray]:
        tv, zv, yv = self._valid_points()
        same_frame = tv[:, None] == tv[None, :]
        K = (sf2 * se_factor(tv, tv, lt) + sw2 * same_frame) * se_factor(zv, zv, lz)
        K[np.diag_indices_from(K)] += sn2
        return K, yv

    def _condition(self, theta: np.ndarray) -> None:
        hyp = self._factors(theta)
        lt, lz, sf2, sn2, sw2 = hyp
        self.lengthscales_ = (lt, lz)
        self.sigma_f2_ = sf2
        self.noise_var_ = sn2
        self.frame_noise_var_ = sw2
        if self.complete_:
            try:
                Qt, Qz, D = self._kron_spectrum(*hyp)
            except np.linalg.LinAlgError as exc:
                # Both factors are symmetric and finite for finite hyperparameters, so this is overflow
                # (a huge sigma_f2, say) rather than a property of the data.
                raise self._failed(hyp, f"cannot be decomposed ({exc})",
                                   "give hyperparameters of the data's scale") from None
            self._Qt, self._Qz, self._W = Qt, Qz, 1.0 / D
        else:
            K, _ = self._dense_gram(*hyp)
            try:
                self._L = np.linalg.cholesky(K)
            except np.linalg.LinAlgError:
                raise self._failed(
                    hyp, "is not positive definite (its Cholesky factorisation failed)",
                    "the observations are nearly copies of each other at these length scales (repeated or "
                    "duplicate frames, frames much closer than l_t) and the noise is too small to tell them "
                    "apart: mask repeated frames, or raise the noise floor (`noise_var` when the "
                    "hyperparameters are given, `FieldGPConfig.min_noise_ratio` when they are learned)") from None
        self._solve()

    def _solve(self) -> float:
        """Condition on ``_y`` with the stored factorisation: the weights ``_alpha`` (complete grid, (nt,
        nz)) or ``_alpha_v`` (the valid entries); returns the negative log evidence (as :meth:`_nll`
        computes it from a fresh factorisation)."""
        if self.complete_:
            Yt = self._Qt.T @ self._y @ self._Qz
            self._alpha = self._Qt @ (Yt * self._W) @ self._Qz.T
            nll = 0.5 * np.sum(Yt**2 * self._W) - 0.5 * np.sum(np.log(self._W))
        else:
            a = np.linalg.solve(self._L, self._y[self._mask])
            self._alpha_v = np.linalg.solve(self._L.T, a)
            nll = 0.5 * a @ a + np.log(np.diag(self._L)).sum()
        return float(nll + 0.5 * self._mask.sum() * np.log(2 * np.pi))

    def _failed(self, hyp: tuple[float, float, float, float, float], problem: str, advice: str) -> DataError:
        """The error of a kernel matrix the linear algebra cannot factorise, naming the hyperparameters."""
        lt, lz, sf2, sn2, sw2 = hyp
        sw2 = sw2 if sw2 > 1e-200 else 0.0  # the 1e-300 floor stands for "no frame noise"
        return DataError(
            f"The field GP's kernel matrix of the {int(self._mask.sum())} valid observations {problem} for "
            f"l_t = {lt:.3g} s, l_z = {lz:.3g} m, sigma_f2 = {sf2:.3g} m^2, noise_var = {sn2:.3g} m^2, "
            f"frame_noise_var = {sw2:.3g} m^2; {advice}."
        )

    def recondition(self, s: np.ndarray, *, t0: float) -> FieldGP:
        """A copy conditioned on new values at the same design, without factorising anything again.

        The design is the fitted field's frame times relative to its first frame, its positions and
        its valid entries; the copy's first frame is at ``t0`` and its observations are ``s``. It is
        exactly what :meth:`fit` with the same hyperparameters gives on the field with these times and
        values, at the cost of two small products (complete grid) or two triangular solves (masked
        entries): what a loop that conditions on a sliding window of frames at a steady rate needs.

        Parameters
        ----------
        s : ndarray (n_frames, n_points)
            New values, in the shape of the fitted field; only the entries the fit used are read.
        t0 : float
            Time of the first frame [s].

        Raises
        ------
        ConfigError
            If the GP is not fitted, or ``s`` has another shape.
        DataError
            If a value the fit used is not finite.
        """
        self._check_fitted()
        shape, rows, cols = self._design
        s = np.asarray(s, dtype=float)
        if s.shape != shape:
            raise ConfigError(f"`s` must have the fitted field's shape {shape}; got {s.shape}.")
        y = np.where(self._mask, s[rows][:, cols], 0.0)
        if not np.all(np.isfinite(y)):
            raise DataError("`s` holds non-finite values at valid entries; mask them and fit again.")
        new = copy.copy(self)
        new.t0_, new._y = float(t0), y
        new.log_marginal_likelihood_ = -new._solve()
        return new

    # ------------------------------------------------------------------ prediction
    def hyperparameters(self) -> dict:
        """The fitted hyperparameters, in the form :meth:`fit` takes as ``hyperparameters`` (to condition
        another field of the same obstacle without learning them again)."""
        self._check_fitted()
        return {"lengthscales": tuple(float(v) for v in self.lengthscales_), "sigma_f2": float(self.sigma_f2_),
                "noise_var": float(self.noise_var_), "frame_noise_var": float(self.frame_noise_var_)}

    def _check_fitted(self) -> None:
        if not hasattr(self, "sigma_f2_"):
            raise ConfigError("This FieldGP is not fitted yet; call `fit(field)` first.")

    def predict_grid(
        self, t: np.ndarray, z: np.ndarray, *, dt: int = 0, dz: int = 0, return_var: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Posterior mean (and variance) of ``d^dt/dt^dt d^dz/dz^dz s`` on the grid ``t x z``.

        Returns
        -------
        mean : ndarray (len t, len z)
        var : ndarray (len t, len z), only with ``return_var``
        """
        self._check_fitted()
        t = np.atleast_1d(np.asarray(t, dtype=float)) - self.t0_
        z = np.atleast_1d(np.asarray(z, dtype=float))
        lt, lz = self.lengthscales_
        kt = self.sigma_f2_ * se_factor(t, self._t, lt, dt, 0)  # (m_t, n_t)
        kz = se_factor(z, self._z, lz, dz, 0)  # (m_z, n_z)
        prior = self.sigma_f2_ * se_prior_derivative_variance(lt, dt) * se_prior_derivative_variance(lz, dz)
        if self.complete_:
            mean = kt @ self._alpha @ kz.T
            if not return_var:
                return mean
            U = (self._Qt.T @ kt.T) ** 2  # (n_t, m_t)
            V = (self._Qz.T @ kz.T) ** 2  # (n_z, m_z)
            var = prior - U.T @ self._W @ V
            return mean, np.clip(var, 0.0, None)
        ti, zi = np.nonzero(self._mask)
        Kx = (kt[:, None, ti] * kz[None, :, zi]).reshape(-1, ti.size)
        mean = (Kx @ self._alpha_v).reshape(t.size, z.size)
        if not return_var:
            return mean
        v = np.linalg.solve(self._L, Kx.T)
        var = prior - np.sum(v * v, axis=0).reshape(t.size, z.size)
        return mean, np.clip(var, 0.0, None)

    def predict(
        self, t: np.ndarray, z: np.ndarray, *, dt: int = 0, dz: int = 0, return_var: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Posterior mean (and variance) of a derivative of ``s`` at scattered points ``(t_k, z_k)``."""
        self._check_fitted()
        t, z = np.broadcast_arrays(np.asarray(t, dtype=float), np.asarray(z, dtype=float))
        shape = t.shape
        tf, zf = t.ravel() - self.t0_, z.ravel()
        lt, lz = self.lengthscales_
        kt = self.sigma_f2_ * se_factor(tf, self._t, lt, dt, 0)
        kz = se_factor(zf, self._z, lz, dz, 0)
        prior = self.sigma_f2_ * se_prior_derivative_variance(lt, dt) * se_prior_derivative_variance(lz, dz)
        if self.complete_:
            mean = np.einsum("ka,ab,kb->k", kt, self._alpha, kz)
            if not return_var:
                return mean.reshape(shape)
            U = self._Qt.T @ kt.T
            V = self._Qz.T @ kz.T
            var = prior - np.einsum("ak,ab,bk->k", U**2, self._W, V**2)
            return mean.reshape(shape), np.clip(var, 0.0, None).reshape(shape)
        ti, zi = np.nonzero(self._mask)
        Kx = kt[:, ti] * kz[:, zi]
        mean = Kx @ self._alpha_v
        if not return_var:
            return mean.reshape(shape)
        v = np.linalg.solve(self._L, Kx.T)
        var = prior - np.sum(v * v, axis=0)
        return mean.reshape(shape), np.clip(var, 0.0, None).reshape(shape)

    def joint_posterior(self, t: float, z: np.ndarray, orders: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
        """Joint posterior mean and covariance of several derivatives of s at one time and positions ``z``.

        Returns the stacked mean (len(orders) * m,) and covariance, ordered order-major.
        """
        self._check_fitted()
        z = np.asarray(z, dtype=float)
        ts = np.array([float(t) - self.t0_])
        lt, lz = self.lengthscales_
        kts = [self.sigma_f2_ * se_factor(ts, self._t, lt, a, 0) for a, _ in orders]  # (1, n_t)
        kzs = [se_factor(z, self._z, lz, b, 0) for _, b in orders]  # (m, n_z)
        means, blocks = [], []
        if self.complete_:
            Us = [(self._Qt.T @ kt.T)[:, 0] for kt in kts]
            Vs = [self._Qz.T @ kz.T for kz in kzs]
            means = [(kt @ self._alpha @ kz.T)[0] for kt, kz in zip(kts, kzs)]
        else:
            ti, zi = np.nonzero(self._mask)
            Kxs = [kt[0, ti][None, :] * kz[:, zi] for kt, kz in zip(kts, kzs)]
            Ls = [np.linalg.solve(self._L, Kx.T) for Kx in Kxs]
            means = [Kx @ self._alpha_v for Kx in Kxs]
        for i, (a1, b1) in enumerate(orders):
            row = []
            for j, (a2, b2) in enumerate(orders):
                prior = self.sigma_f2_ * se_factor(ts, ts, lt, a1, a2)[0, 0] * se_factor(z, z, lz, b1, b2)
                if self.complete_:
                    w = (Us[i] * Us[j]) @ self._W  # (n_z,)
                    red = Vs[i].T @ (w[:, None] * Vs[j])
                else:
                    red = Ls[i].T @ Ls[j]
                row.append(prior - red)
            blocks.append(row)
        cov = np.block(blocks)
        return np.concatenate(means), 0.5 * (cov + cov.T)

    def functional_posterior(
        self, t: np.ndarray, z: np.ndarray, A: np.ndarray, orders: list[tuple[int, int]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Joint posterior of linear functionals of several derivatives of ``s`` at several times.

        The functionals are ``c_k(t_i, m) = sum_j A[m, j] d^a/dt^a d^b/dz^b s(t_i, z_j)`` for each order
        ``(a, b) = orders[k]``, each time ``t_i`` and each row ``m`` of ``A``: with ``A`` a least-squares
        projection onto sine modes they are the modal coefficients of the derivative fields, with ``A``
        the identity the pointwise values.

        Parameters
        ----------
        t : array_like (n_t,)
            Times [s].
        z : array_like (n_z,)
            Positions the functional reads [m].
        A : array_like (n_m, n_z)
            The spatial functional.
        orders : list of (int, int)
            Time and space derivative orders ``(a, b)``.

        Returns
        -------
        mean : ndarray (len(orders), n_t, n_m)
        cov : ndarray (len(orders) * n_t * n_m, len(orders) * n_t * n_m)
            Joint posterior covariance, ordered ``(order, time, row of A)`` (``mean.ravel()``'s order);
            symmetric, its eigenvalues clipped at zero (round-off leaves some of order ``-1e-16`` of the
            largest).

        Notes
        -----
        The prior covariance of two functionals is ``sigma_f2 k_t^(a1,a2)(t, t') (A K_z^(b1,b2) A^T)``
        and their covariance with the observations ``k_t^(a,0)(t, T) (A k_z^(b,0)(z, Z))``, so on a complete
        grid the reduction runs on the eigenvectors of both Kronecker factors (as :meth:`predict_grid`)
        and costs ``n_T n_Z (n_o n_t n_m)^2`` instead of a dense solve; with masked entries the Cholesky factor
        of the valid observations is used.
        """
        self._check_fitted()
        t = np.atleast_1d(np.asarray(t, dtype=float)) - self.t0_
        z = np.atleast_1d(np.asarray(z, dtype=float))
        A = np.atleast_2d(np.asarray(A, dtype=float))
        if A.shape[1] != z.size:
            raise ConfigError(f"`A` must have one column per position in `z` ({z.size}); got shape {A.shape}.")
        orders = [(int(a), int(b)) for a, b in orders]
        lt, lz = self.lengthscales_
        sf2 = self.sigma_f2_
        n_o, n_t, n_m = len(orders), t.size, A.shape[0]
        kts = [sf2 * se_factor(t, self._t, lt, a, 0) for a, _ in orders]  # (n_t, n_T)
        kzs = [A @ se_factor(z, self._z, lz, b, 0) for _, b in orders]  # (n_m, n_Z)
        cov = np.empty((n_o, n_t, n_m, n_o, n_t, n_m))
        for i, (a1, b1) in enumerate(orders):
            for j, (a2, b2) in enumerate(orders):
                prior_t = sf2 * se_factor(t, t, lt, a1, a2)
                prior_z = A @ se_factor(z, z, lz, b1, b2) @ A.T
                cov[i, :, :, j, :, :] = prior_t[:, None, :, None] * prior_z[None, :, None, :]
        if self.complete_:
            mean = np.stack([kt @ self._alpha @ kz.T for kt, kz in zip(kts, kzs)])
            # The covariance with the observations in the eigenbasis of the Gram matrix, whitened:
            # E[(o, t, m), (a, b)] = U_o[a, t] V_o[b, m] sqrt(W[a, b]), and the reduction is E E^T.
            U = np.stack([self._Qt.T @ kt.T for kt in kts])  # (n_o, n_T, n_t)
            V = np.stack([self._Qz.T @ kz.T for kz in kzs])  # (n_o, n_Z, n_m)
            E = U.transpose(0, 2, 1)[:, :, None, :, None] * V.transpose(0, 2, 1)[:, None, :, None, :]
            E = (E * np.sqrt(self._W)).reshape(n_o * n_t * n_m, -1)
            cov = cov.reshape(n_o * n_t * n_m, n_o * n_t * n_m) - E @ E.T
        else:
            ti, zi = np.nonzero(self._mask)
            Kx = np.concatenate([(kt[:, None, ti] * kz[None, :, zi]).reshape(n_t * n_m, ti.size)
                                 for kt, kz in zip(kts, kzs)])  # (n_o n_t n_m, n_valid)
            mean = (Kx @ self._alpha_v).reshape(n_o, n_t, n_m)
            v = np.linalg.solve(self._L, Kx.T)
            cov = cov.reshape(n_o * n_t * n_m, n_o * n_t * n_m) - v.T @ v
        cov = 0.5 * (cov + cov.T)
        lam, Q = np.linalg.eigh(cov)
        if lam.min() < 0:
            cov = (Q * np.clip(lam, 0.0, None)) @ Q.T
            cov = 0.5 * (cov + cov.T)
        return mean, cov
