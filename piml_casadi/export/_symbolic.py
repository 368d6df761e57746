"""Symbolic (CasADi SX) forms of the learned energy densities, and their compact Chebyshev stand-ins.

Three building blocks, each a plain function of arrays so that it can be tested on its own:

- :func:`expansion_h` -- the SE gradient-kernel expansion ``sum_i k(x, c_i) (x - c_i)^T Lambda^-1 w_i``
  (the posterior mean and every sample's correction) as one SX expression of ``(p, q)``; the weights may
  be numbers (baked in) or an SX symbol (a parameter input, for online updates without rebuilding);
- :func:`rff_h` -- a random-Fourier-feature prior draw ``a sum_f coef_f cos(omega_f . x + b_f)``;
- :class:`ChebyshevDensity` -- a total-degree-``d`` Chebyshev polynomial in the scaled coordinates of a
  box ``[p_lo, p_hi] x [q_lo, q_hi]``, fitted to an energy density's *gradient* by least squares
  (:func:`fit_chebyshev`). Its gradient is the exact derivative of one polynomial, so an ensemble member
  built from it is still a port-Hamiltonian system (energy conserved with ``c = 0``); on a staggered grid
  it costs a few dozen operations per point (:func:`chebyshev_grid_grads`) whatever the number of kernel
  centres or Fourier features.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import casadi as ca
import numpy as np
from numpy.polynomial import chebyshev as npcheb

from .._errors import ConfigError
from ..gp import rff_terms, se_expansion_terms

__all__ = ["expansion_h", "expansion_grad", "rff_h", "ChebyshevDensity", "fit_chebyshev", "fit_nodes",
           "chebyshev_grid_grads", "total_degree_terms"]


class _Density(Protocol):
    def grad(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...  # pragma: no cover


def expansion_h(p: ca.SX, q: ca.SX, centres: np.ndarray, weights: np.ndarray | ca.SX,
                lengthscales: np.ndarray, sigma_f2: float, quadratic: np.ndarray | None = None) -> ca.SX:
    """SX expression of ``h(p, q) = (a_p p^2 + a_q q^2) / 2 + sum_i k(x, c_i) (x - c_i)^T Lambda^-1 w_i``.

    ``weights`` is an ``(n, 2)`` array (baked into the graph) or an SX column of length ``2 n`` holding
    the rows of that array one after the other (``w_1p, w_1q, w_2p, ...``, numpy's C order).
    ``quadratic`` holds the prior-mean curvatures ``(a_p, a_q)`` (none: zero mean).
    """
    inv_l2 = 1.0 / np.asarray(lengthscales, dtype=float) ** 2
    centres = np.asarray(centres, dtype=float)
    if isinstance(weights, (ca.SX, ca.MX)):
        wp, wq = weights[0::2], weights[1::2]
    else:
        w = np.asarray(weights, dtype=float)
        wp, wq = ca.DM(w[:, 0]), ca.DM(w[:, 1])
    rp = p - ca.DM(centres[:, 0])
    rq = q - ca.DM(centres[:, 1])
    k = sigma_f2 * ca.exp(-0.5 * (inv_l2[0] * rp * rp + inv_l2[1] * rq * rq))
    a_p, a_q = _curvatures(quadratic)
    return ca.dot(k, inv_l2[0] * rp * wp + inv_l2[1] * rq * wq) + 0.5 * (a_p * p * p + a_q * q * q)


def _curvatures(quadratic: np.ndarray | None) -> tuple[float, float]:
    return (0.0, 0.0) if quadratic is None else tuple(float(v) for v in np.asarray(quadratic, dtype=float))


def expansion_grad(p: ca.SX, q: ca.SX, centres: np.ndarray, weights: np.ndarray | ca.SX,
                   lengthscales: np.ndarray, sigma_f2: float,
                   quadratic: np.ndarray | None = None) -> tuple[ca.SX, ca.SX]:
    """Closed-form SX gradient ``(dh/dp, dh/dq)`` of :func:`expansion_h`, about 19 operations per centre.

    The formula is the package's one (:func:`piml_casadi.gp.se_expansion_terms`, which the numpy densities
    use too) on CasADi columns; half the graph of CasADi's reverse-mode AD of the same sum (which the tests
    compare it with).
    """
    lp, lq = (float(v) for v in np.asarray(lengthscales, dtype=float))
    c = np.asarray(centres, dtype=float)
    if isinstance(weights, (ca.SX, ca.MX)):
        wp, wq = weights[0::2] / lp, weights[1::2] / lq
    else:
        w = np.asarray(weights, dtype=float)
        wp, wq = ca.DM(w[:, 0] / lp), ca.DM(w[:, 1] / lq)
    ru = p / lp - ca.DM(c[:, 0] / lp)
    rv = q / lq - ca.DM(c[:, 1] / lq)
    _, g_p, g_q = se_expansion_terms(ru, rv, wp, wq, sigma_f2, (lp, lq), exp=ca.exp, total=ca.sum1)
    a_p, a_q = _curvatures(quadratic)
    return g_p + a_p * p, g_q + a_q * q


def rff_h(p: ca.SX, q: ca.SX, omega: np.ndarray, phase: np.ndarray, coef: np.ndarray, amplitude: float) -> ca.SX:
    """SX expression of the random-Fourier-feature function ``amplitude * sum_f coef_f cos(omega_f . x + b_f)``."""
    omega = np.asarray(omega, dtype=float)
    value, _, _ = rff_terms(p, q, ca.DM(omega[:, 0]), ca.DM(omega[:, 1]), ca.DM(np.asarray(phase, dtype=float)),
                            ca.DM(amplitude * np.asarray(coef, dtype=float)), cos=ca.cos, sin=ca.sin, total=ca.sum1)
    return value


def total_degree_terms(degree: int) -> list[tuple[int, int]]:
    """Index pairs ``(a, b)`` with ``a + b <= degree``, in the order the coefficient vectors use."""
    return [(a, b) for a in range(degree + 1) for b in range(degree + 1 - a)]


@dataclass(frozen=True, eq=False)
class ChebyshevDensity:
    """``h(p, q) = sum_{a+b<=d} C_ab T_a(u) T_b(v)`` with ``u, v`` the box coordinates scaled to [-1, 1].

    Attributes
    ----------
    degree : int
        Total degree ``d`` of ``h``; its gradient has total degree ``d - 1``.
    box : ndarray (2, 2)
        ``[[p_lo, p_hi], [q_lo, q_hi]]``: the region the fit is made on (outside it the polynomial
        extrapolates and is not trustworthy).
    coef : ndarray (n_terms,)
        Coefficients ``C_ab`` in the order of :func:`total_degree_terms` (``d``).
    grad_coef : ndarray (2, n_terms_grad)
        Coefficients of ``dh/dp`` and ``dh/dq`` (physical units) on the degree ``d - 1`` basis; they are
        the exact derivative of ``coef``.
    """

    degree: int
    box: np.ndarray
    coef: np.ndarray
    grad_coef: np.ndarray

    def _uv(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Box coordinates in [-1, 1] of ``(p, q)``, broadcast to one shape (chebval2d needs equal shapes)."""
        (p0, p1), (q0, q1) = self.box
        p, q = np.broadcast_arrays(np.asarray(p, float), np.asarray(q, float))
        return (2 * p - (p0 + p1)) / (p1 - p0), (2 * q - (q0 + q1)) / (q1 - q0)

    def h(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Polynomial energy density at each ``(p, q)``."""
        u, v = self._uv(p, q)
        return npcheb.chebval2d(u, v, _square(self.coef, self.degree))

    def grad(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dh/dp, dh/dq)`` at each ``(p, q)``; outside the box, the value at the nearest box point.

        A degree-``d`` polynomial explodes outside its fit region (an ensemble member that leaves it
        would diverge); holding the gradient at the box boundary keeps every member bounded. Inside
        the box this is the exact gradient of :meth:`h`; outside it is not a gradient field any more.
        """
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        # The grid function on one cell whose two nodes are the same point: the symbolic export's formula.
        (left,), _ = chebyshev_grid_grads([p, p], [q], self.box, self.degree, self.grad_coef[0], self.grad_coef[1])
        return tuple(np.array(np.broadcast_to(g, p.shape), dtype=float) for g in left)


def _square(vec: np.ndarray, degree: int) -> np.ndarray:
    """Total-degree coefficient vector -> ``(d+1, d+1)`` coefficient matrix (zeros above the anti-diagonal)."""
    C = np.zeros((degree + 1, degree + 1))
    for (a, b), c in zip(total_degree_terms(degree), vec):
        C[a, b] = c
    return C


def _vector(C: np.ndarray, degree: int) -> np.ndarray:
    return np.array([C[a, b] if a < C.shape[0] and b < C.shape[1] else 0.0 for a, b in total_degree_terms(degree)])


def _basis_grads(u: np.ndarray, v: np.ndarray, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """``d/du`` and ``d/dv`` of every basis function ``T_a(u) T_b(v)``, each ``(n_points, n_terms)``."""
    Tu = npcheb.chebvander(u, degree)
    Tv = npcheb.chebvander(v, degree)
    dTu = np.stack([npcheb.chebval(u, npcheb.chebder(np.eye(degree + 1)[a])) for a in range(degree + 1)], axis=1)
    dTv = np.stack([npcheb.chebval(v, npcheb.chebder(np.eye(degree + 1)[b])) for b in range(degree + 1)], axis=1)
    terms = total_degree_terms(degree)
    Du = np.stack([dTu[:, a] * Tv[:, b] for a, b in terms], axis=1)
    Dv = np.stack([Tu[:, a] * dTv[:, b] for a, b in terms], axis=1)
    return Du, Dv


def _fit_nodes(box: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Chebyshev-Gauss-Lobatto nodes of ``box`` (``n`` per axis): scaled ``u, v`` and physical ``p, q``."""
    nodes = np.cos(np.pi * np.arange(n) / (n - 1))
    U, V = np.meshgrid(nodes, nodes, indexing="ij")
    u, v = U.ravel(), V.ravel()
    (p0, p1), (q0, q1) = box
    return u, v, (u * (p1 - p0) + (p0 + p1)) / 2, (v * (q1 - q0) + (q0 + q1)) / 2


def fit_nodes(box: np.ndarray, degree: int, n_fit: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Physical fit points ``(p, q)`` that :func:`fit_chebyshev` uses (to precompute gradients once)."""
    return _fit_nodes(np.asarray(box, dtype=float), n_fit or _n_fit(degree))[2:]


def _n_fit(degree: int) -> int:
    return max(3 * (degree + 1), 24)


def fit_chebyshev(density: _Density, box: np.ndarray, degree: int, *, n_fit: int | None = None,
                  grads: tuple[np.ndarray, np.ndarray] | None = None) -> ChebyshevDensity:
    """Least-squares fit of a Chebyshev polynomial ``h`` whose gradient matches ``density.grad`` on ``box``.

    The fit points are the ``n x n`` Chebyshev-Gauss-Lobatto nodes of the box (default
    ``n = max(3 (d + 1), 24)`` per axis, three times the degree, so that the least-squares problem is
    well determined); each
    gradient component is weighted by the inverse of its RMS so that neither dominates. The constant
    ``C_00`` is unobservable from gradients and is set to match ``density.h`` at the box centre if the
    density has an ``h``, else zero. ``grads`` may hold the density's gradient at :func:`fit_nodes`
    (``(e_p, e_q)``), computed once when several degrees are tried.
    """
    if degree < 1:
        raise ConfigError(f"Chebyshev `degree` must be >= 1; got {degree}.")
    box = np.asarray(box, dtype=float)
    n = n_fit or _n_fit(degree)
    if n < degree + 1:
        raise ConfigError(f"`n_fit` must be >= degree + 1 = {degree + 1}; got {n}.")
    u, v, p, q = _fit_nodes(box, n)
    (p0, p1), (q0, q1) = box
    sp, sq = 2.0 / (p1 - p0), 2.0 / (q1 - q0)  # du/dp, dv/dq
    gp, gq = (np.asarray(a, float).ravel() for a in (grads if grads is not None else density.grad(p, q)))
    Du, Dv = _basis_grads(u, v, degree)
    wp = 1.0 / max(np.sqrt(np.mean(gp**2)), 1e-300)
    wq = 1.0 / max(np.sqrt(np.mean(gq**2)), 1e-300)
    A = np.vstack([wp * sp * Du[:, 1:], wq * sq * Dv[:, 1:]])
    b = np.concatenate([wp * gp, wq * gq])
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    coef = np.concatenate([[0.0], sol])
    C = _square(coef, degree)
    if hasattr(density, "h"):
        pc, qc = np.array([(p0 + p1) / 2]), np.array([(q0 + q1) / 2])
        C[0, 0] = float(np.asarray(density.h(pc, qc)).ravel()[0]) - float(npcheb.chebval2d(0.0, 0.0, C))
    coef = _vector(C, degree)
    dCu = npcheb.chebder(C, axis=0) * sp  # (d, d+1): dh/dp
    dCv = npcheb.chebder(C, axis=1) * sq  # (d+1, d): dh/dq
    grad_coef = np.stack([_vector(dCu, degree - 1), _vector(dCv, degree - 1)])
    return ChebyshevDensity(degree=degree, box=box.copy(), coef=coef, grad_coef=grad_coef)


def chebyshev_grid_grads(p_nodes: list, q_cells: list, box: np.ndarray, degree: int,
                         cp: ca.SX, cq: ca.SX) -> tuple[list, list]:
    """Gradients of a Chebyshev density at every (node, adjacent cell) pair of a staggered grid.

    The one evaluation of a Chebyshev gradient: the export calls it on SX symbols and
    :meth:`ChebyshevDensity.grad` on numpy arrays (one cell, its two nodes at the same point).

    Returns ``(left, right)``: for each cell ``k`` the pairs ``(e_p, e_q)`` at ``(p_k, q_k)`` and at
    ``(p_{k+1}, q_k)``. The work is factorised: ``T_a(u)`` once per node, ``A_a(v) = sum_b C_ab T_b(v)``
    once per cell (shared by its two nodes), then ``sum_a T_a(u) A_a(v)`` per pair -- about half the
    operations of evaluating each pair on its own. Coordinates are clamped to the box, as in
    :meth:`ChebyshevDensity.grad`.
    """
    (p0, p1), (q0, q1) = np.asarray(box, dtype=float)
    d = degree - 1
    terms = total_degree_terms(d)

    def cheb(x):
        T = [1.0, x]
        for _ in range(2, d + 1):
            T.append(2 * x * T[-1] - T[-2])
        return T[: d + 1]

    def clamp(x):
        if isinstance(x, (np.ndarray, np.generic, float)):
            return np.clip(x, -1.0, 1.0)
        return ca.fmin(ca.fmax(x, -1.0), 1.0)

    Tu = [cheb(clamp((2 * p - (p0 + p1)) / (p1 - p0))) for p in p_nodes]
    left, right = [], []
    for k, q in enumerate(q_cells):
        Tv = cheb(clamp((2 * q - (q0 + q1)) / (q1 - q0)))
        Ap = [0.0] * (d + 1)
        Aq = [0.0] * (d + 1)
        for j, (a, b) in enumerate(terms):
            Ap[a] = Ap[a] + cp[j] * Tv[b]
            Aq[a] = Aq[a] + cq[j] * Tv[b]
        for node, out in ((k, left), (k + 1, right)):
            T = Tu[node]
            out.append((sum(T[a] * Ap[a] for a in range(1, d + 1)) + Ap[0],
                        sum(T[a] * Aq[a] for a in range(1, d + 1)) + Aq[0]))
    return left, right
