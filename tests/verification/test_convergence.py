"""Mesh convergence of the 20-node hexahedron (docs/model.md "Mesh convergence").

* the patch test: a distorted block under a homogeneous finite deformation of its boundary
  reproduces it exactly inside;
* a slender cantilever under a tip load against beam theory (E = 3 mu, nearly
  incompressible Neo-Hooke, small strain): the 20-node element is not locked on the
  coarse mesh (the robot's cell aspect ratio) and converges towards beam theory under
  refinement, at a fitted rate; the P0 and P1 pressure fields compared;
* the ci robot's tip-load cantilever between the refined P1 and P0 meshes (slow).

(The trilinear Q1/P0 element and its variants were removed; docs/model.md "History:
removed options" keeps what they measured.)
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from softnav.fem import solid

try:
    from ._hexblocks import block_mesh, quadratic
except ImportError:  # tests/ laid out without packages
    from _hexblocks import block_mesh, quadratic

MU, BULK = 0.038, 19.0  # the robots' silicone: K/mu = 500


# ----------------------------------------------------------------------------- helpers
class Block:
    """A small model of 20-node hexahedra on the compiled kernel (softnav.fem.solid) with
    sparse Newton on the free dofs."""

    def __init__(self, P, cells, degree=solid.PRESSURE_DEGREE):
        self.P, self.cells = P, np.ascontiguousarray(cells, np.int64)
        self.dNdX, self.dV = solid.element_gradients(P[self.cells])
        self.basis = solid.pressure_basis(P[self.cells], degree)
        self.law = solid.neo_hooke_law(MU)
        self.ndof = 3 * len(P)
        nd = 3 * self.cells.shape[1]
        d = (3 * self.cells[:, :, None] + np.arange(3)).reshape(len(cells), nd)
        self.nd = nd
        self.rows = np.repeat(d, nd, axis=1).ravel()
        self.cols = np.tile(d, (1, nd)).ravel()
        self.pos = np.arange(len(cells) * nd * nd, dtype=np.int64).reshape(len(cells), nd * nd)

    def residual_tangent(self, u):
        """Residual and tangent with the consistent cell pressures p = K (v(u)/V - 1) (the
        exact Hessian of the reduced potential)."""
        _, M0, Minv = self.basis
        v, g = np.zeros(M0.shape), np.zeros((*M0.shape, self.nd))
        args = (self.cells, self.dNdX, self.dV, u, self.law, BULK)
        solid.assemble_residual(*args, np.zeros(self.ndof), v, g, basis=self.basis)
        p = BULK * np.einsum("hij,hj->hi", Minv, v - M0)
        r, data = np.zeros(self.ndof), np.zeros(self.pos.size)
        solid.assemble_residual_tangent(*args, p, self.pos, r, data, v, g, basis=self.basis)
        K = sp.coo_matrix((data, (self.rows, self.cols)), shape=(self.ndof, self.ndof)).tocsc()
        return r, K

    def solve(self, fixed, u_fixed, f_ext=None, tol=1e-10, its=20, u0=None):
        """Newton for the free dofs (from u0, default 0) with prescribed u on ``fixed``."""
        u = np.zeros(self.ndof) if u0 is None else np.array(u0, float).ravel()
        u[fixed] = u_fixed
        free = np.flatnonzero(~fixed)
        f = np.zeros(self.ndof) if f_ext is None else f_ext
        for _ in range(its):
            r, K = self.residual_tangent(np.ascontiguousarray(u.reshape(-1, 3)))
            g = (r - f)[free]
            du = spla.spsolve(K[free][:, free].tocsc(), -g)
            u[free] += du
            if np.abs(du).max() < tol:
                break
        return u.reshape(-1, 3)


def face_loads(P, faces, total):
    """Consistent nodal loads (n,) of a uniform traction of resultant ``total`` on quad8
    ``faces`` (f, 8): int N_a da, normalised (serendipity corners take negative shares)."""
    N, dN = solid.QUAD8.shape(solid.QUAD8.points)
    x = P[faces]
    a = np.einsum("qb,fbi->fqi", dN[:, :, 0], x)
    b = np.einsum("qb,fbi->fqi", dN[:, :, 1], x)
    da = np.linalg.norm(np.cross(a, b), axis=2) * solid.QUAD8.weights
    w = np.bincount(faces.ravel(), np.einsum("fq,qb->fb", da, N).ravel(), minlength=len(P))
    return total * w / w.sum()


# ----------------------------------------------------------------------------- patch test
def test_patch_homogeneous_deformation_is_reproduced():
    """Distorted 3 x 3 x 3 block; boundary nodes moved by a homogeneous finite deformation
    (stretch, shear and a volume change of 0.2 %); Newton from the interior nodes displaced
    off it by up to 0.01 mm: they return to it to round-off."""
    P, cells = quadratic(*block_mesh(3, 3, 3, 3.0, 3.0, 6.0, distort=0.25))
    Fh = np.array([[1.15, 0.08, 0.02], [-0.03, 0.92, 0.05], [0.04, -0.02, 1.06]])
    Fh *= (1.002 / np.linalg.det(Fh)) ** (1 / 3)  # J = 1.002: the cell pressure 0.04 MPa ~ mu
    u_aff = P @ (Fh - np.eye(3)).T
    lo, hi = P.min(0), P.max(0)
    bnd = np.any((np.abs(P - lo) < 1e-9) | (np.abs(P - hi) < 1e-9), axis=1)
    fixed = np.repeat(bnd, 3)
    blk = Block(P, cells)
    u0 = u_aff + np.random.default_rng(3).uniform(-0.01, 0.01, size=P.shape)
    u = blk.solve(fixed, u_aff.ravel()[fixed], u0=u0)
    assert np.abs(u - u_aff).max() < 1e-10
    r, _ = blk.residual_tangent(np.ascontiguousarray(u_aff))
    assert np.abs(r[~fixed]).max() < 1e-12


# ----------------------------------------------------------------------------- bending
def cantilever(n_section, n_axial, L=40.0, b=4.0, load=1e-5, degree=solid.PRESSURE_DEGREE):
    """Tip deflection (mm) of a clamped square cantilever (side b, length L along z) under
    a transverse tip load ``load`` (N, along x, a uniform traction on the tip face): the
    work-conjugate deflection f . u / load (the traction-weighted mean of u_x)."""
    P, cells = quadratic(*block_mesh(n_section, n_section, n_axial, b, b, L))
    blk = Block(P, cells, degree)
    base = np.abs(P[:, 2]) < 1e-9
    tip_faces = cells[np.abs(P[cells[:, 4], 2] - L) < 1e-9][:, [4, 5, 6, 7, 12, 13, 14, 15]]
    fixed = np.repeat(base, 3)
    f = np.zeros(blk.ndof)
    f[0::3] = face_loads(P, tip_faces, load)
    u = blk.solve(fixed, np.zeros(fixed.sum()), f_ext=f)
    return float(f @ u.ravel()) / load


def beam_theory(L=40.0, b=4.0, load=1e-5):
    """Timoshenko: P L^3 / (3 E I) + P L / (kappa G A), E = 3 mu, kappa = 5/6."""
    E, I, A = 3 * MU, b**4 / 12, b * b
    return load * L**3 / (3 * E * I) + load * L / (5 / 6 * MU * A)


def test_cantilever_bending_on_the_coarse_mesh_is_not_locked():
    """Coarse mesh: 2 x 2 cells across, 5 along (cell aspect ratio 4, as the robot's wall
    cells). Measured: the 20-node P1 element 94.6 % of beam theory (Q1/P0 gave 42 %: locked
    by parasitic shear; the fine-mesh limit is ~97.5 %, the clamp's restraint of the
    cross-section), from below; the P0 element 109.7 %, from above (its constant cell
    pressure lets the linear dilatation of bending through: too soft)."""
    ref = beam_theory()
    assert 0.92 * ref < cantilever(2, 5) < 0.975 * ref
    assert cantilever(2, 5, degree=0) > 1.05 * ref


def _richardson(h, f):
    """f0 and p of f = f0 + C h^p through three points of decreasing h (bisection)."""
    ratio = (f[0] - f[1]) / (f[1] - f[2])
    lo, hi = 0.3, 8.0
    for _ in range(100):
        p = 0.5 * (lo + hi)
        g = (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) - ratio
        lo, hi = (p, hi) if g < 0 else (lo, p)
    return f[2] - (f[1] - f[2]) / (h[1] ** p - h[2] ** p) * h[2] ** p, p


@pytest.mark.slow
def test_bending_convergence_rate_fitted_over_refinements():
    """The cantilever refined in every direction (2 x 2 x 5 cells times s = 1..3). The P1
    element converges monotonically from below (measured 94.64, 96.86, 97.39 % of beam
    theory); the observed order of the three levels (Richardson) and the polyfit rate of
    log |f - f0| against log h agree, between 1 and 3 (measured 1.6: the clamped corner of
    a nearly incompressible solid is singular, which caps the order below the smooth 3);
    the limit lies within 3 % of beam theory (measured 98.0 %)."""
    levels = np.array([1, 2, 3])
    h = 1.0 / levels
    f = np.array([cantilever(2 * s, 5 * s) for s in levels])
    ref = beam_theory()
    assert np.all(np.diff(f) > 0) and f[-1] < ref
    f0, p = _richardson(h, f)
    assert f0 == pytest.approx(ref, rel=0.03)
    rate = np.polyfit(np.log(h), np.log(np.abs(f - f0)), 1)[0]
    assert abs(rate - p) < 0.1 and 1.0 < p < 3.0


# ----------------------------------------------------------------------------- the robot
def _ci_tip_compliance(ci_config, level: int, degree: int) -> float:
    """The ci robot (fibres off, gravity off, every division times ``level``) under a 1 mN
    transverse tip load (a uniform traction on the tip face): f . u / P in mm (linear:
    three Newton steps from rest)."""
    from softnav.config import Config
    from softnav.fem.linsolve import DirectSolver
    from softnav.fem.model import Model
    from softnav.mesh.build import build_mesh

    d = ci_config.model_dump(mode="json")
    for key in ("chamber_segments", "wall_layers", "web_layers", "core_layers", "axial_layers", "cap_layers"):
        d["robot"]["divisions"][key] *= level
    d["robot"]["wrapping"]["fibre_modulus_mpa"] = 1e-12
    d["solver"]["gravity_m_s2"] = 0.0
    cfg = Config.model_validate(d)
    mesh = build_mesh(cfg.robot)
    model = Model.build(mesh, cfg.robot, cfg.solver, pressure_degree=degree)
    top = mesh.hexes[mesh.hex_layer == mesh.hex_layer.max()][:, [4, 5, 6, 7, 12, 13, 14, 15]]
    f = np.zeros(model.ndof)
    f[0::3] = face_loads(mesh.points, top, 1e-3)
    lin = DirectSolver(symmetric=True)
    for _ in range(3):
        r, K, _ = model.residual(np.zeros(mesh.n_chambers), 0.0)
        r -= f
        r[model._fixed] = 0.0
        lin.factorize(K)
        model.advance(-lin.solve(r))
    return float(f @ model.u.ravel()) / 1e-3


@pytest.mark.slow
def test_ci_cantilever_is_bracketed_by_the_two_pressure_fields(ci_config):
    """The review's cantilever: 1 mN tip load, fibres off, ci mesh. The converged value is
    bracketed by the refined P1 mesh (converging from below) and the refined P0 mesh
    (felupe's element, from above); measured 0.05962 mm on the ci mesh (P1), 0.06007 (P1,
    every division doubled), 0.06120 (P0 doubled): the shipped mesh lies 0.75 % below its
    2x refinement and within 2.6 % of every value of the bracket (Q1/P0 was 9 % short of
    felupe's 20-node cell). 2 % is asserted against the bracket's midpoint."""
    f1 = _ci_tip_compliance(ci_config, 1, 1)
    f2 = _ci_tip_compliance(ci_config, 2, 1)
    g2 = _ci_tip_compliance(ci_config, 2, 0)
    assert f1 < f2 < g2  # P1 from below, P0 from above
    assert abs(f1 - f2) < 0.01 * f2
    assert f1 == pytest.approx(0.5 * (f2 + g2), rel=0.02)
