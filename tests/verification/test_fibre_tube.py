r"""Fibre-reinforced (hoop-inextensible) Neo-Hookean tube with closed ends under internal
pressure, against its closed form: the robot's chamber in isolation (A = 2 mm bore, B =
4 mm wrapped radius, mu = 0.038 MPa, K/mu = 500, Kevlar rings at B).

Closed form (derived here). Incompressible neo-Hookean tube A <= R <= B, a fibre ring of
negligible thickness and axial stiffness at R = B, inextensible in hoop: r(B) = B. The
deformation is axisymmetric and uniform along the tube, r = r(R), theta = Theta, z = lambda Z.
Incompressibility, lambda_r lambda_t lambda_z = (dr/dR)(r/R) lambda = 1, integrates with
r(B) = B to

    R^2 = B^2 + lambda (r^2 - B^2),   lambda_t = r / R,   lambda_r = R / (lambda r),

so the fibre radius is held and the bore opens to a^2 = B^2 - (B^2 - A^2) / lambda. (It is a
pure axial stretch with the radius held only in the thin-wall limit; a tube inextensible
in hoop at every radius could not deform at all.) Cauchy stresses sigma_i = mu lambda_i^2 - q.
Radial equilibrium d sigma_r / dr = (sigma_t - sigma_r) / r with sigma_r(a) = -P and, under
a ring of hoop tension T per unit length, sigma_r(B-) = -T / B:

    P - T / B = mu I1,   I1 = int_a^B (lambda_t^2 - lambda_r^2) / r dr.

Axial equilibrium of a closed end, int_a^B sigma_z 2 pi r dr = P pi a^2, with
sigma_z = sigma_r + mu (lambda^2 - lambda_r^2) and int sigma_r 2 r dr integrated by parts
([sigma_r r^2]_a^B - int r (sigma_t - sigma_r) dr):

    T B = mu I2,   I2 = int_a^B r (2 lambda^2 - lambda_r^2 - lambda_t^2) dr,

hence P(lambda) = mu (I1 + I2 / B^2), T(lambda) = mu I2 / B. Thin-wall check (B - A = t << B):
P = 2 mu t / B (lambda^2 - lambda^-2), the membrane result sigma_z = P B / (2 t).
The integrals are evaluated by adaptive quadrature (scipy.integrate.quad).

FE model: a quarter of the tube (symmetry planes x = 0, y = 0), two element layers of
height H, the axial stretch prescribed on the end planes (z = 0 fixed, z = H moved to
lambda H: the closed-end condition is then checked as the end's axial reaction force, which
must be the cap load P pi a^2 / 4), the pressure P(lambda) as a follower load on the bore,
and the wrap as the robot's: its 8-node faces at R = B with the robot's Kevlar (density
A_f / p), as hoop fibres at their 2 x 2 Gauss points (``softnav.fem.kernels.hoop_fibres``).
Own solid kernel (20-node P1 mixed hexahedra, the robot's element) at the robot's K/mu = 500,
so the FE is nearly but not exactly incompressible (volume change ~ p/K ~ 1e-3).

The hoop tension per unit deformed length is the thread tension E A_f s(e) averaged over
the fibre volume, over lambda p: the windings on a reference length spread over lambda
times it.

Tolerances: the FE's relative error, measured on 3 x 6 / 6 x 12 cells (across the wall x
around the quarter) at lambda = 1.2: bore 4.6e-5 / 3.9e-5, the end's axial force 1.2e-5 /
2.5e-5, hoop tension -3.7e-5 / -3.5e-5, wrap radius 2.6e-5 / 1.9e-5 (the thread's own
strain); at lambda = 1.5: bore 7.6e-6 / -6.7e-6, axial force -6.0e-4 / -5.9e-4 (the ~1e-3
that K/mu = 500 leaves against the incompressible closed form), hoop tension 1.7e-4 /
1.7e-4, wrap radius 5.5e-5 / 4.8e-5. (The node rings the wrap was before left, on 6 x 12
at lambda = 1.2, bore +3.5e-3, axial force +1.1e-2, hoop force -5e-3, and a wrap circle
zig-zagging by 3.3e-3; at lambda = 1.5 they did not converge.) Asserted on 3 x 6: bore,
wrap radius and non-uniformity 1e-4, axial force 1.5e-3, hoop tension 5e-4.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from softnav.config import Material, Robot, Solver, Wrapping
from softnav.fem.model import Model, fibre_tensions
from softnav.fem.solve import Newton
from softnav.mesh.build import Mesh

try:
    from ._hexblocks import bore_faces, grid_hex20
except ImportError:  # tests/ laid out without packages
    from _hexblocks import bore_faces, grid_hex20

A, B, MU, H = 2.0, 4.0, 0.038, 1.0
WRAP = Wrapping()  # the robot's Kevlar: 70 GPa, 0.25 mm, 1 mm pitch


def closed_form(lam):
    """(P MPa, ring tension T N/mm, bore radius a mm) of the hoop-inextensible tube."""
    a = math.sqrt(B**2 - (B**2 - A**2) / lam)

    def stretches(r):
        R = math.sqrt(B**2 + lam * (r**2 - B**2))
        return r / R, R / (lam * r)

    def f1(r):
        lt, lr = stretches(r)
        return (lt**2 - lr**2) / r

    def f2(r):
        lt, lr = stretches(r)
        return r * (2 * lam**2 - lr**2 - lt**2)

    I1 = quad(f1, a, B, epsabs=0, epsrel=1e-12)[0]
    I2 = quad(f2, a, B, epsabs=0, epsrel=1e-12)[0]
    return MU * (I1 + I2 / B**2), MU * I2 / B, a


def wrap_faces(idx, nt, nz):
    """The 8-node faces at R = B (the robot's wrap order: corners a, b bottom then top, then
    the midsides of edges 0-1, 1-2, 2-3, 3-0) of the grid's outer layer idx[-1]."""
    o = idx[-1]
    return np.array(
        [
            [
                o[i, k],
                o[i + 2, k],
                o[i + 2, k + 2],
                o[i, k + 2],
                o[i + 1, k],
                o[i + 2, k + 1],
                o[i + 1, k + 2],
                o[i, k + 1],
            ]
            for i in range(0, 2 * nt, 2)
            for k in range(0, 2 * nz, 2)
        ],
        np.int64,
    )


def wrapped_quarter_tube(nr, nt, nz=2, wrapped=True):
    """20-node cells (midside nodes on the arcs) and, ``wrapped``, the wrap's faces at
    R = B with the robot's Kevlar (density A_f / p)."""
    r = np.linspace(A, B, 2 * nr + 1)
    t = np.linspace(0, math.pi / 2, 2 * nt + 1)
    z = np.linspace(0, H, 2 * nz + 1)
    Rg, Tg, Zg = np.meshgrid(r, t, z, indexing="ij")
    pts, hexes, idx = grid_hex20(np.stack([Rg * np.cos(Tg), Rg * np.sin(Tg), Zg], axis=-1))
    faces = bore_faces(idx)  # right-hand normal into the bore
    wrap = wrap_faces(idx, nt, nz) if wrapped else np.zeros((0, 8), np.int64)
    zero = np.zeros(len(hexes), int)
    return Mesh(
        points=pts,
        hexes=hexes,
        hex_part=zero,
        hex_sector=zero,
        hex_layer=zero,
        wrap_faces=wrap,
        wrap_chamber=np.zeros(len(wrap), int),
        wrap_density_mm=np.full(len(wrap), math.pi * WRAP.fibre_diameter_mm**2 / 4 / WRAP.wrap_pitch_mm),
        base_nodes=np.zeros(0, int),
        tip_nodes=np.arange(len(pts)),
        pressure_faces=[faces],
        n_chambers=1,
    )


def robot_stub(k_over_mu=500.0):
    return Robot.model_construct(
        material=Material(shear_modulus_mpa=MU, bulk_modulus_mpa=k_over_mu * MU, density_kg_m3=0.0),
        wrapping=WRAP,
        geometry=None,
        u_max_kpa=1e9,
    )


def solve_tube(lam, nr=6, nt=12, steps=4):
    mesh = wrapped_quarter_tube(nr, nt)
    X = mesh.points
    sym = np.zeros((len(X), 3), bool)
    sym[np.isclose(X[:, 0], 0, atol=1e-12), 0] = True
    sym[np.isclose(X[:, 1], 0, atol=1e-12), 1] = True
    ends = np.isclose(X[:, 2], 0) | np.isclose(X[:, 2], H)
    fixed = sym.copy()
    fixed[ends, 2] = True
    robot, solver = robot_stub(), Solver(gravity_m_s2=0.0, increments=2)
    model = Model.build(mesh, robot, solver, fixed_dofs=fixed.ravel())
    newton = Newton(model)
    top = np.isclose(X[:, 2], H)
    lam_prev = 1.0
    for lam_i in np.linspace(1, lam, steps + 1)[1:]:  # stretch and pressure raised together
        # start from the last solution stretched axially by lam_i / lam_prev with the radii
        # mapped volume-preservingly about the wrap's radius, r^2 -> b^2 + (r^2 - b^2) lam_prev / lam_i
        # (b: the last solution's mean ring radius); Newton then finds the FE's own equilibrium
        x = X + model.u
        rad = np.hypot(x[:, 0], x[:, 1])
        b = rad[np.isclose(np.hypot(X[:, 0], X[:, 1]), B)].mean()
        x[:, :2] *= (np.sqrt(b**2 + (rad**2 - b**2) * lam_prev / lam_i) / rad)[:, None]
        x[:, 2] *= lam_i / lam_prev
        u = x - X
        u[sym] = 0.0
        model.set_displacement(u)
        lam_prev = lam_i
        res = newton.solve([closed_form(lam_i)[0] * 1e3])
        assert res.converged
    P = closed_form(lam)[0]
    # the end's axial reaction: the residual at the top's z dofs of the model without them fixed
    free_end = Model.build(mesh, robot, solver, fixed_dofs=sym.ravel())
    free_end.set_displacement(model.u)
    r = free_end.residual(np.array([P]), 0.0, tangent=False)[0].reshape(-1, 3)
    return model, mesh, float(r[top, 2].sum())


def _errors(lam, nr=6, nt=12):
    """Relative errors against the closed form: (bore, closed end's axial load, hoop
    tension per unit length, max |wrap radius / B - 1|, min thread tension)."""
    P, T, a = closed_form(lam)
    model, mesh, axial = solve_tube(lam, nr, nt)
    x = mesh.points + model.u
    R0 = np.hypot(mesh.points[:, 0], mesh.points[:, 1])
    bore = np.hypot(x[np.isclose(R0, A), 0], x[np.isclose(R0, A), 1])
    wrap = np.hypot(x[np.isclose(R0, B), 0], x[np.isclose(R0, B), 1])
    N = fibre_tensions(model)  # E A_f s(e) per thread
    # hoop tension per unit deformed length: the fibre volume's windings, 1 / p per unit
    # reference length, now span lam times that length
    hoop = float((N * model.fibre_V).sum() / model.fibre_V.sum()) / (WRAP.wrap_pitch_mm * lam)
    return (
        bore.mean() / a - 1,
        axial / (P * math.pi * a**2 / 4) - 1,
        hoop / T - 1,
        float(np.abs(wrap / B - 1).max()),
        float(N.min()),
        float(np.ptp(bore) / a),
    )


@pytest.mark.parametrize("lam", [1.2, 1.5])
def test_wrapped_tube_matches_closed_form(lam):
    """lambda = 1.2 and 1.5 (P = 40 and 104 kPa) on 3 x 6 cells, at the tolerances the
    module docstring states."""
    bore, axial, hoop, wrap, n_min, ptp = _errors(lam, 3, 6)
    assert wrap < 1e-4  # the fibre radius is held (the thread's own strain ~ 2e-5..5e-5)
    assert abs(bore) < 1e-4
    assert ptp < 1e-4  # axisymmetric, uniform along z
    assert abs(axial) < 1.5e-3  # the closed end's load
    assert n_min > 0
    assert abs(hoop) < 5e-4


def test_unwrapped_tube_would_balloon():
    """Control: without the wrap, half the pressure at the same stretch already opens the
    outer radius by > 1 % (the wrap holds it to 1e-4): the closed form above rests on the wrap."""
    lam = 1.2
    mesh = wrapped_quarter_tube(3, 6, wrapped=False)
    X = mesh.points
    fixed = np.zeros((len(X), 3), bool)
    fixed[np.isclose(X[:, 0], 0, atol=1e-12), 0] = True
    fixed[np.isclose(X[:, 1], 0, atol=1e-12), 1] = True
    fixed[np.isclose(X[:, 2], 0) | np.isclose(X[:, 2], H), 2] = True
    model = Model.build(mesh, robot_stub(), Solver(gravity_m_s2=0.0, increments=4), fixed_dofs=fixed.ravel())
    u = np.c_[X[:, :2] * (1 / math.sqrt(lam) - 1), X[:, 2] * (lam - 1)]  # free incompressible stretch
    u[:, :2][fixed[:, :2]] = 0.0
    model.set_displacement(u)
    res = Newton(model).solve([0.5 * closed_form(lam)[0] * 1e3])
    assert res.converged
    x = X + model.u
    R0 = np.hypot(X[:, 0], X[:, 1])
    assert np.hypot(x[np.isclose(R0, B), 0], x[np.isclose(R0, B), 1]).mean() > 1.01 * B
