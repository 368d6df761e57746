"""Building the CasADi functions of a fitted GP-dPHS: energy, dynamics, integrator, rollout, forecast, query.

Layout of the exported graphs:

- The posterior-mean density is exported **exactly**: ``hamiltonian`` is one SX expression (a sum over
  the kernel centres) with its gradient from CasADi's AD, and the grid functions (``energy``, ``rhs``)
  are small MX graphs that call the point functions ``mean_h``/``mean_grad`` once per cell side through
  ``map``; those sum over the centres in blocks (an SX function of :data:`CENTRE_BLOCK` centres mapped
  over the blocks), so the generated C is a loop over a short body, not one straight-line sum, and the
  values equal :class:`~piml_casadi.pde.StringPDE` to rounding (both are built on
  :func:`~piml_casadi.pde.staggered_rhs`).
- ``step`` is one classical RK4 step (:func:`~piml_casadi.forecast.rk4_step`: explicit, fixed step,
  fourth order; it does not conserve the energy exactly, its drift with ``c = 0`` is ``O(dt^4)`` per
  unit time), ``rollout`` iterates it with ``mapaccum``.
- ``forecast`` integrates an ensemble: the posterior-mean density, whose trajectory is the forecast
  mean, and pathwise sample densities (``model.sample``, seeded at export time, so no sampling happens
  inside a solver), whose spread is the std -- the definition of
  :func:`~piml_casadi.forecast.ensemble_statistics`. Each exact member costs thousands of operations per
  point (random Fourier features plus the kernel correction); the default **compact form** replaces
  each by a :class:`~._symbolic.ChebyshevSplineDensity` (a Chebyshev polynomial in ``p`` times cubic
  splines in ``q``) interpolating it on the region the data visit, with the degree and knots chosen
  by a documented rule (the smallest whose relative RMS gradient error is below
  ``ExportConfig.cheb_tol`` for every member), measured against the exact densities and reported in
  the manifest. Outside that region a member's gradient is held at its value on the region's boundary;
  the forecast is only as good as the data coverage anyway. All members share one step function whose
  coefficient table is an input, mapped over the ensemble; the step calls one rhs function four times,
  and the N steps of a member are unrolled, so each reads its table in place.
  With ``state_std="linearised"`` the members all start from ``x0`` and the state's covariance is carried
  along the mean member's trajectory by its step's Jacobian instead (no sampling error in that part).
- ``deflection_stage`` interpolates one column (the deflection at the nodes and its std) at positions
  ``z`` clamped to ``[0, L]`` with the discrete sine basis of the grid (exact at the nodes, zero at the
  fixed ends, smooth in ``z``); ``deflection_at`` does the same on the horizon, linearly in the step ``k``
  clamped to ``[0, N]``, column 0 being the state ``x0``. Both flag a position or step out of range.
- ``estimate`` is the package's moving-horizon estimate as a matrix function of the frames
  (:mod:`._estimate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from scipy.linalg import solve_triangular

from .._errors import ConfigError
from ..forecast import ensemble_variance, equilibrium_and_jacobian, rk4_step
from ..gp import GPdPHS, se_expansion_terms
from ..pde import StringPDE, sine_modes, staggered_rhs
from ._approximation import warn_if_missed
from ._bundle import bundle_files
from ._config import ExportConfig, ExportedModel
from ._estimate import conserved_quantities, estimate_function
from ._manifest import _graph_size, _manifest
from ._symbolic import (ChebyshevSplineDensity, expansion_h, fit_chebyshev_spline, rff_h,
                        spline_combine, spline_knot_index, spline_p_basis, spline_record,
                        spline_q_parts)

__all__ = ["export_functions", "forecast_function"]

STD_FLOOR = 1e-12  # [m]: the least std deflection_at gives at k = 0 (1 pm, far below any measurement)


#: Kernel centres per block of the posterior mean's grid functions: a block is one flat SX function,
#: mapped over the blocks with the sum taken in the loop. Larger blocks are straight-line code the C
#: compiler spends longer on; 16 evaluates as fast as one straight-line sum over every centre.
CENTRE_BLOCK = 16


def _point_functions(model: GPdPHS, w_sym: ca.SX | None) -> tuple[ca.Function, ca.Function, ca.Function, dict]:
    """Functions of the posterior mean at one point.

    ``hamiltonian`` (SX) gives ``(h, e_p, e_q)`` with the gradient from CasADi's AD of ``h`` (the exact
    derivative of the exported ``h``). ``mean_grad``, the closed-form gradient (the package's formula,
    :func:`~piml_casadi.gp.se_expansion_terms`, half the instructions of the AD graph) that ``rhs`` calls
    at every grid point, and ``mean_h``, ``h`` alone for ``energy``, sum over the centres in blocks of
    :data:`CENTRE_BLOCK`: an SX function of one block (its centres and weights as inputs) mapped over the
    blocks with the sum reduced in the loop, so the generated C is a loop over a short body whatever the
    number of centres (the compiler's time grows with straight-line code), at the speed of one flat sum.
    With ``w_sym`` the weights are an input ``w`` (MX, ``2 n``) of ``mean_grad`` and ``mean_h``. The last
    value returned is the SX work of ``mean_grad`` per point (nodes and instructions over all blocks).
    """
    p, q = ca.SX.sym("p"), ca.SX.sym("q")
    e = model.mean_
    weights = w_sym if w_sym is not None else e.weights
    h = expansion_h(p, q, e.centres, weights, e.lengthscales, e.sigma_f2, e.quadratic)
    ins, names = ([p, q], ["p", "q"]) if w_sym is None else ([p, q, w_sym], ["p", "q", "w"])
    f_h = ca.Function("hamiltonian", ins, [h, ca.gradient(h, p), ca.gradient(h, q)], names, ["h", "e_p", "e_q"])

    B = CENTRE_BLOCK
    C = np.asarray(e.centres, dtype=float)
    n = C.shape[0]
    nb = -(-n // B)
    lp, lq = (float(v) for v in np.asarray(e.lengthscales, dtype=float))
    cb, wb = ca.SX.sym("c", 2, B), ca.SX.sym("w", 2, B)
    ru, rv = (p - cb[0, :].T) / lp, (q - cb[1, :].T) / lq
    val, g_p, g_q = se_expansion_terms(ru, rv, wb[0, :].T / lp, wb[1, :].T / lq, e.sigma_f2, (lp, lq), exp=ca.exp,
                                       total=ca.sum1)
    grad_sx = ca.Function("mean_grad_block", [p, q, cb, wb], [g_p, g_q])
    grad_block = grad_sx.map(nb, [False, False, False, False], [True, True])
    h_block = ca.Function("mean_h_block", [p, q, cb, wb], [val]).map(nb, [False, False, False, False], [True])
    # Padding: the last block's spare centres repeat the first centre with zero weight (they add exact zeros).
    Cp = np.concatenate([C, np.repeat(C[:1], nb * B - n, axis=0)]).T  # (2, nb B)
    pm, qm = ca.MX.sym("p"), ca.MX.sym("q")
    if w_sym is None:
        W = np.concatenate([np.asarray(e.weights, dtype=float), np.zeros((nb * B - n, 2))]).T
        w_blocks, m_ins, m_names = ca.DM(W), [pm, qm], ["p", "q"]
    else:
        w_mx = ca.MX.sym("w", 2 * n)
        w_blocks = ca.horzcat(ca.reshape(w_mx, 2, n), ca.MX.zeros(2, nb * B - n))  # rows w_p, w_q (C order in)
        m_ins, m_names = [pm, qm, w_mx], ["p", "q", "w"]
    a_p, a_q = (0.0, 0.0) if e.quadratic is None else (float(v) for v in np.asarray(e.quadratic, dtype=float))
    gp_m, gq_m = grad_block(pm, qm, ca.DM(Cp), w_blocks)
    f_g = ca.Function("mean_grad", m_ins, [gp_m + a_p * pm, gq_m + a_q * qm], m_names, ["e_p", "e_q"])
    h_m = h_block(pm, qm, ca.DM(Cp), w_blocks) + 0.5 * (a_p * pm * pm + a_q * qm * qm)
    point_size = {"n_nodes": nb * int(grad_sx.n_nodes()), "n_instructions": nb * int(grad_sx.n_instructions()),
                  "blocks": nb, "centres_per_block": B}
    return f_h, f_g, ca.Function("mean_h", m_ins, [h_m], m_names, ["h"]), point_size


def _pairs(x: ca.MX, n: int) -> tuple[ca.MX, ca.MX, ca.MX]:
    """Rows (1, N-1): momentum at the left and right node of each cell, and the cell strain."""
    p, q = x[: n - 2], x[n - 2 :]
    zero = ca.MX.zeros(1, 1)
    p_nodes = ca.vertcat(zero, p, zero)
    return p_nodes[: n - 1].T, p_nodes[1:].T, q.T


def _rhs_from_grad(x: ca.MX, grad_map: ca.Function, pde: StringPDE, extra: list) -> ca.MX:
    """``(J - R) grad H / dz + force`` (:func:`~piml_casadi.pde.staggered_rhs`) with the gradient evaluated by
    ``grad_map`` on the ``2 (N-1)`` half cells."""
    n = pde.grid
    pl, pr, q = _pairs(x, n)
    e_p_all, e_q_all = grad_map(ca.horzcat(pl, pr), ca.horzcat(q, q), *extra)
    return _staggered_column(e_p_all[:, : n - 1], e_q_all[:, : n - 1], e_p_all[:, n - 1 :], e_q_all[:, n - 1 :], pde)


def _staggered_column(hp_l, hq_l, hp_r, hq_r, pde: StringPDE):  # noqa: ANN001, ANN202 - CasADi rows
    """The package's staggered dynamics on CasADi rows, as the column CasADi functions return."""
    G, R = ca.sparsify(ca.DM(pde.G)), ca.sparsify(ca.DM(pde.R))
    return staggered_rhs(hp_l, hq_l, hp_r, hq_r, G, R, pde.force).T


def _deflection(x: ca.MX | ca.SX, n: int, dz: float) -> ca.MX | ca.SX:
    """Deflection at the N nodes, ``[0, cumsum(q) dz]``, as a lower-triangular product."""
    S = np.zeros((n, n - 1))
    S[1:, :] = np.tril(np.ones((n - 1, n - 1))) * dz
    return ca.mtimes(ca.DM(S), x[n - 2 :, :])


def _rk4_growth(lam: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Largest ``|R(lambda dt)|`` over the eigenvalues, for each step; ``R`` is RK4's amplification polynomial."""
    z = np.multiply.outer(dt, lam)
    return np.abs(1 + z * (1 + z / 2 * (1 + z / 3 * (1 + z / 4)))).max(axis=-1)


def _rk4_stable_dt(lam: np.ndarray) -> float:
    """Largest step for which RK4 is stable on every eigenvalue in ``lam`` (and at every smaller step).

    RK4's region reaches ``|lambda dt| = 2 sqrt(2)`` on the imaginary axis but less elsewhere (2.785 on
    the real axis, about 2.66 at 116 degrees, where a damped string's fastest modes lie), so the bound
    is found from the amplification itself: a scan up to ``|lambda dt| = 4`` (the region lies within
    2.96), refined by bisection.
    """
    lam = lam[np.abs(lam) > 0]
    if lam.size == 0:
        return math.inf
    # A rounding error right of the imaginary axis counts as on it: that mode does not grow, and RK4
    # would otherwise look unstable at every step.
    lam = np.minimum(lam.real, 0.0) + 1j * lam.imag
    tol = 1 + 1e-12
    grid = np.linspace(0.0, 4.0 / np.abs(lam).max(), 4001)
    k = int(np.argmax(_rk4_growth(lam, grid) > tol))  # grid[0] = 0 is stable, grid[-1] is not
    lo, hi = grid[k - 1], grid[k]
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _rk4_growth(lam, np.array([mid]))[0] <= tol else (lo, mid)
    return float(lo)


def _check_stable_dt(model: GPdPHS, cfg: ExportConfig) -> tuple[float, np.ndarray, np.ndarray]:
    """Refuse a ``dt`` for which RK4 is unstable on the model's dynamics linearised about their equilibrium.

    Returns the largest stable step for the eigenvalues of the Jacobian of ``rhs`` at the equilibrium
    on the export's grid (:func:`_rk4_stable_dt`), the equilibrium and that Jacobian.
    """
    x_eq, jac = equilibrium_and_jacobian(model.pde(cfg.grid))  # the moving-horizon estimator's linearisation
    lam = np.linalg.eigvals(jac)
    dt_max = _rk4_stable_dt(lam)
    if cfg.dt > dt_max:
        digits = 10.0 ** (math.floor(math.log10(dt_max)) - 2)
        shown = math.floor(dt_max / digits) * digits  # rounded down: the bound shown is itself stable
        raise ConfigError(f"`dt` = {cfg.dt:g} s is too large for the export's RK4 integrator: the model linearised "
                          f"on {cfg.grid} grid nodes has eigenvalues up to |lambda| = {np.abs(lam).max():.4g} 1/s, "
                          f"so RK4 is stable only for dt <= {shown:.3g} s; choose a smaller dt (or fewer grid nodes).")
    return dt_max, x_eq, jac


def _region(model: GPdPHS, margin: float) -> np.ndarray:
    X = np.asarray(model.mean_.centres, dtype=float)
    lo, hi = X.min(axis=0), X.max(axis=0)
    span = np.maximum(hi - lo, 1e-6 * np.maximum(1.0, np.abs(hi)))
    return np.stack([lo - margin * span, hi + margin * span], axis=1)


#: A doubling of the knots that divides the compact members' error by less than this leaves the degree in
#: ``p`` as what limits it (a cubic spline's own error falls about eightfold per doubling).
KNOT_STALL = 2.0


def _knot_counts(max_knots: int) -> list[int]:
    """The knot counts the rule tries: 16, 32, ... (doubling) below ``max_knots``, then ``max_knots``."""
    out, n = [], 16
    while n < max_knots:
        out.append(n)
        n *= 2
    return [*out, max_knots]


def _rel_rms(fit, exact_grad: tuple[np.ndarray, np.ndarray], P: np.ndarray, Q: np.ndarray) -> float:
    """Relative RMS gradient error of ``fit`` against ``exact_grad`` at ``(P, Q)``, the worse component."""
    ap, aq = fit.grad(P, Q)
    gp, gq = exact_grad
    return float(max(np.sqrt(np.mean((ap - gp) ** 2) / max(np.mean(gp**2), 1e-300)),
                     np.sqrt(np.mean((aq - gq) ** 2) / max(np.mean(gq**2), 1e-300))))


def _chebyshev_samples(exact: list, box: np.ndarray, cfg: ExportConfig,
                       states: np.ndarray) -> tuple[list[ChebyshevSplineDensity], dict]:
    """Fit the posterior mean and every sample (``exact``, the mean first) by Chebyshev-spline densities.

    The rule: for each degree in ``p`` (1 .. ``cheb_max_degree``) the knots in ``q`` are doubled from 16
    (:func:`_knot_counts`, up to ``spline_max_knots``) until the relative RMS gradient error is within
    ``cheb_tol`` for all of them -- the first degree and knot count that meet it are taken -- or until a
    doubling no longer divides the error by :data:`KNOT_STALL` (a cubic spline's error falls about
    eightfold per doubling; when it does not, the degree is what limits it), then the next degree is
    tried. If none meets it, the last degree with its last knot count (``met`` false). The errors are
    measured at 1000 uniform points of the box and reported there and at ``states`` (the model's data
    points, where the states the model has seen lie).
    """
    rng = np.random.default_rng(12345)  # fixed validation points, independent of the fit nodes
    P = rng.uniform(box[0, 0], box[0, 1], 1000)
    Q = rng.uniform(box[1, 0], box[1, 1], 1000)
    Ps, Qs = states[:, 0], states[:, 1]
    val = [s.grad(P, Q) for s in exact]  # the exact samples are costly: evaluate each point set once
    at_states = [s.grad(Ps, Qs) for s in exact]

    def errors(degree: int, knots: int) -> tuple[list, list[float]]:
        fits = [fit_chebyshev_spline(s, box, degree, knots) for s in exact]
        return fits, [_rel_rms(f, g, P, Q) for f, g in zip(fits, val)]

    by_degree, by_knots, met = {}, {}, False
    for degree in range(1, cfg.cheb_max_degree + 1):
        by_knots = {}
        for knots in _knot_counts(cfg.spline_max_knots):
            fits, errs = errors(degree, knots)
            by_knots[knots] = max(errs)
            met = by_knots[knots] <= cfg.cheb_tol
            previous = by_knots.get(knots // 2)
            if met or (previous is not None and by_knots[knots] * KNOT_STALL > previous):
                break
        by_degree[degree] = by_knots[knots]
        if met:
            break
    errs_states = [_rel_rms(f, g, Ps, Qs) for f, g in zip(fits, at_states)]
    max_abs = []
    for f, (gp, gq) in zip(fits, val):
        ap, aq = f.grad(P, Q)
        max_abs.append([float(np.max(np.abs(ap - gp))), float(np.max(np.abs(aq - gq)))])
    info = {
        "form": "chebyshev", "basis": "Chebyshev polynomial of `degree` in p times cubic Hermite splines in q on "
                                      "`knots` equally spaced knots (ChebyshevSplineDensity)",
        "degree": degree, "knots": knots, "tolerance": cfg.cheb_tol,
        "met": bool(met),
        "rule": "for d = 1, 2, ... <= cheb_max_degree in p, knots 16, 32, ... (doubling, at most spline_max_knots) "
                "until the relative RMS gradient error (each component, 1000 uniform points of the region) is <= "
                f"tolerance for the posterior mean and every sample, or a doubling divides it by less than {KNOT_STALL:g} "
                "(then the next d); the first (d, knots) meeting it",
        "rel_rms_grad_error_by_degree": {str(k): v for k, v in by_degree.items()},  # at its last knots
        "rel_rms_grad_error_by_knots": {str(k): v for k, v in by_knots.items()},  # at the degree taken
        "rel_rms_grad_error_mean": errs[0],
        "max_abs_grad_error_mean": max_abs[0],
        "rel_rms_grad_error_per_sample": errs[1:],
        "max_abs_grad_error_per_sample": max_abs[1:],
        "rel_rms_grad_error_at_data_mean": errs_states[0],
        "rel_rms_grad_error_at_data_per_sample": errs_states[1:],
        "region": {"p": box[0].tolist(), "q": box[1].tolist()},
        "outside_region": "gradient held at its value on the nearest boundary point (bounded, not energy-consistent)",
    }
    return fits, info


def _sine_basis(n: int, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Interior-node values -> sine-series coefficients (DST-I), and the mode wavenumbers."""
    nodes = np.linspace(0.0, length, n)[1:-1]
    Phi = sine_modes(nodes, (0.0, length), n - 2).T  # node j, mode k
    return np.linalg.inv(Phi), np.pi * np.arange(1, n - 1) / length


# ---------------------------------------------------------------------- main entry
@dataclass(frozen=True)
class _Forecast:
    """The exported ``forecast`` and what the rest of the export needs from its construction."""

    function: ca.Function
    densities: list
    exact: list
    draws: np.ndarray
    approximation: dict
    inner_sizes: dict
    x0_chol: ca.MX


def _forecast(model: GPdPHS, cfg: ExportConfig, pde: StringPDE, x: ca.MX) -> _Forecast:
    """``forecast``: the posterior-mean member for the mean, sample densities for the std."""
    M, N, K = cfg.grid, cfg.horizon, cfg.samples
    n_state, n_pts = pde.n_state, 2 * (M - 1)
    # Initial-state uncertainty: sample k starts from x0 + x0_chol xi_k with draws fixed at export time
    # (seeded), so nothing is sampled inside a solver; x0_chol = 0 (the default input) gives a known x0.
    # The mean member starts from x0 itself, so a nonzero x0_chol widens the band without moving its centre.
    # The draws are centred (each component averages to zero over the ensemble), so the samples' starts
    # average to x0 whatever x0_chol is.
    xi = np.random.default_rng([cfg.seed, 1]).standard_normal((n_state, K))
    xi -= xi.mean(axis=1, keepdims=True)
    x0_chol = ca.MX.sym("x0_chol", n_state, n_state)
    if cfg.state_std == "sampled":
        starts = ca.horzcat(x, ca.repmat(x, 1, K) + ca.mtimes(x0_chol, ca.DM(xi)))  # (n_state, 1 + K)
    else:
        starts = ca.repmat(x, 1, K + 1)
    exact = model.sample(K, seed=cfg.seed)
    box = _region(model, cfg.region_margin)
    if cfg.sample_form == "chebyshev":
        dens, approx_info = _chebyshev_samples([model.mean_, *exact], box, cfg, np.asarray(model.mean_.centres))
        warn_if_missed(approx_info)
        deg, knots = dens[0].degree, dens[0].knots
        tables = np.stack([d.table for d in dens], axis=1)  # (table length, 1 + K)
        # One step per member whose coefficient table is an input. Its rhs is an MX function called by
        # the four RK4 stages (not inlined): flat SX for the knot intervals of the cells, one MX gather
        # of the intervals' coefficients (the one operation that needs MX's symbolic indexing), and
        # flat SX for the rest.
        tab = ca.MX.sym("coef", tables.shape[0])
        xs = ca.MX.sym("x", n_state)
        rhs_s = ca.Function("rhs_sample", [xs, tab], [_rhs_spline(xs, pde, box, deg, knots, tab)], ["x", "coef"],
                            ["dxdt"])
        step_s = ca.Function("step_sample", [xs, tab], [rk4_step(lambda y: rhs_s(y, tab), xs, cfg.dt)],
                             ["x", "coef"], ["x_next"])
        # The N steps unrolled (each call reads the member's table in place; mapaccum would copy the
        # table once per step).
        x0m, tabm = ca.MX.sym("x0", n_state), ca.MX.sym("coef", tables.shape[0])
        traj, xk = [], x0m
        for _ in range(N):
            xk = step_s(xk, tabm)
            traj.append(xk)
        member = ca.Function("member", [x0m, tabm], [_deflection(ca.horzcat(*traj), M, pde.dz)])
        S_all = member.map(K + 1)(starts, ca.DM(tables))  # (M, N (1 + K))
        mean_step = ca.Function("mean_step", [xs], [step_s(xs, ca.DM(tables[:, 0]))])
        members = [S_all[:, k * N : (k + 1) * N] for k in range(K + 1)]
        inner_sizes = {"step_sample": _graph_size(step_s), "rhs_sample": _graph_size(rhs_s)}
    else:
        dens, approx_info = [model.mean_, *exact], {"form": "exact"}
        members = []
        inner_sizes = {}
        for k, d in enumerate(dens):
            ps, qs = ca.SX.sym("p"), ca.SX.sym("q")
            e = getattr(d, "correction", d)  # a sample: prior draw plus correction; the mean: the expansion
            hk = expansion_h(ps, qs, e.centres, e.weights, e.lengthscales, e.sigma_f2, e.quadratic)
            if hasattr(d, "prior"):
                hk = hk + rff_h(ps, qs, d.prior.omega, d.prior.phase, d.prior.coef, d.prior.amplitude)
            gk = ca.Function(f"member_grad_{k}", [ps, qs], [ca.gradient(hk, ps), ca.gradient(hk, qs)]).map(n_pts)
            xk = ca.MX.sym("x", n_state)
            rk = ca.Function(f"rhs_{k}", [xk], [_rhs_from_grad(xk, gk, pde, [])])
            sk = ca.Function(f"step_{k}", [xk], [rk4_step(rk, xk, cfg.dt)])
            if k == 0:
                mean_step = sk
            members.append(_deflection(sk.mapaccum(f"acc_{k}", N)(starts[:, k]), M, pde.dz))
    mean, var = members[0], ensemble_variance(members[1:])  # the package's one definition of mean and std
    if cfg.state_std == "linearised":
        var = var + _linearised_state_var(mean_step, x, x0_chol, N, M, pde.dz)
    # The left end is fixed (deflection exactly 0): its std is 0, and sqrt is kept away from it so that
    # Jacobians of the forecast stay finite. The right end's deflection is the quantity the dynamics
    # conserve, so with a known x0 its variance is exactly 0 too: sqrt sees at least 1e-24 (a std of
    # 1e-12 m), whose derivative is finite, where the interior's variances are many orders larger.
    std = ca.vertcat(ca.MX.zeros(1, N), ca.sqrt(ca.fmax(var[1:, :], 1e-24)))
    f = ca.Function("forecast", [x, x0_chol], [mean, std], ["x0", "x0_chol"], ["mean", "std"])
    return _Forecast(f, dens, exact, xi, approx_info, inner_sizes, x0_chol)



def forecast_function(model: GPdPHS, config: ExportConfig | None = None) -> tuple[ca.Function, dict]:
    """The exported ``forecast`` alone, and its approximation report (the manifest's
    ``forecast.approximation``), without the export's other functions: what a forecaster that integrates
    with it needs, built in a fraction of :func:`export_functions`' time.

    Raises
    ------
    ConfigError
        As :func:`export_functions`.
    """
    if not isinstance(model, GPdPHS) or not hasattr(model, "mean_"):
        raise ConfigError("`model` must be a fitted GPdPHS (call `fit` or `load_model` first).")
    cfg = config or ExportConfig()
    _check_stable_dt(model, cfg)
    pde = model.pde(cfg.grid)
    fc = _forecast(model, cfg, pde, ca.MX.sym("x", pde.n_state))
    return fc.function, fc.approximation


def export_functions(model: GPdPHS, config: ExportConfig | None = None, **overrides: Any) -> ExportedModel:
    """Build every exported CasADi function from a fitted model.

    Parameters
    ----------
    model : GPdPHS
        A fitted model (``fit`` or :func:`~piml_casadi.gp.load_model`).
    config : ExportConfig, optional
        Export options; keyword ``overrides`` (``horizon=``, ``dt=``, ``grid=``, ``samples=``, ``seed=``,
        ...) replace its fields.

    Returns
    -------
    ExportedModel
        ``functions`` (hamiltonian, hamiltonian_var, energy, rhs, step, rollout, forecast,
        deflection_at, deflection_stage, estimate), ``manifest``, ``samples`` (forecast densities),
        ``exact_samples``, ``state_draws`` and ``files`` (the OCP-tool bundle).

    Raises
    ------
    ConfigError
        If the model is not fitted, an option is out of range, or ``dt`` exceeds the largest step for which
        RK4 is stable on the model's dynamics linearised about their equilibrium (written to the manifest
        as ``horizon.dt_max_stable``).
    """
    if not isinstance(model, GPdPHS) or not hasattr(model, "mean_"):
        raise ConfigError("`model` must be a fitted GPdPHS (call `fit` or `load_model` first).")
    cfg = config or ExportConfig()
    if overrides:
        try:
            cfg = ExportConfig(**{**{k: getattr(cfg, k) for k in cfg.__dataclass_fields__}, **overrides})
        except TypeError as exc:
            raise ConfigError(f"Unknown export option ({exc}).") from None
    dt_max, x_eq, jac_eq = _check_stable_dt(model, cfg)
    M, N = cfg.grid, cfg.horizon
    pde = model.pde(M)
    n_state, n_cent = pde.n_state, model.mean_.centres.shape[0]
    n_pts = 2 * (M - 1)
    fns: dict[str, ca.Function] = {}

    # --- posterior mean: point functions (SX) ---------------------------------------------------
    w_sym = ca.SX.sym("w", 2 * n_cent) if cfg.parametric else None
    f_h, f_g, f_h_only, point_size = _point_functions(model, w_sym)
    fns["hamiltonian"] = f_h
    w_mx = [ca.MX.sym("w", 2 * n_cent)] if cfg.parametric else []
    w_names = ["w"] if cfg.parametric else []

    # --- hamiltonian_var: sigma_f2 - |R_qr k_hg(x)|^2 with W = L^-1 M = Q R (exact, triangular R) ----
    p, q = ca.SX.sym("p"), ca.SX.sym("q")
    il2 = 1.0 / np.asarray(model.lengthscales_, dtype=float) ** 2
    X = np.asarray(model._X, dtype=float)
    rp, rq = p - ca.DM(X[:, 0]), q - ca.DM(X[:, 1])
    kk = model.sigma_f2_ * ca.exp(-0.5 * (il2[0] * rp * rp + il2[1] * rq * rq))
    k_hg = ca.vec(ca.horzcat(il2[0] * rp * kk, il2[1] * rq * kk).T)  # (x_i - c)... interleaved p, q per centre
    f_khg = ca.Function("k_hg", [p, q], [k_hg], ["p", "q"], ["k"])
    W = solve_triangular(model._L, model._M, lower=True)
    Rq = np.linalg.qr(W, mode="r")
    pm, qm = ca.MX.sym("p"), ca.MX.sym("q")
    v = ca.mtimes(ca.DM(Rq), f_khg(pm, qm))
    fns["hamiltonian_var"] = ca.Function("hamiltonian_var", [pm, qm], [model.sigma_f2_ - ca.sumsqr(v)],
                                         ["p", "q"], ["var"])

    # --- grid functions (MX calling the SX point functions through map) -------------------------
    h_map = f_h_only.map(n_pts)
    g_map = f_g.map(n_pts)
    x = ca.MX.sym("x", n_state)
    pl, pr, qq = _pairs(x, M)
    hs = h_map(ca.horzcat(pl, pr), ca.horzcat(qq, qq), *w_mx)
    fns["energy"] = ca.Function("energy", [x, *w_mx], [0.5 * pde.dz * ca.sum2(hs)], ["x", *w_names], ["H"])
    rhs_expr = _rhs_from_grad(x, g_map, pde, w_mx)
    f_rhs = ca.Function("rhs", [x, *w_mx], [rhs_expr], ["x", *w_names], ["dxdt"])
    fns["rhs"] = f_rhs
    dt = ca.MX.sym("dt")
    f_step = ca.Function("step", [x, dt, *w_mx], [rk4_step(lambda y: f_rhs(y, *w_mx), x, dt)],
                         ["x", "dt", *w_names], ["x_next"])
    fns["step"] = f_step
    # rollout: x0 -> deflections at N future times (mapaccum over a fixed-dt step)
    step_dt = ca.Function("step_fixed", [x, *w_mx], [f_step(x, cfg.dt, *w_mx)], ["x", *w_names], ["x_next"])
    acc = step_dt.mapaccum("rollout_acc", N, [0], [0])  # accumulates x; other inputs are given per step
    traj = acc(x, ca.repmat(w_mx[0], 1, N)) if cfg.parametric else acc(x)
    S_def = _deflection(traj, M, pde.dz)
    fns["rollout"] = ca.Function("rollout", [x, *w_mx], [S_def], ["x0", *w_names], ["s"])

    fc = _forecast(model, cfg, pde, x)
    fns["forecast"] = fc.function
    dens, exact, xi, approx_info, inner_sizes, x0_chol = (fc.densities, fc.exact, fc.draws, fc.approximation,
                                                          fc.inner_sizes, fc.x0_chol)

    # --- deflection_stage, deflection_at: the obstacle at a position, from one column or the horizon --
    fns["deflection_stage"], fns["deflection_at"] = _query_functions(pde, cfg, x0_chol)

    # --- estimate: the moving-horizon estimate from raw frames -------------------------------------
    fns["estimate"], estimate_info = estimate_function(model, pde, cfg)

    manifest = _manifest(model, cfg, pde, fns, approx_info, inner_sizes, point_size, f_khg, Rq.shape[0])
    # Also the bound for the dt given to `step`; null for a model without dynamics (JSON has no infinity).
    manifest["horizon"]["dt_max_stable"] = dt_max if math.isfinite(dt_max) else None
    _describe(manifest, pde, cfg, estimate_info, x_eq, jac_eq)
    manifest["bundle"] = {
        "acados_model": "acados_model.py: obstacle_model() -> object with the AcadosModel attributes name, x, xdot, "
                        "u, p, z, f_expl_expr = rhs(x), f_impl_expr = xdot - rhs(x); to_acados(model, AcadosModel())",
        "do_mpc_template": "do_mpc_template.py: template_model(add_robot), template_simulator(model, t_step), "
                           "obstacle_point(x, z)",
        "imports": "standard library, casadi and numpy (do_mpc inside the do-mpc template's functions)"}
    return ExportedModel(functions=fns, manifest=manifest, mean_density=dens[0], samples=list(dens[1:]),
                         exact_samples=exact, state_draws=xi, files=bundle_files())


def _rhs_spline(x: ca.MX, pde: StringPDE, box: np.ndarray, degree: int, knots: int, table: ca.MX) -> ca.MX:
    """Right-hand side of one ensemble member with a Chebyshev-spline density (coefficient table symbolic).

    The knot interval of every cell (flat SX), the gather of each interval's record of ``7 d + 3``
    coefficients from ``table`` (MX: one column of the reshaped table per cell), then flat SX: the ``p`` basis once per node, the splines once per
    cell, their products on the ``2 (N-1)`` (node, cell) pairs and the staggered dynamics.
    """
    n = pde.grid
    xs = ca.SX.sym("x", pde.n_state)
    q_row = xs[n - 2 :].T
    k = spline_record(degree)
    index = ca.Function("knot_index", [xs], [spline_knot_index(q_row, box, knots)], {"cse": True})
    G = ca.SX.sym("G", k, n - 1)  # column c: the record of cell c's knot interval
    p_nodes = ca.vertcat(0, xs[: n - 2], 0).T  # (1, N): the fixed ends have zero momentum
    T = spline_p_basis(p_nodes, box, degree)
    parts = spline_q_parts(q_row, box, degree, knots, [G[r, :] for r in range(k)])
    hp_l, hq_l = spline_combine([Ta[:, : n - 1] for Ta in T], parts)
    hp_r, hq_r = spline_combine([Ta[:, 1:] for Ta in T], parts)
    core = ca.Function("rhs_sample_core", [xs, G], [_staggered_column(hp_l, hq_l, hp_r, hq_r, pde)], {"cse": True})
    return core(x, ca.reshape(table, k, knots - 1)[:, index(x)])


def _linearised_state_var(mean_step: ca.Function, x: ca.MX, chol: ca.MX, N: int, M: int, dz: float) -> ca.MX:
    """Deflection variance (M, N) of the state uncertainty ``chol chol^T`` carried along the mean trajectory.

    The factor is propagated by the Jacobian of the mean member's step, ``L_{j+1} = J(x_j) L_j`` (one
    forward-mode product per step, no sampling), and the variance of column ``j`` is the row sums of
    ``(D L_{j+1})^2``, ``D`` the deflection map: the covariance a linear model would carry exactly.
    """
    n = x.numel()
    xs, Ls = ca.SX.sym("x", n), ca.SX.sym("L", n, n)
    if mean_step.is_a("SXFunction"):
        x_next = mean_step(xs)
        lin = ca.Function("linearised_step", [xs, Ls], [x_next, ca.jtimes(x_next, xs, Ls)])
    else:
        xm, Lm = ca.MX.sym("x", n), ca.MX.sym("L", n, n)
        x_next = mean_step(xm)
        lin = ca.Function("linearised_step", [xm, Lm], [x_next, ca.jtimes(x_next, xm, Lm)])
    _, L_all = lin.mapaccum("linearised_acc", N, [0, 1], [0, 1])(x, chol)  # (n, n N): L after each step
    DL = _deflection(L_all, M, dz)
    blocks = ca.DM(np.kron(np.eye(N), np.ones((n, 1))))  # sums the n columns of each step
    return ca.mtimes(DL * DL, blocks)


def _query_functions(pde: StringPDE, cfg: ExportConfig, chol: ca.MX) -> tuple[ca.Function, ca.Function]:
    """``deflection_stage`` (one horizon column) and ``deflection_at`` (the whole horizon and x0), both
    through one point query: the sine series through the interior nodes at ``z`` clamped to ``[0, L]``,
    and the world point ``anchor + z t + s n``."""
    M, N, length = pde.grid, cfg.horizon, pde.length
    Dst, kn = _sine_basis(M, length)
    anchor, tangent, normal = (ca.DM(v) for v in cfg.pose)
    z, col, col_std = ca.MX.sym("z"), ca.MX.sym("mean", M), ca.MX.sym("std", M)
    zc = ca.fmin(ca.fmax(z, 0), length)
    basis = ca.mtimes(ca.DM(Dst).T, ca.sin(ca.DM(kn) * zc))  # weights of the interior nodes at zc
    s_mean = ca.dot(basis, col[1 : M - 1])
    s_std = ca.dot(basis, col_std[1 : M - 1])
    inside = ca.logic_and(z >= 0, z <= length)
    point = ca.Function("point", [z, col, col_std],
                        [s_mean, s_std, anchor + zc * tangent + s_mean * normal, inside])
    P = cfg.stage_points
    zs = ca.MX.sym("z", P)
    outs = point.map(P)(zs.T, col, col_std)
    stage = ca.Function("deflection_stage", [zs, col, col_std], [outs[0].T, outs[1].T, outs[2], outs[3].T],
                        ["z", "mean", "std"], ["s_mean", "s_std", "point", "valid"])

    k = ca.MX.sym("k")
    A, B = ca.MX.sym("mean", M, N), ca.MX.sym("std", M, N)
    x0 = ca.MX.sym("x0", pde.n_state)
    kc = ca.fmin(ca.fmax(k, 0), N)
    hat = ca.fmax(0, 1 - ca.fabs(ca.DM(np.arange(N + 1)) - kc))  # (N + 1, 1) weights of the columns 0..N
    DL = _deflection(chol, M, pde.dz)
    # Column 0 is the state x0 itself: its deflection and the std of x0_chol (only the interior nodes
    # enter the series, and the ends are fixed). The std is floored at STD_FLOOR so that the derivative
    # of the square root stays finite with x0_chol = 0 (a solver's adjoint passes through it).
    var0 = ca.sum2(DL[1 : M - 1, :] * DL[1 : M - 1, :])
    std0 = ca.vertcat(0, ca.sqrt(ca.fmax(var0, STD_FLOOR**2)), 0)
    s_m, s_s, pt, inside_z = point(z, ca.mtimes(ca.horzcat(_deflection(x0, M, pde.dz), A), hat),
                                   ca.mtimes(ca.horzcat(std0, B), hat))
    valid = ca.logic_and(inside_z, ca.logic_and(k >= 0, k <= N))
    at = ca.Function("deflection_at", [z, k, A, B, x0, chol], [s_m, s_s, pt, valid],
                     ["z", "k", "mean", "std", "x0", "x0_chol"], ["s_mean", "s_std", "point", "valid"])
    return stage, at


def _describe(manifest: dict, pde: StringPDE, cfg: ExportConfig, estimate_info: dict, x_eq: np.ndarray,
              jac: np.ndarray) -> None:
    """Add to the manifest what a planner needs besides the functions: the estimate, the equilibrium and
    conserved quantity, the query's ranges and pose, and how the forecast's std is made."""
    K = cfg.samples
    anchor, tangent, normal = cfg.pose
    manifest["estimate"] = estimate_info
    manifest["equilibrium"] = {
        "x": np.asarray(x_eq, float).tolist(), "deflection": pde.deflection(x_eq).tolist(),
        "meaning": "rhs(x) = 0, by Newton from rest (the sag under the body force); estimate's x0 is this "
                   "state plus the fitted modes"}
    manifest["conserved"] = conserved_quantities(pde, jac, x_eq)
    query = ("z [m] along the chord from the left fixed end, clamped to [0, length] (beyond an end the obstacle "
             "is its fixed end point: deflection 0); valid = 1 if z is inside [0, length]")
    manifest["deflection_at"] = {
        "interpolation": "discrete sine series through the interior nodes (zero at the ends) in z, linear in the "
                         "horizon step k",
        "k": f"horizon step, clamped to [0, {cfg.horizon}]: 0 is the state x0 (its deflection, std from "
             "x0_chol, at least 1e-12 m), j >= 1 is forecast column j - 1 (time j dt); fractional values interpolate linearly; "
             "beyond the horizon the last column holds (the obstacle never falls back to the chord); valid = 1 "
             "if z and k are both inside their ranges",
        "z": query, "anchor": anchor.tolist(), "angle": cfg.angle, "roll": cfg.roll,
        "point": "world point anchor + z t + s_mean n (3 x 1)", "t": tangent.tolist(), "n": normal.tolist()}
    manifest["deflection_stage"] = {
        "inputs": f"z ({cfg.stage_points} x 1) and one column of forecast's mean and std (or of the state: "
                  "the deflection of x0)", "z": query,
        "point": "world points anchor + z t + s_mean n, one column each (3 x stage_points)",
        "same_as": "deflection_at at an integer k with that column"}
    fc = manifest["forecast"]
    fc["std"] = "sample std over the K sample members (ddof = 1), ensemble_variance"
    fc["state_std"] = cfg.state_std
    fc["state_std_rule"] = (
        "sampled: sample k starts from x0 + x0_chol xi_k, xi the fixed draws centred over the ensemble (they "
        "average to zero, so the samples' starts average to x0), the mean member from x0"
        if cfg.state_std == "sampled" else
        "linearised: every member starts from x0; the variance of x0_chol carried along the mean trajectory "
        "by the Jacobian of its step (L_{j+1} = J L_j) is added to the ensemble's; no sampling error in that "
        "part, exact for a linear model")
    fc["std_relative_mc_error"] = {
        "value": 1.0 / math.sqrt(2.0 * (K - 1)),
        "meaning": f"standard error of the sample std of {K} draws relative to the std itself, 1 / sqrt(2 (K - "
                   "1)) for a Gaussian spread: the Monte Carlo error of the sampled part of forecast's std"}
    manifest["units"].update({
        "frames": "m (deflection at estimate.observed_z, observations' frame)",
        "mask": "1 valid, 0 missing", "valid": "1 inside the documented ranges, else 0",
        "k": f"horizon step (0..{cfg.horizon}; 0 = x0; fractional values interpolate linearly in time)",
        "point": "m (world coordinates, 3 x 1)",
        "x0_chol": "a square factor S of the covariance of x0, S S^T (lower triangular or not; units of x; zero: "
                   "x0 known)"})
