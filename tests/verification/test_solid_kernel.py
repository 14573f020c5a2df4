"""softnav's mean-dilatation 20-node hexahedron (Neo-Hooke) against independent references.

* the numpy reference kernel against finite differences of its own energy and residual
  (residual = gradient, tangent = Hessian of the reduced potential);
* the compiled (numba) kernels against the numpy reference;
* the assembled solid against felupe's SolidBodyNearlyIncompressible at the same state
  (a second implementation of the same element);
* whole-robot equilibria and sensitivities against the felupe-assembled model.
"""

from __future__ import annotations

import felupe as fem
import numpy as np
import pytest
import scipy.sparse as sp

from softnav.fem import solid
from softnav.fem.felupe_model import FelupeModel
from softnav.fem.model import Model, _dofs
from softnav.fem.solve import solve_from_rest
from softnav.mesh.build import build_mesh

MU, BULK = 0.038, 19.0  # the robots' silicone (configs/ci.yaml, configs/paper.yaml)


@pytest.fixture(scope="module")
def mesh(ci_config):
    m = ci_config.robot.material
    assert (m.shear_modulus_mpa, m.bulk_modulus_mpa) == (MU, BULK)
    return build_mesh(ci_config.robot)


def _state(mesh, scale=0.05, seed=0):
    """A smooth bend plus noise: finite strains, no inverted cell."""
    X = mesh.points
    rng = np.random.default_rng(seed)
    z = X[:, 2] / X[:, 2].max()
    u = np.stack([8.0 * z**2, -3.0 * z**2, 1.5 * z], axis=1) + rng.normal(size=X.shape) * scale
    return u


def test_reference_kernel_is_gradient_and_hessian_of_its_energy(mesh):
    conn = mesh.hexes[:12]
    dN, dV = solid.element_gradients(mesh.points[conn])
    u = _state(mesh)[conn]
    r, K, _ = solid.mixed_hyperelastic(dN, dV, u, MU, BULK)
    rng = np.random.default_rng(1)
    d = rng.normal(size=u.shape) * 1e-6
    rp, _, Ep = solid.mixed_hyperelastic(dN, dV, u + d, MU, BULK)
    rm, _, Em = solid.mixed_hyperelastic(dN, dV, u - d, MU, BULK)
    dE = (Ep - Em) / 2
    assert abs(dE - np.sum(r * d.reshape(len(conn), 60))) < 1e-7 * abs(dE)
    Kd = np.einsum("eij,ej->ei", K, d.reshape(len(conn), 60))
    assert np.abs((rp - rm) / 2 - Kd).max() < 1e-6 * np.abs(Kd).max()
    assert np.abs(K - K.transpose(0, 2, 1)).max() < 1e-10 * np.abs(K).max()


def test_rest_state_is_stress_free_and_rigid_rotation_too(mesh):
    conn = mesh.hexes
    dN, dV = solid.element_gradients(mesh.points[conn])
    X = mesh.points[conn]
    th = 0.7
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    for u in (np.zeros_like(X), X @ R.T - X):
        r, _, E = solid.mixed_hyperelastic(dN, dV, u, MU, BULK, tangent=False)
        assert np.abs(r).max() < 1e-12 and abs(E) < 1e-10


def test_compiled_kernels_equal_the_reference(mesh, ci_config):
    """A sample of 46 cells of every part (the numpy reference is slow): residual, tangent,
    volume moments and their gradients of the compiled kernel against the reference."""
    m = Model.build(mesh, ci_config.robot, ci_config.solver)
    u = _state(mesh)
    rng = np.random.default_rng(2)
    ids = np.arange(0, len(m.conn), 12)
    conn, dN, dV, pos = m.conn[ids], m.dNdX[ids], m.dV[ids], m._pos_hex[ids]
    Np, M0, Minv = (b[ids] for b in m.basis)  # the model's P1 pressure field: 4 modes per cell
    basis = (Np, M0, Minv)
    assert M0.shape == (len(ids), 4)
    p_geo = rng.normal(size=M0.shape) * 0.01  # any pressure coefficients in the geometric term
    r, data = np.zeros(m.ndof), np.zeros(m._nnz)
    v, g = np.zeros(M0.shape), np.zeros((*M0.shape, 60))
    solid.assemble_residual_tangent(conn, dN, dV, u, MU, BULK, p_geo, pos, r, data, v, g, basis)
    re, Ke, _ = solid.mixed_hyperelastic(dN, dV, u[conn], MU, BULK, p_geo=p_geo, basis=basis)
    hd = _dofs(conn)
    r_ref = np.bincount(hd.ravel(), re.ravel(), minlength=m.ndof)
    d_ref = np.bincount(pos.ravel(), Ke.ravel(), minlength=m._nnz)
    assert np.abs(r - r_ref).max() < 1e-12 * np.abs(r_ref).max()
    assert np.abs(data - d_ref).max() < 1e-12 * np.abs(d_ref).max()
    r2 = np.zeros(m.ndof)
    solid.assemble_residual(conn, dN, dV, u, MU, BULK, r2, v, g, basis)
    assert np.abs(r2 - r_ref).max() < 1e-12 * np.abs(r_ref).max()
    # volume moments and their gradients: v = int Np J dV, g = dv/du
    d = rng.normal(size=u.shape) * 1e-6
    vp, vm = np.zeros_like(v), np.zeros_like(v)
    solid.assemble_residual(conn, dN, dV, u + d, MU, BULK, np.zeros(m.ndof), vp, np.zeros_like(g), basis)
    solid.assemble_residual(conn, dN, dV, u - d, MU, BULK, np.zeros(m.ndof), vm, np.zeros_like(g), basis)
    dv = np.einsum("hmk,hk->hm", g, d[conn].reshape(len(conn), 60))
    assert np.abs((vp - vm) / 2 - dv).max() < 1e-6 * np.abs(dv).max()


def test_solid_equals_felupe_nearly_incompressible(mesh, ci_config):
    """Same state, felupe's dual fields consistent (J_bar = v/V, p = K (J_bar - 1)): the
    assembled residual and tangent of both implementations of the P0 element agree (the
    model's P1 field reduces to it with one mode; felupe's dual field is constant)."""
    u = _state(mesh)
    fm = fem.Mesh(mesh.points.copy(), mesh.hexes.copy(), "hexahedron20")
    field = fem.FieldContainer([fem.Field(fem.RegionQuadraticHexahedron(fm), dim=3)])
    field[0].values[:] = u
    body = fem.SolidBodyNearlyIncompressible(fem.NeoHooke(mu=MU), field, bulk=BULK)  # state from u
    r_ref = np.asarray(body.assemble.vector(field).toarray()).ravel()
    K_ref = body.assemble.matrix().tocsr()

    m = Model.build(mesh, ci_config.robot, ci_config.solver)
    r, data = np.zeros(m.ndof), np.zeros(m._nnz)
    v, g = np.zeros(len(m.conn)), np.zeros((len(m.conn), 60))
    solid.assemble_residual(m.conn, m.dNdX, m.dV, u, MU, BULK, r, v, g)
    p = BULK * (v / m.Vcell - 1.0)
    assert np.abs(p - body.results.state.p).max() < 1e-12 * max(np.abs(p).max(), 1e-30)
    solid.assemble_residual_tangent(m.conn, m.dNdX, m.dV, u, MU, BULK, p, m._pos_hex, r * 0, data, v, g)
    K = sp.csr_matrix((data, m._indices, m._indptr), shape=K_ref.shape)
    assert np.abs(r - r_ref).max() < 1e-10 * np.abs(r_ref).max()
    assert abs(K - K_ref).max() < 1e-10 * abs(K_ref).max()


def test_robot_tangent_is_symmetric_and_consistent(mesh, ci_config):
    m = Model.build(mesh, ci_config.robot, ci_config.solver)
    assert m.symmetric  # chamber walls end on the clamped base
    m.set_displacement(_state(mesh, scale=0.01))
    pm = np.array([0.03, 0.01, 0.0])
    _r0, K, _ = m.residual(pm, 1.0)
    A = K[m.active][:, m.active]
    assert abs(A - A.T).max() < 1e-10 * abs(A).max()
    rng = np.random.default_rng(4)
    d = rng.normal(size=m.ndof) * 1e-6
    d[m._fixed] = 0.0
    u0 = m.u.copy()
    m.u[:] = u0 + d.reshape(-1, 3)
    rp = m.residual(pm, 1.0, tangent=False)[0]
    m.u[:] = u0 - d.reshape(-1, 3)
    rm = m.residual(pm, 1.0, tangent=False)[0]
    assert np.abs((rp - rm) / 2 - K @ d).max() < 1e-6 * np.abs(K @ d).max()


@pytest.mark.slow
def test_robot_equilibrium_equals_felupe_model(mesh, ci_config):
    """Whole robot (the wrap, follower pressure, gravity), from rest: tip pose and exact
    sensitivities of the P0 model agree with the felupe-assembled model (felupe's
    SolidBodyNearlyIncompressible on RegionQuadraticHexahedron)."""
    out = []
    for build in (lambda *a: Model.build(*a, pressure_degree=0), FelupeModel.build):
        model = build(mesh, ci_config.robot, ci_config.solver)
        res = solve_from_rest(model, [30.0, 10.0, 0.0], with_sensitivity=True)
        assert res.converged
        out.append(res)
    a, b = out
    assert np.abs(a.pose.position_mm - b.pose.position_mm).max() < 1e-4
    assert np.abs(a.pose.axis - b.pose.axis).max() < 1e-6
    assert np.abs(a.dpos_du - b.dpos_du).max() < 1e-4 * np.abs(b.dpos_du).max()


def test_compiled_fibres_and_pressure_equal_numpy_kernels(mesh, ci_config):
    """The model's compiled wrap-fibre / follower-pressure assembly against the numpy
    kernels (the ones verified against felupe's TrussBody and SolidBodyPressure)."""
    from softnav.fem import compiled, kernels

    m = Model.build(mesh, ci_config.robot, ci_config.solver)
    u = _state(mesh)
    x = mesh.points + u
    r, data = np.zeros(m.ndof), np.zeros(m._nnz)
    compiled.assemble_fibres(x, m.fibre_conn, m.fibre_B, m.fibre_EV, m._pos_fibre, r, data, True)
    rt, Kt = kernels.fibre_force_stiffness(x[m.fibre_conn], m.fibre_B, m.fibre_EV)
    assert 0 < (np.abs(rt).max(axis=1) > 0).sum() < len(rt)  # taut and slack fibres both
    r_ref = np.bincount(_dofs(m.fibre_conn).ravel(), rt.ravel(), minlength=m.ndof)
    d_ref = np.bincount(m._pos_fibre.ravel(), Kt.ravel(), minlength=m._nnz)
    assert np.abs(r - r_ref).max() < 1e-12 * np.abs(r_ref).max()
    assert np.abs(data - d_ref).max() < 1e-12 * np.abs(d_ref).max()
    for k, (faces, pos) in enumerate(zip(m._faces, m._pos_faces)):
        f, data = np.zeros(m.ndof), np.zeros(m._nnz)
        compiled.assemble_pressure(u, mesh.points, faces, 0.02, pos, f, data)
        fe, Ke = kernels.follower_pressure(x[faces])
        f_ref = np.bincount(m.face_dofs[k].ravel(), fe.ravel(), minlength=m.ndof)
        d_ref = -0.02 * np.bincount(pos.ravel(), Ke.ravel(), minlength=m._nnz)
        assert np.abs(f - f_ref).max() < 1e-12 * np.abs(f_ref).max()
        assert np.abs(data - d_ref).max() < 1e-12 * np.abs(d_ref).max()
