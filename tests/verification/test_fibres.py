"""Tension-only fibres (the Kevlar wrap): the regularised slack law, the fibre kernel's
force and tangent, the sign of the fibre force, a slack/taut switch with a closed-form
answer, and the wrap's hoop fibres on a cylinder.

The fibre kernel (``kernels.fibre_force_stiffness``) is tested on two-node trusses, its
simplest case (B = (-1/L, 1/L), V = A L), where the references are written here: finite
differences of the residual (and of an energy written here) and hand-derived equilibria
of small truss systems; the hoop fibres on exact deformations of a cylinder (uniform
radial expansion, axial stretch, rigid rotation) whose hoop strain is known.
"""

from __future__ import annotations

import numpy as np
import pytest

from softnav.fem import compiled, kernels


def _truss(x, X, EA, eps=kernels.SLACK_STRAIN):
    """Trusses (t, 2, 3) as fibre points: r (t, 6), K (t, 6, 6) of the fibre kernel."""
    B, EV = _truss_operator(X, EA)
    return kernels.fibre_force_stiffness(x, B, EV, eps)


def _truss_operator(X, EA):
    L = np.linalg.norm(X[:, 1] - X[:, 0], axis=1)
    return np.c_[-1.0 / L, 1.0 / L], EA * L


def _truss_force(x, X, EA, eps=kernels.SLACK_STRAIN):
    """Axial force EA s(e) of trusses through the fibre strain."""
    B, _ = _truss_operator(X, EA)
    return EA * kernels.slack_ramp(kernels.fibre_strain(x, B), eps)[0]


def _law(e, eps):
    """The slack law written out here: s = 0 | e^2/(2 eps) | e - eps/2."""
    return np.where(e <= 0, 0.0, np.where(e < eps, e * e / (2 * eps), e - eps / 2))


def _energy(x, X, EA, eps):
    """Stored energy of trusses with N = EA s(e): W = EA L int_0^e s = EA L S(e)."""
    l = np.linalg.norm(x[:, 1] - x[:, 0], axis=1)
    L = np.linalg.norm(X[:, 1] - X[:, 0], axis=1)
    e = l / L - 1
    S = np.where(e <= 0, 0.0, np.where(e < eps, e**3 / (6 * eps), e * e / 2 - eps * e / 2 + eps * eps / 6))
    return float(np.sum(EA * L * S))


def _trusses_at_strains(strains, seed=0):
    """Trusses of random orientation and length with prescribed axial strains plus a rigid
    rotation. Returns x, X : (t, 2, 3) float."""
    rng = np.random.default_rng(seed)
    t = len(strains)
    X0 = rng.normal(size=(t, 3)) * 3.0
    d = rng.normal(size=(t, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    L = rng.uniform(2.0, 7.0, t)
    X = np.stack([X0, X0 + L[:, None] * d], axis=1)
    c, s = np.cos(0.4), np.sin(0.4)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    x0 = X0 @ R.T + 1.0
    x = np.stack([x0, x0 + ((1 + np.asarray(strains))[:, None] * L[:, None] * d) @ R.T], axis=1)
    return x, X


def test_slack_ramp_is_c1_and_tension_only():
    eps = 1e-3
    e = np.linspace(-3 * eps, 3 * eps, 601)
    s, ds = kernels.slack_ramp(e, eps)
    np.testing.assert_allclose(s, _law(e, eps), atol=1e-15)
    assert (s >= 0).all() and (s[e <= 0] == 0).all()
    h = 1e-9
    fd = (kernels.slack_ramp(e + h, eps)[0] - kernels.slack_ramp(e - h, eps)[0]) / (2 * h)
    mask = e != 0  # exactly zero strain takes the taut tangent (the rest-state predictor)
    np.testing.assert_allclose(ds[mask], fd[mask], atol=1e-6)
    assert kernels.slack_ramp(np.array([0.0]), eps)[1][0] == 1.0
    # continuity of s and s' at both ends of the ramp
    for e0 in (0.0, eps):
        (s_lo, s_hi), (d_lo, d_hi) = kernels.slack_ramp(np.array([e0 - 1e-12, e0 + 1e-12]), eps)
        assert abs(s_hi - s_lo) < 1e-11 and abs(d_hi - d_lo) < 1e-8
    # beyond the ramp: the linear law, offset by eps/2
    np.testing.assert_allclose(kernels.slack_ramp(np.array([0.1]), eps)[0], 0.1 - eps / 2)


@pytest.mark.parametrize("eps", [1e-3, kernels.SLACK_STRAIN])
def test_fibre_force_is_energy_gradient_and_tangent_is_its_derivative(eps):
    """Central differences of an energy written here (force) and of the kernel's force
    (tangent), at states across the slack: slack, inside the ramp, just taut, taut."""
    strains = eps * np.array([-50.0, -2.0, -0.3, 0.2, 0.5, 0.8, 1.3, 3.0, 40.0, 2e3])
    x, X = _trusses_at_strains(strains)
    EA = np.linspace(1.0, 3.0, len(strains)) * 1e3
    r, K = _truss(x, X, EA, eps)
    L = np.linalg.norm(X[:, 1] - X[:, 0], axis=1)
    # a step that changes no strain by more than eps / 500: no difference straddles a kink
    # of s' (the sampled strains keep >= eps / 10 from 0 and eps), and the truncation error
    # of the cubic ramp energy, (de / e)^2 / 3, stays below 1e-4
    h = 2e-3 * eps * L.min()
    for t in range(len(strains)):
        fd_r, fd_K = np.zeros(6), np.zeros((6, 6))
        for c in range(6):
            xp, xm = x[t : t + 1].copy(), x[t : t + 1].copy()
            xp.reshape(-1)[c] += h
            xm.reshape(-1)[c] -= h
            one = (X[t : t + 1], EA[t : t + 1], eps)
            fd_r[c] = (_energy(xp, *one) - _energy(xm, *one)) / (2 * h)
            rp, rm = _truss(xp, *one)[0][0], _truss(xm, *one)[0][0]
            fd_K[:, c] = (rp - rm) / (2 * h)
        # relative to the truss's own force / stiffness scale (components may vanish)
        np.testing.assert_allclose(fd_r, r[t], rtol=0, atol=1e-4 * np.abs(r[t]).max() + 1e-30)
        np.testing.assert_allclose(fd_K, K[t], rtol=0, atol=1e-4 * np.abs(K[t]).max() + 1e-30)
    # slack trusses: no force, no stiffness
    slack = strains < 0
    assert (r[slack] == 0).all() and (K[slack] == 0).all()


def test_compiled_fibres_equal_numpy_kernel_across_slack():
    eps = kernels.SLACK_STRAIN
    strains = eps * np.array([-1e6, -1.0, 0.0, 0.25, 0.75, 1.0, 5.0, 1e4])
    x, X = _trusses_at_strains(strains, seed=4)
    t = len(strains)
    Xn = X.reshape(-1, 3)
    u = (x - X).reshape(-1, 3)
    lines = np.arange(2 * t, dtype=np.int64).reshape(t, 2)
    u[lines[2]] = 0.0  # exactly the reference state
    EA = np.full(t, 2.3e4)
    ndof = Xn.size
    dofs = (3 * lines[:, :, None] + np.arange(3)).reshape(t, 6)
    pos = (dofs[:, :, None] * ndof + dofs[:, None, :]).reshape(t, 36).astype(np.int64)
    r, data = np.zeros(ndof), np.zeros(ndof * ndof)
    B, EV = _truss_operator(X, EA)
    compiled.assemble_fibres(Xn + u, lines, B, EV, pos, r, data, True)
    re, Ke = _truss((Xn + u)[lines], Xn[lines], EA)
    np.testing.assert_allclose(r, re.ravel(), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(data.reshape(ndof, ndof)[dofs[:, :, None], dofs[:, None, :]], Ke, rtol=1e-12, atol=1e-9)


def test_stretched_truss_pulls_its_nodes_together():
    """Sign: the force a stretched truss exerts on its end nodes (minus the internal force
    vector r, since the residual is r_int - f_ext) points from each node to the other one;
    a compressed truss exerts none (it does not push them apart)."""
    X = np.array([[[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]] * 2)
    x = X.copy()
    x[0, 1, 0] = 3.3  # stretched by 10 %
    x[1, 1, 0] = 2.7  # compressed by 10 %
    r, _ = _truss(x, X, np.array([100.0, 100.0]))
    on_a, on_b = -r[0, :3], -r[0, 3:]
    assert on_a[0] > 0 and on_b[0] < 0  # towards each other
    assert on_a[0] == pytest.approx(100.0 * (0.1 - kernels.SLACK_STRAIN / 2))
    np.testing.assert_array_equal(r[1], 0.0)


def _newton_pair(F, EA, L, eps, k_spring=0.0, x0=0.0):
    """Node B between anchors A (x = -L) and C (x = +L), joined to each by a truss, loaded
    by F along x (and, optionally, tied to the origin by a linear spring k_spring). Newton
    on the kernel's residual and tangent. Returns (u, truss forces, |du| history)."""
    X = np.array([[[-L, 0.0, 0.0], [0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0], [L, 0.0, 0.0]]])
    u, hist = x0, []
    for _ in range(60):
        x = X.copy()
        x[0, 1, 0] += u
        x[1, 0, 0] += u
        r, K = _truss(x, X, np.full(2, EA), eps)
        res = r[0, 3] + r[1, 0] + k_spring * u - F
        tan = K[0, 3, 3] + K[1, 0, 0] + k_spring
        du = -res / tan
        u += du
        hist.append(abs(du))
        if abs(du) < 1e-15 * L:
            break
    x = X.copy()
    x[0, 1, 0] += u
    x[1, 0, 0] += u
    return u, _truss_force(x, X, np.full(2, EA), eps), hist


@pytest.mark.parametrize("F", [5.0, -5.0])
def test_truss_pair_switches_between_slack_and_taut(F):
    """Pulled (+x), truss AB is stretched and BC slack: BC carries nothing and the node
    moves u = L (F/EA + eps/2) (one truss, the eps/2 offset of the law), twice the
    L F / (2 EA) of trusses that also carry compression. Pushed, the roles swap."""
    EA, L, eps = 2.0e4, 3.0, kernels.SLACK_STRAIN
    u, N, _ = _newton_pair(F, EA, L, eps, x0=0.0)
    assert u == pytest.approx(np.sign(F) * L * (abs(F) / EA + eps / 2), rel=1e-10, abs=0)
    taut, slack = (0, 1) if F > 0 else (1, 0)
    assert N[taut] == pytest.approx(abs(F), rel=1e-12)
    assert N[slack] == 0.0
    assert (N >= 0).all()


def test_newton_converges_quadratically_to_a_fibre_at_slack():
    """An equilibrium inside the ramp (a fibre right at slack): with the C1 law the Newton
    corrections fall quadratically, |du_{n+1}| <= C |du_n|^2."""
    EA, L, eps, k = 2.0e4, 3.0, kernels.SLACK_STRAIN, 1.0e-2
    e_star = 0.4 * eps  # the solution's strain of truss AB, inside the ramp
    F = EA * e_star**2 / (2 * eps) + k * e_star * L
    u, N, hist = _newton_pair(F, EA, L, eps, k_spring=k, x0=2.0 * eps * L)
    assert u == pytest.approx(e_star * L, rel=1e-6, abs=0)  # rounding of e ~ 1e-16 / 4e-9
    assert N[1] == 0.0
    d = np.array([h for h in hist if h > 1e-14 * L])
    assert len(d) <= 12
    C = d[1:] / d[:-1] ** 2
    # once in the ramp's basin (|du| << eps L) the ratio settles to the law's curvature
    tail = C[d[:-1] < 0.1 * eps * L]
    assert len(tail) >= 2 and tail.max() < 10 / (eps * L)


def _cylinder_faces(r=4.0, h=3.0, n=8):
    """The 8-node faces (the wrap's order) of one layer of a cylinder of radius r, height h,
    n faces around, midside nodes on the arc. Returns X (n, 8, 3)."""
    phi = 2 * np.pi * np.arange(n) / n
    d = np.pi / n
    p = lambda a, z: np.stack([r * np.cos(a), r * np.sin(a), np.full_like(a, z)], -1)
    return np.stack(
        [
            p(phi, 0),
            p(phi + 2 * d, 0),
            p(phi + 2 * d, h),
            p(phi, h),
            p(phi + d, 0),
            p(phi + 2 * d, h / 2),
            p(phi + d, h),
            p(phi, h / 2),
        ],
        axis=1,
    )


def test_hoop_fibres_measure_the_hoop_strain_of_a_cylinder():
    """On a wrapped cylinder: the fibres' volume is the thread's (density x area, to the
    quadratic arc's error), a uniform radial expansion by e strains every fibre by e
    exactly, and an axial stretch, a twist-free rigid rotation and a translation strain
    none."""
    r, h, n, dens = 4.0, 3.0, 8, 0.049
    X = _cylinder_faces(r, h, n)
    B, V = kernels.hoop_fibres(X, np.full(n, dens))
    q = len(kernels.WRAP_FACE.weights)
    conn = np.repeat(np.arange(n), q)
    assert V.sum() == pytest.approx(dens * 2 * np.pi * r * h, rel=2e-3)
    np.testing.assert_allclose(kernels.fibre_strain(X[conn], B), 0.0, atol=1e-14)
    e = 0.03
    radial = X * np.array([1 + e, 1 + e, 1.0])
    np.testing.assert_allclose(kernels.fibre_strain(radial[conn], B), e, rtol=1e-12)
    axial = X * np.array([1.0, 1.0, 1.2])
    np.testing.assert_allclose(kernels.fibre_strain(axial[conn], B), 0.0, atol=1e-14)
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    moved = X @ R.T + np.array([1.0, -2.0, 3.0])
    np.testing.assert_allclose(kernels.fibre_strain(moved[conn], B), 0.0, atol=1e-13)
    # the expanded cylinder's fibres carry E A_f e per thread: r_a . x_a summed over the
    # points is the virtual work of a radial expansion, N lambda = EV (e - eps/2)(1 + e)
    rr, _ = kernels.fibre_force_stiffness(radial[conn], B, 7e4 * V)
    work = np.einsum("pai,pai->", rr.reshape(-1, 8, 3), radial[conn] * np.array([1.0, 1.0, 0.0]))
    assert work == pytest.approx(7e4 * V.sum() * (e - kernels.SLACK_STRAIN / 2) * (1 + e), rel=1e-10)
