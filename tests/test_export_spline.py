"""The compact forecast members: Chebyshev polynomial in p times cubic splines in q.

Checked against closed forms: exactness on the functions the basis holds, the gradient as the exact
derivative of the energy, the convergence rate in the knots, the numpy, CasADi and C evaluations of one
formula, and the export's selection rule on a density with the short length scale in q of a fitted model.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from numpy.testing import assert_allclose

from piml_casadi.export import ChebyshevSplineDensity, ExportConfig, fit_chebyshev, fit_chebyshev_spline
from piml_casadi.export._functions import _chebyshev_samples, _rhs_spline
from piml_casadi.pde import StringPDE

BOX = np.array([[-1.5, 2.0], [-0.6, 0.9]])


class Poly:
    """Degree 2 in p, cubic in q: inside the basis of a degree-2 Chebyshev-spline density."""

    def h(self, p, q):
        return p**2 / 2 + 3 * q**3 - q**2 + 0.5 * p * q**2 + 0.2 * p**2 * q

    def grad(self, p, q):
        return p + 0.5 * q**2 + 0.4 * p * q, 9 * q**2 - 2 * q + p * q + 0.2 * p**2


class Bumps:
    """Like a fitted GP-dPHS mean: quadratic in p, a sum of Gaussian bumps of width 0.12 in q (the length
    scale of the shared recordings' models) whose size varies linearly in p."""

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.c = rng.uniform(-0.6, 0.9, 30)
        self.a = 0.01 * rng.standard_normal(30)
        self.ell = 0.12

    def _g(self, q):
        r = (np.asarray(q)[..., None] - self.c) / self.ell
        e = np.exp(-0.5 * r * r)
        return (e * self.a).sum(-1), (-r / self.ell * e * self.a).sum(-1)

    def h(self, p, q):
        g, _ = self._g(q)
        return p**2 / 2 + 2 * q**2 + (1 + 0.3 * p) * g

    def grad(self, p, q):
        g, dg = self._g(q)
        return p + 0.3 * g, 4 * q + (1 + 0.3 * p) * dg


def _uniform(n: int, seed: int, box: np.ndarray = BOX) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(*box[0], n), rng.uniform(*box[1], n)


def _rel_rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2) / np.mean(b**2)))


def test_exact_for_functions_in_the_basis():
    fit = fit_chebyshev_spline(Poly(), BOX, 2, 7)
    P, Q = _uniform(200, 1)
    # h is quadratic in p and cubic in q: the interpolation reproduces it, only rounding remains
    # (values of size ~10, a few dozen operations: 1e-12 absolute is a wide margin).
    for a, b in zip(fit.grad(P, Q), Poly().grad(P, Q)):
        assert_allclose(a, b, rtol=0, atol=1e-12)
    assert_allclose(fit.h(P, Q), Poly().h(P, Q), rtol=0, atol=1e-12)


def test_gradient_is_the_derivative_of_the_energy():
    fit = fit_chebyshev_spline(Bumps(), BOX, 3, 40)
    P, Q = _uniform(300, 2)
    gp, gq = fit.grad(P, Q)
    e = 1e-6
    # Central differences of h: truncation ~e^2 |h'''| (h''' ~ 1e3 for the bumps: 1e-9) plus rounding
    # ~1e-16 |h| / e (1e-10); 1e-7 absolute covers both with margin.
    assert_allclose((fit.h(P + e, Q) - fit.h(P - e, Q)) / (2 * e), gp, rtol=0, atol=1e-7)
    assert_allclose((fit.h(P, Q + e) - fit.h(P, Q - e)) / (2 * e), gq, rtol=0, atol=1e-7)


def test_error_falls_with_the_cube_of_the_knot_spacing():
    d, P, Q = Bumps(), *_uniform(2000, 3)
    exact = d.grad(P, Q)
    errs = [max(_rel_rms(a, b) for a, b in zip(fit_chebyshev_spline(d, BOX, 2, n).grad(P, Q), exact))
            for n in (64, 128, 256)]
    # dh/dq of a cubic Hermite spline is third order in the spacing: halving it divides the error by ~8;
    # more than 5 leaves room for the pre-asymptotic range.
    assert errs[0] / errs[1] > 5 and errs[1] / errs[2] > 5
    assert errs[2] < 1e-5


def test_short_q_length_scale_needs_the_spline():
    # The density of a fitted model varies on 0.12 in q over a box 1.5 wide: a total-degree-12 Chebyshev
    # polynomial misses it by per cents, the spline meets 1e-6 with a degree 1 in p (h is linear in p
    # but for p^2 / 2, which degree 2 holds) and a few hundred knots.
    d, P, Q = Bumps(), *_uniform(2000, 4)
    exact = d.grad(P, Q)
    cheb = max(_rel_rms(a, b) for a, b in zip(fit_chebyshev(d, BOX, 12).grad(P, Q), exact))
    spline = max(_rel_rms(a, b) for a, b in zip(fit_chebyshev_spline(d, BOX, 2, 512).grad(P, Q), exact))
    assert cheb > 1e-3
    assert spline < 1e-6


def test_rule_picks_the_smallest_degree_and_for_it_the_fewest_knots():
    exact = [Bumps(0), Bumps(1), Bumps(2)]
    cfg = ExportConfig(cheb_tol=1e-5, spline_max_knots=1024)
    states = np.stack(_uniform(300, 5), axis=1)
    fits, info = _chebyshev_samples(exact, BOX, cfg, states)
    assert info["met"] and info["degree"] == 2
    assert info["rel_rms_grad_error_by_degree"]["1"] > cfg.cheb_tol  # p^2 / 2 needs degree 2
    by_knots = {int(k): v for k, v in info["rel_rms_grad_error_by_knots"].items()}
    assert by_knots[info["knots"]] <= cfg.cheb_tol
    assert all(v > cfg.cheb_tol for k, v in by_knots.items() if k < info["knots"])
    assert all(f.knots == info["knots"] and f.degree == 2 for f in fits)
    # degree 1 cannot hold p^2 / 2: its error stalls as the knots double, and the search moves on early
    assert info["rel_rms_grad_error_by_degree"]["1"] > 0.1
    # the reported errors are the fitted densities' (uniform points and the given states)
    P, Q = states[:, 0], states[:, 1]
    at_states = max(_rel_rms(a, b) for a, b in zip(fits[0].grad(P, Q), exact[0].grad(P, Q)))
    assert info["rel_rms_grad_error_at_data_mean"] == pytest.approx(at_states, rel=1e-12)


def test_rule_reports_a_missed_tolerance():
    cfg = ExportConfig(cheb_tol=1e-12, spline_max_knots=64, cheb_max_degree=3)
    _, info = _chebyshev_samples([Bumps()], BOX, cfg, np.stack(_uniform(50, 6), axis=1))
    assert not info["met"] and info["degree"] == 3 and info["knots"] == 64


def test_outside_the_box_the_gradient_is_held_at_the_boundary():
    fit = fit_chebyshev_spline(Bumps(), BOX, 2, 64)
    (p0, p1), (q0, q1) = BOX
    for (pi, qi), (po, qo) in (((p1, q1), (p1 + 3, q1 + 2)), ((p0, q0), (p0 - 3, q0 - 1)), ((p1, 0.1), (p1 + 9, 0.1))):
        assert_allclose(np.ravel(fit.grad(np.array([po]), np.array([qo]))),
                        np.ravel(fit.grad(np.array([pi]), np.array([qi]))), rtol=0, atol=0)


def test_a_nan_coordinate_gives_a_nan_gradient():
    # not a clamped value: a diverged state must show as NaN (the forecaster falls back on it)
    fit = fit_chebyshev_spline(Bumps(), BOX, 2, 64)
    for p, q in ((0.1, np.nan), (np.nan, 0.1)):
        assert all(np.isnan(g).all() for g in fit.grad(np.array([p]), np.array([q])))


def test_symbolic_rhs_equals_numpy_in_the_vm_and_in_c(tmp_path):
    fit = fit_chebyshev_spline(Bumps(), BOX, 2, 96)
    pde = StringPDE(fit, grid=12, length=0.5, damping="structural", c=0.02, force=0.0)
    x = ca.MX.sym("x", pde.n_state)
    tab = ca.MX.sym("coef", fit.table.size)
    f = ca.Function("rhs_spline", [x, tab], [_rhs_spline(x, pde, BOX, fit.degree, fit.knots, tab)])
    rng = np.random.default_rng(7)
    # states inside the box, and beyond it (the clamp)
    X = np.concatenate([rng.uniform(-0.5, 0.5, (20, pde.n_state)), rng.uniform(-3, 3, (5, pde.n_state))])
    ref = np.stack([pde.rhs(0.0, xi) for xi in X])
    vm = np.stack([np.array(f(xi, fit.table)).ravel() for xi in X])
    # the same operations in the same order up to CasADi's reassociation: rounding only (1e-12 of the
    # largest rate, which is ~1e2 here)
    scale = np.abs(ref).max()
    assert_allclose(vm, ref, rtol=0, atol=1e-12 * scale)
    cg = ca.CodeGenerator("rhs_spline.c")
    cg.add(f)
    cg.generate(str(tmp_path) + "/")
    import subprocess
    subprocess.run(["gcc", "-O2", "-fPIC", "-shared", str(tmp_path / "rhs_spline.c"), "-o", str(tmp_path / "lib.so"),
                    "-lm"], check=True)
    fc = ca.external("rhs_spline", str(tmp_path / "lib.so"))
    c = np.stack([np.array(fc(xi, fit.table)).ravel() for xi in X])
    assert_allclose(c, vm, rtol=0, atol=1e-13 * scale)  # compiled C against the VM: rounding order only


def test_density_fields():
    fit = fit_chebyshev_spline(Poly(), BOX, 2, 9)
    assert isinstance(fit, ChebyshevSplineDensity)
    assert fit.values.shape == fit.slopes.shape == (3, 9)
    assert fit.table.size == (7 * 2 + 3) * 8
    assert fit.spacing == pytest.approx((BOX[1, 1] - BOX[1, 0]) / 8)
