"""The exported ``estimate``: the moving-horizon state estimate as a CasADi function of raw frames and a mask.

The package's estimator (:class:`~piml_casadi.forecast.MovingHorizonEstimator` with ``initial="zero"``, what
:class:`~piml_casadi.forecast.GPdPHSForecaster` uses) is linear-Gaussian about the model's equilibrium: for
frames at fixed times ``t_j = j frame_dt`` (``j = 0 .. W-1``) at fixed positions, its least-squares
matrix ``H`` and the flow ``exp(A t)`` are constants, so the estimate is a small matrix function of the
observations ``y`` and of the mask ``w`` (1 valid, 0 missing):

- ``theta = (H^T W H)^-1 H^T W (y - C x_eq)``, ``W = diag(w)`` -- the least squares over the valid
  observations alone (a masked row carries zero weight, so its value, even NaN, is never used);
- ``x0 = x_eq + exp(A t_{W-1}) B^T theta``;
- the covariance of ``theta``: the residual variance times ``(H^T W H)^-1`` (white noise), or with the
  camera's noise ``R`` (one block per frame) the sandwich ``(H^T W H)^-1 (sum_f H_f^T W_f R W_f H_f)
  (H^T W H)^-1`` times ``max(1, chi^2 / dof)``, ``chi^2 = sum_f e_f^T R_f^-1 e_f`` over each frame's
  valid points (the inverse of the valid block of ``R`` is that of ``W_f R W_f + I - W_f``);
- ``x0_chol = [Phi L, 0]``, ``Phi = exp(A t_{W-1}) B^T`` and ``L`` the Cholesky factor of that
  covariance: ``x0_chol x0_chol^T`` is the estimator's ``state_cov`` (rank ``2 K``, so the factor is
  square but not triangular).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from ..forecast import MovingHorizonEstimator, ObservationNoise
from ..gp import GPdPHS
from ..pde import StringPDE
from ._config import ExportConfig

__all__: list[str] = []


_HUGE = 1e300  # clamps a missing entry (NaN, +-inf) to a finite value, which its zero weight then removes


def _finite(values: ca.MX) -> ca.MX:
    """``values`` with NaN and infinities replaced by finite numbers (``fmax``/``fmin`` return the other
    argument for a NaN, in CasADi's virtual machine and in generated C alike)."""
    return ca.fmin(ca.fmax(values, -_HUGE), _HUGE)


def _tree_sum(terms: list):
    """The sum of ``terms`` by pairs, then pairs of pairs: log2(n) dependent additions instead of n. In
    generated C a running sum waits for each addition in turn; the tree's additions overlap."""
    if not terms:
        return ca.SX(0)
    while len(terms) > 1:
        terms = [a + b for a, b in zip(terms[0::2], terms[1::2])] + terms[len(terms) - len(terms) % 2:]
    return terms[0]


def _product(A, X: ca.SX) -> ca.SX:
    """``A X`` for a constant (numpy) or SX matrix ``A`` and an SX matrix ``X``, each entry a tree sum over the
    nonzero entries of ``A``'s row."""
    dense = isinstance(A, np.ndarray)
    out = ca.SX.zeros(A.shape[0], X.shape[1])
    for i in range(A.shape[0]):
        ks = np.flatnonzero(A[i]) if dense else range(A.shape[1])
        for c in range(X.shape[1]):
            out[i, c] = _tree_sum([(float(A[i, k]) if dense else A[i, k]) * X[k, c] for k in ks])
    return out


def _square(x: ca.SX) -> ca.SX:
    """``x * x`` as a product. CasADi otherwise writes a square as a call of its helper ``sq``, which the C of a
    shared library (``-fPIC``) does not inline: a call through the PLT, every floating-point register saved."""
    simplify = ca.GlobalOptions.getSimplificationOnTheFly()
    ca.GlobalOptions.setSimplificationOnTheFly(False)
    try:
        return x * x
    finally:
        ca.GlobalOptions.setSimplificationOnTheFly(simplify)


def _upper_gram(X: ca.SX, Y: ca.SX | None = None) -> ca.SX:
    """The upper triangle of ``X^T Y`` (default ``X^T X``), row-major (``numpy.triu_indices``): each distinct
    entry once, for ``X^T Y`` symmetric."""
    def term(k: int, i: int, j: int) -> ca.SX:
        return _square(X[k, i]) if Y is None and i == j else X[k, i] * (X if Y is None else Y)[k, j]
    return ca.vertcat(*[_tree_sum([term(k, i, j) for k in range(X.shape[0])])
                        for i, j in zip(*np.triu_indices(X.shape[1]))])


def _symmetric(upper: ca.SX, n: int) -> ca.SX:
    """The symmetric n x n SX matrix whose upper triangle, row-major (``numpy.triu_indices``), is ``upper``."""
    A = ca.SX.zeros(n, n)
    for e, (i, j) in enumerate(zip(*np.triu_indices(n))):
        A[i, j] = A[j, i] = upper[e]
    return A


def _cholesky(M: ca.SX) -> ca.SX:
    """The lower triangular ``L``, ``L L^T = M``, of a symmetric positive definite SX matrix, entry by entry."""
    n = M.shape[0]
    L = ca.SX.zeros(n, n)
    for j in range(n):
        L[j, j] = ca.sqrt(M[j, j] - _tree_sum([_square(L[j, k]) for k in range(j)]))
        inv = 1 / L[j, j]  # one division per column; the column's entries multiply by it
        for i in range(j + 1, n):
            L[i, j] = (M[i, j] - _tree_sum([L[i, k] * L[j, k] for k in range(j)])) * inv
    return L


def _back_substitution(T: ca.SX, rhs: ca.SX, *, lower: bool) -> ca.SX:
    """``T^-1 rhs`` for a triangular SX matrix ``T``, written out row by row (a few operations per entry;
    CasADi's general ``solve`` on a symbolic matrix expands a QR into a far larger expression)."""
    n = T.shape[0]
    rows: list = [None] * n
    for i in (range(n) if lower else range(n - 1, -1, -1)):
        done = range(i) if lower else range(i + 1, n)
        rows[i] = (rhs[i, :] - _tree_sum([T[i, j] * rows[j] for j in done])) / T[i, i]
    return ca.vertcat(*rows)


def _frame_sums(n_points: int, n_coef: int, noise_factor: np.ndarray | None) -> ca.Function:
    """One frame's terms of the normal equations, ``(w, r, H_f) -> (upper(H_f^T W H_f), H_f^T r[, upper(H_f^T
    W R W H_f)])``, ``w`` the frame's 0/1 weights, ``r`` its weighted residuals at the equilibrium; the last,
    with the camera's noise, as ``|U W H_f|^2`` for ``noise_factor = U`` (``U^T U = R``, upper triangular)."""
    w, r, Hf = ca.SX.sym("w", n_points), ca.SX.sym("r", n_points), ca.SX.sym("H", n_points, n_coef)
    G = Hf * ca.repmat(w, 1, n_coef)
    # H_f^T W H_f as G^T H_f, G = W H_f: the same products for 0/1 weights (w^2 = w), and no squares.
    outs = [_upper_gram(G, Hf), _product(Hf.T, r)]
    if noise_factor is not None:
        outs.append(_upper_gram(_product(noise_factor, G)))
    return ca.Function("estimate_frame", [w, r, Hf], outs)


def _frame_residual(n_points: int, n_coef: int, R: np.ndarray | None) -> ca.Function:
    """One frame's squared residual norm, ``(w, r, H_f, theta) -> |e|^2`` with ``e = r - W H_f theta``, or with
    the camera's noise ``R`` its chi^2 ``e_v^T R_vv^-1 e_v`` over the valid points ``v`` (the inverse of the
    valid block of ``R`` is that of ``W R W + I - W``, by its Cholesky factor)."""
    w, r, Hf = ca.SX.sym("w", n_points), ca.SX.sym("r", n_points), ca.SX.sym("H", n_points, n_coef)
    theta = ca.SX.sym("theta", n_coef)
    e = r - w * _product(Hf, theta)
    if R is not None:
        # W R W + I - W entry by entry; on the diagonal R_ii w_i + 1 - w_i (w_i^2 = w_i for 0/1 weights).
        Rm = ca.SX.zeros(n_points, n_points)
        for i in range(n_points):
            Rm[i, i] = float(R[i, i]) * w[i] + (1 - w[i])
            for j in range(i):
                Rm[i, j] = Rm[j, i] = float(R[i, j]) * (w[i] * w[j])
        e = _back_substitution(_cholesky(Rm), e, lower=True)
    return ca.Function("estimate_chi2" if R is not None else "estimate_rss", [w, r, Hf, theta],
                       [_tree_sum([_square(e[i]) for i in range(n_points)])])


def estimator_for(model: GPdPHS, pde: StringPDE, cfg: ExportConfig) -> MovingHorizonEstimator:
    """The package's estimator with the export's window, modes, origin and noise."""
    noise = ObservationNoise.from_model(model) if cfg.observation_noise else None
    return MovingHorizonEstimator(pde, window=cfg.window, n_modes=estimate_modes(pde, cfg), z0=cfg.z0, noise=noise)


def estimate_modes(pde: StringPDE, cfg: ExportConfig) -> int:
    """The modes ``estimate`` fits: ``cfg.estimate_modes``, at most ``grid - 2`` (more alias on the grid)."""
    return min(cfg.estimate_modes, pde.grid - 2)


def observed_positions(pde: StringPDE, cfg: ExportConfig) -> np.ndarray:
    """Positions of the frames ``estimate`` takes, in the observations' coordinates."""
    return np.asarray(cfg.observed_z, dtype=float) if cfg.observed_z is not None else pde.z + cfg.z0


def estimate_function(model: GPdPHS, pde: StringPDE, cfg: ExportConfig) -> tuple[ca.Function, dict[str, Any]]:
    """Build ``estimate(frames, mask) -> (x0, x0_chol, valid)`` and its manifest entry."""
    mhe = estimator_for(model, pde, cfg)
    W, K2, n = cfg.window, 2 * mhe.n_modes, pde.n_state
    frame_dt = cfg.frame_dt if cfg.frame_dt is not None else cfg.dt
    z_obs = observed_positions(pde, cfg)
    P = z_obs.size
    C = mhe._observation_matrix(z_obs)  # (P, n): spline through the nodes of the deflection
    F = mhe._flow_matrices(frame_dt * np.arange(W))  # exp(A t_j); the estimate is at the last frame
    H_all = (C @ F) @ mhe.basis_.T  # (W, P, 2K)
    informative = (np.abs(C).sum(axis=1) > 0).astype(float)  # a point at a fixed end says nothing
    # Columns scaled to unit norm: the normal equations then lose no more digits than the fit needs.
    H = H_all.reshape(W * P, K2)
    scale = np.linalg.norm(H, axis=0)
    scale[scale == 0] = 1.0
    Phi = F[-1] @ mhe.basis_.T / scale  # (n, 2K) in the scaled parameters
    frames, mask = ca.MX.sym("frames", W, P), ca.MX.sym("mask", W, P)
    # Only the informative points enter the sums (the others have zero rows in H); frame f is column f of
    # y, w and r. A masked entry has weight 0 and its value, made finite first, is multiplied by that 0:
    # it never reaches the result, even as a NaN.
    keep = np.flatnonzero(informative)
    Pi = keep.size
    cols = [int(i) for i in keep]
    y = _finite(frames[:, cols].T)
    w_obs = mask[:, cols].T > 0.5
    r = w_obs * (y - ca.repmat(ca.DM((C @ mhe.x_eq_)[keep]), 1, W))
    H_frames = ca.DM(np.concatenate(list(H_all[:, keep, :] / scale), axis=1))  # (Pi, W 2K): frame f's H_f
    # The package refuses fewer than 4 valid observations per fitted coefficient pair (all points counted);
    # then the normal matrix is replaced by the identity, so that the result is finite (and flagged).
    n_given = ca.sum1(ca.vec(mask) > 0.5)
    valid = n_given >= 4 * mhe.n_modes
    R = mhe.noise.covariance(z_obs[keep]) if mhe.noise is not None else None
    # Everything that grows with the window is a sum over frames of one frame's flat SX terms (mapped, the
    # sum taken by the map): straight-line C, which runs several times faster per operation than CasADi's
    # dense matrix products (a dot-product loop whose every addition waits for the previous one).
    sums = _frame_sums(Pi, K2, None if R is None else np.linalg.cholesky(R).T)
    A_upper, Htr, *meat_upper = sums.map("estimate_sums", "serial", W, [], list(range(sums.n_out())))(
        w_obs, r, H_frames)
    # The normal equations by one Cholesky factor and substitutions, written out (flat SX, a few thousand
    # operations); with too few observations the identity stands in, so that the result stays finite.
    iu, ju = np.triu_indices(K2)
    up, bs, ok = ca.SX.sym("upper", iu.size), ca.SX.sym("b", K2), ca.SX.sym("valid")
    U = _cholesky(ca.if_else(ok, _symmetric(up, K2), ca.DM.eye(K2))).T  # U^T U = H^T W H
    solve = lambda rhs: _back_substitution(U, _back_substitution(U.T, rhs, lower=True), lower=False)  # noqa: E731
    normal = ca.Function("estimate_normal", [up, bs, ok], [solve(bs), solve(ca.SX.eye(K2))])
    theta, inv_HtWH = normal(A_upper, Htr, valid)
    n_valid = ca.sum1(ca.sum2(w_obs))
    dof = ca.fmax(1, n_valid - K2)
    # The residuals' squared norm (white noise) or chi^2 (the camera's noise), frame by frame.
    resid = _frame_residual(Pi, K2, R)
    ss = resid.map("estimate_residual", "serial", W, [3], [0])(w_obs, r, H_frames, theta)
    if R is None:
        cov_theta = (ss / dof) * inv_HtWH
    else:
        m = ca.SX.sym("m", iu.size)
        meat = ca.Function("estimate_meat", [m], [_symmetric(m, K2)])(meat_upper[0])
        cov_theta = ca.fmax(1, ss / dof) * ca.mtimes([inv_HtWH, meat, inv_HtWH])
    cov_theta = 0.5 * (cov_theta + cov_theta.T)
    a = ca.SX.sym("a", K2, K2)
    chol = ca.Function("chol", [a], [_cholesky(a)])  # lower L, L L^T = a
    x0 = ca.DM(mhe.x_eq_) + ca.mtimes(ca.DM(Phi), theta)
    x0_chol = ca.horzcat(ca.mtimes(ca.DM(Phi), chol(cov_theta)), ca.DM.zeros(n, n - K2))
    f = ca.Function("estimate", [frames, mask], [x0, x0_chol, valid], ["frames", "mask"], ["x0", "x0_chol", "valid"])
    info = {
        "estimator": "moving-horizon least squares of the model linearised about its equilibrium, initial "
                     "guess the equilibrium (MovingHorizonEstimator with initial='zero')",
        "window": W, "frame_dt": frame_dt, "modes": mhe.n_modes, "z0": cfg.z0,
        "observed_z": z_obs.tolist(),
        "frames": "row j is the frame at time (j - W + 1) frame_dt: the last row is the newest frame, the time "
                  "of the estimate (and of forecast's x0)",
        "mask": "1 where the entry is a valid observation, 0 where it is missing (its value, even NaN, is "
                "ignored)",
        "valid": "1 if at least 4 * modes entries are valid (the package refuses fewer; x0 and x0_chol are then "
                 "finite but meaningless); a mask that leaves some mode unobserved although valid is 1 gives NaN "
                 "(or an evaluation error in CasADi's virtual machine)",
        "x0_chol": "square factor of the estimate's covariance (x0_chol x0_chol^T = covariance, rank 2 * modes; "
                   "not triangular), the input x0_chol of forecast",
        "noise": ("camera noise of the model's field GP: white_var %.6g m^2, frame_var %.6g m^2, frame_lengthscale "
                  "%.6g m" % (mhe.noise.white_var, mhe.noise.frame_var, mhe.noise.frame_lengthscale)
                  if mhe.noise is not None else "white, variance of the fit's residuals"),
    }
    return f, info


def conserved_quantities(pde: StringPDE, jac: np.ndarray, x_eq: np.ndarray) -> dict[str, Any]:
    """The manifest's description of the equilibrium's Jacobian and the quantity ``rhs`` conserves."""
    sv = np.linalg.svd(jac, compute_uv=False)
    rank = int(np.sum(sv > 1e-9 * sv[0])) if sv.size else 0
    c = np.concatenate([np.zeros(pde.grid - 2), np.full(pde.grid - 1, pde.dz)])
    return {
        "jacobian_rank": rank, "n_state": pde.n_state,
        "quantities": [{
            "name": "right-end deflection s(L) = dz * sum(q)",
            "vector": c.tolist(),
            "meaning": "c^T x, the deflection the strains give at the right fixed end; d/dt c^T x = 0 for rhs "
                       "and every exported step, because the momentum is zero at both ends. A physical state "
                       "has c^T x = 0; estimate keeps the equilibrium's value. A root of rhs is unique only "
                       "with c^T x fixed: another value gives another (lopsided) equilibrium.",
            "value_at_equilibrium": float(c @ x_eq),
        }],
    }
