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

Mixed u/p: the cells' discontinuous pressure / dilatation field (the model's own basis,
``model.basis`` of :func:`softnav.fem.solid.pressure_basis`: P1 on the robot, P0 on
request) is cell-local, so it condenses per sampled cell. The reduced model uses the
consistent pressure coefficients p = K Minv (v(u) - M0) (v the cell's volume moments
int Np J dV) in its geometric term too, so that K_r is the exact Hessian of the reduced
potential: the exact reduced tangent gives the exact tip sensitivities (the full Newton
carries a linearised p instead, which agrees at equilibrium;
``solid.assemble_residual_tangent``). The moments v(u) are one cheap pass
(:func:`cell_moments`, the kernel's own). Every size (nodes per cell, quadrature points,
pressure modes, nodes per face and per fibre point) is the model's: the families hold no
element of their own.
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
def cell_moments(conn, dNdX, dV, Np, u, out):
    """out (E, m) = deformed volume moments sum_q Np_qm det(F_q) dV_q of the cells
    (conn (E, k) node ids into u (., 3); dNdX (E, q, k, 3), dV (E, q), Np (E, q, m): the
    model's element gradients and pressure basis), as the solid kernel computes them."""
    F = np.empty((3, 3))
    nq, na, nm = dNdX.shape[1], dNdX.shape[2], Np.shape[2]
    for e in range(dV.shape[0]):
        for m in range(nm):
            out[e, m] = 0.0
        for q in range(nq):
            for i in range(3):
                for j in range(3):
                    s = 1.0 if i == j else 0.0
                    for a in range(na):
                        s += u[conn[e, a], i] * dNdX[e, q, a, j]
                    F[i, j] = s
            det = (
                F[0, 0] * (F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1])
                + F[0, 1] * (F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2])
                + F[0, 2] * (F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0])
            )
            jdv = det * dV[e, q]
            for m in range(nm):
                out[e, m] += Np[e, q, m] * jdv


#: the pressure degree of the cells' discontinuous field by its number of modes
#: (``solid.pressure_basis``: P0 the constant, P1 the complete linear polynomial)
_PRESSURE_DEGREE_OF_MODES = {1: 0, 4: 1}


def element_name(model) -> str:
    """The solid element of a full model, as rom.h5 records it: ``hex<nodes per cell>p<pressure
    degree>``, e.g. ``hex20p1`` (the robot's 20-node cells with the P1 pressure field)."""
    modes = int(model.basis[1].shape[1])
    return f"hex{int(model.conn.shape[1])}p{_PRESSURE_DEGREE_OF_MODES.get(modes, modes)}"


def _private(conn: np.ndarray, k: int) -> np.ndarray:
    return np.arange(len(conn) * k, dtype=np.int64).reshape(len(conn), k)


def _pos(E: int, k: int) -> np.ndarray:
    return np.arange(E * k * k, dtype=np.int64).reshape(E, k * k)


def node_dofs(nodes: np.ndarray) -> np.ndarray:
    """(E, k) node ids -> (E, 3k) dof ids, point-major (the models' numbering)."""
    return (3 * nodes[:, :, None] + np.arange(3)).reshape(len(nodes), 3 * nodes.shape[1])


class Family:
    """One kind of element (solid cells, fibre points, one chamber's pressure faces) on a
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
        # runs of consecutive elements on the same nodes (the fibre points of one wrap face)
        # are summed before the projection: one basis block per run instead of per element
        same = np.all(nodes[1:] == nodes[:-1], axis=1) if self.E > 1 else np.zeros(0, bool)
        self._starts = np.flatnonzero(np.concatenate([[True], ~same])) if self.E else np.zeros(0, np.int64)
        self._runs = len(self._starts) < self.E
        self._PhiR = np.ascontiguousarray(self.Phi[self._starts]) if self._runs else self.Phi
        self._PhiR2 = self._PhiR.reshape(-1, self.n)
        kd = dofs.shape[1]
        self.r = np.zeros(self.E * kd)
        self.data = np.zeros(self.E * kd * kd)
        self.pos = _pos(self.E, kd)
        self._nopos = np.zeros((0, kd * kd), np.int64)

    def local_u(self, q: np.ndarray) -> np.ndarray:
        """(k*E, 3) displacement of the private nodes at reduced coordinates q (n,)."""
        return (self._Phi2 @ q).reshape(-1, 3) + self.u0

    def evaluate(self, u: np.ndarray, tangent: bool) -> None:
        """Fill self.r (element forces) and self.data (element matrices) at u (kE, 3)."""
        raise NotImplementedError

    def add(self, q, fr, Kr, tangent: bool) -> None:
        """fr += this family's hyper-reduced force at q, Kr += its tangent."""
        if self.E == 0:
            return
        self.evaluate(self.local_u(q), tangent)
        kd = self.Phi.shape[1]
        # the projection as BLAS products: fr += Phi^T (w r); Kr += Phi^T [w_e K_e Phi_e]_e, the
        # last one (3k n^2 per element, most of the work at n ~ 50) one (n, 3kE) x (3kE, n) product
        # (measured: 3-6x faster than the numba loop of :func:`project`, the reference); the
        # elements of a run on the same nodes summed first
        re = self.r.reshape(self.E, kd) * self.w[:, None]
        if self._runs:
            re = np.add.reduceat(re, self._starts, axis=0)
        fr += self._PhiR2.T @ re.ravel()
        if tangent:
            Ke = self.data.reshape(self.E, kd, kd) * self.w[:, None, None]
            if self._runs:
                Ke = np.add.reduceat(Ke, self._starts, axis=0)
            Kr += self._PhiR2.T @ np.matmul(Ke, self._PhiR).reshape(-1, self.n)

    def contributions(self, q) -> np.ndarray:
        """(E, n): Phi_e^T f_e(Phi q) of each element, unweighted (ECSW training)."""
        out = np.zeros((self.E, self.n))
        if self.E == 0:
            return out
        self.evaluate(self.local_u(q), False)
        element_contributions(self.Phi, self.r.reshape(self.E, -1), out)
        return out


class SolidFamily(Family):
    """Solid cells of the model's element, law and pressure field (``model.conn``,
    ``dNdX``, ``dV``, ``basis``)."""

    def __init__(self, model, ids: np.ndarray, basis: np.ndarray, w: np.ndarray, offset=None):
        ids = np.asarray(ids, np.int64)
        conn = model.conn[ids]
        super().__init__(conn, basis, w, offset)
        self.conn = _private(conn, conn.shape[1])
        self.law, self.bulk = model.law, model.bulk
        self.dNdX = np.ascontiguousarray(model.dNdX[ids])
        self.dV = np.ascontiguousarray(model.dV[ids])
        #: the cells' pressure basis (Np (E, q, m), M0 (E, m), Minv (E, m, m))
        self.pbasis = tuple(np.ascontiguousarray(a[ids]) for a in model.basis)
        M0 = self.pbasis[1]
        self.v = M0.copy()
        self.g = np.zeros((*M0.shape, 3 * conn.shape[1]))
        self.p = np.zeros(M0.shape)

    def evaluate(self, u, tangent):
        """Cell forces at u (kE, 3) mm; with ``tangent``, the matrices at the consistent
        pressure coefficients K Minv (v(u) - M0)."""
        self.r[:] = 0.0
        if tangent:
            self.data[:] = 0.0
            _, M0, Minv = self.pbasis
            cell_moments(self.conn, self.dNdX, self.dV, self.pbasis[0], u, self.v)
            self.p[:] = self.bulk * np.einsum("hij,hj->hi", Minv, self.v - M0)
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
                self.pbasis,
            )
        else:
            solid.assemble_residual(
                self.conn, self.dNdX, self.dV, u, self.law, self.bulk, self.r, self.v, self.g, self.pbasis
            )


class FibreFamily(Family):
    """The wrap's tension-only fibre points (``model.fibre_conn``, ``fibre_B``,
    ``fibre_EV``; ``compiled.assemble_fibres``): each point is one element of the family,
    with the nodes of its wrap face."""

    def __init__(self, model, ids: np.ndarray, basis: np.ndarray, w: np.ndarray, offset=None):
        ids = np.asarray(ids, np.int64)
        conn = np.asarray(model.fibre_conn, np.int64)[ids]
        super().__init__(conn, basis, w, offset)
        self.conn = _private(conn, conn.shape[1])
        self.X = np.ascontiguousarray(model.mesh.points[conn].reshape(-1, 3))
        self.B = np.ascontiguousarray(np.asarray(model.fibre_B, float)[ids])
        self.EV = np.ascontiguousarray(np.asarray(model.fibre_EV, float)[ids])

    def evaluate(self, u, tangent):
        """Fibre forces (tension only) at u (kE, 3) mm; with ``tangent``, their matrices."""
        self.r[:] = 0.0
        if tangent:
            self.data[:] = 0.0
        compiled.assemble_fibres(
            self.X + u, self.conn, self.B, self.EV, self.pos, self.r, self.data, tangent, SLACK_STRAIN
        )


class FaceFamily(Family):
    """One chamber's follower-pressure faces; :meth:`evaluate` gives the load per unit
    pressure in self.r and (with ``tangent``) -p dF/dx in self.data (``compiled.assemble_pressure``),
    so the family's projected "force" is the chamber's reduced unit load."""

    def __init__(self, model, chamber: int, ids: np.ndarray, basis: np.ndarray, w: np.ndarray, offset=None):
        ids = np.asarray(ids, np.int64)
        every = np.asarray(model.mesh.pressure_faces[chamber], np.int64)
        faces = every[ids].reshape(-1, every.shape[1])
        super().__init__(faces, basis, w, offset)
        self.faces = _private(faces, faces.shape[1])
        self.X = np.ascontiguousarray(model.mesh.points[faces].reshape(-1, 3))
        self.p_mpa = 0.0

    def evaluate(self, u, tangent):
        """Load per unit pressure at u (kE, 3) mm; with ``tangent``, -p dF/dx at ``self.p_mpa``."""
        self.r[:] = 0.0
        if tangent:
            self.data[:] = 0.0
        pos = self.pos if (tangent and self.p_mpa != 0.0) else self._nopos
        compiled.assemble_pressure(u, self.X, self.faces, float(self.p_mpa), pos, self.r, self.data)


class QuadraticFaces:
    """A chamber's complete follower-pressure load in reduced coordinates as its exact
    quadratic polynomial: L(q) = L0 + M q + Q(q, q) / 2, the load stiffness -p (M + Q q).

    Exact because the discrete load on a face, -sum_gauss w N_a (x_xi x x_eta), is a
    quadratic form of the nodal positions (x_xi and x_eta are linear in them) whatever the
    face's shape functions and quadrature (the 8-node faces' 3 x 3 points here), and
    u = u0 + B q is affine in q. Built from a :class:`FaceFamily` (every face, weight 1): L0 and M at q = 0,
    Q by differences of M along each mode, exact for a linear M whatever the step.
    Evaluating it costs ~n^3 flops (0.03 ms at n = 31) against the faces' own kernel
    (``benchmarks/bench_rom.py`` prints both)."""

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
