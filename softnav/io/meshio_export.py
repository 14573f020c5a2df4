"""Mesh export for ParaView: VTU (meshio) with hexahedron and line cells and region tags."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from softnav.mesh.build import Mesh


def write_vtu(path: str | Path, mesh: Mesh, displacement: np.ndarray | None = None) -> None:
    """Write ``mesh`` (optionally deformed by ``displacement`` (n, 3)) as VTU.

    Cell data: ``part`` (0 web, 1 chamber wall, 2 cap plug, 3 wrap), ``sector`` /
    ``chamber`` (owning chamber), ``layer``. Point data: ``displacement`` if given,
    ``base`` and ``tip`` node flags.
    """
    import meshio

    n = len(mesh.points)
    pts = mesh.points if displacement is None else mesh.points + displacement
    base = np.zeros(n, np.int8)
    base[mesh.base_nodes] = 1
    tip = np.zeros(n, np.int8)
    tip[mesh.tip_nodes] = 1
    point_data = {"base": base, "tip": tip}
    if displacement is not None:
        point_data["displacement"] = np.asarray(displacement, float)
    pressure = np.full(n, -1, np.int8)
    for k, f in enumerate(mesh.pressure_faces):
        pressure[np.unique(f)] = k
    point_data["pressure_surface_chamber"] = pressure
    m = meshio.Mesh(
        pts,
        [("hexahedron20", mesh.hexes), ("quad8", mesh.wrap_faces)],
        point_data=point_data,
        cell_data={
            "part": [mesh.hex_part.astype(np.int32), np.full(len(mesh.wrap_faces), 3, np.int32)],
            "chamber": [mesh.hex_sector.astype(np.int32), mesh.wrap_chamber.astype(np.int32)],
            "layer": [mesh.hex_layer.astype(np.int32), np.zeros(len(mesh.wrap_faces), np.int32)],
        },
    )
    m.write(str(path))
