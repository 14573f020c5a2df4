"""The bicubic Hermite kernel (softnav.lookup.hermite) against analytic functions: its
observed order (fitted as scikit-fem's test_convergence does), exactness on the polynomials
it should reproduce, and not on one it should not."""

from __future__ import annotations

import numpy as np
import pytest

from softnav.lookup.hermite import bicubic_hermite, bilinear, cross_derivative


def _smooth(x, y):
    """f, f_x, f_y of an analytic test function (no polynomial of low degree)."""
    f = np.sin(1.3 * x) * np.cos(0.9 * y) + np.exp(0.4 * x * y)
    fx = 1.3 * np.cos(1.3 * x) * np.cos(0.9 * y) + 0.4 * y * np.exp(0.4 * x * y)
    fy = -0.9 * np.sin(1.3 * x) * np.sin(0.9 * y) + 0.4 * x * np.exp(0.4 * x * y)
    return f, fx, fy


def _nodes(fun, x, y):
    X, Y = np.meshgrid(x, y, indexing="ij")
    f, fx, fy = (a[..., None] for a in fun(X, Y))
    return f, fx, fy, cross_derivative(x, y, fx, fy)


def _errors(n, queries, method="hermite"):
    x = y = np.linspace(0.0, 2.0, n)
    f, fx, fy, fxy = _nodes(_smooth, x, y)
    if method == "hermite":
        v, dx, dy = bicubic_hermite(x, y, f, fx, fy, fxy, *queries)
    else:
        v, dx, dy = bilinear(x, y, f, *queries)
    tf, tx, ty = _smooth(*queries)
    return np.abs(v[:, 0] - tf).max(), max(np.abs(dx[:, 0] - tx).max(), np.abs(dy[:, 0] - ty).max())


@pytest.mark.parametrize(("method", "value_order", "slope_order"), [("hermite", 4, 3), ("linear", 2, 1)])
def test_observed_order(method, value_order, slope_order):
    q = np.random.default_rng(3).uniform(0.0, 2.0, (2, 400))
    ns = [17, 33, 65]  # the asymptotic range (on 5 -> 9 -> 17 the max error ratios are 12x, 54x)
    hs = [2.0 / (n - 1) for n in ns]
    ev, ed = np.array([_errors(n, q, method) for n in ns]).T
    rate_v = np.polyfit(np.log(hs), np.log(ev), 1)[0]
    rate_d = np.polyfit(np.log(hs), np.log(ed), 1)[0]
    assert rate_v == pytest.approx(value_order, abs=0.3)
    assert rate_d >= slope_order - 0.3  # the slopes converge at least one order lower
    if method == "hermite":  # ~16x per halving on the finest grids
        assert ev[-2] / ev[-1] > 12.0


def test_interpolates_nodes_and_slopes():
    x, y = np.array([0.0, 0.3, 1.0, 1.6]), np.array([-1.0, 0.0, 0.5])
    f, fx, fy, fxy = _nodes(_smooth, x, y)
    X, Y = np.meshgrid(x, y, indexing="ij")
    v, dx, dy = bicubic_hermite(x, y, f, fx, fy, fxy, X.ravel(), Y.ravel())
    np.testing.assert_allclose(v, f.reshape(-1, 1), atol=1e-13)
    np.testing.assert_allclose(dx, fx.reshape(-1, 1), atol=1e-12)
    np.testing.assert_allclose(dy, fy.reshape(-1, 1), atol=1e-12)


#: (a, b) exponents of x^a y^b the scheme reproduces: total degree <= 3 and the biquadratics
EXACT = [(a, b) for a in range(4) for b in range(4) if a + b <= 3 or (a <= 2 and b <= 2)]


@pytest.mark.parametrize(("a", "b"), EXACT)
def test_exact_on_cubics_and_biquadratics(a, b):
    x = np.array([0.0, 0.25, 0.9, 1.2, 2.0])  # non-uniform on purpose
    y = np.array([-0.5, 0.1, 0.4, 1.5])

    def mono(X, Y):
        fx = a * X ** max(a - 1, 0) * Y**b
        fy = b * X**a * Y ** max(b - 1, 0)
        return X**a * Y**b, fx, fy

    f, fx, fy, fxy = _nodes(mono, x, y)
    q = np.random.default_rng(a * 4 + b).uniform([-0.1, -0.6], [2.1, 1.6], (300, 2)).T
    v, dx, dy = bicubic_hermite(x, y, f, fx, fy, fxy, *q)
    tv, tx, ty = mono(*q)
    np.testing.assert_allclose(v[:, 0], tv, atol=1e-11)
    np.testing.assert_allclose(dx[:, 0], tx, atol=1e-10)
    np.testing.assert_allclose(dy[:, 0], ty, atol=1e-10)


def test_not_exact_on_x3y():
    """x^3 y (degree 4) has a twist the three-point difference misses: the test can fail."""
    x = y = np.linspace(0.0, 1.0, 4)
    f, fx, fy, fxy = _nodes(lambda X, Y: (X**3 * Y, 3 * X**2 * Y, X**3), x, y)
    v = bicubic_hermite(x, y, f, fx, fy, fxy, [0.1], [0.4])[0][0, 0]
    assert abs(v - 0.1**3 * 0.4) > 1e-4  # the twist is h^2 = 1/9 off at x = 0


def test_shape_errors():
    x = y = np.linspace(0, 1, 3)
    f = np.zeros((3, 3, 2))
    with pytest.raises(ValueError, match="fx must have shape"):
        bicubic_hermite(x, y, f, np.zeros((3, 2, 2)), f, f, [0.5], [0.5])
    with pytest.raises(ValueError, match="strictly increasing"):
        bicubic_hermite(np.array([0, 0, 1.0]), y, f, f, f, f, [0.5], [0.5])
