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

Everything that grows with the window is a sum over frames (``H^T W H``, ``H^T W r``, the sandwich's middle
term, chi^2), so each frame's part is one flat SX function, mapped over the frames with the sum taken by the
map, and only the points that say something about the state enter it (a point at a fixed end has a zero row
in ``H``). With the camera's noise a frame's part holds the Cholesky factor ``L_f`` of ``W_f R W_f + I -
W_f``, from which come both its chi^2 (``|L_f^-1 e_f|^2``) and its middle term (``|L_f^T W_f H_f|^2``, since
``W_f H_f`` is zero where ``W_f R W_f`` and ``R`` differ). For 0/1 weights ``H_f^T W_f H_f = (W_f H_f)^T H_f``.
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


# The per-frame terms below are flat SX built entry by entry on lists of scalars (indexing an SX matrix from
# Python is slow). Their sums are trees and their squares products, which the generated C runs several times
# faster than CasADi's dense matrix products (a dot-product loop whose every addition waits for the previous
# one) or its helper ``sq`` (a call the C of a shared library does not inline: every floating-point register
# saved around it).


def _entries(X: ca.SX) -> list[list[ca.SX]]:
    """The entries of ``X``, row by row."""
    cols = ca.horzsplit(X, 1)
    return [list(row) for row in zip(*[ca.vertsplit(c, 1) for c in cols])] if X.numel() else []


def _tree_sum(terms: list) -> ca.SX:
    """The sum of ``terms`` by pairs, then pairs of pairs: log2(n) dependent additions instead of n. In
    generated C a running sum waits for each addition in turn; the tree's additions overlap."""
    if not terms:
        return ca.SX(0)
    while len(terms) > 1:
        terms = [a + b for a, b in zip(terms[0::2], terms[1::2])] + terms[len(terms) - len(terms) % 2:]
    return terms[0]


def _square(x: ca.SX) -> ca.SX:
    """``x * x`` as a product (CasADi otherwise writes a square as a call of its helper ``sq``): CasADi's
    on-the-fly simplification is off for this one product and restored at once (an expression built meanwhile
    elsewhere is only less simplified, never different in value)."""
    simplify = ca.GlobalOptions.getSimplificationOnTheFly()
    ca.GlobalOptions.setSimplificationOnTheFly(False)
    try:
        return x * x
    finally:
        ca.GlobalOptions.setSimplificationOnTheFly(simplify)


def _product(A, X: list) -> list:
    """``A X`` for a constant (numpy) matrix or the SX entries of a matrix ``A`` and the entries ``X`` of an SX
    matrix; each entry a tree sum over the nonzero entries of ``A``'s row."""
    out = []
    for a in A:
        if isinstance(a, np.ndarray):
            row = [(float(a[k]), X[k]) for k in np.flatnonzero(a)]
        else:
            row = [(a[k], X[k]) for k in range(len(a)) if not a[k].is_zero()]
        out.append([_tree_sum([c * x[j] for c, x in row]) for j in range(len(X[0]))])
    return out


def _upper_gram(X: list, Y: list | None = None) -> list:
    """The upper triangle of ``X^T Y`` (default ``X^T X``), row-major (``numpy.triu_indices``), for the
    entries of SX matrices: each distinct entry once, for ``X^T Y`` symmetric."""
    Y = X if Y is None else Y
    def term(x: list, y: list, i: int, j: int) -> ca.SX:
        return _square(x[i]) if x is y and i == j else x[i] * y[j]
    return [_tree_sum([term(x, y, i, j) for x, y in zip(X, Y)]) for i, j in zip(*np.triu_indices(len(X[0])))]


def _symmetric(upper: ca.SX, n: int) -> ca.SX:
    """The symmetric n x n SX matrix whose upper triangle, row-major (``numpy.triu_indices``), is ``upper``."""
    A = ca.SX.zeros(n, n)
    for e, (i, j) in enumerate(zip(*np.triu_indices(n))):
        A[i, j] = A[j, i] = upper[e]
    return A


def _cholesky(M: list) -> tuple[list, list]:
    """The lower triangular ``L``, ``L L^T = M``, of a symmetric positive definite matrix (its SX entries),
    entry by entry, and the reciprocals of its diagonal (one division per column; its entries multiply by it)."""
    n = len(M)
    L: list = [[ca.SX(0)] * n for _ in range(n)]
    inv: list = [None] * n
    for j in range(n):
        L[j][j] = ca.sqrt(M[j][j] - _tree_sum([_square(L[j][k]) for k in range(j)]))
        inv[j] = 1 / L[j][j]
        for i in range(j + 1, n):
            L[i][j] = (M[i][j] - _tree_sum([L[i][k] * L[j][k] for k in range(j)])) * inv[j]
    return L, inv


def _back_substitution(T: list, rhs: list, *, lower: bool, inv_diag: list | None = None) -> list:
    """``T^-1 rhs`` for a triangular matrix ``T`` and a right-hand side (their SX entries), row by row (a few
    operations per entry; CasADi's general ``solve`` on a symbolic matrix expands a QR into a far larger
    expression); with ``inv_diag``, the reciprocals of ``T``'s diagonal, multiplications stand for divisions."""
    n = len(T)
    rows: list = [None] * n
    for i in (range(n) if lower else range(n - 1, -1, -1)):
        done = range(i) if lower else range(i + 1, n)
        rows[i] = []
        for c in range(len(rhs[i])):
            acc = rhs[i][c] - _tree_sum([T[i][j] * rows[j][c] for j in done])
            rows[i].append(acc / T[i][i] if inv_diag is None else acc * inv_diag[i])
    return rows


def _matrix(entries: list) -> ca.SX:
    """The SX matrix of ``entries``, row by row."""
    return ca.vertcat(*[ca.horzcat(*row) for row in entries])


def _frame_sums(n_points: int, n_coef: int, R: np.ndarray | None) -> ca.Function:
    """One frame's terms of the normal equations, ``(w, r, H_f) -> (upper(H_f^T W H_f), H_f^T r)``, ``w`` the
    frame's 0/1 weights, ``r`` its weighted residuals at the equilibrium; with the camera's noise ``R`` also
    ``upper(H_f^T W R W H_f)`` and the Cholesky factor ``L`` of the frame's valid block of ``R`` (of ``W R W +
    I - W``: its strict lower triangle row by row, then the reciprocals of its diagonal), which the frame's
    chi^2 needs and by which the middle term is ``|L^T W H_f|^2``."""
    w, r, Hf = ca.SX.sym("w", n_points), ca.SX.sym("r", n_points), ca.SX.sym("H", n_points, n_coef)
    ws, rs, H = ca.vertsplit(w, 1), ca.vertsplit(r, 1), _entries(Hf)
    G = [[wa * h for h in row] for wa, row in zip(ws, H)]
    HT = [list(col) for col in zip(*H)]
    # H_f^T W H_f as G^T H_f, G = W H_f: the same products for 0/1 weights (w^2 = w), and no squares.
    outs = [_upper_gram(G, H), [row[0] for row in _product(HT, [[x] for x in rs])]]
    if R is not None:
        L, inv = _cholesky(_masked_covariance(R, ws))
        outs += [_upper_gram(_product([list(col) for col in zip(*L)], G)),
                 [L[i][j] for i, j in zip(*np.tril_indices(n_points, -1))] + inv]
    return ca.Function("estimate_frame", [w, r, Hf], [ca.vertcat(*o) for o in outs])


def _masked_covariance(R: np.ndarray, w: list) -> list:
    """``W R W + I - W`` for 0/1 weights ``w`` (SX scalars), entry by entry (on the diagonal
    ``R_ii w_i + 1 - w_i``)."""
    n = R.shape[0]
    Rm: list = [[None] * n for _ in range(n)]
    for i in range(n):
        Rm[i][i] = float(R[i, i]) * w[i] + (1 - w[i])
        for j in range(i):
            Rm[i][j] = Rm[j][i] = float(R[i, j]) * (w[i] * w[j])
    return Rm


def _frame_residual(n_points: int, n_coef: int, noise: bool) -> ca.Function:
    """One frame's squared residual norm, ``(w, r, H_f, theta) -> |e|^2`` with ``e = r - W H_f theta``, or with
    the camera's noise (``(w, r, H_f, theta, factor)``, the factor as :func:`_frame_sums` gives it) its chi^2
    ``e_v^T R_vv^-1 e_v`` over the valid points ``v``, ``|L^-1 e|^2``."""
    w, r, Hf = ca.SX.sym("w", n_points), ca.SX.sym("r", n_points), ca.SX.sym("H", n_points, n_coef)
    theta = ca.SX.sym("theta", n_coef)
    fit = _product(_entries(Hf), [[t] for t in ca.vertsplit(theta, 1)])
    e = [[ri - wi * f[0]] for ri, wi, f in zip(ca.vertsplit(r, 1), ca.vertsplit(w, 1), fit)]
    ins = [w, r, Hf, theta]
    if noise:
        il, jl = np.tril_indices(n_points, -1)
        factor = ca.SX.sym("factor", il.size + n_points)
        f = ca.vertsplit(factor, 1)
        L: list = [[ca.SX(0)] * n_points for _ in range(n_points)]
        for k, (i, j) in enumerate(zip(il, jl)):
            L[i][j] = f[k]
        e = _back_substitution(L, e, lower=True, inv_diag=f[il.size:])
        ins.append(factor)
    return ca.Function("estimate_chi2" if noise else "estimate_rss", ins, [_tree_sum([_square(x[0]) for x in e])])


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
    sums = _frame_sums(Pi, K2, R)
    A_upper, Htr, *noise_terms = sums.map("estimate_sums", "serial", W, [], [0, 1] if R is None else [0, 1, 2])(
        w_obs, r, H_frames)
    # The normal equations by one Cholesky factor and substitutions, written out (flat SX, a few thousand
    # operations); with too few observations the identity stands in, so that the result stays finite.
    iu, ju = np.triu_indices(K2)
    up, bs, ok = ca.SX.sym("upper", iu.size), ca.SX.sym("b", K2), ca.SX.sym("valid")
    L, inv = _cholesky(_entries(ca.if_else(ok, _symmetric(up, K2), ca.DM.eye(K2))))  # L L^T = H^T W H
    LT = [list(col) for col in zip(*L)]
    solve = lambda rhs: _matrix(_back_substitution(  # noqa: E731
        LT, _back_substitution(L, _entries(rhs), lower=True, inv_diag=inv), lower=False, inv_diag=inv))
    normal = ca.Function("estimate_normal", [up, bs, ok], [solve(bs), solve(ca.SX.eye(K2))])
    theta, inv_HtWH = normal(A_upper, Htr, valid)
    n_valid = ca.sum1(ca.sum2(w_obs))
    dof = ca.fmax(1, n_valid - K2)
    # The residuals' squared norm (white noise) or chi^2 (the camera's noise), frame by frame.
    resid = _frame_residual(Pi, K2, R is not None)
    ss = resid.map("estimate_residual", "serial", W, [3], [0])(w_obs, r, H_frames, theta, *noise_terms[1:])
    if R is None:
        cov_theta = (ss / dof) * inv_HtWH
    else:
        m = ca.SX.sym("m", iu.size)
        meat = ca.Function("estimate_meat", [m], [_symmetric(m, K2)])(noise_terms[0])
        cov_theta = ca.fmax(1, ss / dof) * ca.mtimes([inv_HtWH, meat, inv_HtWH])
    cov_theta = 0.5 * (cov_theta + cov_theta.T)
    a = ca.SX.sym("a", K2, K2)
    chol = ca.Function("chol", [a], [_matrix(_cholesky(_entries(a))[0])])  # lower L, L L^T = a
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
