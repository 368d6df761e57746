"""The observation model of GP-dPHS on its derivative data, and its evidence.

:func:`build_design` writes the string's discrete dPHS on the derivative data of some time slices as a
linear-Gaussian model ``y = M(c) g + noise`` of the gradients ``g`` of ``h`` (:class:`Design`);
:func:`neg_log_evidence` is its negative log marginal likelihood under the SE gradient kernel, with the
analytic gradient in the hyperparameters; :func:`fit_structure` optimises it for one damping structure
(:class:`StructureFit`). :class:`~piml_casadi.gp.GPdPHS` conditions on the design of the structure it
selects (its module describes the method).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.linalg import cho_solve
from scipy.optimize import minimize

from .._errors import DataError
from ._data import DerivativeData
from ._dphs_config import GPdPHSConfig
from ._optimizer import OptimizerStatus

__all__ = ["INIT_KEYS", "Design", "StructureFit", "build_design", "fit_structure", "grad_cross", "grad_gram",
           "initial_theta", "neg_log_evidence", "theta_from_init"]


# eq=False on the dataclasses holding arrays: a generated __eq__ would compare arrays elementwise and
# fail on the truth value, and frozen with eq would try to hash them.
@dataclass(frozen=True, kw_only=True, eq=False)
class Design:
    """The linear-Gaussian observation model of one damping structure on some time slices.

    The data are ``y = M(c) g + noise`` with ``g`` the gradients ``(e_p, e_q)`` of ``h`` at the points
    ``X``, interleaved (``e_p`` of point 0, ``e_q`` of point 0, ``e_p`` of point 1, ...), and the rows
    grouped by equation. Built by :func:`build_design` only (the jitter is set afterwards with
    :func:`dataclasses.replace`, since it is probed on the design itself).

    Attributes
    ----------
    damping : {"viscous", "structural"}
        Damping structure of the operator.
    slices : ndarray of int (s,)
        Indices of the time slices of :class:`DerivativeData` whose data it holds.
    M0, M1 : scipy.sparse.csr_matrix (rows, 2 n)
        Operator ``M(c) = M0 + c M1``: ``M0`` the lossless balance equations, the kinematic rows and the
        gauge row, ``M1`` the damping operator ``S`` in the momentum rows; with ``data_covariance="joint"``
        each slice's rows of each equation in the coordinates of the data's row bases (see the module).
    X : ndarray (n, 2)
        Gradient points ``(p, q)``: every node of every slice, slice by slice, then the gauge point ``(0, 0)``.
    y : ndarray (rows,)
        Data, grouped: ``q_t`` and then ``p_t`` at the interior nodes of every slice, ``p`` at every node
        of every slice (or their coordinates, with ``"joint"``), then the gauge value 0.
    var : ndarray (rows,)
        Diagonal part of the data covariance: the field GP's marginal posterior variance of each datum
        with ``data_covariance="independent"``, zero with ``"joint"`` (and for the gauge).
    factor : ndarray (rows, r)
        Factor of the dense part of the data covariance, ``Sigma_data = factor factor^T``: the field GP's
        joint posterior covariance of the data with ``"joint"``, ``r = 0`` with ``"independent"``.
    sigma_data : ndarray (rows, rows)
        ``factor factor^T``, formed once (every evidence evaluation adds it).
    groups : ndarray of int (rows,)
        Equation group of each row (0: ``q_t``, 1: ``p_t``, 2: kinematic, 3: gauge), each with its noise.
    force_dir : ndarray (rows,)
        Rows the body force enters: ``y + g force_dir`` is what ``M g`` explains (on the nodal ``p_t``
        rows the projection ``Q_pt Q_pt^T 1`` of a uniform force onto the node values the data can take,
        on their coordinates ``Q_pt^T 1``, 0 elsewhere).
    mp, mq : ndarray (2 n,)
        Gradients of the prior mean's two terms at ``X``, interleaved like ``g``: ``(p, 0)`` and ``(0, q)``,
        so that the prior-mean gradient is ``mp + T mq``.
    prior : bool
        Whether ``h`` has the linear-string prior mean (its tension is then a hyperparameter).
    gauge_var : float
        Fixed noise variance of the gauge row.
    jitter : float
        Absolute jitter added to the covariance diagonal.
    """

    damping: str
    slices: np.ndarray
    M0: sparse.csr_matrix
    M1: sparse.csr_matrix
    X: np.ndarray
    y: np.ndarray
    var: np.ndarray
    factor: np.ndarray
    sigma_data: np.ndarray
    groups: np.ndarray
    force_dir: np.ndarray
    mp: np.ndarray
    mq: np.ndarray
    prior: bool
    gauge_var: float
    jitter: float


@dataclass(frozen=True, kw_only=True, eq=False)
class StructureFit:
    """The fit of one damping structure.

    Attributes
    ----------
    design : Design
        The posterior design (all slices).
    theta : ndarray (9,)
        Hyperparameters at the optimum (see :func:`neg_log_evidence`).
    nll : float
        Negative log marginal likelihood at the optimum, on the optimisation slices.
    post : dict
        The posterior pieces :func:`neg_log_evidence` returns without gradient.
    status : OptimizerStatus
        How the optimiser ended.
    """

    design: Design
    theta: np.ndarray
    nll: float
    post: dict
    status: OptimizerStatus

    @property
    def c(self) -> float:
        """The damping coefficient at the optimum."""
        return float(np.exp(self.theta[3]))


def grad_gram(X: np.ndarray, sf2: float, lengthscales: np.ndarray, parts: bool = False):
    """Gradient-gradient SE kernel ``d_x d_x'^T k`` for all point pairs, (2n, 2n), interleaved (e_p, e_q).

    With ``parts`` also returns the pieces the evidence gradient reuses: the (n, 2, n, 2) blocks, the
    kernel values, differences ``r``, ``lambda r`` and ``lambda = 1 / l^2``.
    """
    lam = 1.0 / np.asarray(lengthscales, dtype=float) ** 2
    r = X[:, None, :] - X[None, :, :]
    k = sf2 * np.exp(-0.5 * np.einsum("ijd,d->ij", r * r, lam))
    lr = r * lam
    n = X.shape[0]
    B = np.empty((n, 2, n, 2))
    for cc in range(2):
        for dd in range(2):
            B[:, cc, :, dd] = ((lam[cc] if cc == dd else 0.0) - lr[..., cc] * lr[..., dd]) * k
    K = B.reshape(2 * n, 2 * n)
    return (K, (B, k, r, lr, lam)) if parts else K


def grad_cross(x: np.ndarray, X: np.ndarray, sf2: float, lengthscales: np.ndarray) -> np.ndarray:
    """``Cov(g(x_i), g(X_j))`` of the SE gradients at two point sets, (2m, 2n), interleaved (e_p, e_q).

    ``d_x d_x'^T k = (Lambda - Lambda r r^T Lambda) k(x, x')`` with ``r = x - x'`` and ``Lambda = diag(1 / l^2)``.
    """
    lam = 1.0 / np.asarray(lengthscales, dtype=float) ** 2
    r = x[:, None, :] - X[None, :, :]
    k = sf2 * np.exp(-0.5 * np.einsum("ijd,d->ij", r * r, lam))
    lr = r * lam
    B = (np.diag(lam)[None, :, None, :] - np.einsum("ijc,ijd->icjd", lr, lr)) * k[:, None, :, None]
    return B.reshape(2 * x.shape[0], 2 * X.shape[0])


def group_order(s: int, sizes: tuple[int, int, int]) -> np.ndarray:
    """Row permutation from per-slice blocks ``[q_t; p_t; v]`` (``sizes`` rows each) to grouped
    ``[all q_t; all p_t; all v]``."""
    base = np.arange(s)[:, None] * sum(sizes)
    starts = np.cumsum((0,) + tuple(sizes[:2]))
    return np.concatenate([(base + a + np.arange(k)).ravel() for a, k in zip(starts, sizes)])


def operators(n_nodes: int, dz: float, damping: str) -> tuple[np.ndarray, np.ndarray]:
    """Central difference ``D`` and damping operator ``S`` (rows: interior nodes, columns: all nodes)."""
    ni = n_nodes - 2
    D = np.zeros((ni, n_nodes))
    S = np.zeros((ni, n_nodes))
    for r in range(ni):
        j = r + 1
        D[r, j - 1], D[r, j + 1] = -0.5 / dz, 0.5 / dz
        if damping == "viscous":
            S[r, j] = -1.0
        else:
            S[r, j - 1], S[r, j], S[r, j + 1] = 1.0 / dz**2, -2.0 / dz**2, 1.0 / dz**2
    return D, S


def build_design(data: DerivativeData, damping: str, slices: np.ndarray, *, joint: bool, prior: bool,
                 gauge_var: float | None = None, jitter: float = 0.0) -> Design:
    """The :class:`Design` of ``damping`` on the derivative data of the time slices ``slices``.

    Rows, per time slice: ``q_t = D e_p`` and ``p_t = D e_q + c S e_p - g`` at the interior nodes, and
    the kinematic relation ``e_p = s_t = p`` at every node (unit mass density: the velocity is the
    effort of the momentum). The last pins the p-dependence of ``h``, which the balance equations
    alone leave free up to ``h + a p``, and carries the fixed-end condition ``e_p = 0`` at the ends.
    ``g`` is a constant body force (gravity, entering through the input port), which makes the
    static sag of a hanging obstacle part of the model rather than an error. With
    ``data_covariance="joint"`` each slice's rows of each equation are their coordinates ``Q_i^T`` in
    the data's row bases (:attr:`DerivativeData.row_bases`), the data likewise.

    ``gauge_var`` left out is set from these slices' data; the posterior design is given the one of
    the optimisation design, so that the posterior is the model whose evidence was optimised.
    """
    d = data
    n = d.z.size
    s = slices.size
    ni = n - 2
    dz = float(d.z[1] - d.z[0])
    D, S = (sparse.csr_matrix(A) for A in operators(n, dz, damping))
    ep = sparse.csr_matrix((np.ones(n), (np.arange(n), 2 * np.arange(n))), shape=(n, 2 * n))
    eq = sparse.csr_matrix((np.ones(n), (np.arange(n), 2 * np.arange(n) + 1)), shape=(n, 2 * n))
    zero = sparse.csr_matrix((ni, 2 * n))
    blk0 = sparse.vstack([D @ ep, D @ eq, ep])  # per slice: [q_t; p_t; v] rows
    blk1 = sparse.vstack([zero, S @ ep, sparse.csr_matrix((n, 2 * n))])
    # The joint design observes each slice's rows in the subspace its data live in (see GPdPHSConfig):
    # the coordinates Q_i^T of the q_t, p_t and v rows, with Q_i the data's orthonormal row bases.
    Qs = d.row_bases if joint else (np.eye(ni), np.eye(ni), np.eye(n))
    proj = sparse.block_diag([Q.T for Q in Qs], format="csr")
    sizes = tuple(Q.shape[1] for Q in Qs)
    blk0, blk1 = proj @ blk0, proj @ blk1
    blk0.eliminate_zeros()
    blk1.eliminate_zeros()
    eye = sparse.identity(s, format="csr")
    perm = group_order(s, sizes)
    M0 = sparse.kron(eye, blk0, format="csr")[perm]
    M1 = sparse.kron(eye, blk1, format="csr")[perm]
    # Gauge row: zero stress at zero strain and velocity, e_q(0, 0) = 0. h + a q is invisible to the
    # dynamics (d/dz of a constant stress vanishes), so without it e_q carries an arbitrary offset.
    n_g = 2 * s * n
    gauge0 = sparse.csr_matrix(([1.0], ([0], [n_g + 1])), shape=(1, n_g + 2))
    M0 = sparse.vstack([sparse.hstack([M0, sparse.csr_matrix((M0.shape[0], 2))]), gauge0], format="csr")
    M1 = sparse.vstack([sparse.hstack([M1, sparse.csr_matrix((M1.shape[0], 2))]),
                        sparse.csr_matrix((1, n_g + 2))], format="csr")
    X = np.stack([d.p[slices].ravel(), d.q[slices].ravel()], axis=1)
    X = np.vstack([X, np.zeros((1, 2))])
    y = np.concatenate([d.q_t[slices, 1:-1] @ Qs[0], d.p_t[slices, 1:-1] @ Qs[1], d.p[slices] @ Qs[2]],
                       axis=1)  # per slice: the coordinates of [q_t; p_t; v]
    y = np.append(y.ravel()[perm], 0.0)
    groups = np.repeat([0, 1, 2, 3], [s * sizes[0], s * sizes[1], s * sizes[2], 1])
    # The body force's direction in the rows: -g on every p_t node, seen in the subspace the p_t data
    # live in (Q_pt^T 1 in coordinates, Q_pt Q_pt^T 1 on the nodes). Why projected on the nodes too:
    # the static sag a uniform force holds has every odd mode, but the modal data keep only the
    # leading ones; the force's part outside them balances the sag's part the reconstruction left
    # out, so on the nodes it is a misfit no stiffness can explain. Unprojected, the fit traded it
    # against T, most where the swing is small next to the sag (the later windows of a recording),
    # where the learned T came out well above what the modes' own frequencies say.
    force_dir = np.zeros(y.size)
    Qf = d.row_bases[1]
    force_dir[groups == 1] = np.tile(Qf.sum(axis=0) if joint else Qf @ Qf.sum(axis=0), s)
    if joint:
        factor = d.data_factor(slices, project=True)
        var = np.zeros(y.size)
    else:
        factor = np.zeros((y.size, 0))
        var = np.concatenate([d.var_q_t[slices, 1:-1].ravel(), d.var_p_t[slices, 1:-1].ravel(),
                              d.var_p[slices].ravel(), [0.0]])
    # Prior-mean gradients at the data points, interleaved like g: (p, 0) and (0, q), so that the
    # mean gradient is mp + T mq.
    mp = np.stack([X[:, 0], np.zeros(len(X))], axis=1).ravel()
    mq = np.stack([np.zeros(len(X)), X[:, 1]], axis=1).ravel()
    if gauge_var is None:
        # The gauge is a convention, held tightly: its noise is a millionth of the stress scale squared.
        gauge_var = 1e-6 * float(np.var(d.q)) * float(np.var(d.p_t[slices, 1:-1]) + 1e-30)
    return Design(damping=damping, slices=slices, M0=M0, M1=M1, X=X, y=y, var=var, factor=factor,
                   sigma_data=factor @ factor.T, groups=groups, force_dir=force_dir, mp=mp, mq=mq,
                   prior=prior, gauge_var=gauge_var, jitter=jitter)


def initial_theta(des: Design) -> np.ndarray:
    """Starting hyperparameters of the evidence optimisation (see :func:`neg_log_evidence`)."""
    # Length scales a few data spreads wide (h is smooth over the region the data visit); sigma_f2 so
    # that the prior gradient std matches the spread of the data; noise a small share of each
    # equation's spread; tension, damping and body force from the linear string's momentum balance.
    X, y, groups = des.X, des.y, des.groups
    sp, sq = X.std(axis=0) + 1e-12
    lp, lq = 3 * sp, 3 * sq
    noise = [math.log(1e-3 * np.var(y[groups == g]) + 1e-30) for g in range(3)]
    # Least squares of p_t = T D q + c S p - g. Why c too: log c is the parameter, so the evidence's
    # gradient in it is c times that in c, and from a near-zero start the optimiser never moved it (a
    # viscous string was fitted with no damping, and lost the evidence to the structural one).
    rows = groups == 1
    A = np.stack([np.asarray(des.M0 @ des.mq)[rows], np.asarray(des.M1 @ des.mp)[rows], -des.force_dir[rows]],
                 axis=1)
    t0, c0, _ = np.linalg.lstsq(A, y[rows], rcond=None)[0] if np.any(A[:, 0]) else (0.0, 0.0, 0.0)
    log_t = math.log(t0) if t0 > 0 else 0.0
    log_c = math.log(c0) if c0 > 1e-4 else math.log(1e-4)
    return np.array([math.log(4 * (lp * sp) ** 2), math.log(lp), math.log(lq), log_c, *noise, 0.0, log_t])


def neg_log_evidence(theta: np.ndarray, des: Design, with_grad: bool = True) -> tuple[float, np.ndarray] | dict:
    """Negative log marginal likelihood and its analytic gradient in ``theta``.

    ``theta = (log sigma_f2, log l_p, log l_q, log c, log n_qt, log n_pt, log n_v, g, log T)``; ``T``
    (the prior-mean tension) is used only with ``des.prior``. With
    ``W = C^-1 - alpha alpha^T`` every kernel derivative is ``0.5 tr(W dC)``, and since
    ``C = M K M^T + Sigma_data + diag(noise)`` (``Sigma_data`` fixed) that is a sum over
    ``G = M^T W M`` times ``dK`` elementwise.
    """
    sf2, lp, lq, c = np.exp(theta[:4])
    noise = np.exp(theta[4:7])
    g = theta[7]
    tension = math.exp(theta[8]) if des.prior else 0.0
    X, groups = des.X, des.groups
    M = des.M0 + c * des.M1
    K, (B, k, r, lr, lam) = grad_gram(X, sf2, np.array([lp, lq]), parts=True)
    n = X.shape[0]
    MK = np.asarray((M @ K))
    C = np.asarray((M @ MK.T).T)
    C = 0.5 * (C + C.T) + des.sigma_data
    C[np.diag_indices_from(C)] += des.var + np.append(noise, des.gauge_var)[groups] + des.jitter
    m_grad = des.mp + tension * des.mq if des.prior else np.zeros(2 * n)
    resid = des.y + g * des.force_dir - M @ m_grad
    try:
        L = np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return (1e25, np.zeros_like(theta)) if with_grad else {"ok": False}
    alpha = cho_solve((L, True), resid)
    nll = 0.5 * resid @ alpha + np.log(np.diag(L)).sum() + 0.5 * resid.size * math.log(2 * math.pi)
    if not with_grad:
        return {"ok": True, "nll": float(nll), "C": C, "L": L, "alpha": alpha, "M": M, "K": K,
                "resid": resid, "tension": tension}
    W = cho_solve((L, True), np.eye(C.shape[0])) - np.outer(alpha, alpha)
    MtW = np.asarray(M.T @ W)
    G = np.asarray((M.T @ MtW.T).T)  # M^T W M
    grad = np.zeros_like(theta)
    grad[0] = 0.5 * np.sum(G * K)
    G4 = G.reshape(n, 2, n, 2)
    for e in range(2):
        re2 = lam[e] * r[..., e] ** 2  # d log k / d log l_e
        total = 0.0
        for cc in range(2):
            for dd in range(2):
                dB = B[:, cc, :, dd] * re2
                dl = -2.0 * lam[cc] * k if (cc == dd == e) else 0.0
                dl = dl + 2.0 * lr[..., cc] * lr[..., dd] * k * ((cc == e) + (dd == e))
                total += np.sum(G4[:, cc, :, dd] * (dB + dl))
        grad[1 + e] = 0.5 * total
    M1tW = np.asarray(des.M1.T @ W)
    grad[3] = c * np.sum(np.asarray((M.T @ M1tW.T).T) * K)  # c tr(W M1 K M^T), both terms
    diagW = np.diag(W)
    for gi in range(3):  # group 3 (the gauge) has a fixed noise level
        grad[4 + gi] = 0.5 * noise[gi] * diagW[groups == gi].sum()
    grad[7] = alpha @ des.force_dir
    if des.prior:  # the mean enters the residual: d nll = alpha^T d resid
        grad[3] -= c * alpha @ (des.M1 @ m_grad)
        grad[8] = -tension * alpha @ (M @ des.mq)
    return float(nll), grad


#: Hyperparameters a warm start may set (:func:`fit_structure`'s ``init``), and their places in ``theta``.
INIT_KEYS = ("sigma_f2", "lengthscales", "noise_var", "force", "tension")


def theta_from_init(theta0: np.ndarray, init: dict) -> np.ndarray:
    """``theta0`` with the hyperparameters given in ``init`` (a subset of :data:`INIT_KEYS`, in the units of
    :class:`~piml_casadi.gp.GPdPHS`'s attributes) put in its place (see :func:`neg_log_evidence`)."""
    th = np.array(theta0, dtype=float)
    if "sigma_f2" in init:
        th[0] = math.log(float(init["sigma_f2"]))
    if "lengthscales" in init:
        th[1:3] = np.log(np.asarray(init["lengthscales"], dtype=float))
    if "noise_var" in init:
        th[4:7] = np.log(np.asarray(init["noise_var"], dtype=float))
    if "force" in init:
        th[7] = -float(init["force"])
    if "tension" in init and float(init["tension"]) > 0:
        th[8] = math.log(float(init["tension"]))
    return th


def fit_structure(data: DerivativeData, config: GPdPHSConfig, damping: str,
                  c: float | None = None, init: dict | None = None, hold: tuple[str, ...] = ()) -> StructureFit:
    """Optimise the evidence of ``damping`` on ``config.n_opt_slices`` slices of ``data`` (with ``c``
    given, the damping is held there) and return the fit with the posterior design of all slices.

    ``init`` (a dict with some of :data:`INIT_KEYS`) starts the optimiser there instead of at the data's
    start (:func:`initial_theta`), clipped into the same bounds, which stay those of the data's start:
    a warm start changes where L-BFGS begins, not the problem it solves. The keys in ``hold`` (each
    given in ``init``) are held at their ``init`` values instead, as ``c`` is when given.
    """
    n_s = data.t.size
    joint = config.data_covariance == "joint"
    opt_slices = np.unique(np.linspace(0, n_s - 1, min(config.n_opt_slices, n_s)).round().astype(int))
    des = build_design(data, damping, opt_slices, joint=joint, prior=config.prior_mean == "linear-string")
    theta0 = initial_theta(des)
    if c is not None:
        theta0[3] = math.log(max(c, 1e-8))
    # Jitter relative to the prior data variance at the start (probed without jitter), then held fixed
    # so the gradient is exact.
    probe = neg_log_evidence(theta0, des, with_grad=False)
    des = dataclasses.replace(
        des, jitter=config.jitter * float(np.mean(np.diag(probe["C"]))) if probe["ok"] else 1e-8)
    lo = theta0 + np.array([-12, -4, -4, -16, -25, -25, -25, -np.inf, -6])
    hi = theta0 + np.array([12, 4, 4, 16, 8, 8, 8, np.inf, 6])
    if not des.prior:
        lo[8] = hi[8] = theta0[8]
    lo[3], hi[3] = (theta0[3], theta0[3]) if c is not None else (math.log(1e-8), math.log(1e3))
    start = theta0 if not init else np.clip(theta_from_init(theta0, init), lo, hi)
    places = {"sigma_f2": [0], "lengthscales": [1, 2], "noise_var": [4, 5, 6], "force": [7], "tension": [8]}
    for key in hold:
        idx = places[key]
        start[idx] = theta_from_init(theta0, init)[idx]  # held where given, even outside the search box
        lo[idx] = hi[idx] = start[idx]
    res = minimize(neg_log_evidence, start, args=(des,), jac=True, method="L-BFGS-B",
                   bounds=list(zip(lo, hi)), options={"maxiter": config.max_iter})
    theta = res.x
    full = build_design(data, damping, np.arange(n_s), joint=joint, prior=des.prior, gauge_var=des.gauge_var,
                        jitter=des.jitter)
    post = neg_log_evidence(theta, full, with_grad=False)
    # All slices are more nearly redundant than the optimisation slices, so their Gram matrix may
    # fail to factorise at the jitter the evidence was optimised with: raise it tenfold, at most
    # three times (to 1000 times, still far below the data's noise), before giving up.
    for _ in range(3):
        if post["ok"]:
            break
        full = dataclasses.replace(full, jitter=10 * max(full.jitter, 1e-12))
        post = neg_log_evidence(theta, full, with_grad=False)
    if not post["ok"]:
        raise DataError("GP-dPHS posterior is numerically singular; raise `jitter` or use fewer slices.")
    return StructureFit(design=full, theta=theta, nll=float(res.fun), post=post,
                         status=OptimizerStatus.from_result(res))
