r"""A force on the tip face (softnav.fem.loads.TipLoad) and the exact tip compliance.

1. The square cantilever of test_contact.py under a small tip force: its tip compliance
   (Newton.sensitivity's dpos_df) against Timoshenko, c = L^3 / (3 E I) + L / (kappa G A);
   measured 0.963 of it on this 2 x 2 x 10 mesh of 20-node cells (linear hexahedra: 0.944 on
   2 x 2 x 20): asserted 8 %. The tip rotation per force against Euler-Bernoulli
   L^2 / (2 E I) (measured 0.975) and the axial compliance against L / (E A) (measured
   1.013: the clamp's and the tip's end effects on a 10:1 beam): asserted 8 %.
2. ``softnav solve --tip-force`` on the ci robot: the tip moves along the force, and the
   compliance at a loaded, pressurised state predicts the tip's response to a further
   2 mN to 3 % (the done-when of the loads' issue), against two full solves.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from softnav.cli import app
from softnav.fem.loads import TipLoad, outer_surface, tip_weights
from softnav.fem.solve import Newton

sys.path.insert(0, str(Path(__file__).parent))
from test_contact import A_MM, BULK, L_MM, MU, beam_model, timoshenko_compliance

ROOT = Path(__file__).resolve().parents[2]
CI = ROOT / "configs" / "ci.yaml"


def test_tip_weights_share_the_tip_face_by_area():
    model = beam_model()
    w = tip_weights(model.mesh)
    assert w.sum() == pytest.approx(1.0)
    # 2 x 2 faces of 1 mm^2 on the tip, each shared by its 8 nodes: a node on x = 1 (the
    # faces' common edge) lies in two faces' x ranges, any other in one; likewise in y
    x = model.mesh.points[model.mesh.tip_nodes]
    faces_holding = np.where(x[:, 0] == 1.0, 2, 1) * np.where(x[:, 1] == 1.0, 2, 1)
    assert np.allclose(w, faces_holding / 8 / A_MM**2)
    nodes, area = outer_surface(model.mesh)
    # four sides and the tip face, less the clamped base nodes' share: 3 of the 8 nodes of
    # each of the first layer's side faces (2 mm high)
    h = L_MM / 10
    assert area.sum() == pytest.approx(4 * A_MM * L_MM + A_MM**2 - 4 * A_MM * h * 3 / 8)
    assert not np.isin(model.mesh.base_nodes, nodes).any()


def test_beam_tip_compliance_matches_timoshenko():
    model = beam_model()
    model.terms.append(TipLoad(model, [1e-4, 0.0, 0.0]))
    res = Newton(model).solve(np.zeros(0), with_sensitivity=True)
    assert res.converged
    C = res.dpos_df
    assert C[0, 0] == pytest.approx(timoshenko_compliance(), rel=0.08)
    assert C[1, 1] == pytest.approx(C[0, 0], rel=1e-3)  # the square section (at a state loaded along x)
    nu = (3 * BULK - 2 * MU) / (2 * (3 * BULK + MU))
    assert C[2, 2] == pytest.approx(L_MM / (2 * MU * (1 + nu) * A_MM**2), rel=0.08)
    # the tip's rotation per force: theta = L^2 / (2 E I) F (Euler-Bernoulli) along x
    E = 2 * MU * (1 + nu)
    assert res.daxis_df[0, 0] == pytest.approx(L_MM**2 / (2 * E * A_MM**4 / 12), rel=0.08)


def _solve(*args):
    res = CliRunner().invoke(app, ["solve", str(CI), "--json", *args])
    assert res.exit_code == 0, res.output
    return json.loads(res.output.strip().splitlines()[-1])


@pytest.mark.slow
def test_solve_tip_force_compliance_predicts_a_further_2_mN():
    p = "30,10,0"
    base = _solve("--pressure", p, "--tip-force", "0,0.02,0")
    free = _solve("--pressure", p)
    moved = np.array(base["tip_position_mm"]) - np.array(free["tip_position_mm"])
    assert moved[1] > 0.5  # 20 mN along +y moves the tip by about a millimetre along +y
    C = np.array(base["dpos_df_mm_per_n"])
    D = np.array(base["daxis_df_per_n"])
    assert C.shape == D.shape == (3, 3)
    for df in ([0.002, 0.0, 0.0], [0.0, 0.002, 0.0]):
        f = np.array([0.0, 0.02, 0.0]) + df
        further = _solve("--pressure", p, "--tip-force", ",".join(map(str, f)))
        dx = np.array(further["tip_position_mm"]) - np.array(base["tip_position_mm"])
        dn = np.array(further["tip_axis"]) - np.array(base["tip_axis"])
        assert np.linalg.norm(C @ df - dx) <= 0.03 * np.linalg.norm(dx)
        assert np.linalg.norm(D @ df - dn) <= 0.03 * np.linalg.norm(dn)


def test_solve_tip_force_is_checked():
    for bad in ("1,2", "a,b,c", "0,0,nan"):
        res = CliRunner().invoke(app, ["solve", str(CI), "--pressure", "0,0,0", "--tip-force", bad])
        assert res.exit_code == 2
        assert "--tip-force" in res.output


def test_surface_weights_serve_a_quadratic_hexahedron():
    """One 20-node hexahedron (VTK order: corners, then the mid-edge nodes) of a 2 x 3 x 4 mm
    box: six boundary faces of 8 nodes each, the box's area shared over all 20 nodes."""
    from softnav.fem.loads import boundary_faces, nodal_areas

    c = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    X = np.vstack([c, [(c[a] + c[b]) / 2 for a, b in edges]]) * [2.0, 3.0, 4.0]
    faces = boundary_faces(np.arange(20)[None])
    assert faces.shape == (6, 8)
    for f in faces:  # every face's mid-edge nodes lie on its own edges
        corners = set(map(tuple, X[f[:4]]))
        mids = {tuple((np.array(a) + np.array(b)) / 2) for a in corners for b in corners}
        assert all(tuple(m) in mids for m in X[f[4:]])
    area = nodal_areas(X, faces)
    assert area.sum() == pytest.approx(2 * (2 * 3 + 3 * 4 + 2 * 4))
    assert np.all(area > 0)
