"""Verification of the robot model on the ci config (coarse, fast)."""

import math

import numpy as np
import pytest

from softnav.config import Config
from softnav.fem.model import Model
from softnav.fem.solve import solve_from_rest
from softnav.mesh.build import build_mesh


def variant(cfg, **changes):
    d = cfg.model_dump()
    for path, v in changes.items():
        node = d
        keys = path.split("__")
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = v
    return Config.model_validate(d)


@pytest.fixture(scope="module")
def ci_model(ci_config):
    return Model.build(build_mesh(ci_config.robot), ci_config.robot, ci_config.solver)


def rot(k, n=3):
    a = 2 * math.pi * k / n
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


@pytest.fixture(scope="module")
def single_chamber(ci_model):
    """Solves from rest with chamber k (k = 0, 1, 2) alone at 30 kPa."""
    return [solve_from_rest(ci_model, np.roll([30.0, 0, 0], k)) for k in range(3)]


@pytest.mark.slow  # the fast lane's budget on the 20-node element
def test_single_chamber_solves_are_rotations(single_chamber):
    res = single_chamber
    assert all(r.converged for r in res)
    for k in (1, 2):
        assert np.allclose(res[k].pose.position_mm, rot(k) @ res[0].pose.position_mm, atol=1e-6)
        assert np.allclose(res[k].pose.axis, rot(k) @ res[0].pose.axis, atol=1e-8)


@pytest.mark.slow  # the fast lane's budget on the 20-node element
def test_bends_away_from_pressurised_chamber(single_chamber):
    for k, r in enumerate(single_chamber):
        chamber_dir = rot(k)[:2, 0]
        tip_xy = r.pose.position_mm[:2]
        assert tip_xy @ chamber_dir < -0.5  # mm, away from chamber k
        assert r.pose.axis[:2] @ chamber_dir < 0
        assert r.pose.bending_deg > 5


def test_equal_pressure_elongates_without_bending(ci_model, ci_config):
    r0 = solve_from_rest(ci_model, [0.0, 0.0, 0.0])
    r = solve_from_rest(ci_model, [30.0, 30.0, 30.0])
    assert r.converged
    assert r.pose.bending_deg < 1e-5
    assert np.hypot(*r.pose.position_mm[:2]) < 1e-6
    assert r.pose.position_mm[2] > r0.pose.position_mm[2] + 1.0  # elongation, mm


def test_linear_at_small_pressure(ci_config):
    cfg = variant(ci_config, solver__gravity_m_s2=0.0)
    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    X = model.mesh.points[model.mesh.tip_nodes].mean(0)
    # one load increment each: a linear response needs no continuation (8 increments reach
    # the same equilibrium within the solver's tolerance, at 4x the Newton iterations)
    d1 = solve_from_rest(model, [0.2, 0, 0], increments=1).pose.position_mm - X
    d2 = solve_from_rest(model, [0.4, 0, 0], increments=1).pose.position_mm - X
    assert np.linalg.norm(d2 - 2 * d1) < 0.01 * np.linalg.norm(d2)


def section_inertia(g):
    """Second moment of area (mm^4) of the disc minus N chambers about a diameter."""
    R, ri, rp, n = g.outer_radius_mm, g.chamber_inner_radius_mm, g.pitch_radius_mm, g.n_chambers
    # sum over chambers of (pi ri^4 / 4 + pi ri^2 y_k^2) with sum y_k^2 = n rp^2 / 2
    return math.pi * R**4 / 4 - n * math.pi * ri**4 / 4 - math.pi * ri**2 * n * rp**2 / 2


def test_cantilever_under_transverse_gravity_matches_beam_theory(ci_config):
    """Horizontal cantilever under its own weight, small deflection (g scaled down).

    Timoshenko: delta = q L^4 / (8 E I) + q L^2 / (2 kappa G A_s), E = 3 mu (incompressible),
    kappa = 0.9 (solid circle, nu -> 0.5). On the ci mesh itself (20-node cells, exact
    section); tolerance 8 %: beam theory's own error for this stubby beam (L / D = 2.7, the
    clamped base's restraint of the section, the solid cap).
    """
    cfg = variant(
        ci_config,
        solver__gravity_direction=(1.0, 0.0, 0.0),
        solver__gravity_m_s2=0.5,
        robot__wrapping__fibre_modulus_mpa=1e-3,  # trusses off: beam theory knows no wrapping
    )
    g, m = cfg.robot.geometry, cfg.robot.material
    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    # one load increment: the deflection is small (asserted below), so the continuation's 8
    # increments reach the same tip (measured: equal to 1e-15 mm) at 4x the Newton iterations
    res = solve_from_rest(model, [0.0, 0.0, 0.0], increments=1)
    assert res.converged
    X = model.mesh.points[model.mesh.tip_nodes].mean(0)
    delta_fe = res.pose.position_mm[0] - X[0]
    area = math.pi * g.outer_radius_mm**2 - g.n_chambers * math.pi * g.chamber_inner_radius_mm**2
    q = m.density_kg_m3 * 1e-9 * 0.5 * area  # N/mm
    E, G, L = 3 * m.shear_modulus_mpa, m.shear_modulus_mpa, g.length_mm
    delta = q * L**4 / (8 * E * section_inertia(g)) + q * L**2 / (2 * 0.9 * G * area)
    assert delta < 0.03 * L  # small-deflection regime
    assert delta_fe == pytest.approx(delta, rel=0.08)


@pytest.mark.slow
def test_tip_displacement_converges_under_refinement(ci_config):
    """Tip displacement under one chamber's pressure on 3 meshes, the axial divisions (where
    most of the error is: docs/model.md "Element") times 1, 2, 3: the change between
    successive meshes falls (ratio < 0.6), i.e. the discretisation error decreases."""
    tips = []
    for level in (1, 2, 3):
        cfg = variant(
            ci_config,
            solver__gravity_m_s2=0.0,
            robot__divisions__axial_layers=8 * level,
            robot__divisions__cap_layers=2 * level,
        )
        model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
        res = solve_from_rest(model, [5.0, 0.0, 0.0], increments=2)
        assert res.converged
        tips.append(res.pose.position_mm - model.mesh.points[model.mesh.tip_nodes].mean(0))
    d12 = np.linalg.norm(tips[0] - tips[1])
    d23 = np.linalg.norm(tips[1] - tips[2])
    assert d23 < 0.6 * d12
