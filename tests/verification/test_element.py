"""The quadratic mesh's geometry (softnav/mesh/build.py): midside nodes on the true arcs.

The chamber bores, the wrap circle and the skin are circles; the 20-node cells place their
midside nodes on them, so the section is the exact one to the quadratic interpolation
error of a 45 deg arc (~1e-4) instead of the polygon's (8-gon bore: -10 % pressurised area).
References: pi r^2 and the exact volume, independent of the mesh.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from softnav.fem import kernels
from softnav.mesh.build import build_mesh, exact_volume, hex_volumes


@pytest.fixture(scope="module")
def ci_mesh(ci_config):
    return build_mesh(ci_config.robot)


def test_pressurised_area_is_the_bore_circle(ci_mesh, ci_config):
    """8 segments per bore: the cap's unit-pressure load (the pressurised area of the
    chamber section) and the enclosed chamber volume per unit length are pi ri^2 to 1e-3
    (the 8-gon of the trilinear mesh gave 11.31 against 12.57 mm^2)."""
    g = ci_config.robot.geometry
    assert ci_config.robot.divisions.chamber_segments == 8
    ri, zc = g.chamber_inner_radius_mm, g.length_mm - g.tip_cap_mm
    exact = math.pi * ri**2
    na = ci_config.robot.divisions.axial_layers
    for faces in ci_mesh.pressure_faces:
        x = ci_mesh.points[faces]
        cap = np.isclose(x[:, :, 2], zc).all(axis=1)
        assert cap.sum() > 0 and (~cap).sum() == na * 8
        f, _ = kernels.follower_pressure(x[cap], tangent=False)
        area = f.reshape(-1, 3)[:, 2].sum()  # the load -n da on the cap per unit pressure, +z
        assert area == pytest.approx(exact, rel=1e-3)
        assert kernels.chamber_volume(x) / zc == pytest.approx(exact, rel=1e-3)
        # the wall's lateral load per unit pressure closes (a closed bore): no net x, y force
        fl, _ = kernels.follower_pressure(x[~cap], tangent=False)
        assert np.abs(fl.reshape(-1, 3).sum(0)).max() < 1e-9 * exact


def test_section_and_volume_are_exact(ci_mesh, ci_config):
    """The body's volume (skin circle, bores, cap) to 2e-4 of the exact geometry (the
    polygon mesh was -3.9 %); every midside node of the bores, wrap circle and skin lies on
    its circle."""
    g = ci_config.robot.geometry
    vol = hex_volumes(ci_mesh.points, ci_mesh.hexes).sum()
    assert vol == pytest.approx(exact_volume(ci_config.robot), rel=2e-4)
    P = ci_mesh.points
    # skin: a midside node on the straight chord of a 30 deg edge would sit at R cos(15 deg)
    r = np.hypot(P[:, 0], P[:, 1])
    outer = r > 0.95 * g.outer_radius_mm
    np.testing.assert_allclose(r[outer], g.outer_radius_mm, rtol=1e-12)
    base = outer & (P[:, 2] == 0.0)
    assert base.sum() == 2 * g.n_chambers * 4 * (ci_config.robot.divisions.chamber_segments // 8)
    zc = g.length_mm - g.tip_cap_mm
    for k in range(g.n_chambers):
        a = 2 * math.pi * k / g.n_chambers
        c = g.pitch_radius_mm * np.array([math.cos(a), math.sin(a)])
        faces = ci_mesh.pressure_faces[k]
        lateral = faces[~np.isclose(P[faces][:, :, 2], zc).all(axis=1)]
        rb = np.linalg.norm(P[np.unique(lateral), :2] - c, axis=1)
        np.testing.assert_allclose(rb, g.chamber_inner_radius_mm, rtol=1e-12)
        # and the wrap's nodes on the chamber's outer circle
        wrap = np.unique(ci_mesh.wrap_faces[ci_mesh.wrap_chamber == k])
        rw = np.linalg.norm(P[wrap, :2] - c, axis=1)
        np.testing.assert_allclose(rw, g.chamber_outer_radius_mm, rtol=1e-12)
