"""Method-of-lines discretization of the string as a distributed port-Hamiltonian system.

The continuous model on ``z in [0, L]`` with fixed ends is

    p_t = d/dz e_q - (R e)_p,    q_t = d/dz e_p,    e = grad h(p, q),

with ``p = s_t`` the momentum density (unit mass density), ``q = s_z`` the strain and ``h`` an energy
density. This module discretizes it on a **staggered grid**: ``N`` nodes ``z_i = i dz`` carry the
momentum ``p_i`` (zero at the two fixed ends, so only the ``N - 2`` interior nodes are states) and the
``N - 1`` cells between them carry the strain ``q_k = (s_{k+1} - s_k) / dz``. The discrete energy pairs
each cell's strain with the momentum at each of its two nodes (a midpoint rule on the half cells):

    H(x) = dz * sum_k [h(p_k, q_k) + h(p_{k+1}, q_k)] / 2,

which for a separable density ``h = K(p) + V(q)`` is exactly ``dz sum_i K(p_i) + dz sum_k V(q_k)``, the
classical staggered energy. With ``G`` the node-to-cell difference matrix and ``e = grad H / dz`` the
dynamics are

    dx/dt = (J - R) e,   J = [[0, -G^T], [G, 0]],

a finite-dimensional port-Hamiltonian system: ``J`` is exactly skew, ``R`` is symmetric positive
semidefinite (``c I`` for viscous damping, ``c G^T G`` -- the Dirichlet Laplacian -- for structural
damping), so ``dH/dt = -dz e_p^T R e_p <= 0`` holds for the discrete system itself, not only in the limit.
For the linear string ``h = p^2/2 + T q^2/2`` mode ``n`` has the frequency
``omega_n = (2 sqrt(T) / dz) sin(k_n dz / 2)``, ``k_n = n pi / L``: relative error ``-(k_n dz)^2 / 24``, and
the ``N - 2`` frequencies are distinct and increasing (no spurious slow grid modes; an earlier version
averaged the strain to the nodes, which made mode ``N - 1 - n`` as slow as mode ``n``).
The deflection at the nodes is the cumulative sum of ``q dz`` from the left end; the dynamics conserve
``sum(q) dz = s(L) - s(0) = 0``, so the right end stays fixed too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

from ._errors import ConfigError, DataError
from ._validate import check_int, check_number, check_positive
from .field import DeflectionField

__all__ = ["EnergyDensity", "LinearDensity", "StringPDE", "PDESolution", "DAMPING_STRUCTURES", "linear_flow",
           "sine_modes", "staggered_rhs"]

DAMPING_STRUCTURES = ("viscous", "structural")
Damping = Literal["viscous", "structural"]


class EnergyDensity(Protocol):
    """An energy density ``h(p, q)`` with its gradient, vectorised over arrays of equal shape."""

    def h(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:  # pragma: no cover - protocol
        """Energy density at each (p, q)."""

    def grad(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
        """Partial derivatives ``(dh/dp, dh/dq)`` at each (p, q)."""


@dataclass(frozen=True)
class LinearDensity:
    """``h = p^2 / 2 + T q^2 / 2``: the linear string (unit mass density)."""

    tension: float

    def h(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Energy density at each ``(p, q)`` (broadcasting)."""
        return 0.5 * np.asarray(p, dtype=float) ** 2 + 0.5 * self.tension * np.asarray(q, dtype=float) ** 2

    def grad(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dh/dp, dh/dq) = (p, T q)``: new arrays of the broadcast shape of ``p`` and ``q``."""
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        return p.copy(), self.tension * q


GradFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def sine_modes(z: np.ndarray, span: tuple[float, float], n_modes: int, *, derivative: int = 0) -> np.ndarray:
    """The fixed-end span's sine modes ``sin(n pi (z - a) / (b - a))``, ``n = 1 .. n_modes``, at ``z``.

    The one modal basis of the package: the moving-horizon estimate, the linear-wave baseline, the GP-dPHS
    derivative data and the export's sine interpolation all use it.

    Parameters
    ----------
    z : array_like (Z,)
        Positions [m].
    span : (a, b)
        The fixed ends [m].
    n_modes : int
    derivative : {0, 1}
        The modes themselves, or their derivatives along ``z``.

    Returns
    -------
    ndarray (n_modes, Z)
    """
    a, b = (float(v) for v in span)
    k = np.arange(1, int(n_modes) + 1) * np.pi / (b - a)
    arg = np.outer(k, np.asarray(z, dtype=float) - a)
    if derivative == 0:
        return np.sin(arg)
    if derivative == 1:
        return np.cos(arg) * k[:, None]
    raise ConfigError(f"`derivative` must be 0 or 1; got {derivative!r}.")


def _half_cell_efforts(hp_left, hq_left, hp_right, hq_right):  # noqa: ANN001, ANN202 - numpy or CasADi rows
    """Efforts ``e_p`` at the interior nodes and ``e_q`` on the cells from the half-cell gradients (rows)."""
    return 0.5 * (hp_right[:, :-1] + hp_left[:, 1:]), 0.5 * (hq_left + hq_right)


def staggered_rhs(hp_left, hq_left, hp_right, hq_right, G, R, force):  # noqa: ANN001, ANN201 - numpy or CasADi
    """``dx/dt = (J - R) e + f`` of the staggered grid from the density's gradient on every half cell.

    The one definition of the discretized dynamics: :meth:`StringPDE.rhs` calls it on numpy arrays and
    the CasADi export on symbols. Cell ``k`` pairs its strain with the momentum at its left node
    (``hp_left[:, k], hq_left[:, k]``, the gradient there) and at its right node; interior node ``i`` is
    the right node of cell ``i - 1`` and the left node of cell ``i``, so its effort ``e_p`` averages
    those two, and the cell's ``e_q`` averages its two halves.

    Parameters
    ----------
    hp_left, hq_left, hp_right, hq_right : (B, N-1) numpy arrays or CasADi rows (1, N-1)
        ``(dh/dp, dh/dq)`` at the left and at the right half of every cell.
    G, R : matrices
        The node-to-cell difference matrix and the damping matrix of :class:`StringPDE`.
    force : float
        The body force on the momentum.

    Returns
    -------
    (B, 2N-3) array or CasADi row
        ``(dp at the interior nodes, dq on the cells)``.
    """
    e_p, e_q = _half_cell_efforts(hp_left, hq_left, hp_right, hq_right)
    dp = -(e_q @ G) - e_p @ R + force  # -G^T e_q - R e_p + f on rows (R is symmetric)
    dq = e_p @ G.T
    if isinstance(dp, np.ndarray):
        return np.concatenate([dp, dq], axis=-1)
    import casadi as ca

    return ca.horzcat(dp, dq)


@dataclass(frozen=True)
class PDESolution:
    """Result of :meth:`StringPDE.solve`.

    Attributes
    ----------
    t : ndarray (T,)
        Output times [s].
    x : ndarray (T, 2N - 3) or (B, T, 2N - 3)
        States ``(p interior nodes, q cells)`` (per member of a batch).
    s : ndarray (T, N) or (B, T, N)
        Deflection at the grid nodes [m].
    success : bool
        Whether the integrator reached the last time.
    message : str
        The integrator's message.
    nfev : int
        Right-hand-side evaluations.
    """

    t: np.ndarray
    x: np.ndarray
    s: np.ndarray
    success: bool
    message: str
    nfev: int


class StringPDE:
    """Staggered-grid port-Hamiltonian discretization of a string with fixed ends.

    Parameters
    ----------
    grad : callable or EnergyDensity
        ``grad(p, q) -> (e_p, e_q)``, vectorised; or an object with ``.grad`` (and optionally ``.h``,
        needed by :meth:`energy`).
    grid : int
        Number of grid nodes N (>= 3), including the two fixed ends.
    length : float
        Distance L between the fixed ends [m].
    damping : {"viscous", "structural"}
        ``(R e)_p = c e_p`` or ``(R e)_p = -c d2/dz2 e_p``.
    c : float
        Damping coefficient (>= 0).
    force : float
        Uniform body force per unit mass acting on ``p`` (gravity through the input port), so that
        ``p_t = d/dz e_q - (R e)_p + force``. The supplied power ``dz sum(e_p) force`` then enters the
        balance: ``dH/dt = -dissipation + supply`` (see :meth:`supply`).
    """

    def __init__(
        self,
        grad: GradFn | EnergyDensity,
        *,
        grid: int,
        length: float,
        damping: Damping = "structural",
        c: float = 0.0,
        force: float = 0.0,
    ) -> None:
        grid = check_int(grid, "grid", minimum=3, reason="(two fixed ends and an interior node)")
        length = check_positive(length, "length", unit="metres")
        if damping not in DAMPING_STRUCTURES:
            raise ConfigError(f"`damping` must be one of {DAMPING_STRUCTURES}; got {damping!r}.")
        if not (np.isfinite(c) and c >= 0):
            raise ConfigError(f"`c` must be >= 0 (passivity); got {c}.")
        self.density = None if callable(grad) else grad
        self._grad: GradFn = grad if callable(grad) else grad.grad
        self.grid = int(grid)
        self.length = float(length)
        self.damping: Damping = damping
        self.c = float(c)
        self.force = check_number(force, "force")
        self.dz = self.length / (self.grid - 1)
        self.z = np.linspace(0.0, self.length, self.grid)
        n = self.grid
        # G maps interior-node values (ends are zero) to cell differences: (G e)_k = (e_{k+1} - e_k) / dz.
        G = np.zeros((n - 1, n - 2))
        idx = np.arange(n - 2)
        G[idx + 1, idx] = -1.0 / self.dz
        G[idx, idx] = 1.0 / self.dz
        self.G = G
        self.R = self.c * (np.eye(n - 2) if damping == "viscous" else G.T @ G)

    # ------------------------------------------------------------------ state conversions
    @property
    def n_state(self) -> int:
        """Dimension of the state ``(p interior, q cells)``: 2N - 3."""
        return 2 * self.grid - 3

    def split_state(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Split states ``x[..., 2N-3]`` into ``p[..., N-2]`` and ``q[..., N-1]``."""
        return x[..., : self.grid - 2], x[..., self.grid - 2 :]

    def node_values(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Momentum (zero at the ends) and node-averaged strain at every node, shape ``[..., N]``."""
        p, q = self.split_state(np.asarray(x, dtype=float))
        zeros = np.zeros(p.shape[:-1] + (1,))
        p_nodes = np.concatenate([zeros, p, zeros], axis=-1)
        q_nodes = np.concatenate([q[..., :1], 0.5 * (q[..., 1:] + q[..., :-1]), q[..., -1:]], axis=-1)
        return p_nodes, q_nodes

    def state_from_deflection(self, s: np.ndarray, v: np.ndarray | None = None) -> np.ndarray:
        """State from deflection ``s`` and velocity ``v = s_t`` at the N nodes (``v`` default zero).

        The end values are ignored: the ends are fixed, so ``s`` is shifted to zero there by the strain
        differences and ``p`` is zero at the ends by construction.
        """
        s = np.asarray(s, dtype=float)
        if s.shape[-1] != self.grid:
            raise DataError(f"Deflection must have {self.grid} node values; got shape {s.shape}.")
        v = np.zeros_like(s) if v is None else np.asarray(v, dtype=float)
        q = np.diff(s, axis=-1) / self.dz
        # Remove any net end-to-end offset so that the right end is fixed (sum q dz = 0).
        q = q - q.mean(axis=-1, keepdims=True)
        return np.concatenate([v[..., 1:-1], q], axis=-1)

    def deflection(self, x: np.ndarray) -> np.ndarray:
        """Deflection at the nodes from states ``x[..., 2N-3]``: cumulative ``q dz`` from the left end."""
        _, q = self.split_state(np.asarray(x, dtype=float))
        zeros = np.zeros(q.shape[:-1] + (1,))
        return np.concatenate([zeros, np.cumsum(q, axis=-1) * self.dz], axis=-1)

    # ------------------------------------------------------------------ dynamics and energy
    def _pairs(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per cell: momentum at its left node, at its right node, and its strain, each ``[..., N-1]``."""
        p_nodes, _ = self.node_values(x)
        _, q = self.split_state(np.asarray(x, dtype=float))
        return p_nodes[..., :-1], p_nodes[..., 1:], q

    def _half_cell_grads(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(dh/dp, dh/dq)`` at the left and right half of every cell, each ``[..., N-1]``."""
        p_left, p_right, q = self._pairs(x)
        # Both halves in one call: the density's fixed cost per call is paid once.
        hp, hq = (np.asarray(a, dtype=float) for a in self._grad(np.concatenate([p_left, p_right], axis=-1),
                                                                 np.concatenate([q, q], axis=-1)))
        m = q.shape[-1]
        return hp[..., :m], hq[..., :m], hp[..., m:], hq[..., m:]

    def efforts(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Efforts ``e_p`` at interior nodes and ``e_q`` on cells, ``grad H / dz``."""
        grads = self._half_cell_grads(x)
        batch = grads[0].shape[:-1]
        e_p, e_q = _half_cell_efforts(*(g.reshape(-1, self.grid - 1) for g in grads))
        return e_p.reshape(batch + (-1,)), e_q.reshape(batch + (-1,))

    def rhs(self, t: float, x: np.ndarray) -> np.ndarray:
        """Right-hand side ``dx/dt = (J - R) e`` for one state or a batch ``x[..., 2N-3]`` (:func:`staggered_rhs`)."""
        grads = self._half_cell_grads(x)
        batch = grads[0].shape[:-1]
        rows = [g.reshape(-1, self.grid - 1) for g in grads]
        return staggered_rhs(*rows, self.G, self.R, self.force).reshape(batch + (self.n_state,))

    def energy(self, x: np.ndarray) -> np.ndarray:
        """Discrete energy ``H(x) = dz sum_k [h(p_k, q_k) + h(p_{k+1}, q_k)] / 2`` (needs ``.h``)."""
        if self.density is None or not hasattr(self.density, "h"):
            raise ConfigError("energy() needs an energy density with an `h` method, not a bare gradient.")
        p_left, p_right, q = self._pairs(x)
        h = np.asarray(self.density.h(p_left, q), dtype=float) + np.asarray(self.density.h(p_right, q), dtype=float)
        return 0.5 * self.dz * h.sum(axis=-1)

    def dissipation(self, x: np.ndarray) -> np.ndarray:
        """Dissipated power ``dz e_p^T R e_p >= 0``, so that ``dH/dt = -dissipation``."""
        e_p, _ = self.efforts(x)
        return self.dz * np.einsum("...i,ij,...j->...", e_p, self.R, e_p)

    def supply(self, x: np.ndarray) -> np.ndarray:
        """Power supplied by the body force, ``dz sum_i e_p,i force`` (zero without a force)."""
        e_p, _ = self.efforts(x)
        return self.dz * self.force * e_p.sum(axis=-1)

    # ------------------------------------------------------------------ integration
    def solve(
        self,
        x0: np.ndarray,
        t_eval: np.ndarray,
        *,
        method: str = "DOP853",
        rtol: float = 1e-8,
        atol: float = 1e-10,
        max_step: float = np.inf,
    ) -> PDESolution:
        """Integrate from ``x0`` at ``t_eval[0]`` with an adaptive solver (``scipy.integrate.solve_ivp``).

        ``x0`` may be one state ``(2N - 3,)`` or a batch ``(B, 2N - 3)`` for a right-hand side that takes
        one (an ensemble's :class:`~piml_casadi.forecast.EnsembleGrad`, members on axis 0). A batch is
        integrated as one system: every member takes the same steps, chosen by the solver's error norm
        over all of them, and ``x`` and ``s`` of the result gain the batch axis in front.

        Raises
        ------
        DataError
            If ``x0`` has the wrong size or ``t_eval`` is not strictly increasing.
        """
        x0 = np.asarray(x0, dtype=float)
        t_eval = np.asarray(t_eval, dtype=float)
        if x0.ndim not in (1, 2) or x0.shape[-1] != self.n_state:
            raise DataError(f"`x0` must have shape ({self.n_state},) or (batch, {self.n_state}); got {x0.shape}.")
        if t_eval.ndim != 1 or t_eval.size < 1 or np.any(np.diff(t_eval) <= 0):
            raise DataError("`t_eval` must be a non-empty, strictly increasing 1-D array of times.")
        if t_eval.size == 1:
            x = x0[..., None, :]
            return PDESolution(t_eval, x, self.deflection(x), True, "single time", 0)
        shape = x0.shape
        fun = self.rhs if x0.ndim == 1 else (lambda t, y: self.rhs(t, y.reshape(shape)).ravel())
        extra = {"jac": self._numerical_jacobian()} if method in ("Radau", "BDF", "LSODA") and x0.ndim == 1 else {}
        sol = solve_ivp(
            fun, (t_eval[0], t_eval[-1]), x0.ravel(), t_eval=t_eval, method=method,
            rtol=rtol, atol=atol, max_step=max_step, **extra,
        )
        x = sol.y.T
        if x.shape[0] < t_eval.size:  # failed early: pad with NaN so shapes stay fixed
            x = np.vstack([x, np.full((t_eval.size - x.shape[0], x0.size), np.nan)])
        x = np.moveaxis(x.reshape((t_eval.size,) + shape), 0, -2)  # (..., T, n_state)
        return PDESolution(t_eval, x, self.deflection(x), bool(sol.success), str(sol.message), int(sol.nfev))

    def _numerical_jacobian(self) -> Callable[[float, np.ndarray], np.ndarray]:
        """Jacobian of :meth:`rhs` by central differences, for implicit solvers on stiff grids."""

        def jac(t: float, x: np.ndarray) -> np.ndarray:
            eps = 1e-7 * max(1.0, float(np.abs(x).max()))
            E = np.eye(self.n_state) * eps
            return ((self.rhs(t, x + E) - self.rhs(t, x - E)) / (2 * eps)).T

        return jac

    def to_field(self, sol: PDESolution, z_out: np.ndarray | None = None, meta: dict | None = None) -> DeflectionField:
        """Deflection field of a solution, at the nodes or interpolated (cubic spline) at ``z_out``."""
        s = sol.s
        z = self.z
        if z_out is not None:
            z_out = np.asarray(z_out, dtype=float)
            s = CubicSpline(z, s, axis=1)(z_out)
            z = z_out
        return DeflectionField(t=sol.t, z=z, s=s, meta=meta or {})


def linear_flow(pde: StringPDE) -> tuple[np.ndarray, np.ndarray]:
    """``A, b`` with ``pde.rhs(t, x) = A x + b``, for a PDE with a linear density."""
    b = pde.rhs(0.0, np.zeros(pde.n_state))
    A = (pde.rhs(0.0, np.eye(pde.n_state)) - b).T
    return A, b
