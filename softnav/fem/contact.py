"""Contact of the body's outer surface with a rigid wall: augmented-Lagrangian penalty on
the outer-surface nodes (node-to-surface), a term of :mod:`softnav.fem.loads`' kind.

A wall gives, at points x, the signed gap g(x) (mm, positive in the free region), its
gradient n = dg/dx (the unit normal into the free region) and its Hessian H. Node i
(lumped area a_i) carries the energy (1 / 2 k_i) <lambda_i - k_i g_i>^2 with
k_i = ``penalty_mpa_per_mm`` * a_i: its wall force f_i n_i, f_i = <lambda_i - k_i g_i>,
residual -f_i n_i, tangent k_i n_i n_i^T - f_i H_i where f_i > 0 (Wriggers,
Computational Contact Mechanics, 2006, ch. 5 and 6). :func:`solve_with_contact`
updates the multipliers lambda_i <- f_i (Uzawa) until the deepest penetration is below
``PENETRATION_TOL_MM``.

Walls: :class:`PlaneWall` and :class:`SphereWall` (a sphere's inside, the cavity of the
paper) analytically; :class:`MeshWall` a closed triangle surface (the cavity meshes of
:class:`softnav.geometry.cavity.MeshCavity`) through each node's closest point and the
interpolated normal there.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from softnav.fem.loads import node_dofs, outer_surface

log = logging.getLogger(__name__)

__all__ = [
    "PENETRATION_TOL_MM",
    "Contact",
    "ContactState",
    "MeshWall",
    "PlaneWall",
    "SphereWall",
    "solve_with_contact",
]

#: the deepest penetration (mm) a contact solve accepts
PENETRATION_TOL_MM = 0.01
#: the penalty stiffness per area, in shear moduli per element size (k_i = PENALTY_FACTOR
#: mu / h a_i, h the square root of the mean nodal area)
PENALTY_FACTOR = 5.0
#: the most multiplier updates of a contact solve
MAX_AUGMENTATIONS = 12


@dataclass(frozen=True)
class PlaneWall:
    """The half space (x - point) . normal >= 0 is free; ``normal`` points into it."""

    point: tuple[float, float, float]
    normal: tuple[float, float, float]

    def gap(self, x: np.ndarray):
        """(k,) gap, (k, 3) gradient, (k, 3, 3) Hessian (zero) at points x (k, 3)."""
        n = np.asarray(self.normal, float) / np.linalg.norm(self.normal)
        g = (x - np.asarray(self.point, float)) @ n
        return g, np.broadcast_to(n, x.shape).copy(), np.zeros((len(x), 3, 3))


@dataclass(frozen=True)
class SphereWall:
    """The inside of a sphere (center_mm (3,), radius_mm) is free: g = R - |x - c|."""

    center_mm: tuple[float, float, float]
    radius_mm: float

    def gap(self, x: np.ndarray):
        """(k,) gap, (k, 3) gradient, (k, 3, 3) Hessian at points x (k, 3)."""
        d = x - np.asarray(self.center_mm, float)
        rho = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        e = d / rho[:, None]
        H = -(np.eye(3) - e[:, :, None] * e[:, None, :]) / rho[:, None, None]
        return self.radius_mm - rho, -e, H


class MeshWall:
    """The inside of a closed triangle surface is free (``cavity`` a
    :class:`softnav.geometry.cavity.MeshCavity`: its ``mesh``, ``triangles`` and outward
    ``face_normals``): g = (c - x) . n(c), c the closest point on the surface and n(c) the
    outward vertex normals interpolated there (Phong). The gradient is taken as -n(c)
    and the Hessian as zero: exact on a flat face; the interpolated normal keeps the wall
    force continuous across the edges of a faceted surface (with the face normals, a
    node on an edge of a faceted tube flips its lateral force between the two faces at
    every Newton iteration and never converges)."""

    def __init__(self, cavity) -> None:
        from softnav.geometry.cavity import closest_point_on_triangles

        self._closest = closest_point_on_triangles
        self.triangles = cavity.triangles
        self.vertex_normals = corner_normals(cavity.mesh)  # (f, 3, 3)

    def gap(self, x: np.ndarray):
        """(k,) gap, (k, 3) gradient, (k, 3, 3) Hessian (zero) at points x (k, 3)."""
        c, face = self._closest(x, self.triangles)
        tri = self.triangles[face]
        e1, e2, d = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], c - tri[:, 0]
        d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
        w1, w2 = (d * e1).sum(1), (d * e2).sum(1)
        den = d11 * d22 - d12 * d12
        s, t = (d22 * w1 - d12 * w2) / den, (d11 * w2 - d12 * w1) / den
        b = np.clip(np.stack([1.0 - s - t, s, t], axis=1), 0.0, 1.0)
        n = np.einsum("kj,kjd->kd", b, self.vertex_normals[face])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        return np.einsum("ij,ij->i", c - x, n), -n, np.zeros((len(x), 3, 3))


#: faces meeting at a vertex at more than this angle (deg) do not share a normal there (a crease)
CREASE_DEG = 30.0


def corner_normals(mesh) -> np.ndarray:
    """(f, 3, 3) float: at each corner of each face of a trimesh.Trimesh, the area-weighted
    mean normal of the faces at that vertex within CREASE_DEG of this face (a cylinder's
    side keeps radial normals next to its caps)."""
    fn = np.asarray(mesh.face_normals, float)
    area = np.asarray(mesh.area_faces, float)
    adj = np.asarray(mesh.vertex_faces)[np.asarray(mesh.faces)]  # (f, 3, m), -1 padded
    nb = fn[adj] * ((adj >= 0) * area[adj])[..., None]
    same = np.einsum("fjmd,fd->fjm", fn[adj], fn) > np.cos(np.radians(CREASE_DEG))
    n = (nb * same[..., None]).sum(axis=2)
    return n / np.linalg.norm(n, axis=2, keepdims=True)


@dataclass
class ContactState:
    """The contact of a state: gap (k,) mm and wall force (k, 3) N per surface node."""

    nodes: np.ndarray
    gap_mm: np.ndarray
    force_n: np.ndarray

    @property
    def min_gap_mm(self) -> float:
        """The smallest signed gap over the surface nodes (negative: penetration)."""
        return float(self.gap_mm.min())

    @property
    def total_force_n(self) -> np.ndarray:
        """(3,) the resultant wall force on the body."""
        return self.force_n.sum(axis=0)

    @property
    def touching(self) -> np.ndarray:
        """The nodes carrying a wall force."""
        return self.nodes[np.linalg.norm(self.force_n, axis=1) > 0]


class Contact:
    """Contact of ``model``'s outer-surface nodes with ``wall``; multipliers start at 0."""

    def __init__(self, model, wall, penalty_mpa_per_mm: float | None = None) -> None:
        self.wall = wall
        self.nodes, self.area = outer_surface(model.mesh)
        if penalty_mpa_per_mm is None:
            h = float(np.sqrt(self.area.mean()))
            penalty_mpa_per_mm = PENALTY_FACTOR * model.mu / h
        self.k = penalty_mpa_per_mm * self.area  # N/mm per node
        self.lam = np.zeros(len(self.nodes))
        self.dofs = node_dofs(self.nodes)
        self.pos = model._positions(self.dofs)  # (k, 9): the nodes' diagonal blocks

    def _eval(self, model, u=None):
        u = model.u if u is None else u
        x = model.mesh.points[self.nodes] + u[self.nodes]
        g, n, H = self.wall.gap(x)
        f = np.maximum(self.lam - self.k * g, 0.0)
        return g, n, H, f

    def add(self, model, r: np.ndarray, data: np.ndarray | None) -> None:
        """r -= f_i n_i; data += k_i n_i n_i^T - f_i H_i on the touching nodes."""
        _g, n, H, f = self._eval(model)
        on = f > 0
        if not on.any():
            return
        np.subtract.at(r, self.dofs[on], f[on, None] * n[on])
        if data is not None:
            Kn = self.k[on, None, None] * n[on, :, None] * n[on, None, :] - f[on, None, None] * H[on]
            np.add.at(data, self.pos[on], Kn.reshape(-1, 9))

    def state(self, model, u=None) -> ContactState:
        """The gaps and wall forces at displacement u (default the model's)."""
        g, n, _, f = self._eval(model, u)
        return ContactState(self.nodes, g, f[:, None] * n)

    def augment(self, model) -> None:
        """Uzawa update: the multipliers become the current wall forces."""
        self.lam = self._eval(model)[3]


def solve_with_contact(
    newton, contact: Contact, p_kpa, with_sensitivity: bool = True, tol_mm=PENETRATION_TOL_MM, increments=None
):
    """Solve ``newton``'s model (``contact`` among its terms) at ``p_kpa`` from its current
    state (in ``increments`` load steps, default the solver's), then update the multipliers
    and re-solve at the full load until the deepest penetration is below ``tol_mm``. Returns
    the SolveResult (not converged if the penetration stays above ``tol_mm`` after
    MAX_AUGMENTATIONS updates)."""
    model = newton.model
    res = newton.solve(p_kpa, increments=increments, with_sensitivity=False)
    n_aug = 0
    while res.converged and -contact.state(model).min_gap_mm > tol_mm:
        if n_aug == MAX_AUGMENTATIONS:
            res.converged = False
            res.message = f"penetration {-contact.state(model).min_gap_mm:.3g} mm above {tol_mm} mm"
            return res
        contact.augment(model)
        ok, it, res.residual = newton._iterate(np.asarray(p_kpa, float) * 1e-3, 1.0)
        res.newton_iterations += it
        n_aug += 1
        if not ok:
            res.converged, res.message = False, "did not converge after a multiplier update"
            return res
    log.debug("contact: %d multiplier updates, min gap %.4g mm", n_aug, contact.state(model).min_gap_mm)
    if res.converged:
        from softnav.fem.solve import tip_pose

        res.pose = tip_pose(model)
    if res.converged and with_sensitivity:
        res.dpos_du, res.daxis_du = newton.sensitivity()
        res.dpos_df, res.daxis_df = newton.dpos_df, newton.daxis_df
        res.residual = newton.final_residual
    res.timing = dict(newton.timing, **newton.counts, augmentations=n_aug)
    return res
