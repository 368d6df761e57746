"""The contract every energy density of the package keeps: ``h(p, q)`` and its gradient ``grad(p, q)``.

Six classes share that interface (the protocol :class:`piml_casadi.pde.EnergyDensity`): the GP-dPHS
posterior mean and its pathwise samples with their random-feature prior, the simulator's string, the
linear string of the baselines and the Chebyshev density of the export. Whatever drives a
:class:`~piml_casadi.pde.StringPDE` or is exported relies on the same behaviour of each, so it is
tested once, here, in the base-test-case pattern: :class:`DensityContract` is a mixin holding the
tests, written against two factory hooks, :meth:`~DensityContract.create_density` and
:meth:`~DensityContract.create_points`; each density's ``Test*`` class inherits it and supplies the
hooks (the mixin's name does not start with ``Test``, so it is not collected by itself). Tests of one
class's own behaviour stay in that class's test module.
"""

from __future__ import annotations

import numpy as np
import pytest

from piml_casadi.baselines import LinearDensity
from piml_casadi.export import fit_chebyshev
from piml_casadi.gp import RandomFourierFunction, SampleDensity, SEGradientExpansion
from piml_casadi.sim import StringDensity

# Broadcast shapes of p and q, and the shape they give.
_BROADCAST = ((3, 1), (4,), (3, 4))


class DensityContract:
    """Tests every density must pass; a subclass supplies the density and the points to test it at.

    Attributes
    ----------
    fd_step : float
        Central-difference step, relative to the spread of the test points in each coordinate.
        The spread is about the scale over which the densities under test vary, so the truncation
        error is of the order of ``fd_step**2`` of the gradient (1e-10) and the rounding error of
        ``eps / fd_step`` (2e-11, for ``|h|`` of the order of gradient times spread); the largest error
        measured over the six classes is 1e-9 of the largest gradient.
    fd_rtol : float
        Tolerance of the finite-difference check, relative to the gradient (and, as ``atol``, to its
        largest magnitude: components near zero have no relative accuracy). Three orders above the
        errors just stated; a wrong coefficient or sign in a gradient is off by far more.
    """

    fd_step = 1e-5
    fd_rtol = 1e-6

    # ------------------------------------------------------------------ hooks
    def create_density(self):
        """The density under test."""
        raise NotImplementedError

    def create_points(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D arrays ``p, q`` of equal length (a few dozen), inside the region where ``grad`` is the
        gradient of ``h`` (with room for the finite-difference step)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ helpers
    def _points_of_shape(self, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        p, q = self.create_points()
        n = int(np.prod(shape))
        return np.resize(p, n).reshape(shape), np.resize(q, n).reshape(shape)

    # ------------------------------------------------------------------ the contract
    def test_grad_equals_central_differences_of_h(self):
        d = self.create_density()
        p, q = self.create_points()
        hp = self.fd_step * np.ptp(p)
        hq = self.fd_step * np.ptp(q)
        fd_p = (d.h(p + hp, q) - d.h(p - hp, q)) / (2 * hp)
        fd_q = (d.h(p, q + hq) - d.h(p, q - hq)) / (2 * hq)
        gp, gq = d.grad(p, q)
        np.testing.assert_allclose(gp, fd_p, rtol=self.fd_rtol, atol=self.fd_rtol * np.abs(gp).max())
        np.testing.assert_allclose(gq, fd_q, rtol=self.fd_rtol, atol=self.fd_rtol * np.abs(gq).max())

    def test_vectorised_calls_equal_pointwise_calls(self):
        d = self.create_density()
        p, q = self.create_points()
        h = d.h(p, q)
        gp, gq = d.grad(p, q)
        one = [(d.h(a, b), *d.grad(a, b)) for a, b in zip(p, q)]
        for got, want in zip((h, gp, gq), np.array(one).T):
            # Only the order of summation may differ (BLAS kernels for one point and for many): round-off.
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())

    @pytest.mark.parametrize("shape", [(), (1,), (7,), (3, 4), (2, 1, 5)])
    def test_values_are_finite_floats_of_the_input_shape(self, shape):
        d = self.create_density()
        p, q = self._points_of_shape(shape)
        h = d.h(p, q)
        gp, gq = d.grad(p, q)
        for name, out in (("h", h), ("dh/dp", gp), ("dh/dq", gq)):
            # np.shape and np.result_type, not isinstance(ndarray): numpy itself returns a numpy scalar,
            # not a 0-d array, for arithmetic on 0-d inputs.
            assert np.shape(out) == shape, (name, np.shape(out))
            assert np.result_type(out) == np.float64, (name, np.result_type(out))
            assert np.all(np.isfinite(out)), name
        # the elements are those of the flat call, in the same order
        flat = d.h(p.ravel(), q.ravel())
        np.testing.assert_array_equal(np.reshape(h, -1), flat)

    def test_p_and_q_broadcast_against_each_other(self):
        d = self.create_density()
        sp, sq, shape = _BROADCAST
        p, _ = self._points_of_shape(sp)
        _, q = self._points_of_shape(sq)
        P, Q = np.broadcast_arrays(p, q)
        for got, want in zip((d.h(p, q), *d.grad(p, q)), (d.h(P.copy(), Q.copy()), *d.grad(P.copy(), Q.copy()))):
            assert np.shape(got) == shape
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())

    def test_inputs_are_not_modified(self):
        d = self.create_density()
        p, q = self._points_of_shape((3, 4))
        before = p.copy(), q.copy()
        # Read-only inputs turn any write into them into an error, the comparison catches the rest
        # (a write through a copy that was then copied back, say).
        p.setflags(write=False)
        q.setflags(write=False)
        d.h(p, q)
        d.grad(p, q)
        np.testing.assert_array_equal(p, before[0])
        np.testing.assert_array_equal(q, before[1])

    def test_outputs_are_not_views_of_the_inputs(self):
        # A caller may modify an effort in place (a boundary condition, say); that must not change the state.
        d = self.create_density()
        p, q = self._points_of_shape((7,))
        for out in (d.h(p, q), *d.grad(p, q)):
            assert not (np.shares_memory(out, p) or np.shares_memory(out, q))


# ---------------------------------------------------------------------------------------------- factories
def _expansion(seed: int = 0) -> SEGradientExpansion:
    """A posterior-mean density like a fitted one: 12 centres in the data region, a linear-string mean."""
    rng = np.random.default_rng(seed)
    return SEGradientExpansion(centres=rng.uniform([-1.0, -0.3], [1.0, 0.3], (12, 2)),
                               weights=rng.normal(0.0, 0.5, (12, 2)), lengthscales=np.array([0.6, 0.2]),
                               sigma_f2=2.0, quadratic=np.array([1.0, 11.24]))


def _random_features(seed: int = 1) -> RandomFourierFunction:
    """A prior draw as :meth:`GPdPHS.sample` makes it: 200 features of the same length scales."""
    rng = np.random.default_rng(seed)
    n = 200
    return RandomFourierFunction(omega=rng.standard_normal((n, 2)) / np.array([0.6, 0.2]),
                                 phase=rng.uniform(0.0, 2 * np.pi, n), coef=rng.standard_normal(n),
                                 amplitude=np.sqrt(2 * 2.0 / n))


def _data_region(seed: int = 2, n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Momenta and strains of the size the recordings visit."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.2, 1.2, n), rng.uniform(-0.35, 0.35, n)


# ---------------------------------------------------------------------------------------------- the densities
class TestSEGradientExpansion(DensityContract):
    def create_density(self):
        return _expansion()

    def create_points(self):
        return _data_region()


class TestRandomFourierFunction(DensityContract):
    def create_density(self):
        return _random_features()

    def create_points(self):
        return _data_region()


class TestSampleDensity(DensityContract):
    def create_density(self):
        return SampleDensity(prior=_random_features(), correction=_expansion())

    def create_points(self):
        return _data_region()


class TestStringDensity(DensityContract):
    def create_density(self):
        return StringDensity(tension=11.24, stiffening=40.0)

    def create_points(self):
        return _data_region()


class TestLinearDensity(DensityContract):
    def create_density(self):
        return LinearDensity(11.24)

    def create_points(self):
        return _data_region()


class TestChebyshevDensity(DensityContract):
    _BOX = np.array([[-1.5, 1.5], [-0.4, 0.4]])

    def create_density(self):
        return fit_chebyshev(StringDensity(tension=11.24, stiffening=40.0), self._BOX, 8)

    def create_points(self):
        # Inside the box, where grad is the gradient of h (outside it is held at the boundary value);
        # the data region leaves a margin far wider than the finite-difference step.
        return _data_region()
