"""The full model's element kernels evaluated on a sample of elements, projected on a basis.

A hyper-reduced force is f_r(q) = sum_e w_e Phi_e^T f_e(Phi_e q) over a sample of elements
e with weights w_e (ECSW, Farhat, Avery, Chapman & Cortial 2014, IJNME 98, 625-662), and
its tangent K_r = sum_e w_e Phi_e^T K_e Phi_e is its exact derivative. The element forces
are the full model's own compiled kernels (:mod:`softnav.fem.solid`,
:mod:`softnav.fem.compiled`), called on a private copy of the sampled
elements in which every element has its own nodes (node ids 0..k*E-1): the kernels then
leave each element's force and matrix unscattered (the force in r, the matrix in the
``data`` array at positions 0..), so the weights are applied in the projection, and the
same code serves every element type.

Mixed u/p: the Q1/P0 cell pressure and dilatation are cell-local, so they condense per
sampled cell. The reduced model uses the consistent cell pressure p = K (v(u)/V - 1)
(its geometric term too), so that K_r is the exact Hessian of the reduced potential:
the exact reduced tangent gives the exact tip sensitivities (the full Newton carries a
linearised p instead, which agrees at equilibrium; ``solid.assemble_residual_tangent``).
The cell volume v(u) is one cheap pass (:func:`cell_volumes`, the kernel's own Q1 volume).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from softnav.fem import compiled, solid
from softnav.fem.kernels import SLACK_STRAIN


@nb.njit(cache=True, fastmath=True)
def project(Phi, w, re, Ke, fr, Kr, tangent):
    """fr (n,) += sum_e w_e Phi_e^T re_e; Kr (n, n) += sum_e w_e Phi_e^T Ke_e Phi_e (the loop
    form of :meth:`Family.add`'s BLAS products; tests/rom checks they agree).

    Phi : (E, k, n) the basis at each element's k dofs; w : (E,); re : (E, k); Ke : (E, k, k)."""
    E, k, n = Phi.shape
    T = np.empty((k, n))
    for e in range(E):
        we = w[e]
        P = Phi[e]
        for m in range(n):
            s = 0.0
            for a in range(k):
                s += P[a, m] * re[e, a]
            fr[m] += we * s
        if not tangent:
            continue
        K = Ke[e]
        for a in range(k):
            for m in range(n):
                T[a, m] = 0.0
            for b in range(k):
                kab = we * K[a, b]
                for m in range(n):
                    T[a, m] += kab * P[b, m]
        for m in range(n):
            for l in range(n):
                s = 0.0
                for a in range(k):
                    s += P[a, m] * T[a, l]
                Kr[m, l] += s


@nb.njit(cache=True, fastmath=True)
def element_contributions(Phi, re, out):
    """out (E, n) = Phi_e^T re_e of every element (the ECSW training columns)."""
    E, k, n = Phi.shape
    for e in range(E):
        for m in range(n):
            s = 0.0
            for a in range(k):
                s += Phi[e, a, m] * re[e, a]
            out[e, m] = s


@nb.njit(cache=True)
def cell_volumes(dNdX, dV, u, out):
    """out (E,) = deformed volumes sum_q det(F_q) dV_q of the private-node cells
    (cell e owns nodes 8e..8e+7 of u (8E, 3))."""
    F = np.empty((3, 3))
    for e in range(dV.shape[0]):
        v = 0.0
        for q in range(8):
            for i in range(3):
                for j in range(3):
                    s = 1.0 if i == j else 0.0
                    for a in range(8):
                        s += u[8 * e + a, i] * dNdX[e, q, a, j]
                    F[i, j] = s
            det = (
                F[0, 0] * (F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1])
                + F[0, 1] * (F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2])
                + F[0, 2] * (F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0])
            )
            v += det * dV[e, q]
        out[e] = v


def _private(conn: np.ndarray, k: int) -> np.ndarray:
    return np.arange(len(conn) * k, dtype=np.int64).reshape(len(conn), k)


def _pos(E: int, k: int) -> np.ndarray:
    return np.arange(E * k * k, dtype=np.int64).reshape(E, k * k)


def node_dofs(nodes: np.ndarray) -> np.ndarray:
    """(E, k) node ids -> (E, 3k) dof ids, point-major (the models' numbering)."""
    return (3 * nodes[:, :, None] + np.arange(3)).reshape(len(nodes), 3 * nodes.shape[1])


class Family:
    """One kind of element (solid cells, fibre trusses, one chamber's pressure faces) on a
    sample ``ids`` with weights ``w``, and the basis at their dofs.

    Parameters
    ----------
    nodes : (E, k) int, the elements' node ids in the full mesh (the sample's rows)
    basis : (ndof, n) float, the reduced basis of the full model
    w : (E,) float, ECSW weights (1 for the unreduced sum)
    """

    k: int

    def __init__(self, nodes: np.ndarray, basis: np.ndarray, w: np.ndarray, offset: np.ndarray | None = None):
        nodes = np.asarray(nodes, np.int64)
        self.E = len(nodes)
        self.n = basis.shape[1]
        dofs = node_dofs(nodes)
        self.Phi = np.ascontiguousarray(basis[dofs.ravel()].reshape(self.E, dofs.shape[1], self.n))
        self._Phi2 = self.Phi.reshape(-1, self.n)
        #: the affine offset u0 at the private nodes (u = u0 + Phi q), (k*E, 3)
        u0 = np.zeros(basis.shape[0]) if offset is None else np.asarray(offset, float).ravel()
        self.u0 = np.ascontiguousarray(u0[dofs.ravel()].reshape(-1, 3))
        self.w = np.ascontiguousarray(w, float)
        kd = dofs.shape[1]
        self.r = np.zeros(self.E * kd)
        self.data = np.zeros(self.E * kd * kd)
        self.pos = _pos(self.E, kd)
        self._nopos = np.zeros((0, kd * kd), np.int64)

    def local_u(self, q: np.ndarray) -> np.ndarray:
        """(k*E, 3) displacement of the private nodes at reduced coordinates q (n,)."""
        return (self._Phi2 @ q).reshape(-1, 3) + self.u0

    def evaluate(self, u: np.ndarray, tangent: bool) -> None:
        """Fill self.r (element forces) and self.data (element matrices) at u (k*E, 3)."""
        raise NotImplementedError

    def add(self, q, fr, Kr, tangent: bool) -> None:
        """fr += this family's hyper-reduced force at q, Kr += its tangent."""
        if self.E == 0:
            return
        self.evaluate(self.local_u(q), tangent)
        kd = self.Phi.shape[1]
        # the projection as BLAS products: fr += Phi^T (w r); Kr += Phi^T [w_e K_e Phi_e]_e, the
        # last one (24 n^2 per cell, most of the work at n ~ 50) one (n, kE) x (kE, n) product
        # (measured: 3-6x faster than the numba loop of :func:`project`, the reference)
        fr += self._Phi2.T @ (self.r.reshape(self.E, kd) * self.w[:, None]).ravel()
        if tangent:
            Ke = self.data.reshape(self.E, kd, kd) * self.w[:, None, None]
            Kr += self._Phi2.T @ np.matmul(Ke, self.Phi).reshape(-1, self.n)

    def contributions(self, q) -> np.ndarray:
        """(E, n): Phi_e^T f_e(Phi q) of each element, unweighted (ECSW training)."""
        out = np.zeros((self.E, self.n))
        if self.E == 0:
            return out
        self.evaluate(self.local_u(q), False)
        element_contributions(self.Phi, self.r.reshape(self.E, -1), out)
        return out


class SolidFamily(Family):
    """Solid cells (Q1/P0) of the model's law."""

    def __init__(self, model, ids: np.ndarray, basis: np.ndarray, w: np.ndarray, offset=None):
        ids = np.asarray(ids, np.int64)
        conn = model.conn[ids]
        super().__init__(conn, basis, w, offset)
        self.conn = _private(conn, 8)
        self.law, self.bulk = model.law, model.bulk
        self.dNdX = np.ascontiguousarray(model.dNdX[ids])
        self.dV = np.ascontiguousarray(model.dV[ids])
        self.Vcell = self.dV.sum(1)
        self.v = self.Vcell.copy()
        self.g = np.zeros((self.E, 24))
        self.p = np.zeros(self.E)

    def evaluate(self, u, tangent):
        """Cell forces at u (8E, 3) mm; with ``tangent``, the matrices at the consistent cell pressure."""
        self.r[:] = 0.0
        if tangent:
            self.data[:] = 0.0
            cell_volumes(self.dNdX, self.dV, u, self.v)
            self.p[:] = self.bulk * (self.v / self.Vcell - 1.0)
            solid.assemble_residual_tangent(
                self.conn,
                self.dNdX,
                self.dV,
                u,
                self.law,
                self.bulk,
                self.p,
                self.pos,
                self.r,
                self.data,
                self.v,
                self.g,
            )
        else:
            solid.assemble_residual(self.conn, self.dNdX, self.dV, u, self.law, self.bulk, self.r, self.v, self.g)


class TrussFamily(Family):
    """Tension-only fibre trusses (``compiled.assemble_trusses``)."""

    def __init__(self, model, ids: np.ndarray, basis: np.ndarray, w: np.ndarray, offset=None):
        ids = np.asarray(ids, np.int64)
        lines = np.asarray(model.mesh.trusses, np.int64)[ids].reshape(-1, 2)
        super().__init__(lines, basis, w, offset)
        self.lines = _private(lines, 2)
        self.X = np.ascontiguousarray(model.mesh.points[lines].reshape(-1, 3))
        self.EA = np.ascontiguousarray(np.asarray(model.truss_EA, float)[ids])

    def evaluate(self, u, tangent):
        """Truss forces (tension only) at u (2E, 3) mm; with ``tangent``, their matrices."""
        self.r[:] = 0.0
        if tangent:
            self.data[:] = 0.0
        compiled.assemble_trusses(u, self.X, self.lines, self.EA, self.pos, self.r, self.data, tangent, SLACK_STRAIN)


class FaceFamily(Family):
    """One chamber's follower-pressure faces; :meth:`evaluate` gives the load per unit
    pressure in self.r and (with ``tangent``) -p dF/dx in self.data (``compiled.assemble_pressure``),
    so the family's projected "force" is the chamber's reduced unit load."""

    def __init__(self, model, chamber: int, ids: np.ndarray, basis: np.ndarray, w: np.ndarray, offset=None):
        ids = np.asarray(ids, np.int64)
        faces = np.asarray(model.mesh.pressure_faces[chamber], np.int64)[ids].reshape(-1, 4)
        super().__init__(faces, basis, w, offset)
        self.faces = _private(faces, 4)
        self.X = np.ascontiguousarray(model.mesh.points[faces].reshape(-1, 3))
        self.p_mpa = 0.0

    def evaluate(self, u, tangent):
        """Load per unit pressure at u (4E, 3) mm; with ``tangent``, -p dF/dx at ``self.p_mpa``."""
        self.r[:] = 0.0
        if tangent:
            self.data[:] = 0.0
        pos = self.pos if (tangent and self.p_mpa != 0.0) else self._nopos
        compiled.assemble_pressure(u, self.X, self.faces, float(self.p_mpa), pos, self.r, self.data)


class QuadraticFaces:
    """A chamber's complete follower-pressure load in reduced coordinates as its exact
    quadratic polynomial: L(q) = L0 + M q + Q(q, q) / 2, the load stiffness -p (M + Q q).

    Exact because the load on a bilinear face, -sum_gauss N_a (x_xi x x_eta), is quadratic
    in the nodal positions and the 2 x 2 Gauss rule integrates it exactly (degree 2 per
    direction). Built from a :class:`FaceFamily` (every face, weight 1): L0 and M at q = 0,
    Q by differences of M along each mode, exact for a linear M whatever the step.
    Evaluating it costs ~n^3 flops (0.03 ms at n = 31) against ~0.4 ms per chamber for the
    faces themselves (measured on the paper robot)."""

    def __init__(self, fam: FaceFamily):
        n = fam.n
        self.E = fam.E
        self.p_mpa = 0.0
        fam.p_mpa = 1.0

        def load_and_slope(q):
            L = np.zeros(n)
            K = np.zeros((n, n))
            fam.add(q, L, K, True)
            return L, -K  # the family adds -p dL/dq at p = 1

        self.L0, self.M = load_and_slope(np.zeros(n))
        Q = np.zeros((n, n, n))
        for c in range(n):
            e = np.zeros(n)
            e[c] = 1.0
            Q[:, :, c] = load_and_slope(e)[1] - self.M
        self.Q = Q
        fam.p_mpa = 0.0

    def add(self, q, fr, Kr, tangent: bool) -> None:
        """fr += L(q) (the load per unit pressure); Kr += -p dL/dq with p = self.p_mpa."""
        S = self.M + self.Q @ q
        fr += self.L0 + (self.M + 0.5 * (self.Q @ q)) @ q
        if tangent and self.p_mpa != 0.0:
            Kr -= self.p_mpa * S
