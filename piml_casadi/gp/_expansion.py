"""Closed-form energy densities: the posterior mean and the pathwise samples of a GP-dPHS.

Everything a learned Hamiltonian is made of lives here as plain arrays, so that the same object can be
evaluated with numpy, rebuilt symbolically in CasADi, saved to ``.npz`` and loaded without executing code.

With the SE kernel ``k(x, x') = sigma_f2 * exp(-0.5 (x - x')^T Lambda^-1 (x - x'))`` on ``x = (p, q)``
and gradient data, the posterior mean of ``h`` is the *gradient-kernel expansion*

    mu_h(x) = sum_i k(x, c_i) (x - c_i)^T Lambda^-1 w_i,

(``c_i`` the points where the gradient was observed, ``w_i = (M^T alpha)_i``), and a pathwise sample is
``h0(x) + expansion`` with ``h0`` a random-Fourier-feature draw from the prior,

    h0(x) = amplitude * sum_f a_f cos(omega_f . x + b_f).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

__all__ = ["SEGradientExpansion", "RandomFourierFunction", "SampleDensity", "rff_grads", "rff_terms",
           "se_expansion_moments", "se_expansion_terms", "se_moment_weights"]


def rff_terms(p, q, omega_p, omega_q, phase, coef, *, cos=np.cos, sin=np.sin, total=None):  # noqa: ANN001, ANN201
    """Value and gradient of a random-Fourier-feature function ``sum_f coef_f cos(omega_f . x + b_f)``.

    The form the CasADi export builds (numpy evaluates the same sums as matrix products, :func:`rff_grads`):
    ``p, q`` broadcast against the features, which lie along the axis ``total`` sums over; the amplitude
    is folded into ``coef``.

    Returns
    -------
    value, dh_dp, dh_dq
    """
    total = (lambda a: a.sum(axis=-1)) if total is None else total
    arg = p * omega_p + q * omega_q + phase
    s = coef * sin(arg)
    return total(coef * cos(arg)), -total(s * omega_p), -total(s * omega_q)


def se_expansion_terms(ru, rv, wu, wv, sigma_f2: float, lengthscales, *, exp=np.exp, total=None):  # noqa: ANN001, ANN201
    """Value and closed-form gradient of the SE gradient-kernel expansion, as the CasADi export builds it.

    Numpy evaluates the same sums as kernel-weighted moments (:func:`se_expansion_moments`, four times
    faster on arrays); the tests compare the two.

    In length-scale units ``r_u = (p - c_p) / l_p``, ``r_v = (q - c_q) / l_q`` and ``w~ = w / l`` the
    expansion is ``sigma_f2 sum_i k_i (r_u w~_p + r_v w~_q)`` with ``k_i = exp(-(r_u^2 + r_v^2) / 2)``,
    so ``dh/dp = (sigma_f2 / l_p) sum_i k_i (w~_p - r_u rw_i)``, ``rw_i = r_u w~_p + r_v w~_q`` (and
    likewise for ``q``): about 19 operations per centre, half the graph of an AD of the sum.

    Parameters
    ----------
    ru, rv : arrays or CasADi expressions
        Scaled offsets from the centres, the centres along the axis ``total`` sums over.
    wu, wv : arrays or CasADi expressions
        Scaled weights ``w / l``, broadcasting against ``ru``.
    sigma_f2 : float
    lengthscales : pair of float
    exp, total : callables
        Exponential and the sum over the centres: numpy's (default, the last axis) or CasADi's
        (``casadi.exp``, ``casadi.sum1`` for centres along a column).

    Returns
    -------
    value, dh_dp, dh_dq
        Without the quadratic prior mean (the caller adds it).
    """
    total = (lambda a: a.sum(axis=-1)) if total is None else total
    lp, lq = (float(v) for v in np.asarray(lengthscales, dtype=float))
    k = exp(-0.5 * (ru * ru + rv * rv))
    krw = k * (ru * wu + rv * wv)
    return (sigma_f2 * total(krw), (sigma_f2 / lp) * (total(k * wu) - total(krw * ru)),
            (sigma_f2 / lq) * (total(k * wv) - total(krw * rv)))


def se_moment_weights(centres: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The nine weight columns of :func:`se_expansion_moments` for scaled centres ``(C, 2)`` and weights
    ``(..., C, 2)`` (both in length-scale units, as :func:`se_expansion_terms` takes them)."""
    cp, cq = centres[:, 0], centres[:, 1]
    a, b = weights[..., 0], weights[..., 1]
    d = a * cp + b * cq
    return np.stack([a, b, d, d + a * cp, b * cp, d * cp, d + b * cq, a * cq, d * cq], axis=-1)


def se_expansion_moments(u: np.ndarray, centres: np.ndarray, moments: np.ndarray, sigma_f2: float,
                         lengthscales: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`se_expansion_terms` for numpy, as kernel-weighted moments: two matrix products and one exp.

    With ``r = u - c_i`` and ``rw_i = u . w~_i - c_i . w~_i``, every sum of :func:`se_expansion_terms`
    is a polynomial in ``u`` whose coefficients are sums ``sum_i k_i m_i`` over nine per-centre columns
    (:func:`se_moment_weights`), and ``k_i = exp(u . c_i - |u|^2 / 2 - |c_i|^2 / 2)``; so one product
    ``K @ moments`` replaces some twenty passes over the ``(points, centres)`` arrays (about four times
    faster). The expansion of the squares costs round-off of order ``|u|^2`` times the machine epsilon
    relative, negligible at the few length scales the data span; the tests compare the two forms.

    Parameters
    ----------
    u : ndarray (..., P, 2)
        Points in length-scale units.
    centres : ndarray (C, 2)
        Centres in length-scale units.
    moments : ndarray (..., C, 9)
        :func:`se_moment_weights` of the scaled weights (batch axes broadcast against ``u``'s).
    sigma_f2 : float
    lengthscales : pair of float

    Returns
    -------
    value, dh_dp, dh_dq : ndarray (..., P)
        Without the quadratic prior mean (the caller adds it).
    """
    lp, lq = (float(v) for v in np.asarray(lengthscales, dtype=float))
    e = u @ centres.T
    e -= 0.5 * (centres * centres).sum(axis=1)
    e -= 0.5 * (u * u).sum(axis=-1)[..., None]
    k = np.exp(e, out=e)
    sa, sb, sd, s3, s4, s5, s6, s7, s8 = np.moveaxis(k @ moments, -1, 0)
    up, uq = u[..., 0], u[..., 1]
    value = sigma_f2 * (up * sa + uq * sb - sd)
    dh_dp = (sigma_f2 / lp) * (sa - (up * (up * sa + uq * sb - s3) - uq * s4 + s5))
    dh_dq = (sigma_f2 / lq) * (sb - (uq * (up * sa + uq * sb - s6) - up * s7 + s8))
    return value, dh_dp, dh_dq


def rff_grads(x: np.ndarray, omega: np.ndarray, phase: np.ndarray, coef: np.ndarray, *,
              values: bool = False) -> tuple[np.ndarray | None, np.ndarray]:
    """:func:`rff_terms` for numpy by matrix products: ``x (..., P, 2)``, ``omega (..., F, 2)``, ``phase``
    and ``coef`` ``(..., F)`` (amplitude folded in). Returns the values (None unless ``values``) and the
    gradients ``(..., P, 2)``."""
    arg = x @ np.swapaxes(omega, -1, -2) + phase[..., None, :]
    grad = -(np.sin(arg) * coef[..., None, :]) @ omega
    return (np.cos(arg) @ coef[..., :, None])[..., 0] if values else None, grad


def _as_points(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
    p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
    return np.stack([p.ravel(), q.ravel()], axis=1), p.shape


@dataclass(frozen=True, eq=False)
class SEGradientExpansion:
    """``h(x) = (a_p p^2 + a_q q^2) / 2 + sum_i k(x, c_i) (x - c_i)^T Lambda^-1 w_i``, SE kernel on ``x = (p, q)``.

    The quadratic part is the GP's prior mean (a linear string, ``a_p = 1`` for unit mass density and
    ``a_q`` the learned tension); it is zero for a zero-mean GP.

    Attributes
    ----------
    centres : ndarray (n, 2)
        Expansion centres ``c_i`` (points ``(p, q)`` where gradients were observed).
    weights : ndarray (n, 2)
        Gradient weights ``w_i``.
    lengthscales : ndarray (2,)
        SE length scales ``(l_p, l_q)``; ``Lambda = diag(l^2)``.
    sigma_f2 : float
        SE signal variance.
    quadratic : ndarray (2,)
        Curvatures ``(a_p, a_q)`` of the quadratic prior mean.
    """

    centres: np.ndarray
    weights: np.ndarray
    lengthscales: np.ndarray
    sigma_f2: float
    quadratic: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2))

    def _terms(self, x: np.ndarray, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
        ls = np.asarray(self.lengthscales, dtype=float)
        c = np.asarray(self.centres, dtype=float) / ls  # (n, 2), in length-scale units
        moments = se_moment_weights(c, np.asarray(self.weights, dtype=float) / ls)
        val = np.empty(x.shape[0])
        grad = np.empty_like(x)
        for a in range(0, x.shape[0], chunk):  # chunks bound the (points x centres) work arrays
            val[a : a + chunk], grad[a : a + chunk, 0], grad[a : a + chunk, 1] = se_expansion_moments(
                x[a : a + chunk] / ls, c, moments, self.sigma_f2, ls)
        quad = np.asarray(self.quadratic, dtype=float)
        return val + 0.5 * (x * x) @ quad, grad + x * quad

    def h(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Energy density at each ``(p, q)`` (broadcast), up to the unobservable constant."""
        x, shape = _as_points(p, q)
        return self._terms(x)[0].reshape(shape)

    def grad(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dh/dp, dh/dq)`` at each ``(p, q)``, in closed form."""
        x, shape = _as_points(p, q)
        g = self._terms(x)[1]
        return g[:, 0].reshape(shape), g[:, 1].reshape(shape)


@dataclass(frozen=True, eq=False)
class RandomFourierFunction:
    """``h0(x) = amplitude * sum_f a_f cos(omega_f . x + b_f)``: an RFF draw from the SE prior.

    With ``omega_f ~ N(0, Lambda^-1)``, ``b_f ~ U(0, 2 pi)``, ``a_f ~ N(0, 1)`` and
    ``amplitude = sqrt(2 sigma_f2 / F)`` its covariance approaches the SE kernel as F grows.
    """

    omega: np.ndarray  # (F, 2)
    phase: np.ndarray  # (F,)
    coef: np.ndarray  # (F,)
    amplitude: float

    def values_and_grads(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values (m,) and gradients (m, 2) at the points ``x`` (m, 2) (:func:`rff_terms`)."""
        om = np.asarray(self.omega, dtype=float)
        coef = self.amplitude * np.asarray(self.coef, dtype=float)
        return rff_grads(x, om, np.asarray(self.phase, dtype=float), coef, values=True)

    def h(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        x, shape = _as_points(p, q)
        return self.values_and_grads(x)[0].reshape(shape)

    def grad(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, shape = _as_points(p, q)
        g = self.values_and_grads(x)[1]
        return g[:, 0].reshape(shape), g[:, 1].reshape(shape)


@dataclass(frozen=True, eq=False)
class SampleDensity:
    """A deterministic sample Hamiltonian density: ``prior(x) + correction(x)`` (pathwise conditioning)."""

    prior: RandomFourierFunction
    correction: SEGradientExpansion

    def h(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        return self.prior.h(p, q) + self.correction.h(p, q)

    def grad(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gp0, gq0 = self.prior.grad(p, q)
        gp1, gq1 = self.correction.grad(p, q)
        return gp0 + gp1, gq0 + gq1
