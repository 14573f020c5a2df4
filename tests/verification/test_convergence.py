"""Mesh convergence of the Q1/P0 hexahedron (docs/model.md "Mesh convergence").

* the patch test: a distorted block under a homogeneous finite deformation of its boundary
  reproduces it exactly inside;
* a slender cantilever under a tip load against beam theory (E = 3 mu, nearly
  incompressible Neo-Hooke, small strain): Q1/P0 locks on the coarse mesh (the robot's
  cell aspect ratio) and converges towards beam theory under refinement, at a fitted rate;
* the observed convergence rate of Q1/P0 in bending on the ci robot (slow).

(The element variants that unlocked the cantilever, incompatible modes and assumed shear
strains, were removed; docs/model.md "History: removed options" keeps what they measured.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from softnav.fem import solid

try:
    from ._hexblocks import block_mesh
except ImportError:  # tests/ laid out without packages
    from _hexblocks import block_mesh

MU, BULK = 0.038, 19.0  # the robots' silicone: K/mu = 500


# ----------------------------------------------------------------------------- helpers
class Block:
    """A small hex model on the compiled Q1/P0 kernel (softnav.fem.solid) with sparse
    Newton on the free dofs."""

    def __init__(self, P, cells):
        self.P, self.cells = P, np.ascontiguousarray(cells, np.int64)
        self.dNdX, self.dV = solid.hex_gradients(P[self.cells])
        self.Vcell = self.dV.sum(1)
        self.law = solid.neo_hooke_law(MU)
        self.ndof = 3 * len(P)
        d = (3 * self.cells[:, :, None] + np.arange(3)).reshape(len(cells), 24)
        self.rows = np.repeat(d, 24, axis=1).ravel()
        self.cols = np.tile(d, (1, 24)).ravel()
        self.pos = np.arange(len(cells) * 576, dtype=np.int64).reshape(len(cells), 576)

    def residual_tangent(self, u):
        """Residual and tangent with the consistent cell pressures p = K (v(u)/V - 1) (the
        exact Hessian of the reduced potential)."""
        n = len(self.cells)
        v, g = np.zeros(n), np.zeros((n, 24))
        solid.assemble_residual(self.cells, self.dNdX, self.dV, u, self.law, BULK, np.zeros(self.ndof), v, g)
        p = BULK * (v / self.Vcell - 1.0)
        r, data = np.zeros(self.ndof), np.zeros(self.pos.size)
        solid.assemble_residual_tangent(self.cells, self.dNdX, self.dV, u, self.law, BULK, p, self.pos, r, data, v, g)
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


# ----------------------------------------------------------------------------- patch test
def test_patch_homogeneous_deformation_is_reproduced():
    """Distorted 3 x 3 x 3 block; boundary nodes moved by a homogeneous finite deformation
    (stretch, shear and a volume change of 0.2 %); Newton from the interior nodes displaced
    off it by up to 0.01 mm: they return to it to round-off."""
    P, cells = block_mesh(3, 3, 3, 3.0, 3.0, 6.0, distort=0.25)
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
def cantilever(n_section, n_axial, L=40.0, b=4.0, load=1e-5):
    """Tip displacement (mm) of a clamped square cantilever (side b, length L along z) under
    a transverse tip load ``load`` (N, along x, spread over the tip face nodes)."""
    P, cells = block_mesh(n_section, n_section, n_axial, b, b, L)
    blk = Block(P, cells)
    base = np.abs(P[:, 2]) < 1e-9
    tip = np.abs(P[:, 2] - L) < 1e-9
    fixed = np.repeat(base, 3)
    f = np.zeros(blk.ndof)
    # consistent loads of a uniform traction on the tip face (bilinear quads: corner,
    # edge and interior node weights 1 : 2 : 4)
    w = np.ones(len(P))
    for k in (0, 1):
        on = (np.abs(P[:, k]) < 1e-9) | (np.abs(P[:, k] - b) < 1e-9)
        w[~on] *= 2.0
    f[3 * np.flatnonzero(tip)] = load * w[tip] / w[tip].sum()
    u = blk.solve(fixed, np.zeros(fixed.sum()), f_ext=f)
    return float(np.average(u[tip, 0], weights=w[tip]))


def beam_theory(L=40.0, b=4.0, load=1e-5):
    """Timoshenko: P L^3 / (3 E I) + P L / (kappa G A), E = 3 mu, kappa = 5/6."""
    E, I, A = 3 * MU, b**4 / 12, b * b
    return load * L**3 / (3 * E * I) + load * L / (5 / 6 * MU * A)


def test_cantilever_bending_q1p0_locks_on_the_coarse_mesh():
    """Coarse mesh: 2 x 2 cells across, 5 along (cell aspect ratio 4, as the robot's wall
    cells). Measured: Q1/P0 42 % of beam theory (too stiff: parasitic shear; the fine-mesh
    limit is 97.5 %, the clamp's restraint of the cross-section)."""
    assert cantilever(2, 5) < 0.5 * beam_theory()


def _richardson(h, f):
    """f0 and p of f = f0 + C h^p through three points of decreasing h (bisection)."""
    ratio = (f[0] - f[1]) / (f[1] - f[2])
    lo, hi = 0.3, 8.0
    for _ in range(100):
        p = 0.5 * (lo + hi)
        g = (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) - ratio
        lo, hi = (p, hi) if g < 0 else (lo, p)
    return f[2] - (f[1] - f[2]) / (h[1] ** p - h[2] ** p) * h[2] ** p, p


def test_bending_convergence_rate_fitted_over_refinements():
    """The cantilever refined in every direction (2 x 2 x 5 cells times s = 1..4). Q1/P0
    converges monotonically from below (measured 42, 73, 85, 90 % of beam theory); the
    Richardson limit of s = 2, 3, 4 lies within 5 % of beam theory (measured 100.6 %) and
    its observed order (np.polyfit of log |f - f0| against log h) rises with refinement
    (measured 0.76 over s = 1-3, 1.38 over s = 2-4): the coarse meshes are pre-asymptotic,
    locked in bending."""
    levels = np.array([1, 2, 3, 4])
    h = 1.0 / levels
    q1 = np.array([cantilever(2 * s, 5 * s) for s in levels])
    ref = beam_theory()
    assert np.all(np.diff(q1) > 0) and q1[-1] < ref
    f0, p = _richardson(h[1:], q1[1:])
    assert f0 == pytest.approx(ref, rel=0.05)
    rate = np.polyfit(np.log(h[1:]), np.log(np.abs(q1[1:] - f0)), 1)[0]
    _, p_coarse = _richardson(h[:3], q1[:3])
    assert abs(rate - p) < 0.1 and 1.0 < p < 2.5 and p_coarse < p


# ----------------------------------------------------------------------------- the robot
@pytest.mark.slow
def test_ci_robot_bending_converges_at_the_measured_order(ci_config):
    """ci robot, one chamber at 5 kPa, no gravity, every division count times 1, 2, 3
    (Q1/P0): the bending grows monotonically towards its Richardson limit and the fitted
    order lies in (1, 3.5) (measured 2.357, 2.522, 2.560 deg, limit 2.601, order 1.63)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "studies"))
    from convergence_study import refined, richardson

    from softnav.fem.model import Model
    from softnav.fem.solve import solve_from_rest
    from softnav.mesh.build import build_mesh

    levels, bend = (1, 2, 3), []
    for s in levels:
        cfg = refined(ci_config, s)
        model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
        res = solve_from_rest(model, [5.0, 0.0, 0.0], increments=2)
        assert res.converged
        bend.append(res.pose.bending_deg)
    h = [1.0 / s for s in levels]
    f0, p = richardson(h, bend)
    rate = np.polyfit(np.log(h), np.log(np.abs(np.array(bend) - f0)), 1)[0]
    assert 1.0 < rate < 3.5 and math.isfinite(p)
    assert bend[0] < bend[1] < bend[2] < f0
