"""Derivatives of the one-dimensional squared-exponential factor ``exp(-(a - b)^2 / (2 l^2))``.

``d^j/da^j exp(-r^2 / 2 l^2) = (-1)^j l^-j He_j(r / l) exp(-r^2 / 2 l^2)`` with ``r = a - b`` and
``He_j`` the probabilists' Hermite polynomial; a derivative in ``b`` flips the sign once per order.
These give every derivative kernel of the ARD SE kernel as a product of 1-D factors.
"""

from __future__ import annotations

import numpy as np
from numpy.polynomial.hermite_e import hermeval

__all__ = ["se_factor", "se_prior_derivative_variance"]


def se_factor(a: np.ndarray, b: np.ndarray, lengthscale: float, order_a: int = 0, order_b: int = 0) -> np.ndarray:
    """``d^order_a/da d^order_b/db exp(-(a_i - b_j)^2 / 2 l^2)`` as a matrix (len a, len b)."""
    r = (np.asarray(a, dtype=float)[:, None] - np.asarray(b, dtype=float)[None, :]) / lengthscale
    base = np.exp(-0.5 * r * r)
    j = order_a + order_b
    if j == 0:
        return base
    coef = np.zeros(j + 1)
    coef[j] = 1.0
    return (-1.0) ** order_a * lengthscale ** (-j) * hermeval(r, coef) * base


def se_prior_derivative_variance(lengthscale: float, order: int) -> float:
    """Prior variance of the ``order``-th derivative of a unit-variance SE process: ``He_2m(0)`` scaled."""
    coef = np.zeros(2 * order + 1)
    coef[2 * order] = 1.0
    return float((-1.0) ** order * lengthscale ** (-2 * order) * hermeval(0.0, coef))
