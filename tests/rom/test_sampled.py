"""The sampled families at full sampling are the full model: on a tiny robot of the
production element (20-node cells, P1 pressure, 8-node pressure faces, the wrap's fibre
points), the reduced residual, tangent and unit loads at a deformed state equal the full
model's (``Model.residual`` at u = u0 + Phi q with its consistent cell pressures)
projected on the basis, to round-off. No FEM solve: a smooth trial state with taut and
slack fibres and a random basis."""

from __future__ import annotations

import numpy as np
import pytest
from _projected import assert_projected_full_model

from softnav.config import Config
from softnav.fem.model import Model
from softnav.mesh.build import build_mesh
from softnav.rom.model import ReducedModel, RomSample

P_KPA = np.array([22.0, 14.0, 6.0])


def _tiny(ci_config, degree: int = 1) -> Model:
    raw = ci_config.model_dump()
    raw["robot"]["divisions"] = {"chamber_segments": 8, "axial_layers": 2, "cap_layers": 1}
    raw["robot"]["geometry"].update(length_mm=20.0, tip_cap_mm=4.0)
    cfg = Config.model_validate(raw)
    return Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver, pressure_degree=degree)


@pytest.fixture(scope="module")
def tiny(ci_config) -> Model:
    return _tiny(ci_config)


def _state_and_basis(model: Model, n: int = 6, seed: int = 0):
    """A trial state u0 (a radial bulge with a bend: hoop fibres stretched on one side,
    slack on the other) and an orthonormal basis of smooth fields, zero on the clamp."""
    X = model.mesh.points
    rng = np.random.default_rng(seed)
    z = (X[:, 2] - X[:, 2].min()) / np.ptp(X[:, 2])
    u0 = np.zeros_like(X)
    u0[:, :2] = 0.02 * X[:, :2] * np.sin(np.pi * z)[:, None] * np.tanh(X[:, 0:1] / 3.0)
    u0[:, 0] += 0.5 * z**2
    cols = []
    for _ in range(n):
        f = np.sin(X @ rng.normal(size=(3, 3)) / 8.0) * z[:, None] * 0.1 * rng.normal(size=3)
        cols.append(f.ravel())
    B = np.column_stack(cols)
    B[model._fixed] = 0.0
    u0 = u0.ravel()
    u0[model._fixed] = 0.0
    return u0, np.linalg.qr(B)[0]


def _check_full_sampling(model: Model) -> None:
    u0, Phi = _state_and_basis(model)
    rom = ReducedModel(model, Phi, RomSample.full(model), offset=u0)
    q = np.random.default_rng(1).normal(size=Phi.shape[1]) * 0.05

    def exercises_both_fibre_branches(model):  # else the test could not see them
        from softnav.fem.kernels import fibre_strain

        e = fibre_strain(model.mesh.points[model.fibre_conn] + model.u[model.fibre_conn], model.fibre_B)
        assert (e > 1e-6).sum() > 10 and (e < 0).sum() > 10

    assert_projected_full_model(rom, model, q, P_KPA, 1e-11, exercises_both_fibre_branches)


def test_full_sampling_is_the_projected_full_model(tiny):
    """The production element (hex20, P1): every cell, fibre point and face, weight 1."""
    model = tiny
    assert model.conn.shape[1] == 20 and model.basis[1].shape[1] == 4
    assert model.fibre_conn.shape[1] == 8 and model.mesh.pressure_faces[0].shape[1] == 8
    _check_full_sampling(model)


@pytest.mark.slow  # a second tiny model (~2 s)
def test_full_sampling_is_the_projected_full_model_with_p0_cells(ci_config):
    """The families take the pressure field from the model: the P0 cell (felupe's) too."""
    model = _tiny(ci_config, degree=0)
    assert model.basis[1].shape[1] == 1
    _check_full_sampling(model)


def test_cell_moments_are_the_solid_kernels(tiny):
    """sampled.cell_moments (the consistent pressures' volume moments) against the moments
    the solid kernel itself returns, on the model's cells at a deformed state."""
    from softnav.fem import solid
    from softnav.rom.sampled import cell_moments

    model = tiny
    u0, _ = _state_and_basis(model)
    u = u0.reshape(-1, 3)
    v = np.zeros(model.basis[1].shape)
    g = np.zeros((*v.shape, 3 * model.conn.shape[1]))
    solid.assemble_residual(
        model.conn, model.dNdX, model.dV, u, model.law, model.bulk, np.zeros(model.ndof), v, g, model.basis
    )
    got = np.zeros_like(v)
    cell_moments(model.conn, model.dNdX, model.dV, model.basis[0], u, got)
    np.testing.assert_allclose(got, v, rtol=1e-13, atol=1e-13 * np.abs(v).max())
    assert np.abs(v - model.basis[1]).max() > 1e-3 * np.abs(model.basis[1]).max()  # it did deform


def test_projection_matches_the_element_loop(tiny):
    """Family.add's BLAS products (a wrap face's fibre points summed before projecting)
    against the plain per-element loop (sampled.project), with random positive weights."""
    from softnav.rom.sampled import project

    model = tiny
    u0, Phi = _state_and_basis(model)
    rom = ReducedModel(model, Phi, RomSample.full(model), offset=u0)
    q = np.random.default_rng(1).normal(size=Phi.shape[1]) * 0.05
    rng = np.random.default_rng(3)
    assert rom.fibre._runs and not rom.solid._runs  # 4 fibre points per wrap face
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


def test_quadratic_faces_are_the_8_node_faces_exactly(tiny):
    """The discrete follower load on the 8-node faces (3 x 3 Gauss points) is a quadratic
    form of the nodal positions, so its polynomial in q (built from the load and load
    stiffness at q = 0 and at the unit vectors) equals the faces' own kernel far away."""
    from softnav.rom.sampled import FaceFamily, QuadraticFaces

    model = tiny
    u0, Phi = _state_and_basis(model)
    n = Phi.shape[1]
    rng = np.random.default_rng(9)
    for k in range(model.mesh.n_chambers):
        every = np.arange(len(model.mesh.pressure_faces[k]))
        poly = QuadraticFaces(FaceFamily(model, k, every, Phi, np.ones(len(every)), u0))
        ref = FaceFamily(model, k, every, Phi, np.ones(len(every)), u0)
        q = rng.normal(size=n) * 2.0  # mm per mode
        ref.p_mpa = poly.p_mpa = 0.03
        a, Ka = np.zeros(n), np.zeros((n, n))
        b, Kb = np.zeros(n), np.zeros((n, n))
        ref.add(q, a, Ka, True)
        poly.add(q, b, Kb, True)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-10 * np.abs(a).max())
        np.testing.assert_allclose(Kb, Ka, rtol=0, atol=1e-10 * np.abs(Ka).max())
        assert np.abs(Ka).max() / ref.p_mpa > 1e-3 * np.abs(a).max()  # a load stiffness there to compare
