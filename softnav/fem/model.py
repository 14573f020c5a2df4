"""The robot's FEM model: mixed u/p hexahedra + the wrap's hoop fibres + follower pressure + gravity.

Physics choices (and why):

* Solid: 20-node serendipity hexahedra (:data:`softnav.fem.solid.HEX20`, 3 x 3 x 3 Gauss
  points) with a discontinuous linear pressure / dilatation field per cell (P1,
  ``solid.PRESSURE_DEGREE``), statically condensed, and an isochoric hyperelastic energy,
  psi = W_iso(I1_bar, I2_bar) + K/2 (J_bar - 1)^2 (``robot.material.law``: Neo-Hooke,
  Mooney-Rivlin or Yeoh): the Hu-Washizu u/p/J element (Simo, Taylor & Pister 1985,
  CMAME 51) of Abaqus C3D20H. With the constant field (P0, ``pressure_degree=0``) it is
  felupe's ``SolidBodyNearlyIncompressible`` on ``RegionQuadraticHexahedron``, against
  which it is tested. The element is written in :mod:`softnav.fem.solid` (one compiled
  loop, generic over nodes, points and pressure modes, fused with the CSR scatter); the
  residual is a function of the displacement alone, the tangent's geometric term uses the
  pressure coefficients ``p_geo`` carried by Newton (``advance``). Why quadratic and why
  P1: docs/model.md "Element".
* The wrap: geometrically exact, tension-only hoop fibres (engineering strain; a Kevlar
  thread goes slack in compression) at the 2 x 2 Gauss points of each chamber's wrap
  faces (``kernels.hoop_fibres``: the membrane of stiffness E A_f / p per unit length),
  sharing the solid's nodes. The slack is regularised by a C1 ramp of the strain over
  SLACK_STRAIN = 1e-8 (``kernels.slack_ramp``) so that the tangent is continuous and
  Newton stays quadratic near slack fibres. ``fibre_tensions`` gives the thread tensions
  of a state.
* Chamber pressure: a follower load on the deformed chamber walls (8-node faces, 3 x 3
  Gauss points; t = -p n da) with its
  consistent load stiffness. Element-wise it is not symmetric, but each chamber's wall
  ends on the clamped base, so the assembled load stiffness on the free dofs is symmetric
  (it derives from the potential p * V_chamber). ``Model.symmetric`` records this check,
  made once at build time, and the linear solver then uses a symmetric factorisation.
* Gravity: a dead body load rho * g on the reference volume (consistent nodal loads).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np
import scipy.sparse as sp

from softnav.config import Robot, Solver
from softnav.fem import compiled, kernels, solid
from softnav.mesh.build import Mesh


def _dofs(conn: np.ndarray) -> np.ndarray:
    """(e, k) node ids -> (e, 3k) dof ids (point-major)."""
    return (3 * conn[:, :, None] + np.arange(3)).reshape(len(conn), 3 * conn.shape[1])


@dataclass
class LoadedModel:
    """What :func:`prepare_loads` gives a model (this one and the felupe reference model):
    the clamp, the wrap's fibre points, the chamber-face dofs and the gravity load."""

    mesh: Mesh
    robot: Robot
    solver: Solver
    # set by prepare_loads (shared with the felupe reference model)
    ndof: int = dc_field(init=False, default=0)
    size_mm: float = dc_field(init=False, default=0.0)
    active: np.ndarray = dc_field(init=False, default_factory=lambda: np.zeros(0, dtype=bool))
    #: the wrap's fibre points (kernels.hoop_fibres): node ids (p, 8), direction operators
    #: (p, 8), fibre volumes (p,) mm^3, and EV = fibre modulus x volume (p,) N mm
    fibre_conn: np.ndarray = dc_field(init=False, default_factory=lambda: np.zeros((0, 8), dtype=np.int64))
    fibre_B: np.ndarray = dc_field(init=False, default_factory=lambda: np.zeros((0, 8)))
    fibre_V: np.ndarray = dc_field(init=False, default_factory=lambda: np.zeros(0))
    fibre_EV: np.ndarray = dc_field(init=False, default_factory=lambda: np.zeros(0))
    face_dofs: list = dc_field(init=False, default_factory=list)
    f_gravity: np.ndarray = dc_field(init=False, default_factory=lambda: np.zeros(0))
    _fixed: np.ndarray = dc_field(init=False, default_factory=lambda: np.zeros(0, dtype=bool))


def prepare_loads(model: LoadedModel, fixed_dofs=None) -> None:
    """The parts a model shares with :class:`softnav.fem.felupe_model.FelupeModel`: dof
    count and size, the clamp (all dofs of the base nodes unless ``fixed_dofs`` (ndof,)
    bool says otherwise), the wrap's fibre points, pressure-face dofs, and the gravity load."""
    mesh, m, w = model.mesh, model.robot.material, model.robot.wrapping
    model.ndof = 3 * len(mesh.points)
    model.size_mm = float(np.ptp(mesh.points, axis=0).max())
    if fixed_dofs is None:
        fixed = np.zeros(model.ndof, bool)
        fixed[_dofs(mesh.base_nodes[:, None]).ravel()] = True
    else:
        fixed = np.asarray(fixed_dofs, bool)
    model.active = np.flatnonzero(~fixed)
    model._fixed = fixed
    B, V = kernels.hoop_fibres(mesh.points[mesh.wrap_faces], mesh.wrap_density_mm)
    q = len(kernels.WRAP_FACE.weights)
    model.fibre_conn = np.ascontiguousarray(np.repeat(mesh.wrap_faces, q, axis=0), dtype=np.int64)
    model.fibre_B, model.fibre_V = np.ascontiguousarray(B), V
    model.fibre_EV = w.fibre_modulus_mpa * V
    model.face_dofs = [_dofs(f) for f in mesh.pressure_faces]
    g = np.asarray(model.solver.gravity_direction, float)
    g = g / np.linalg.norm(g) if np.linalg.norm(g) > 0 else g
    rho_g = m.density_kg_m3 * model.solver.gravity_m_s2 * 1e-9  # N/mm^3
    fe = kernels.hex_body_force(mesh.points[mesh.hexes], rho_g * g)
    model.f_gravity = np.bincount(_dofs(mesh.hexes).ravel(), fe.ravel(), minlength=model.ndof)


def fibre_tensions(model, u: np.ndarray | None = None) -> np.ndarray:
    """Thread tension (N, tension-only, so >= 0) at every fibre point of the wrap of
    ``model`` (a :class:`Model` or :class:`softnav.fem.felupe_model.FelupeModel`) at
    displacement ``u`` (n, 3) float, default the model's current one: E A_f s(e), the force
    in the one wound thread there. Returns (p,) float."""
    mesh = model.mesh
    u = model.u if u is None else np.asarray(u, float).reshape(-1, 3)
    x = mesh.points[model.fibre_conn] + u[model.fibre_conn]
    w = model.robot.wrapping
    return (
        w.fibre_modulus_mpa
        * math.pi
        * w.fibre_diameter_mm**2
        / 4
        * kernels.slack_ramp(kernels.fibre_strain(x, model.fibre_B))[0]
    )


@dataclass
class Model(LoadedModel):
    """The assembled model: geometry, sparsity pattern and the current displacement ``u``."""

    @classmethod
    def build(
        cls,
        mesh: Mesh,
        robot: Robot,
        solver: Solver,
        fixed_dofs: np.ndarray | None = None,
        pressure_degree: int = solid.PRESSURE_DEGREE,
    ) -> "Model":
        """``fixed_dofs`` (ndof,) bool overrides the default clamp (all dofs of the base
        nodes); ``pressure_degree`` 0 gives the P0 cell (felupe's, for the cross-check)."""
        model = cls(mesh, robot, solver)
        model._prepare(fixed_dofs, pressure_degree)
        return model

    def _prepare(self, fixed_dofs=None, pressure_degree: int = solid.PRESSURE_DEGREE):
        mesh, m = self.mesh, self.robot.material
        self.u = np.zeros((len(mesh.points), 3))
        # the isochoric law (id + constants) for the compiled kernel; mu: its initial shear modulus
        self.law = solid.law_from_config(m)
        self.mu, self.bulk = self.law.initial_shear_modulus, float(m.bulk_modulus_mpa)
        self.conn = np.ascontiguousarray(mesh.hexes, dtype=np.int64)
        self.dNdX, self.dV = solid.element_gradients(mesh.points[self.conn], solid.HEX20)
        self.Vcell = self.dV.sum(1)
        # the cells' discontinuous pressure field (solid.PRESSURE_DEGREE): Np, M0, Minv
        self.basis = solid.pressure_basis(mesh.points[self.conn], pressure_degree, solid.HEX20)
        M0 = self.basis[1]
        # mixed-field state: the pressure coefficients of the tangent's geometric term (see
        # solid.assemble_residual_tangent), and the cells' volume moments / their gradients
        # of the last evaluation (for the linearised pressure update in ``advance``)
        self.p_geo = np.zeros(M0.shape)
        self._v = M0.copy()
        self._g = np.zeros((*M0.shape, 3 * self.conn.shape[1]))
        prepare_loads(self, fixed_dofs)
        # per-chamber effective gains on the follower load (robot.chamber_gains, fitted by
        # softnav calibrate): chamber k is loaded by g_k p_k, its unit load is g_k f_k
        gains = getattr(self.robot, "chamber_gains", None)
        self.chamber_gain = np.ones(mesh.n_chambers) if gains is None else np.asarray(gains, float).copy()
        # and per-chamber pressure offsets (robot.chamber_offsets_kpa): the load is g_k (p_k - b_k)
        offsets = getattr(self.robot, "chamber_offsets_kpa", None)
        self.chamber_offset_kpa = np.zeros(mesh.n_chambers) if offsets is None else np.asarray(offsets, float).copy()
        # extra energy terms on node sets (softnav.fem.loads, softnav.fem.contact): tip loads, wall contact
        self.terms: list = []
        self._pattern()
        self.symmetric = self._check_symmetry()

    # ------------------------------------------------------------------ state
    def checkpoint(self):
        """A copy of the state (u and the cell pressures), for :meth:`restore`."""
        return self.u.copy(), self.p_geo.copy()

    def restore(self, ck):
        """Return to a state from :meth:`checkpoint`."""
        self.u[:] = ck[0]
        self.p_geo[:] = ck[1]

    def advance(self, du: np.ndarray) -> None:
        """u += du, with the cell pressures updated by the linearised volume change
        p = K ((v + g . du) / V - 1), v and g from the last evaluation (which must have been
        made at the current u: the Newton loop evaluates, solves, then advances)."""
        du = np.asarray(du).reshape(-1, 3)
        du_cells = du[self.conn].reshape(len(self.conn), -1)
        dv = np.einsum("hmk,hk->hm", self._g, du_cells)
        self.u += du
        self.p_geo[:] = self._pressure(self._v + dv)

    def _pressure(self, v: np.ndarray) -> np.ndarray:
        """The pressure coefficients K Minv (v - M0) of the cells' volume moments v (h, m)."""
        _, M0, Minv = self.basis
        return self.bulk * np.einsum("hij,hj->hi", Minv, v - M0)

    def set_displacement(self, u: np.ndarray) -> None:
        """Set u, with consistent cell pressures p = K (v(u) / V - 1) (an equilibrium state,
        or the rest state)."""
        self.u[:] = u
        r = np.zeros(self.ndof)
        solid.assemble_residual(
            self.conn, self.dNdX, self.dV, self.u, self.law, self.bulk, r, self._v, self._g, self.basis
        )
        self.p_geo[:] = self._pressure(self._v)

    # ------------------------------------------------------------------ assembly
    def _positions(self, dofs: np.ndarray) -> np.ndarray:
        """Positions in the CSR data of the (e, k, k) element entries, row-major per element."""
        k = dofs.shape[1]
        q = (np.repeat(dofs, k, axis=1).astype(np.int64) * self.ndof + np.tile(dofs, (1, k))).ravel()
        if q.size == 0:
            return q.reshape(len(dofs), k * k)
        pos = np.searchsorted(self._keys, q)
        if not np.array_equal(self._keys[np.minimum(pos, len(self._keys) - 1)], q):
            raise RuntimeError("element entry outside the solid's sparsity pattern")
        return pos.reshape(len(dofs), k * k)

    def _pattern(self):
        """The fixed CSR pattern of the hexahedra (the fibre points and pressure faces lie
        on hex faces, so they fall inside it) and the scatter positions."""
        hd = _dofs(self.conn)
        nd = hd.shape[1]
        rows, cols = np.repeat(hd, nd, axis=1).ravel(), np.tile(hd, (1, nd)).ravel()
        keys = np.sort(rows.astype(np.int64) * self.ndof + cols)
        # the distinct keys by sorting: np.unique (numpy 2.4's hash path) took 3.3 s of CPU
        # on the 2.3M entries of a 4663-node mesh, the sort 0.06 s
        keys = keys[np.concatenate([[True], keys[1:] != keys[:-1]])]
        r, c = keys // self.ndof, keys % self.ndof
        self._keys = keys
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=self.ndof))]).astype(np.int32)
        self._indices = c.astype(np.int32)
        self._nnz = len(keys)
        self._pos_hex = self._positions(hd)
        self._pos_fibre = self._positions(_dofs(self.fibre_conn))
        self._pos_faces = [self._positions(d) for d in self.face_dofs]
        self._faces = [np.ascontiguousarray(f, dtype=np.int64) for f in self.mesh.pressure_faces]
        self._no_pos = np.zeros((0, 1), np.int64)
        fixed = self._fixed
        self._bc_offdiag = (fixed[r] | fixed[c]) & (r != c)
        self._bc_diag = fixed[r] & (r == c)
        self._upper = c >= r  # the upper triangle, in CSR order (for symmetric factorisation)

    def _check_symmetry(self) -> bool:
        """Whether the tangent on the free dofs is symmetric: evaluated once at a smooth,
        non-trivial trial deformation with unit pressure in every chamber."""
        X = self.mesh.points
        self.u[:] = 1e-3 * np.sin(X / max(self.size_mm, 1e-9) * 3.0) * (X[:, 2:3] - X[:, 2].min())
        _, K, _ = self.residual(np.full(self.mesh.n_chambers, 1e-3), 1.0)
        self.set_displacement(np.zeros_like(self.u))
        A = K[self.active][:, self.active]
        return bool(abs(A - A.T).max() <= 1e-10 * abs(A).max())

    def residual(self, p_mpa: np.ndarray, gscale: float, tangent: bool = True):
        """Residual r = f_int - f_ext and (``tangent``) K = dr/du at the current state.

        p_mpa : (N,) chamber pressures in MPa; gscale: gravity load factor. The clamped dofs
        are eliminated by identity rows/columns (r = 0 there), so K keeps one fixed pattern.
        Returns r (ndof,), K (ndof, ndof) CSR or None, and the unit-pressure loads (list of
        (ndof,); chamber k's scaled by its gain ``chamber_gain[k]``, default 1). A non-finite
        r means some cell inverted (J <= 0): the caller cuts back.
        """
        X = self.mesh.points
        r = np.zeros(self.ndof)
        data = np.zeros(self._nnz) if tangent else None
        if tangent:
            solid.assemble_residual_tangent(
                self.conn,
                self.dNdX,
                self.dV,
                self.u,
                self.law,
                self.bulk,
                self.p_geo,
                self._pos_hex,
                r,
                data,
                self._v,
                self._g,
                self.basis,
            )
        else:
            solid.assemble_residual(
                self.conn, self.dNdX, self.dV, self.u, self.law, self.bulk, r, self._v, self._g, self.basis
            )
        sink = data if tangent else np.zeros(0)
        if len(self.fibre_conn):
            compiled.assemble_fibres(
                X + self.u, self.fibre_conn, self.fibre_B, self.fibre_EV, self._pos_fibre, r, sink, tangent
            )
        loads = []
        for pk, gk, bk, faces, pos in zip(
            p_mpa, self.chamber_gain, self.chamber_offset_kpa, self._faces, self._pos_faces
        ):
            fk = np.zeros(self.ndof)
            pk = (float(pk) - 1e-3 * float(bk)) * float(gk)  # the effective pressure of chamber k
            compiled.assemble_pressure(self.u, X, faces, pk, pos if (tangent and pk != 0.0) else self._no_pos, fk, sink)
            if pk != 0.0:
                r -= pk * fk
            loads.append(fk if gk == 1.0 else float(gk) * fk)
        r -= gscale * self.f_gravity
        for term in self.terms:
            term.add(self, r, data if tangent else None)
        r[self._fixed] = 0.0
        K = None
        if tangent:
            assert data is not None  # for the type checker: allocated above whenever tangent
            data[self._bc_offdiag] = 0.0
            data[self._bc_diag] = 1.0
            K = sp.csr_matrix((data, self._indices, self._indptr), shape=(self.ndof, self.ndof))
            K.has_sorted_indices = True
        return r, K, loads
