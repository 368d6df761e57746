"""The derivative data GP-dPHS learns from: the field GP's posterior of p, q and their time derivatives."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..pde import sine_modes
from ._field_gp import FieldGP

__all__ = ["DerivativeData", "row_bases"]


def _central_difference(z: np.ndarray) -> np.ndarray:
    """The design's central difference on the nodes ``z`` as an (n, n) matrix, its end rows zero."""
    n = z.size
    dz = float(z[1] - z[0])
    D = np.zeros((n, n))
    D[np.arange(1, n - 1), np.arange(0, n - 2)] = -0.5 / dz
    D[np.arange(1, n - 1), np.arange(2, n)] = 0.5 / dz
    return D

# Which coefficient order and which basis give each datum, in the row order of the design: q_t, p_t, p.
_QUANTITIES = ("q_t", "p_t", "p")


def covariance_root(cov: np.ndarray) -> np.ndarray:
    """A factor ``R`` with ``R R^T = cov`` for a symmetric positive semi-definite ``cov``, (n, r).

    From the eigendecomposition, negative round-off eigenvalues clipped and null directions dropped
    (``r`` is the numerical rank), so that it exists for the rank-deficient covariances of smooth
    posteriors, where a Cholesky factorisation fails.
    """
    lam, Q = np.linalg.eigh(0.5 * (cov + cov.T))
    keep = lam > 1e-14 * max(float(lam.max()), 0.0) if lam.size else np.zeros(0, bool)
    return Q[:, keep] * np.sqrt(lam[keep])


def _row_basis(B: np.ndarray) -> np.ndarray:
    """A canonical orthonormal basis ``Q`` (rows, k) of the column space of ``B`` (rows, n_b).

    The identity when ``B`` has full row rank (the data then fill their rows: nothing to project); the
    QR factor with a positive diagonal of ``R`` when ``B`` has full column rank (unique, so a model file
    rebuilds the same basis on any machine); otherwise the left singular vectors of the nonzero singular
    values.
    """
    rows, cols = B.shape
    sv = np.linalg.svd(B, compute_uv=False)
    rank = int(np.sum(sv > 1e-10 * max(float(sv.max()), 1e-300))) if sv.size else 0
    if rank == rows:
        return np.eye(rows)
    if rank == cols:
        Q, R = np.linalg.qr(B)
        return Q * np.where(np.diag(R) < 0, -1.0, 1.0)
    U = np.linalg.svd(B, full_matrices=False)[0]
    return U[:, :rank]


def row_bases(basis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For ``q_t``, ``p_t`` and ``p``: the orthonormal basis ``Q_i`` of the node values their data can take.

    ``Q_i`` (rows_i, k_i) spans the columns of ``basis[i]`` restricted to the design's rows of that
    quantity (the interior nodes for ``q_t`` and ``p_t``, every node for ``p``). The joint design observes
    the coordinates ``Q_i^T`` of each slice's rows (see :class:`GPdPHSConfig`, ``data_covariance``).
    """
    return tuple(_row_basis(basis[i] if name == "p" else basis[i][1:-1]) for i, name in enumerate(_QUANTITIES))


def data_factor(root: np.ndarray, basis: np.ndarray, coef_index: tuple[int, int, int], n_slices: int,
                slices: np.ndarray, *, project: bool = False) -> np.ndarray:
    """The factor ``F`` of the covariance of the design's data rows on the time slices ``slices``.

    ``root`` (n_o n_slices n_b, r) is a factor of the coefficients' covariance, ordered (order, slice,
    basis function); ``basis[i]`` (n_nodes, n_b) maps the coefficients of order ``coef_index[i]`` of a
    slice to the nodal values of the ``i``-th quantity (``q_t``, ``p_t``, ``p``). Rows as
    :func:`~piml_casadi.gp._design.build_design` groups them: ``q_t`` at the interior nodes of every slice, ``p_t`` likewise,
    ``p`` at every node, then a zero row for the gauge. With ``project`` the rows of each quantity and
    slice are the coordinates ``Q_i^T`` in :func:`row_bases` instead of the node values. Returns (rows, r).
    """
    r = root.shape[1]
    R = root.reshape(-1, n_slices, basis.shape[2], r)[:, slices]  # (n_o, s, n_b, r)
    Qs = row_bases(basis) if project else (None,) * 3
    blocks = []
    for i, name in enumerate(_QUANTITIES):
        B = basis[i] if name == "p" else basis[i][1:-1]
        if project:
            B = Qs[i].T @ B
        blocks.append(np.einsum("jb,sbr->sjr", B, R[coef_index[i]]).reshape(-1, r))
    blocks.append(np.zeros((1, r)))
    return np.concatenate(blocks)


@dataclass(frozen=True, eq=False)
class DerivativeData:
    """Derivative data on ``n_slices x n_nodes`` points from a field GP, with their joint covariance.

    Attributes
    ----------
    t : ndarray (n_slices,)
        Times [s].
    z : ndarray (n_nodes,)
        Positions [m].
    p, q, p_t, q_t : ndarray (n_slices, n_nodes)
        Posterior means of ``s_t``, ``s_z``, ``s_tt`` and ``s_tz`` (in the kept sine modes, with ``n_modes``).
        At the interior nodes ``q_t`` is the central difference of ``p`` (the operator's ``D p``, see
        :meth:`from_field_gp`), at the two end nodes (which no operator row reads) the derivative itself.
    var_p_t, var_q_t, var_p : ndarray (n_slices, n_nodes)
        The field GP's *pointwise marginal* posterior variances of ``s_tt``, ``s_tz`` and ``s_t``
        (``GPdPHSConfig.data_covariance="independent"`` puts them on the diagonal).
    n_modes : int or None
        Sine modes kept (None for pointwise data).
    coef_cov : ndarray (n_o n_slices n_b, n_o n_slices n_b)
        Joint posterior covariance of the coefficients ``c[o, slice, b]`` the data are made of (see
        :meth:`from_field_gp`), from :meth:`FieldGP.functional_posterior`.
    basis : ndarray (3, n_nodes, n_b)
        For ``q_t``, ``p_t`` and ``p``: the matrix taking one slice's coefficients of order
        ``coef_index[i]`` to the values at the nodes.
    coef_index : tuple of int
        The coefficient order of ``q_t``, ``p_t`` and ``p``.
    """

    t: np.ndarray
    z: np.ndarray
    p: np.ndarray
    q: np.ndarray
    p_t: np.ndarray
    q_t: np.ndarray
    var_p_t: np.ndarray
    var_q_t: np.ndarray
    var_p: np.ndarray

    n_modes: int | None = None
    coef_cov: np.ndarray | None = None
    basis: np.ndarray | None = None
    coef_index: tuple[int, int, int] = (0, 1, 0)

    @classmethod
    def from_field_gp(cls, gp: FieldGP, t: np.ndarray, z: np.ndarray, *, span: tuple[float, float] | None = None,
                      modal_share: float = 1.0) -> DerivativeData:
        """Derivative data at the times ``t`` and positions ``z``, with their joint posterior covariance.

        With ``modal_share < 1`` the means are those of the field GP's posterior reconstructed in the
        fewest sine modes ``sin(n pi (z - a) / (b - a))`` of the fixed-end ``span = (a, b)`` that carry
        ``modal_share`` of its variance at the times ``t`` (see :class:`GPdPHSConfig`). The coefficients
        are least-squares fits on a fine grid, ``c_o(t, m) = sum_j pinv[m, j] d^o s/dt^o (t, z_j)``
        (orders 0, 1, 2); ``coef_cov`` is their joint posterior covariance over orders, slices and modes,
        and the data are ``p = c_1 phi^T``, ``p_t = c_2 phi^T`` and at the interior nodes ``q_t = c_1 (D phi)^T``
        (``q = c_0 phi'^T`` places the data and is taken as exact).

        ``q_t`` is the operator's central difference ``D`` of ``p`` rather than the derivative ``s_tz``
        itself: the row ``q_t = D e_p`` with ``e_p = p`` then holds exactly. With ``s_tz`` the two differ
        by the discretisation error of ``D`` (``1 - sin(k dz) / (k dz)``, half a per cent for the first
        mode on 20 nodes), while the joint covariance says both are the same coefficients known to about
        2 % of their size; that contradiction, far outside the covariance, dominated the evidence and
        drove the length scales to their bounds. (``s_tz = s_zt`` is a kinematic identity: the row
        carries nothing about ``h`` but ``e_p``, which the kinematic rows pin anyway.)

        With ``modal_share == 1`` (or no ``span``) the data are the pointwise posterior means (``q_t``
        again the central difference of ``p`` inside), and ``coef_cov`` is the joint posterior covariance
        of the pointwise values ``s_t`` and ``s_tt`` at every node of every slice (coefficients of the
        identity basis; with 30 slices x 20 nodes a 1200 x 1200 matrix).

        ``var_p``, ``var_p_t`` and ``var_q_t`` are always the field GP's pointwise marginal variances.
        """
        p, var_p = gp.predict_grid(t, z, dt=1, return_var=True)
        p_t, var_p_t = gp.predict_grid(t, z, dt=2, return_var=True)
        q_t, var_q_t = gp.predict_grid(t, z, dt=1, dz=1, return_var=True)
        marginal = dict(var_p_t=var_p_t, var_q_t=var_q_t, var_p=var_p)
        if modal_share >= 1.0 or span is None:
            q = gp.predict_grid(t, z, dz=1)
            _, cov = gp.functional_posterior(t, z, np.eye(z.size), [(1, 0), (2, 0)])
            D = _central_difference(z)
            q_t = np.concatenate([q_t[:, :1], (p @ D.T)[:, 1:-1], q_t[:, -1:]], axis=1)
            return cls(t=t, z=z, p=p, q=q, p_t=p_t, q_t=q_t, **marginal, coef_cov=cov,
                       basis=np.stack([D, np.eye(z.size), np.eye(z.size)]), coef_index=(0, 1, 0))
        z_fit = np.linspace(z[0], z[-1], 4 * z.size)  # where the field GP interpolates
        pinv = np.linalg.pinv(sine_modes(z_fit, span, z.size // 2).T)
        coef = {o: gp.predict_grid(t, z_fit, dt=o) @ pinv.T for o in (0, 1, 2)}  # (slices, modes)
        share = np.cumsum(np.sum(coef[0] ** 2, axis=0)) / np.sum(coef[0] ** 2)
        n = int(np.searchsorted(share, modal_share) + 1)
        phi, dphi = sine_modes(z, span, n).T, sine_modes(z, span, n, derivative=1).T
        c0, c1, c2 = (coef[o][:, :n] for o in (0, 1, 2))
        _, cov = gp.functional_posterior(t, z_fit, pinv[:n], [(0, 0), (1, 0), (2, 0)])
        Dphi = _central_difference(z) @ phi
        Dphi[[0, -1]] = dphi[[0, -1]]
        return cls(t=t, z=z, p=c1 @ phi.T, q=c0 @ dphi.T, p_t=c2 @ phi.T, q_t=c1 @ Dphi.T, **marginal,
                   n_modes=n, coef_cov=cov, basis=np.stack([Dphi, phi, phi]), coef_index=(1, 2, 1))

    @cached_property
    def coef_root(self) -> np.ndarray:
        """A factor ``R`` (n_coef, r) of ``coef_cov``, ``R R^T = coef_cov`` (see :func:`covariance_root`)."""
        return covariance_root(self.coef_cov)

    @cached_property
    def row_bases(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The orthonormal bases ``Q_i`` of the node values of ``q_t``, ``p_t`` and ``p`` (see :func:`row_bases`)."""
        return row_bases(self.basis)

    def data_factor(self, slices: np.ndarray, *, project: bool = False) -> np.ndarray:
        """Factor ``F`` (rows, r) of the joint covariance ``F F^T`` of the design's data on ``slices``.

        Rows in the order :func:`~piml_casadi.gp._design.build_design` groups them (``q_t`` at the interior nodes of every
        slice, ``p_t`` likewise, ``p`` at every node, the gauge), the gauge row zero; with ``project`` the
        node values of each quantity are replaced by their coordinates in :attr:`row_bases`.
        """
        return data_factor(self.coef_root, self.basis, self.coef_index, self.t.size, np.asarray(slices),
                           project=project)
