"""The strain wrap on the robot (ci config): the wrap faces and their fibre points against
the hand formula of the helical winding's hoop stiffness, the mirror symmetry of
single-chamber bending, and the sign and tension-only state of the fibres in the inflated
robot."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softnav.fem import compiled, kernels
from softnav.fem.model import Model, fibre_tensions
from softnav.fem.solve import solve_from_rest
from softnav.mesh.build import build_mesh


@pytest.fixture(scope="module")
def ci_mesh(ci_config):
    return build_mesh(ci_config.robot)


@pytest.fixture(scope="module")
def ci_model(ci_mesh, ci_config):
    return Model.build(ci_mesh, ci_config.robot, ci_config.solver)


def _centre(g, k):
    ang = 2 * math.pi * k / g.n_chambers
    return g.pitch_radius_mm * np.array([math.cos(ang), math.sin(ang)])


def test_wrap_covers_each_chamber_with_the_windings_hoop_stiffness(ci_mesh, ci_model, ci_config):
    """The wrap of chamber k: ``chamber_segments x axial_layers`` 8-node faces on its outer
    circle (every node at r_o from its centre) from the clamped base to the cap; their
    fibre points hold the thread's volume, A_f / p x 2 pi r_o x the wrapped length (to the
    quadratic arc's error), and point along the hoop (horizontal, tangent to the circle)."""
    g, d, w = ci_config.robot.geometry, ci_config.robot.divisions, ci_config.robot.wrapping
    P = ci_mesh.points
    zc = g.length_mm - g.tip_cap_mm
    a_f = math.pi * w.fibre_diameter_mm**2 / 4
    q = len(kernels.WRAP_FACE.weights)
    for k in range(g.n_chambers):
        c = _centre(g, k)
        mine = ci_mesh.wrap_chamber == k
        faces = ci_mesh.wrap_faces[mine]
        assert len(faces) == d.chamber_segments * d.axial_layers
        np.testing.assert_allclose(
            np.linalg.norm(P[faces][..., :2] - c, axis=-1), g.chamber_outer_radius_mm, rtol=1e-12
        )
        assert P[faces][..., 2].min() == 0.0 and P[faces][..., 2].max() == pytest.approx(zc, rel=1e-12)
        np.testing.assert_allclose(ci_mesh.wrap_density_mm[mine], a_f / w.wrap_pitch_mm, rtol=1e-12)
        pts = np.repeat(mine, q)
        V = ci_model.fibre_V[pts]
        assert V.sum() == pytest.approx(a_f / w.wrap_pitch_mm * 2 * math.pi * g.chamber_outer_radius_mm * zc, rel=2e-3)
        conn, B = ci_model.fibre_conn[pts], ci_model.fibre_B[pts]
        a = np.einsum("pa,pai->pi", B, P[conn])  # the reference fibre directions
        N = np.tile(kernels.WRAP_FACE.shape(kernels.WRAP_FACE.points)[0], (len(faces), 1))
        xq = np.einsum("pa,pai->pi", N, P[conn])  # the points' reference positions
        radial = xq[:, :2] - c
        radial /= np.linalg.norm(radial, axis=1)[:, None]
        np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, rtol=1e-12)
        np.testing.assert_allclose(a[:, 2], 0.0, atol=1e-12)
        # tangent to the circle up to the quadratic arc's normal error (0.65 deg on 45 deg faces)
        assert np.abs(np.einsum("pi,pi->p", a[:, :2], radial)).max() < 0.015


def _steer(res):
    return math.degrees(math.atan2(res.pose.axis[1], res.pose.axis[0]))


@pytest.mark.slow  # the fast lane's budget on the 20-node element
def test_single_chamber_bends_in_its_mirror_plane(ci_model):
    """The section is mirror-symmetric about the plane through the axis and chamber k's
    centre; so is the wrap (closed transverse rings), so chamber k alone must bend the
    robot exactly in that plane, away from the chamber: steering 180 deg + k 120 deg (the
    old climbing-chord helix gave 176.5 deg here at 30 kPa). Two chambers at equal
    pressure bend on the bisector of their single-chamber directions."""
    res = [solve_from_rest(ci_model, p) for p in ([40.0, 0, 0], [0, 40.0, 0], [40.0, 40.0, 0])]
    assert all(r.converged for r in res)
    assert abs(_steer(res[0]) % 360 - 180.0) < 1e-6
    assert abs(res[0].pose.position_mm[1]) < 1e-8  # tip stays in the x-z plane (mm)
    assert abs((_steer(res[1]) - (-60.0) + 180) % 360 - 180) < 1e-6
    bisector = (180.0 + 300.0) / 2 - 360.0  # of 180 and -60 deg
    assert abs((_steer(res[2]) - bisector + 180) % 360 - 180) < 1e-6
    assert res[0].pose.bending_deg > 10.0


def test_inflated_wrap_is_taut_and_pulls_the_wall_in(ci_model):
    """All chambers at 30 kPa: every fibre point is in tension (tension-only forces >= 0,
    and > 0 here) and the force the wrap exerts on each chamber's wall, summed over each
    layer of its faces, points towards the chamber's axis (it holds the wall against the
    pressure)."""
    res = solve_from_rest(ci_model, [30.0, 30.0, 30.0])
    assert res.converged
    N = fibre_tensions(ci_model)
    assert (N > 0).all()
    mesh, x = ci_model.mesh, ci_model.mesh.points + ci_model.u
    r = np.zeros(ci_model.ndof)  # the wrap's internal force; it acts on the nodes as -r
    compiled.assemble_fibres(
        x, ci_model.fibre_conn, ci_model.fibre_B, ci_model.fibre_EV, np.zeros((0, 1), np.int64), r, np.zeros(0), False
    )
    f = -r.reshape(-1, 3)
    g = ci_model.robot.geometry
    for k in range(g.n_chambers):
        c = _centre(g, k)
        for j in range(ci_model.robot.divisions.axial_layers):
            faces = mesh.wrap_faces[mesh.wrap_chamber == k]
            layer = faces[np.isclose(mesh.points[faces[:, 0], 2], np.unique(mesh.points[faces[:, 0], 2])[j])]
            nodes = np.unique(layer[:, [0, 1, 4]])  # the layer's bottom ring (clamped at j = 0)
            if j == 0:
                continue
            radial = x[nodes, :2] - c
            radial /= np.linalg.norm(radial, axis=1)[:, None]
            assert np.einsum("ij,ij->", f[nodes, :2], radial) < 0


def test_fibre_forces_never_compressive_and_slack_where_squeezed(ci_model):
    """One chamber inflated: the wrap of the squeezed, unpressurised chambers goes slack
    (zero force, not the compression linear trusses would carry: 41 of 408 on the paper
    robot with linear rings), the pressurised chamber's wrap is taut."""
    res = solve_from_rest(ci_model, [30.0, 0.0, 0.0])
    assert res.converged
    N = fibre_tensions(ci_model)
    assert N.min() >= 0.0
    ch = np.repeat(ci_model.mesh.wrap_chamber, len(kernels.WRAP_FACE.weights))
    assert (N[ch == 0] > 0).all()
    assert (N[ch != 0] == 0).sum() > 0
