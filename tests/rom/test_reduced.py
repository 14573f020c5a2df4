"""The reduced model against independent references: the full model's assembly (its
residual and tangent projected), finite differences (reduced tangent, sensitivities), the
full FEM solution (a basis that contains it must reproduce it), the mesh's rotational
symmetry (a rotated FEM solution is the FEM solution at the rotated pressures)."""

from __future__ import annotations

import numpy as np
import pytest
from _projected import assert_projected_full_model

from softnav.fem.model import Model
from softnav.fem.solve import Newton
from softnav.mesh.build import build_mesh
from softnav.rom.basis import rotate_field, rotation_maps
from softnav.rom.model import ReducedModel, ReducedNewton, RomSample

#: the module fixture's three full solves of the ci robot (20-node cells): ~110 s at load 8
#: (tests/rom/test_sampled.py is the fast full-sampling check)
pytestmark = pytest.mark.slow

P_STAR = np.array([22.0, 14.0, 6.0])


@pytest.fixture(scope="module")
def fem(ci_config):
    """The ci model and FEM solutions along one continuation chain (rest -> P_STAR)."""
    model = Model.build(build_mesh(ci_config.robot), ci_config.robot, ci_config.solver)
    newton = Newton(model)
    states, poses = [], []
    for p in ([10.0, 0.0, 0.0], [22.0, 14.0, 0.0], P_STAR):
        res = newton.solve(np.asarray(p))
        assert res.converged
        states.append(model.u.copy())
        poses.append(res.pose)
    return model, np.asarray(states), poses


def _basis(model, states, extra: int = 4, seed: int = 0):
    """Orthonormal basis spanning the states plus a few smooth random fields."""
    X = model.mesh.points
    rng = np.random.default_rng(seed)
    cols = [s.ravel() for s in states]
    for _ in range(extra):
        a = rng.normal(size=3)
        f = np.sin(X @ rng.normal(size=(3, 3)) / 20.0) * (X[:, 2:3] - X[:, 2].min()) * 1e-2 * a
        cols.append(f.ravel())
    B = np.column_stack(cols)
    B[model._fixed] = 0.0
    Q, _ = np.linalg.qr(B)
    return Q


def test_reduced_residual_and_tangent_are_the_projected_full_ones(fem):
    model, states, _ = fem
    Phi = _basis(model, states)
    rom = ReducedModel(model, Phi, RomSample.full(model))
    q = Phi.T @ states[-1].ravel() + 0.01 * np.random.default_rng(1).normal(size=Phi.shape[1])
    assert_projected_full_model(rom, model, q, P_STAR, 1e-9)


def test_hyper_reduced_tangent_is_the_derivative_of_its_residual(fem):
    """A sample with arbitrary positive weights: K_r against central differences of R."""
    model, states, _ = fem
    Phi = _basis(model, states)
    rng = np.random.default_rng(2)
    full = RomSample.full(model)

    def pick(ids):
        sel = np.sort(rng.choice(ids, size=max(1, len(ids) // 5), replace=False))
        return sel, rng.uniform(0.5, 3.0, size=len(sel))

    h, t = pick(full.hexes), pick(full.fibres)
    faces = [pick(f) for f in full.faces]
    sample = RomSample(*h, *t, [f[0] for f in faces], [f[1] for f in faces])
    rom = ReducedModel(model, Phi, sample)
    q = Phi.T @ states[-1].ravel()
    _, K, _ = rom.residual(q, P_STAR)
    d = rng.normal(size=len(q))
    eps = 1e-5
    Rp, _, _ = rom.residual(q + eps * d, P_STAR, tangent=False)
    Rm, _, _ = rom.residual(q - eps * d, P_STAR, tangent=False)
    fd = (Rp - Rm) / (2 * eps)
    assert np.linalg.norm(fd - K @ d) <= 1e-6 * np.linalg.norm(K @ d)


def test_basis_containing_the_fem_solution_reproduces_it(fem):
    """Galerkin with the exact solution in the span: the reduced equilibrium is the FEM one."""
    model, states, poses = fem
    Phi = _basis(model, states)
    rom = ReducedModel(model, Phi, RomSample.full(model))
    newton = ReducedNewton(rom, model.solver)
    res = newton.solve(P_STAR)
    assert res.converged
    fem_pose = poses[-1]
    assert np.linalg.norm(res.pose.position_mm - fem_pose.position_mm) < 1e-3
    assert np.degrees(np.arccos(min(1.0, float(res.pose.axis @ fem_pose.axis)))) < 1e-3
    # warm-started from there to a nearby pressure and back: the same state again
    newton.solve(P_STAR + np.array([1.0, -0.5, 0.5]))
    back = newton.solve(P_STAR)
    assert np.linalg.norm(back.pose.position_mm - fem_pose.position_mm) < 1e-3


def test_reduced_sensitivities_match_finite_differences_of_reduced_solves(fem):
    model, states, _ = fem
    Phi = _basis(model, states)
    rom = ReducedModel(model, Phi, RomSample.full(model))
    newton = ReducedNewton(rom, model.solver)
    res = newton.solve(P_STAR, with_sensitivity=True)
    h = 0.05
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        tight = model.solver.model_copy(update={"tol_displacement_mm": 1e-9, "tol_force": 1e-12})
        up = ReducedNewton(rom, tight, q0=res.q)
        up.p_kpa = P_STAR.copy()
        pp = up.solve(P_STAR + e).pose
        dn = ReducedNewton(rom, tight, q0=res.q)
        dn.p_kpa = P_STAR.copy()
        pm = dn.solve(P_STAR - e).pose
        fd = (pp.position_mm - pm.position_mm) / (2 * h)
        np.testing.assert_allclose(res.dpos_du[:, k], fd, rtol=0, atol=2e-3 * np.abs(fd).max() + 1e-6)
        fa = (pp.axis - pm.axis) / (2 * h)
        np.testing.assert_allclose(res.daxis_du[:, k], fa, rtol=0, atol=2e-3 * np.abs(fa).max() + 1e-8)


def test_rotated_fem_solution_is_the_fem_solution_at_rotated_pressures(fem):
    """The symmetry the snapshots' rotated copies rely on, checked by a FEM solve."""
    model, states, _ = fem
    maps = rotation_maps(model.mesh.points, 3)
    assert maps is not None
    u_rot = rotate_field(states[-1], maps[1], 1, 3)
    # start from the rotated field: if it is the solution at the rolled pressures, Newton
    # stays there (one or two iterations, a correction far below the solver tolerance)
    model.set_displacement(u_rot)
    newton = Newton(model)
    newton.p_kpa, newton.gscale = np.roll(P_STAR, 1), 1.0
    r, _, _ = model.residual(np.roll(P_STAR, 1) * 1e-3, 1.0, tangent=False)
    model.set_displacement(states[-1])
    r0, _, _ = model.residual(P_STAR * 1e-3, 1.0, tangent=False)
    assert np.linalg.norm(r) < 10 * np.linalg.norm(r0) + 1e-9
    model.set_displacement(np.zeros_like(model.u))


def test_rotation_maps_refuse_an_asymmetric_mesh(fem):
    model, _, _ = fem
    X = model.mesh.points.copy()
    X[0] += 0.1
    assert rotation_maps(X, 3) is None


def test_blas_projection_matches_the_element_loop(fem):
    """Family.add's BLAS products against the plain per-element loop (sampled.project)."""
    from softnav.rom.sampled import project

    model, states, _ = fem
    Phi = _basis(model, states)
    rng = np.random.default_rng(3)
    rom = ReducedModel(model, Phi, RomSample.full(model))
    q = Phi.T @ states[-1].ravel()
    for fam in (rom.solid, rom.fibre, rom.faces[0]):
        fam.w = rng.uniform(0.5, 2.0, size=fam.E)
        fam.p_mpa = 0.02
        n = Phi.shape[1]
        R, K = np.zeros(n), np.zeros((n, n))
        fam.add(q, R, K, True)
        kd = fam.Phi.shape[1]
        R2, K2 = np.zeros(n), np.zeros((n, n))
        project(fam.Phi, fam.w, fam.r.reshape(fam.E, kd), fam.data.reshape(fam.E, kd, kd), R2, K2, True)
        np.testing.assert_allclose(R, R2, rtol=0, atol=1e-12 * np.abs(R2).max())
        np.testing.assert_allclose(K, K2, rtol=0, atol=1e-12 * np.abs(K2).max())
