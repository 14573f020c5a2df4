r"""Contact of the body with a rigid wall (softnav.fem.contact).

1. A cantilever pressed on a plane. A square beam (a = 2 mm, L = 20 mm, clamped at z = 0)
   carries a tip force F along +x; a plane at gap g0 from its side stops the tip. In linear
   beam theory the tip stops at g0 and the wall takes the rest of the force:
   F_wall = F - g0 / c, c the tip compliance, Timoshenko: c = L^3 / (3 E I) + L / (kappa G A),
   E = 2 mu (1 + nu), kappa = 10 (1 + nu) / (12 + 11 nu). With F = 2 g0 / c the wall takes F / 2.
   Measured (wall force over the closed form): 0.961 on the 2 x 2 x 10 mesh of the model's
   20-node cells used here (linear hexahedra gave 0.941 on 2 x 2 x 20, 0.964 on 4 x 4 x 40;
   the nodal contact's lumped areas and the short, stubby beam leave the rest): asserted
   8 %. Against the model's own compliance, where the discretisation cancels, the contact
   law itself is asserted to 1 %.
2. Equilibrium: the wall force, the tip force and the clamp's reaction (the internal force
   on the base nodes) sum to zero, forces and moments.
3. The consistent tangent with contact active (sphere wall: curved, with multipliers)
   against central differences of the residual.
4. ``softnav solve --contact`` on the ci robot in a tube lumen (radius 15 mm, the body's
   11 mm) that the free body, bent at u_max, would leave.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from softnav.cli import app
from softnav.config import Material, Robot, Solver, Wrapping
from softnav.fem.contact import PENETRATION_TOL_MM, Contact, PlaneWall, SphereWall, solve_with_contact
from softnav.fem.loads import TipLoad
from softnav.fem.model import Model
from softnav.fem.solve import Newton
from softnav.mesh.build import Mesh

sys.path.insert(0, str(Path(__file__).parent))
from _hexblocks import block_mesh, quadratic

ROOT = Path(__file__).resolve().parents[2]
MU, BULK = 1.0, 1000.0
A_MM, L_MM, GAP_MM = 2.0, 20.0, 0.5


def beam_mesh(n=2, nz=10) -> Mesh:
    """A square cantilever of the model's 20-node cells, clamped at z = 0, the tip face at z = L."""
    P, cells = quadratic(*block_mesh(n, n, nz, A_MM, A_MM, L_MM))
    z = np.zeros(len(cells), int)
    base, tip = np.flatnonzero(P[:, 2] < 1e-9), np.flatnonzero(P[:, 2] > L_MM - 1e-9)
    return Mesh(P, cells, z, z, z, np.zeros((0, 8), int), np.zeros(0, int), np.zeros(0), base, tip, [], 0)


def beam_model(fixed_dofs=None) -> Model:
    robot = Robot.model_construct(
        material=Material(shear_modulus_mpa=MU, bulk_modulus_mpa=BULK, density_kg_m3=0.0),
        wrapping=Wrapping(),
        geometry=None,
        u_max_kpa=1e9,
    )
    return Model.build(beam_mesh(), robot, Solver(gravity_m_s2=0.0), fixed_dofs)


def timoshenko_compliance() -> float:
    nu = (3 * BULK - 2 * MU) / (2 * (3 * BULK + MU))
    E, kappa = 2 * MU * (1 + nu), 10 * (1 + nu) / (12 + 11 * nu)
    return L_MM**3 / (3 * E * A_MM**4 / 12) + L_MM / (kappa * MU * A_MM**2)


@pytest.fixture(scope="module")
def pressed_beam():
    c = timoshenko_compliance()
    force = 2 * GAP_MM / c
    model = beam_model()
    model.terms.append(TipLoad(model, [force, 0.0, 0.0]))
    contact = Contact(model, PlaneWall((A_MM + GAP_MM, 0.0, 0.0), (-1.0, 0.0, 0.0)))
    model.terms.append(contact)
    res = solve_with_contact(Newton(model), contact, np.zeros(0), with_sensitivity=False)
    assert res.converged, res.message
    return model, contact, force


def test_cantilever_pressed_on_a_plane_matches_beam_theory(pressed_beam):
    model, contact, force = pressed_beam
    st = contact.state(model)
    assert st.min_gap_mm >= -PENETRATION_TOL_MM
    wall = -st.total_force_n[0]
    expected = force - GAP_MM / timoshenko_compliance()
    assert wall == pytest.approx(expected, rel=0.08)
    assert np.allclose(st.total_force_n[1:], 0.0, atol=1e-9 * force)
    # the touching nodes: the tip's edge against the plane
    assert np.all(model.mesh.points[st.touching, 2] == L_MM)
    assert np.all(model.mesh.points[st.touching, 0] == A_MM)


def test_the_contact_law_against_the_models_own_compliance(pressed_beam):
    model, contact, force = pressed_beam
    free = beam_model()
    free.terms.append(TipLoad(free, [1e-4, 0.0, 0.0]))
    res = Newton(free).solve(np.zeros(0), with_sensitivity=True)
    c_fem = res.dpos_df[0, 0]
    wall = -contact.state(model).total_force_n[0]
    assert wall == pytest.approx(force - GAP_MM / c_fem, rel=0.01)


def test_wall_force_tip_force_and_reaction_are_in_equilibrium(pressed_beam):
    model, contact, force = pressed_beam
    st = contact.state(model)
    unclamped = beam_model(fixed_dofs=np.zeros(model.ndof, bool))
    unclamped.set_displacement(model.u)
    r_int = unclamped.residual(np.zeros(0), 0.0, tangent=False)[0].reshape(-1, 3)  # internal forces
    base = model.mesh.base_nodes
    x = model.mesh.points + model.u
    reaction = r_int[base].sum(axis=0)
    tip_force = np.array([force, 0.0, 0.0])
    total = reaction + tip_force + st.total_force_n
    assert np.linalg.norm(total) <= 1e-3 * force
    tip = model.terms[0]
    moment = (
        np.cross(x[base], r_int[base]).sum(axis=0)
        + np.cross(x[model.mesh.tip_nodes], tip.weights[:, None] * tip_force).sum(axis=0)
        + np.cross(x[st.nodes], st.force_n).sum(axis=0)
    )
    assert np.linalg.norm(moment) <= 1e-3 * force * L_MM


def test_contact_tangent_matches_finite_differences():
    model = beam_model()
    X = model.mesh.points
    model.set_displacement(np.c_[0.3 * (X[:, 2] / L_MM) ** 2, 0.02 * np.sin(X[:, 2]), 0.01 * X[:, 0]])
    # a curved wall the bent tip presses into, with multipliers on some nodes
    center = np.array([1.0, 1.0, 4.0])
    probe = Contact(model, SphereWall(tuple(center), 1.0))
    dist = np.sort(np.linalg.norm(X[probe.nodes] + model.u[probe.nodes] - center, axis=1))
    k = int(0.9 * len(dist))  # a radius between two nodes' distances: none sits on the kink g = 0
    contact = Contact(model, SphereWall(tuple(center), float(0.5 * (dist[k] + dist[k + 1]))))
    contact.lam[:] = np.where(np.arange(len(contact.lam)) % 3 == 0, 1e-3, 0.0)
    model.terms.append(contact)
    st = contact.state(model)
    assert 3 <= len(st.touching) < len(st.nodes)
    _r0, K, _ = model.residual(np.zeros(0), 0.0)
    rng = np.random.default_rng(1)
    du = rng.standard_normal(model.u.shape) * (~np.isin(np.arange(len(X)), model.mesh.base_nodes))[:, None]
    u0, h = model.u.copy(), 1e-6
    model.set_displacement(u0 + h * du)
    rp = model.residual(np.zeros(0), 0.0, tangent=False)[0]
    model.set_displacement(u0 - h * du)
    rm = model.residual(np.zeros(0), 0.0, tangent=False)[0]
    model.set_displacement(u0)
    fd, exact = (rp - rm) / (2 * h), K @ du.ravel()
    # the contact's part alone (the solid's is tested elsewhere) must also agree
    rc_p, rc_m, data = np.zeros(model.ndof), np.zeros(model.ndof), np.zeros(model._nnz)
    contact.add(model, np.zeros(model.ndof), data)
    model.u[:] = u0 + h * du
    contact.add(model, rc_p, None)
    model.u[:] = u0 - h * du
    contact.add(model, rc_m, None)
    model.u[:] = u0
    Kc = type(K)((data, model._indices, model._indptr), shape=K.shape)
    fd_c, exact_c = (rc_p - rc_m) / (2 * h), Kc @ du.ravel()
    # the contact's part is not negligible (1.9e-4 of the whole on these 20-node cells, whose
    # random-mode stiffness dwarfs a wall's), so the whole's check below sees it too
    assert np.linalg.norm(exact_c) > 1e-4 * np.linalg.norm(exact)
    assert np.linalg.norm(fd_c - exact_c) <= 1e-6 * np.linalg.norm(exact_c)
    assert np.linalg.norm(fd - exact) <= 1e-6 * np.linalg.norm(exact)


@pytest.mark.slow
def test_solve_contact_holds_the_body_in_a_lumen_it_would_leave(tmp_path):
    import trimesh

    radius = 15.0
    trimesh.creation.cylinder(radius=radius, height=200.0, sections=96).export(tmp_path / "tube.stl")
    data = yaml.safe_load((ROOT / "configs" / "ci.yaml").read_text())
    data["cavity"] = {"shape": "mesh", "mesh_file": "tube.stl"}
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump(data))

    def solve(*extra):
        res = CliRunner().invoke(app, ["solve", str(cfg), "--pressure", "55,0,0", "--json", *extra])
        assert res.exit_code == 0, res.output
        return json.loads(res.output.strip().splitlines()[-1])

    free = solve()
    x = np.array(free["tip_position_mm"])
    # the free bent tip's centre alone is further off the axis than the lumen's wall
    assert np.hypot(x[0], x[1]) > radius
    held = solve("--contact")
    assert held["converged"]
    assert held["min_gap_mm"] >= -0.05
    assert held["contact_force_n"] > 0.0
    assert held["touching"]["nodes"] >= 1
    assert np.hypot(*held["tip_position_mm"][:2]) < np.hypot(x[0], x[1])
