"""External loads on node sets: a dead force distributed over the tip face.

Loads (and contact, :mod:`softnav.fem.contact`) are extra energy terms of the model, kept
apart from the element: a term works on node coordinates, node sets and nodal area
weights, so it serves whatever element the mesh has. A term has

* ``add(model, r, data)``: adds its residual to ``r`` (ndof,) and, when ``data`` is not
  None, its tangent to the model's CSR data (through ``model._positions`` of its nodes'
  diagonal blocks, which every element's pattern holds);
* optionally ``unit_loads(model)``: the load vectors (ndof,) per unit of its parameters,
  which :meth:`softnav.fem.solve.Newton.sensitivity` solves with the pressures' (the tip
  compliance ``dpos_df`` / ``daxis_df``).

``Model.terms`` holds the model's terms (empty: free space, no load).
"""

from __future__ import annotations

import numpy as np

__all__ = ["TipLoad", "boundary_faces", "nodal_areas", "node_dofs", "outer_surface", "tip_weights"]

#: the six faces of a hexahedron by its corner nodes (VTK order; the first 8 nodes of a
#: linear and of a quadratic hexahedron)
HEX_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])
#: the mid-edge nodes (VTK quadratic hexahedron: 8..19) of each face in HEX_FACES
HEX20_FACE_MIDS = np.array(
    [[11, 10, 9, 8], [12, 13, 14, 15], [8, 17, 12, 16], [9, 18, 13, 17], [10, 19, 14, 18], [11, 16, 15, 19]]
)


def node_dofs(nodes: np.ndarray) -> np.ndarray:
    """(k,) node ids -> (k, 3) dof ids (point-major)."""
    nodes = np.asarray(nodes, np.int64)
    return 3 * nodes[:, None] + np.arange(3)


def boundary_faces(cells: np.ndarray) -> np.ndarray:
    """The faces of a hexahedral mesh held by one cell only.

    cells : (h, 8) or (h, 20) int, VTK order. Returns (f, 4) or (f, 8) int: each boundary
    face's corners, then (quadratic cells) its mid-edge nodes.
    """
    cells = np.asarray(cells, np.int64)
    if cells.ndim != 2 or cells.shape[1] not in (8, 20):
        raise ValueError(f"cells: expected (h, 8) or (h, 20) hexahedra, got shape {cells.shape}")
    corners = cells[:, HEX_FACES].reshape(-1, 4)
    key = np.sort(corners, axis=1)
    _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    once = count[inv.ravel()] == 1
    faces = corners
    if cells.shape[1] == 20:
        faces = np.concatenate([corners, cells[:, HEX20_FACE_MIDS].reshape(-1, 4)], axis=1)
    return faces[once]


def nodal_areas(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Lumped area (mm^2) per node of the faces (f, k) (corners first): each face's area
    (of its corner quadrilateral) shared equally by its k nodes. Returns (n,) float."""
    x = np.asarray(points, float)[faces[:, :4]]
    area = 0.5 * np.linalg.norm(np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 1]), axis=1)
    k = faces.shape[1]
    return np.bincount(faces.ravel(), np.repeat(area / k, k), minlength=len(points))


def outer_surface(mesh) -> tuple[np.ndarray, np.ndarray]:
    """The body's outer surface: its boundary faces less the chamber walls, without the
    clamped base nodes. Returns nodes (k,) int and their lumped areas (k,) float (mm^2)."""
    faces = boundary_faces(mesh.hexes)
    walls = np.zeros(len(mesh.points), bool)
    for f in mesh.pressure_faces:
        walls[np.asarray(f).ravel()] = True
    faces = faces[~walls[faces[:, :4]].all(axis=1)]
    area = nodal_areas(mesh.points, faces)
    keep = area > 0
    keep[mesh.base_nodes] = False
    nodes = np.flatnonzero(keep)
    return nodes, area[nodes]


def tip_weights(mesh) -> np.ndarray:
    """(len(tip_nodes),) float: the tip face's lumped nodal areas normalised to sum 1 (a
    resultant on the tip face shared by area; uniform if the tip nodes hold no face)."""
    tip = np.asarray(mesh.tip_nodes, np.int64)
    faces = boundary_faces(mesh.hexes)
    on_tip = np.zeros(len(mesh.points), bool)
    on_tip[tip] = True
    area = nodal_areas(mesh.points, faces[on_tip[faces].all(axis=1)])[tip]
    if area.sum() <= 0:
        return np.full(len(tip), 1.0 / len(tip))
    return area / area.sum()


class TipLoad:
    """A dead force ``force_n`` (3,) N (robot base frame) on the tip face, shared by the
    tip nodes' areas. Its unit loads (one per axis) give the tip compliance."""

    def __init__(self, model, force_n) -> None:
        f = np.asarray(force_n, float)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ValueError(f"force_n: expected 3 finite numbers (N), got {force_n!r}")
        self.force_n = f
        self.dofs = node_dofs(model.mesh.tip_nodes)
        self.weights = tip_weights(model.mesh)

    def add(self, model, r: np.ndarray, data: np.ndarray | None) -> None:
        """r -= the nodal forces (a dead load: no tangent)."""
        np.subtract.at(r, self.dofs, self.weights[:, None] * self.force_n)

    def unit_loads(self, model) -> list[np.ndarray]:
        """The load vectors (ndof,) of a unit force (1 N) along x, y and z."""
        out = []
        for j in range(3):
            f = np.zeros(model.ndof)
            np.add.at(f, self.dofs[:, j], self.weights)
            out.append(f)
        return out
