"""The kernels written here against felupe's own implementations (a second implementation):
the fibre kernel on two-node trusses (its simplest case) against felupe.TrussBody, the
follower pressure against felupe.SolidBodyPressure."""

from __future__ import annotations

import felupe as fem
import numpy as np
import scipy.sparse as sp

from softnav.fem import kernels
from softnav.fem.model import _dofs


def _assemble(dofs, values, n):
    k = dofs.shape[1]
    rows = np.repeat(dofs, k, axis=1).ravel()
    cols = np.tile(dofs, (1, k)).ravel()
    return sp.csr_matrix((values.ravel(), (rows, cols)), shape=(n, n)).toarray()


def test_fibre_kernel_on_trusses_matches_felupe_trussbody():
    """In tension (felupe's LinearElastic1D truss also carries compression, ours goes slack:
    tests/verification/test_fibres.py), with the sharp slack law (eps = 0), which is exactly
    the linear law for a stretched truss."""
    rng = np.random.default_rng(3)
    X = rng.normal(size=(6, 3)) * 5.0
    lines = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [0, 5]])
    EA = rng.uniform(1.0, 3.0, len(lines)) * 100.0
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    u = 1.25 * X @ R.T - X + rng.normal(size=X.shape) * 0.05  # large stretches and rotations
    dx, dX = np.diff((X + u)[lines], axis=1)[:, 0], np.diff(X[lines], axis=1)[:, 0]
    assert (np.linalg.norm(dx, axis=1) > 1.1 * np.linalg.norm(dX, axis=1)).all()  # all taut

    mesh = fem.Mesh(X.copy(), lines, "line")
    region = fem.RegionTruss(mesh)
    field = fem.FieldContainer([fem.Field(region, dim=3)])
    field[0].values[:] = u
    E = 50.0
    truss = fem.TrussBody(fem.LinearElastic1D(E=E), field, area=EA / E)
    r_ref = np.asarray(truss.assemble.vector(field).toarray()).ravel()
    K_ref = truss.assemble.matrix().toarray()

    x = X + u
    L = np.linalg.norm(dX, axis=1)
    B = np.c_[-1.0 / L, 1.0 / L]  # a truss as a fibre point: t = (x_b - x_a) / L, V = A L
    r_e, K_e = kernels.fibre_force_stiffness(x[lines], B, EA * L, eps=0.0)
    d = _dofs(lines)
    r = np.bincount(d.ravel(), r_e.ravel(), minlength=X.size)
    K = _assemble(d, K_e, X.size)
    np.testing.assert_allclose(r, r_ref, rtol=1e-10, atol=1e-10 * np.abs(r_ref).max())
    np.testing.assert_allclose(K, K_ref, rtol=1e-10, atol=1e-10 * np.abs(K_ref).max())


def test_follower_pressure_matches_felupe_solidbodypressure():
    """One distorted, deformed 20-node hexahedron; unit pressure on its x = 1 face (an
    8-node quad, 3 x 3 Gauss points: felupe's RegionQuadraticHexahedronBoundary)."""
    from softnav.fem.solid import HEX20

    rng = np.random.default_rng(8)
    X = (HEX20.nodes + 1.0) * 0.5
    X[:, 1:] += rng.normal(size=(20, 2)) * 0.04  # curved edges, the face stays at x = 1
    mesh = fem.Mesh(X.copy(), np.arange(20)[None], "hexahedron20")
    u = rng.normal(size=X.shape) * 0.1
    on = np.isclose(X[:, 0], 1.0)

    boundary = fem.RegionQuadraticHexahedronBoundary(mesh, mask=on)
    field = fem.FieldContainer([fem.Field(boundary, dim=3)])
    field[0].values[:] = u
    pressure = fem.SolidBodyPressure(field, pressure=1.0)
    # felupe's vector of a pressure item is the nodal load of -p n da itself (as ours)
    f_ref = np.asarray(pressure.assemble.vector(field).toarray()).ravel()
    K_ref = pressure.assemble.matrix().toarray()

    # our kernel wants the face as a quad8 (corners counter-clockwise about the outward
    # normal +x, then the midsides of edges 0-1, 1-2, 2-3, 3-0): the hex's face 1-2-6-5
    order = np.array([1, 2, 6, 5, 9, 18, 13, 17])
    assert on[order].all() and on.sum() == 8
    x = X + u
    f_e, K_e = kernels.follower_pressure(x[order][None])
    d = _dofs(order[None])
    f = np.bincount(d.ravel(), f_e.ravel(), minlength=X.size)
    K = _assemble(d, K_e, X.size)
    scale = np.abs(f_ref).max()
    np.testing.assert_allclose(f, f_ref, atol=1e-12 * scale)
    np.testing.assert_allclose(K, K_ref, atol=1e-12 * np.abs(K_ref).max())
    # the undeformed face's load is its area vector: |sum f| = area, along -x
    f0, _ = kernels.follower_pressure(X[order][None], tangent=False)
    area = np.abs(f0.reshape(8, 3).sum(0))
    assert area[0] > 0.9 and np.abs(area[1:]).max() < 1e-12
