"""The table's interpolant (softnav.lookup.interp.PoseMap) on sweep layouts of analytic
maps: the constant-curvature robot (order of the Hermite and bilinear tables, sensitivities
against its derivatives) and a cubic polynomial map (reproduced exactly on the faces)."""

from __future__ import annotations

import numpy as np
import pytest

from softnav.geometry.frames import paper_grid_pressures, pcc_pose_from_pressure, pcc_sweep
from softnav.lookup.interp import PoseMap

U_MAX = 55.0


def _pcc_samples(n):
    u = paper_grid_pressures(n, U_MAX)
    pos, axis, dpos, daxis = pcc_sweep(u)
    return {"pressure_kpa": u, "tip_position_mm": pos, "tip_axis": axis, "dpos_du": dpos, "daxis_du": daxis}


def _face_points(count, seed):
    rng = np.random.default_rng(seed)
    u = np.zeros((count, 3))
    for row in u:
        k = rng.integers(3)
        row[k], row[(k + 1) % 3] = rng.uniform(0.0, U_MAX, 2)
    return u


def _angle_deg(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def _errors(n, u, method):
    table = PoseMap(_pcc_samples(n), method=method)
    pred = [table.evaluate(x) for x in u]
    pos, axis = pcc_pose_from_pressure(u)
    _, _, dpos, _ = pcc_sweep(u)
    e_pos = np.linalg.norm(np.array([p.position_mm for p in pred]) - pos, axis=1).max()
    e_axis = _angle_deg(np.array([p.axis for p in pred]), axis).max()
    e_sens = np.abs(np.array([p.dpos_du for p in pred]) - dpos).max()
    return e_pos, e_axis, e_sens


@pytest.mark.parametrize(("method", "order"), [("hermite", 4.0), ("linear", 2.0)])
def test_order_on_the_constant_curvature_robot(method, order):
    u = _face_points(60, 0)
    ns = [17, 33, 65]  # max errors (Hermite): 5.5e-5, 2.3e-6, 2.2e-7 mm
    hs = [U_MAX / (n - 1) for n in ns]
    e = np.array([_errors(n, u, method) for n in ns])
    for col in (0, 1):  # position and axis
        rate = np.polyfit(np.log(hs), np.log(e[:, col]), 1)[0]
        assert rate == pytest.approx(order, abs=0.5)
    if method == "hermite":
        assert np.polyfit(np.log(hs), np.log(e[:, 2]), 1)[0] > 2.6  # sensitivities: O(h^3)
        assert e[0, 0] < 0.01 * _errors(17, u, "linear")[0]  # the same samples, 100x closer


def _cubic_map():
    """A pose map whose position and (unnormalised) axis are cubic polynomials of u."""
    rng = np.random.default_rng(5)
    A, B, C = rng.normal(size=(6, 3)), rng.normal(size=(6, 3, 3)), rng.normal(size=(6, 3, 3, 3))
    s = 1.0 / U_MAX

    def f(u):
        x = u * s
        out = A @ x + np.einsum("kij,i,j->k", B, x, x) + np.einsum("kijl,i,j,l->k", C, x, x, x)
        return out + np.array([0, 0, 0, 0, 0, 6.0])

    def grad(u):
        x = u * s
        g = A + np.einsum("kij,j->ki", B + B.transpose(0, 2, 1), x)
        g = g + np.einsum("kijl,j,l->ki", C + C.transpose(0, 2, 1, 3) + C.transpose(0, 3, 2, 1), x, x)
        return g * s

    return f, grad


def test_exact_on_a_cubic_map_on_the_faces():
    f, grad = _cubic_map()
    u = paper_grid_pressures(4, U_MAX)  # coarse on purpose: 18.3 kPa steps
    F, G = np.array([f(x) for x in u]), np.array([grad(x) for x in u])
    table = PoseMap({"pressure_kpa": u, "tip_position_mm": F[:, :3], "tip_axis": F[:, 3:],
                     "dpos_du": G[:, :3], "daxis_du": G[:, 3:]})  # fmt: skip
    for x in _face_points(40, 1):
        out, v, dv = table.evaluate(x), f(x), grad(x)
        n = v[3:] / np.linalg.norm(v[3:])
        np.testing.assert_allclose(out.position_mm, v[:3], atol=1e-10)
        np.testing.assert_allclose(out.dpos_du, dv[:3], atol=1e-11)  # every column, the off-face one too
        np.testing.assert_allclose(out.axis, n, atol=1e-11)
        np.testing.assert_allclose(out.daxis_du, (dv[3:] - np.outer(n, n @ dv[3:])) / np.linalg.norm(v[3:]), atol=1e-11)


def test_linear_is_not_exact_on_the_cubic_map():
    f, grad = _cubic_map()
    u = paper_grid_pressures(4, U_MAX)
    F, G = np.array([f(x) for x in u]), np.array([grad(x) for x in u])
    table = PoseMap({"pressure_kpa": u, "tip_position_mm": F[:, :3], "tip_axis": F[:, 3:],
                     "dpos_du": G[:, :3], "daxis_du": G[:, 3:]}, method="linear")  # fmt: skip
    x = np.array([10.0, 30.0, 0.0])
    assert np.abs(table.evaluate(x).position_mm - f(x)[:3]).max() > 1e-3


def test_sensitivities_are_the_interpolants_derivatives():
    table = PoseMap(_pcc_samples(7))
    u, h = np.array([12.0, 31.0, 4.0]), 1e-5
    out = table.evaluate(u)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (table.evaluate(u + e).position_mm - table.evaluate(u - e).position_mm) / (2 * h)
        np.testing.assert_allclose(out.dpos_du[:, k], fd, atol=1e-6)


def test_incomplete_grid_falls_back_to_rbf():
    s = _pcc_samples(7)
    s["converged"] = np.ones(len(s["pressure_kpa"]), bool)
    s["converged"][10] = False  # a failed point inside sector 0's face
    table = PoseMap(s)
    assert table.info["face_methods"] == ["hermite", "rbf"]
    with pytest.raises(ValueError, match="method must be one of"):
        PoseMap(s, method="cubic")
