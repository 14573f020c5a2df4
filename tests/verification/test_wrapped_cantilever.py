r"""Horizontal cantilever under its own weight with the wrap ON, on the production element
size (the ci config's divisions), against a composite-beam theory of the wrapped section.

(tests/verification/test_robot_fem.py has the unwrapped variant on a 2x refined mesh.)

Theory. Timoshenko: delta = q L^4 / (8 EI) + q L^2 / (2 kappa G A), kappa = 0.9, G = mu,
incompressible silicone E = 3 mu. The wrap (tension-only hoop fibres on each chamber's
outer radius B = 4 mm, bore A = 2 mm) changes one thing: a chamber whose mean axial strain
is compressive wants to grow in hoop (Poisson), its ring goes taut and holds its perimeter.
The wall annulus A..B then deforms, in small strain, as a tube with r(B) fixed: incompressible,
u_r = (eps/2)(B^2/r - r), eps_t = (eps/2)(B^2/r^2 - 1), eps_r = -(eps/2)(B^2/r^2 + 1), so its
energy density is mu (eps_r^2 + eps_t^2 + eps^2) = mu eps^2 (3/2 + B^4/(2 r^4)); averaged
over the annulus this is mu eps^2 (3/2 + B^2/(2 A^2)): an axial modulus
E_w = mu (3 + B^2/A^2) = 7 mu instead of 3 mu, for the chamber's mean strain only (a
hoop-inextensible wrap keeps its perimeter but not its shape: it can ovalise without hoop
strain, so the strain's variation across the chamber is unconstrained). A chamber under
tension has a slack wrap. Bending the section towards chamber 0 (gravity along +x), chamber 0
is on the compressed side and chambers 1
and 2 (x = -2.75 mm) on the stretched side, so the section is the unwrapped one plus
(E_w - 3 mu) on chamber 0's annulus area at x = pitch radius, about the shifted neutral axis:

    EI_w = 3 mu I + dE A_ann x_c^2 - (dE A_ann x_c)^2 / (3 mu A + dE A_ann),   dE = 4 mu,

14 % above 3 mu I on the ci section (the shear term is unchanged: the wrap takes no shear).

Tolerances, from measurement on the ci cantilever (g = 0.5 m/s^2, the 20-node element with
the wrap's hoop fibres): the FE tip deflection over this theory is 0.945 on the production
mesh (unwrapped, against 3 mu beam theory: 0.958); the theory leaves ~5 % (the solid tip
cap, the clamped base, the composite-beam idealisation), as the unwrapped beam leaves
~4 %. Asserted: 10 %. The ratio wrapped / unwrapped, in which the idealisation largely
cancels (0.890, theory 0.903), to 4 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from softnav.config import Config
from softnav.fem import kernels
from softnav.fem.model import Model, fibre_tensions
from softnav.fem.solve import solve_from_rest
from softnav.mesh.build import build_mesh

G_MS2 = 0.5


def _variant(cfg, **changes):
    d = cfg.model_dump()
    for path, v in changes.items():
        node = d
        keys = path.split("__")
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = v
    return Config.model_validate(d)


def _section(g):
    """Area and second moment (about a diameter) of the disc minus N bores, mm^2 and mm^4."""
    R, ri, rp, n = g.outer_radius_mm, g.chamber_inner_radius_mm, g.pitch_radius_mm, g.n_chambers
    area = math.pi * R**2 - n * math.pi * ri**2
    inertia = math.pi * R**4 / 4 - n * math.pi * ri**4 / 4 - math.pi * ri**2 * n * rp**2 / 2
    return area, inertia


def theory(g, m, wrapped):
    """Tip deflection (mm) of the horizontal cantilever, unwrapped or wrapped (docstring)."""
    area, inertia = _section(g)
    mu, L = m.shear_modulus_mpa, g.length_mm
    EI = 3 * mu * inertia
    if wrapped:
        A, B, xc = g.chamber_inner_radius_mm, g.chamber_outer_radius_mm, g.pitch_radius_mm
        dE = mu * (3 + B**2 / A**2) - 3 * mu
        a_ann = math.pi * (B**2 - A**2)
        EI += dE * a_ann * xc**2 - (dE * a_ann * xc) ** 2 / (3 * mu * area + dE * a_ann)
    q = m.density_kg_m3 * 1e-9 * G_MS2 * area  # N/mm
    return q * L**4 / (8 * EI) + q * L**2 / (2 * 0.9 * mu * area)


def _tip_deflection(cfg):
    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    res = solve_from_rest(model, [0.0, 0.0, 0.0])
    assert res.converged
    X = model.mesh.points[model.mesh.tip_nodes].mean(0)
    return res.pose.position_mm[0] - X[0], model


def test_wrapped_cantilever_on_production_mesh_matches_composite_beam(ci_config):
    on = _variant(ci_config, solver__gravity_direction=(1.0, 0.0, 0.0), solver__gravity_m_s2=G_MS2)
    off = _variant(on, robot__wrapping__fibre_modulus_mpa=1e-3)
    g, m = on.robot.geometry, on.robot.material
    d_on, model = _tip_deflection(on)
    d_off, _ = _tip_deflection(off)
    t_on, t_off = theory(g, m, True), theory(g, m, False)
    assert t_on < 0.03 * g.length_mm  # small-deflection regime
    assert d_on == pytest.approx(t_on, rel=0.10)
    assert d_on / d_off == pytest.approx(t_on / t_off, rel=0.04)
    # the theory's premise: chamber 0 (compressed side) holds a taut wrap along its length,
    # chambers 1 and 2 (stretched side) are slack but near the clamped base
    N = fibre_tensions(model)
    ch = np.repeat(model.mesh.wrap_chamber, len(kernels.WRAP_FACE.weights))
    assert N.min() >= 0.0
    assert (N[ch == 0] > 0).mean() > 0.9
    assert (N[ch != 0] > 0).mean() < 0.5
