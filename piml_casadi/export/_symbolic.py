"""Symbolic (CasADi SX) forms of the learned energy densities, and their compact Chebyshev stand-ins.

Four building blocks, each a plain function of arrays so that it can be tested on its own:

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
- :class:`ChebyshevSplineDensity` -- ``h(p, q) = sum_a T_a(u) g_a(q)``: a Chebyshev polynomial of low
  degree in the scaled momentum ``u`` times cubic Hermite splines in the strain on equally spaced knots
  (:func:`fit_chebyshev_spline`), the export's forecast members. The fitted densities vary slowly in
  ``p`` (on the shared recordings and the simulated string their length scale in ``p`` is many times the
  range the data span) and on short scales in ``q``; a spline resolves the
  short scales at a cost per evaluation that does not grow with the number of knots (one table look-up),
  where a global polynomial needs a degree that grows with the number of length scales in the box. Its
  gradient is the exact derivative of ``h`` inside the box; on a staggered grid the work is split into
  a part per node, per cell and per (node, cell) pair, evaluated on CasADi SX or numpy arrays by the
  same code; only the look-up of a cell's coefficients needs MX's symbolic indexing.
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
           "chebyshev_grid_grads", "total_degree_terms", "ChebyshevSplineDensity", "fit_chebyshev_spline",
           "spline_grid_grads", "spline_record", "spline_knot_index", "spline_gather", "spline_q_parts",
           "spline_p_basis", "spline_combine"]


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


# ---------------------------------------------------------------------- Chebyshev (p) x cubic spline (q)
@dataclass(frozen=True, eq=False)
class ChebyshevSplineDensity:
    """``h(p, q) = sum_{a<=d} T_a(u) g_a(q)``: Chebyshev degree ``d`` in ``p``, cubic Hermite splines in ``q``.

    ``u`` is ``p`` scaled from the box's ``p`` side to [-1, 1]; each ``g_a`` is the cubic Hermite
    spline through ``values[a]`` with slopes ``slopes[a]`` at ``knots`` equally spaced knots spanning
    the box's ``q`` side, so ``h`` is continuously differentiable and its gradient is the exact
    derivative of ``h`` inside the box.

    Attributes
    ----------
    degree : int
        Degree ``d`` in ``p``.
    knots : int
        Number of knots in ``q`` (>= 2), the box's ``q`` ends included.
    box : ndarray (2, 2)
        ``[[p_lo, p_hi], [q_lo, q_hi]]``, the region of the fit.
    values, slopes : ndarray (d + 1, knots)
        ``g_a`` and ``dg_a/dq`` at the knots.
    """

    degree: int
    knots: int
    box: np.ndarray
    values: np.ndarray
    slopes: np.ndarray

    @property
    def spacing(self) -> float:
        """Knot spacing in ``q``."""
        (q0, q1) = self.box[1]
        return float(q1 - q0) / (self.knots - 1)

    @property
    def table(self) -> np.ndarray:
        """The flat coefficient vector :func:`spline_q_parts` reads: a record of ``k = 7 d + 3`` coefficients
        for each of the ``knots - 1`` knot intervals, one after the other.

        On knot interval ``i`` with ``t`` in [0, 1] its position, each of the ``d`` splines of ``dh/dp``
        (the Chebyshev derivative in ``p`` of the ``g_a``) is the cubic ``c0 + c1 t + c2 t^2 + c3 t^3``
        (rows ``4 a .. 4 a + 3``), and each of the ``d + 1`` splines of ``dh/dq`` (``g_a'``) the quadratic
        ``b0 + b1 t + b2 t^2`` (rows ``4 d + 3 a .. 4 d + 3 a + 2``); entry ``k i + r`` is row ``r`` on
        interval ``i``, so the table reshaped to ``(k, knots - 1)`` (column-major) has one column per interval.
        """
        (p0, p1) = self.box[0]
        dq = self.spacing
        scale = 2.0 / (p1 - p0)

        def cubic(v: np.ndarray, s: np.ndarray) -> list[np.ndarray]:  # Hermite data -> power form in t
            v0, v1, s0, s1 = v[:-1], v[1:], dq * s[:-1], dq * s[1:]
            return [v0, s0, 3 * (v1 - v0) - 2 * s0 - s1, 2 * (v0 - v1) + s0 + s1]

        dp_v = npcheb.chebder(self.values, axis=0) * scale
        dp_s = npcheb.chebder(self.slopes, axis=0) * scale
        rows = []
        for v, sl in zip(dp_v, dp_s):
            rows += cubic(v, sl)
        for v, sl in zip(self.values, self.slopes):
            c0, c1, c2, c3 = cubic(v, sl)
            rows += [c1 / dq, 2 * c2 / dq, 3 * c3 / dq]
        return np.stack(rows).ravel(order="F")  # interval-major: interval i's record is entries k i .. k i + k - 1

    def h(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Energy density at each ``(p, q)`` inside the box (outside it: at the nearest box point)."""
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        T = _cheb_basis(_box_u(p, self.box, np), self.degree)
        i, t = _knot_interval(q, self.box, self.knots, np)
        h00, h10 = (1 + 2 * t) * (1 - t) ** 2, t * (1 - t) ** 2
        h01, h11 = t * t * (3 - 2 * t), t * t * (t - 1)
        dq, j = self.spacing, i.astype(np.intp)
        g = [h00 * v[j] + dq * h10 * s[j] + h01 * v[j + 1] + dq * h11 * s[j + 1]
             for v, s in zip(self.values, self.slopes)]
        return sum(Ta * ga for Ta, ga in zip(T, g))

    def grad(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dh/dp, dh/dq)`` at each ``(p, q)``; outside the box, the value at the nearest box point.

        Holding the gradient at the box boundary keeps an ensemble member bounded where the data never
        went; there the field is not a gradient any more. The formula is the symbolic export's
        (:func:`spline_grid_grads`).
        """
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        return spline_grid_grads(p, q, self.box, self.degree, self.knots, self.table)


def _clamp(x, lo: float, hi: float, lib):  # noqa: ANN001, ANN202 - numpy arrays or CasADi SX/MX
    """``x`` clamped to ``[lo, hi]`` (NaN stays NaN). CasADi gets comparisons and selections, which the
    generated C inlines (its ``fmin``/``fmax`` are calls into the C library)."""
    if lib is np:
        return np.clip(x, lo, hi)
    return ca.if_else(x < lo, lo, ca.if_else(x > hi, hi, x))


def _box_u(p, box: np.ndarray, lib):  # noqa: ANN001, ANN202 - numpy arrays or CasADi
    (p0, p1) = np.asarray(box, dtype=float)[0]
    return _clamp(p * (2.0 / (p1 - p0)) - (p0 + p1) / (p1 - p0), -1.0, 1.0, lib)


def _cheb_basis(u, degree: int) -> list:  # noqa: ANN001 - numpy arrays or CasADi MX
    T = [1.0 + 0 * u, u]
    for _ in range(2, degree + 1):
        T.append(2 * u * T[-1] - T[-2])
    return T[: degree + 1]


def _knot_interval(q, box: np.ndarray, knots: int, lib):  # noqa: ANN001, ANN202
    """Index ``i`` (a float holding an integer, ``0 <= i <= knots - 2``) of the knot interval of the clamped
    ``q`` and the position ``t`` in [0, 1] within it."""
    (q0, q1) = np.asarray(box, dtype=float)[1]
    inv = (knots - 1) / float(q1 - q0)
    s = _clamp(q * inv - q0 * inv, 0.0, knots - 1.0, lib)
    # the last knot belongs to the last interval (t = 1 there); a comparison is 1.0 or 0.0 in both libraries
    i = (np.floor(s) - (s >= knots - 1.0)) if lib is np else (ca.floor(s) - (s >= knots - 1.0))
    return i, s - i


def spline_grid_grads(p, q, box: np.ndarray, degree: int, knots: int, table):  # noqa: ANN001, ANN201
    """Gradient ``(dh/dp, dh/dq)`` of a :class:`ChebyshevSplineDensity` at the pairs ``(p, q)``.

    ``p`` and ``q`` are numpy arrays of one shape; ``table`` is :attr:`ChebyshevSplineDensity.table`.
    Coordinates are clamped to the box. The symbolic export combines the same pieces itself
    (:func:`spline_p_basis` per node, the record of each cell's knot interval gathered per cell,
    :func:`spline_q_parts`, :func:`spline_combine` per pair), so that both evaluate one formula.
    """
    rows = spline_gather(table, q, box, degree, knots)
    return spline_combine(spline_p_basis(p, box, degree), spline_q_parts(q, box, degree, knots, rows))


def spline_p_basis(p, box: np.ndarray, degree: int) -> list:  # noqa: ANN001
    """``T_0 .. T_d`` of the scaled, clamped ``p`` (the work per node)."""
    lib = np if isinstance(p, (np.ndarray, np.generic, float)) else ca
    return _cheb_basis(_box_u(p, box, lib), degree)


def spline_record(degree: int) -> int:
    """Number ``k = 7 d + 3`` of coefficients per knot interval in :attr:`ChebyshevSplineDensity.table`."""
    return 7 * degree + 3


def spline_knot_index(q, box: np.ndarray, knots: int):  # noqa: ANN001, ANN201
    """Index of the knot interval of the clamped ``q`` (a float holding an integer in ``[0, knots - 2]``)."""
    lib = np if isinstance(q, (np.ndarray, np.generic, float)) else ca
    return _knot_interval(q, box, knots, lib)[0]


def spline_gather(table: np.ndarray, q: np.ndarray, box: np.ndarray, degree: int, knots: int) -> list[np.ndarray]:
    """The rows :func:`spline_q_parts` reads, from a numpy ``table`` at the knot intervals of ``q``."""
    k = spline_record(degree)
    i = spline_knot_index(q, box, knots)
    bad = np.isnan(i)  # a NaN coordinate gives NaN coefficients, as CasADi's gather does
    j = np.where(bad, 0, i).astype(np.intp)
    table = np.asarray(table, dtype=float)
    return [np.where(bad, np.nan, table[k * j + r]) for r in range(k)]


def spline_q_parts(q, box: np.ndarray, degree: int, knots: int, rows: list) -> tuple[list, list]:  # noqa: ANN001
    """The splines of ``dh/dp`` (``d`` of them) and of ``dh/dq`` (``d + 1``) at the clamped ``q`` (the work per
    cell), by Horner's rule from the coefficients ``rows`` of its knot interval (the record of
    :attr:`ChebyshevSplineDensity.table`: numpy arrays from :func:`spline_gather`, or CasADi rows gathered
    by the caller)."""
    lib = np if isinstance(q, (np.ndarray, np.generic, float)) else ca
    _, t = _knot_interval(q, box, knots, lib)
    d = degree
    e_p = [rows[4 * a] + t * (rows[4 * a + 1] + t * (rows[4 * a + 2] + t * rows[4 * a + 3])) for a in range(d)]
    e_q = [rows[4 * d + 3 * a] + t * (rows[4 * d + 3 * a + 1] + t * rows[4 * d + 3 * a + 2]) for a in range(d + 1)]
    return e_p, e_q


def spline_combine(T: list, parts: tuple[list, list]):  # noqa: ANN201
    """``(dh/dp, dh/dq)`` from the ``p`` basis at the nodes and the ``q`` parts at the cells (same shapes)."""
    e_p, e_q = parts
    g_p = T[0] * e_p[0] if e_p else 0 * T[0]
    for Ta, ga in zip(T[1:], e_p[1:]):
        g_p = g_p + Ta * ga
    g_q = T[0] * e_q[0]
    for Ta, ga in zip(T[1:], e_q[1:]):
        g_q = g_q + Ta * ga
    return g_p, g_q


def fit_chebyshev_spline(density: _Density, box: np.ndarray, degree: int, knots: int) -> ChebyshevSplineDensity:
    """Interpolate ``density`` by a :class:`ChebyshevSplineDensity` of ``degree`` in ``p`` and ``knots`` knots in ``q``.

    At every knot ``q_j`` the energy ``density.h`` and its slope ``dh/dq`` (from ``density.grad``) are
    interpolated in ``p`` at the ``d + 1`` Chebyshev points of the first kind of the box's ``p`` side
    (the near-best polynomial of degree ``d``); between knots the cubic Hermite spline through those
    values and slopes. The error in ``q`` falls as the fourth power of the knot spacing for ``h`` and
    its ``p`` derivative, the third for ``dh/dq``; in ``p`` as fast as the Chebyshev coefficients of
    ``h`` decay.

    Raises
    ------
    ConfigError
        If ``degree < 1``, ``knots < 2``, or the density has no ``h`` (the fit interpolates energies).
    """
    if degree < 1:
        raise ConfigError(f"Chebyshev `degree` must be >= 1; got {degree}.")
    if knots < 2:
        raise ConfigError(f"`knots` must be >= 2; got {knots}.")
    if not hasattr(density, "h"):
        raise ConfigError("`density` must have an energy `h(p, q)`: the spline fit interpolates energies.")
    box = np.asarray(box, dtype=float)
    (p0, p1), (q0, q1) = box
    u = np.cos(np.pi * (np.arange(degree + 1) + 0.5) / (degree + 1))
    P, Q = np.meshgrid((u * (p1 - p0) + (p0 + p1)) / 2, np.linspace(q0, q1, knots), indexing="ij")
    H = np.asarray(density.h(P.ravel(), Q.ravel()), dtype=float).reshape(P.shape)
    Hq = np.asarray(density.grad(P.ravel(), Q.ravel())[1], dtype=float).reshape(P.shape)
    V = npcheb.chebvander(u, degree)
    return ChebyshevSplineDensity(degree=degree, knots=knots, box=box.copy(),
                                  values=np.linalg.solve(V, H), slopes=np.linalg.solve(V, Hq))
