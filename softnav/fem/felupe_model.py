"""The same robot model assembled with felupe: the reference implementation.

``FelupeModel`` is the robot assembled by felupe: felupe's ``SolidBodyNearlyIncompressible``
on its ``RegionQuadraticHexahedron`` (the 20-node hexahedron, 3 x 3 x 3 Gauss points, P0
pressure: softnav's element; bulk K) with felupe's own isochoric law of the
configured name (:func:`felupe_law`: ``NeoHooke(mu)``, or ``Hyperelastic(mooney_rivlin)`` /
``Hyperelastic(yeoh)``, which need tensortrax) for the solid, with the
same wrap fibre, follower-pressure and gravity terms as :class:`softnav.fem.model.Model`. It
offers the same interface to :class:`softnav.fem.solve.Newton`, so the two can be solved
side by side: the verification tests check that both give the same equilibria, and the
sweep benchmark times the plain from-rest loop with it (felupe assembly + SciPy SuperLU,
the loop a user of the library would write first). Not used by the pipeline.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any

import numpy as np
import scipy.sparse as sp

from softnav._optional import require
from softnav.config import Robot, Solver
from softnav.fem import kernels
from softnav.fem.model import LoadedModel, _dofs, prepare_loads
from softnav.mesh.build import Mesh


def felupe_law(material):
    """felupe's isochoric material of the same name as ``material.law`` (a
    :class:`softnav.config.Material`), for ``SolidBodyNearlyIncompressible``: ``NeoHooke``,
    or felupe's ``mooney_rivlin`` / ``yeoh`` strain energies in ``Hyperelastic`` (automatic
    differentiation by tensortrax, felupe's optional dependency)."""
    fem = require("felupe", "verify", "the felupe reference model")

    if material.law == "neo_hooke":
        return fem.NeoHooke(mu=material.shear_modulus_mpa)
    require("tensortrax", "verify", f"felupe's {material.law} law")
    if material.law == "mooney_rivlin":
        return fem.Hyperelastic(fem.mooney_rivlin, C10=material.c10_mpa, C01=material.c01_mpa)
    if material.law == "yeoh":
        return fem.Hyperelastic(
            fem.yeoh, C10=material.c10_mpa, C20=material.c20_mpa or 0.0, C30=material.c30_mpa or 0.0
        )
    raise ValueError(f"no felupe law for {material.law!r}")


@dataclass
class FelupeModel(LoadedModel):
    """The model with felupe's solid; numerics of the other terms live in kernels."""

    field: Any
    solid: Any
    symmetric: bool = dc_field(init=False, default=False)
    #: no extra terms (tip loads, contact): the reference of the solid, the wrap, pressure and gravity
    terms: list = dc_field(init=False, default_factory=list)

    @classmethod
    def build(cls, mesh: Mesh, robot: Robot, solver: Solver, fixed_dofs: np.ndarray | None = None) -> "FelupeModel":
        """``fixed_dofs`` (ndof,) bool overrides the default clamp (all dofs of the base nodes)."""
        fem = require("felupe", "verify", "the felupe reference model")

        fmesh = fem.Mesh(mesh.points.copy(), mesh.hexes.copy(), "hexahedron20")
        region = fem.RegionQuadraticHexahedron(fmesh)
        field = fem.FieldContainer([fem.Field(region, dim=3)])
        m = robot.material
        solid = fem.SolidBodyNearlyIncompressible(felupe_law(m), field, bulk=m.bulk_modulus_mpa)
        model = cls(mesh, robot, solver, field, solid)
        model._prepare(fixed_dofs)
        model.symmetric = False  # the plain loop: non-symmetric solver, as a first user would
        return model

    def _prepare(self, fixed_dofs=None):
        prepare_loads(self, fixed_dofs)

    # ------------------------------------------------------------------ state
    @property
    def u(self) -> np.ndarray:
        """(n, 3) float nodal displacements (a view of the felupe field)."""
        return self.field[0].values

    def checkpoint(self):
        """A copy of the state, for :meth:`restore`."""
        return self.u.copy(), self.solid.checkpoint()

    def restore(self, ck):
        """Return to a state from :meth:`checkpoint`."""
        self.u[:] = ck[0]
        self.solid.restore(ck[1])

    def advance(self, du):
        """u += du; felupe updates its dual fields from the change at the next evaluation."""
        self.u.ravel()[:] += du

    def set_displacement(self, u):
        """Set u with fresh dual fields (J_bar = v/V, p = K (J_bar - 1))."""
        self.u[:] = u
        self.solid.results.state = type(self.solid.results.state)(self.field)
        self.solid.results.kinematics = self.solid._extract(self.field)

    # ------------------------------------------------------------------ assembly
    def _positions(self, K: sp.csr_matrix, dofs: np.ndarray) -> np.ndarray:
        """Positions in K.data of the (e, k, k) element entries (all inside the hex pattern:
        the fibre points and pressure faces lie on hex faces)."""
        keys = self._keys
        k = dofs.shape[1]
        q = (np.repeat(dofs, k, axis=1).astype(np.int64) * self.ndof + np.tile(dofs, (1, k))).ravel()
        if q.size == 0:
            return q
        pos = np.searchsorted(keys, q)
        if not np.array_equal(keys[np.minimum(pos, len(keys) - 1)], q):
            raise RuntimeError("element entry outside the solid's sparsity pattern")
        return pos

    def _pattern(self, K: sp.csr_matrix):
        K.sort_indices()
        rows = np.repeat(np.arange(self.ndof), np.diff(K.indptr))
        self._keys = rows.astype(np.int64) * self.ndof + K.indices
        self._nnz = K.nnz
        self._fibre_dofs = _dofs(self.fibre_conn)
        self._pos_fibre = self._positions(K, self._fibre_dofs)
        self._pos_faces = [self._positions(K, d) for d in self.face_dofs]
        fixed = np.ones(self.ndof, bool)
        fixed[self.active] = False
        self._fixed = fixed
        self._bc_offdiag = (fixed[rows] | fixed[K.indices]) & (rows != K.indices)
        self._bc_diag = fixed[rows] & (rows == K.indices)

    def pressure_loads(self, x: np.ndarray):
        """Per chamber: (load vector per unit pressure (ndof,), element derivatives (f, 24, 24))."""
        out = []
        for faces, dofs in zip(self.mesh.pressure_faces, self.face_dofs):
            fe, Ke = kernels.follower_pressure(x[faces])
            out.append((np.bincount(dofs.ravel(), fe.ravel(), minlength=self.ndof), Ke))
        return out

    def residual(self, p_mpa: np.ndarray, gscale: float, tangent: bool = True):
        """(r, K) as :meth:`residual_tangent` (felupe always assembles the tangent)."""
        return self.residual_tangent(p_mpa, gscale)

    def residual_tangent(self, p_mpa: np.ndarray, gscale: float):
        """Residual r = f_int - f_ext and tangent K = dr/du at the current state.

        p_mpa : (N,) chamber pressures in MPa; gscale: gravity load factor. The clamped dofs
        are eliminated by identity rows/columns (r = 0 there), so K keeps one fixed pattern.
        Returns r (ndof,), K (ndof, ndof) CSR, and the unit-pressure loads (list of (ndof,)).
        """
        X = self.mesh.points
        x = X + self.u
        # felupe's threaded assembly (parallel=True) measured slower here (65 vs 45 ms per
        # evaluation on the paper mesh, 2 cores): numpy's BLAS threads already share it
        r = np.asarray(self.solid.assemble.vector(self.field).toarray()).ravel()
        K = self.solid.assemble.matrix().tocsr()
        if getattr(self, "_nnz", None) != K.nnz:
            self._pattern(K)
        K.sort_indices()
        data = K.data
        if len(self.fibre_conn):
            rt, Kt = kernels.fibre_force_stiffness(x[self.fibre_conn], self.fibre_B, self.fibre_EV)
            r += np.bincount(self._fibre_dofs.ravel(), rt.ravel(), minlength=self.ndof)
            data += np.bincount(self._pos_fibre, Kt.ravel(), minlength=len(data))
        loads = self.pressure_loads(x)
        for pk, (fk, Ke), pos in zip(p_mpa, loads, self._pos_faces):
            if pk != 0.0:
                r -= pk * fk
                data -= pk * np.bincount(pos, Ke.ravel(), minlength=len(data))
        r -= gscale * self.f_gravity
        r[self._fixed] = 0.0
        data[self._bc_offdiag] = 0.0
        data[self._bc_diag] = 1.0
        return r, K, [fk for fk, _ in loads]
