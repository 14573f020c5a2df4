"""Thick-walled incompressible Neo-Hookean tube under internal pressure (plane strain).

Closed form (Ogden, Non-linear elastic deformations, sec. 5.3; derived from the radial
equilibrium with lambda = r/R and r^2 - R^2 = const):
    p = mu [ ln(lambda_a / lambda_b) + (lambda_b^-2 - lambda_a^-2) / 2 ],
    lambda_b^2 = 1 + (lambda_a^2 - 1) A^2 / B^2.
The FE model is this package's own (softnav.fem.model.Model: the compiled 20-node mixed
u/p (P1) hexahedron of softnav.fem.solid and the follower pressure of softnav.fem.compiled), loaded
with the exact pressure for lambda_a = 1.3 and 1.8; it must reproduce the inner stretch
within 1.5 %. It runs at K/mu = 500, the robots' (nu = 0.499), and at 5000: the closed form
is for an incompressible solid, and a locking element would show it as a stiffer tube at
the higher ratio (4 x 8 quadratic cells).
"""

import math

import numpy as np
import pytest

from softnav.config import Material, Robot, Solver
from softnav.fem.model import Model
from softnav.fem.solve import Newton
from softnav.mesh.build import Mesh

try:
    from ._hexblocks import bore_faces, grid_hex20
except ImportError:  # tests/ laid out without packages
    from _hexblocks import bore_faces, grid_hex20

A, B, MU = 1.0, 2.0, 0.04


def exact_pressure(lam_a):
    lam_b = math.sqrt(1 + (lam_a**2 - 1) * A**2 / B**2)
    return MU * (math.log(lam_a / lam_b) + (lam_b**-2 - lam_a**-2) / 2)


def tube_mesh(nr=4, nt=8):
    """20-node cells of a quarter annulus, one layer; midside nodes on the arcs, the radial
    spacing graded geometrically toward the bore."""
    r = A * (B / A) ** np.linspace(0, 1, 2 * nr + 1)
    t = np.linspace(0, math.pi / 2, 2 * nt + 1)
    z = np.array([0.0, 0.05, 0.1])
    R, T, Z = np.meshgrid(r, t, z, indexing="ij")
    pts, hexes, idx = grid_hex20(np.stack([R * np.cos(T), R * np.sin(T), Z], axis=-1))
    faces = bore_faces(idx)  # normal toward the axis (into the bore)
    z = np.zeros(len(hexes), int)
    return Mesh(
        points=pts,
        hexes=hexes,
        hex_part=z,
        hex_sector=z,
        hex_layer=z,
        wrap_faces=np.zeros((0, 8), int),
        wrap_chamber=np.zeros(0, int),
        wrap_density_mm=np.zeros(0),
        base_nodes=np.zeros(0, int),
        tip_nodes=np.arange(len(pts)),
        pressure_faces=[faces],
        n_chambers=1,
    )


def robot_stub(k_over_mu=5000.0):
    return Robot.model_construct(
        material=Material(shear_modulus_mpa=MU, bulk_modulus_mpa=k_over_mu * MU, density_kg_m3=0.0),
        wrapping=Robot.model_fields["wrapping"].default,
        geometry=None,
        u_max_kpa=1e9,
    )


@pytest.mark.parametrize("k_over_mu", [500.0, 5000.0])
@pytest.mark.parametrize("lam_a", [1.3, 1.8])
def test_tube_inflation_matches_closed_form(lam_a, k_over_mu):
    mesh = tube_mesh()
    X = mesh.points
    fixed = np.zeros((len(X), 3), bool)
    fixed[:, 2] = True  # plane strain
    fixed[np.isclose(X[:, 0], 0, atol=1e-12), 0] = True  # symmetry x = 0
    fixed[np.isclose(X[:, 1], 0, atol=1e-12), 1] = True  # symmetry y = 0
    model = Model.build(mesh, robot_stub(k_over_mu), Solver(gravity_m_s2=0.0, increments=10), fixed_dofs=fixed.ravel())
    p_kpa = exact_pressure(lam_a) * 1e3
    res = Newton(model).solve([p_kpa])
    assert res.converged
    inner = np.isclose(np.hypot(X[:, 0], X[:, 1]), A)
    x = X + model.u
    lam_fe = np.hypot(x[inner, 0], x[inner, 1]).mean() / A
    assert abs(lam_fe - lam_a) / (lam_a - 1) < 0.015
    # incompressibility: the deformed annulus keeps its area
    outer = np.isclose(np.hypot(X[:, 0], X[:, 1]), B)
    b = np.hypot(x[outer, 0], x[outer, 1]).mean()
    assert b**2 - B**2 == pytest.approx(lam_fe**2 * A**2 - A**2, rel=0.02)
