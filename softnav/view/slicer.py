"""A 3D Slicer scene of a run's fixed geometry: the cavity surface S and the reference path.

:func:`write_scene` writes, into one folder,

* ``cavity.vtk``: S as triangles (a mesh cavity's own triangles; a sphere tessellated, an
  icosphere of 642 vertices);
* ``path.vtk``: the reference path as one polyline (the points the loop targets);
* ``scene.mrml``: a Slicer scene loading both as models (the cavity translucent, the path
  red).

Both .vtk files are legacy ASCII POLYDATA whose header says ``SPACE=RAS``: Slicer reads
them in its RAS frame unchanged, the frame it shows the OpenIGTLink transforms in, so the
streamed ``TipToTracker`` / ``TargetToTracker`` / ``PointingToTracker`` and the body sit
on this cavity and path (all in the tracker frame, mm). docs/slicer.md says how to open
them; docs/slicer/ holds the scene of configs/ci.yaml.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["cavity_triangles", "icosphere", "vtk_polydata", "write_scene"]

#: the scene's files (in the folder ``write_scene`` writes)
CAVITY_FILE, PATH_FILE, SCENE_FILE = "cavity.vtk", "path.vtk", "scene.mrml"


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (v, 3), faces (f, 3)) of the unit icosphere: the icosahedron's triangles
    split in four ``subdivisions`` times, the new vertices pushed onto the sphere
    (10 * 4**s + 2 vertices, outward faces)."""
    g = (1.0 + 5.0**0.5) / 2.0
    v = [(-1, g, 0), (1, g, 0), (-1, -g, 0), (1, -g, 0), (0, -1, g), (0, 1, g)]
    v += [(0, -1, -g), (0, 1, -g), (g, 0, -1), (g, 0, 1), (-g, 0, -1), (-g, 0, 1)]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2)]
    faces += [(10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5)]
    faces += [(2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    for _ in range(subdivisions):
        faces = _split(verts, faces, {})
    return np.array(verts), np.array(faces, np.int64)


def _split(verts: list, faces: list, mid: dict) -> list:
    """Each triangle in four; new vertices (edge midpoints on the sphere) appended to ``verts``."""

    def middle(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in mid:
            m = verts[a] + verts[b]
            verts.append(m / np.linalg.norm(m))
            mid[key] = len(verts) - 1
        return mid[key]

    split = []
    for a, b, c in faces:
        ab, bc, ca = middle(a, b), middle(b, c), middle(c, a)
        split += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
    return split


def cavity_triangles(cavity) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (v, 3) mm, faces (f, 3) int) of S: a mesh cavity's own, a sphere's icosphere."""
    if hasattr(cavity, "vertices") and hasattr(cavity, "faces"):
        return np.asarray(cavity.vertices, float), np.asarray(cavity.faces, np.int64)
    v, f = icosphere(3)
    return v * float(cavity.radius_mm) + np.asarray(cavity.center_mm, float), f


def vtk_polydata(points: np.ndarray, cells: list[np.ndarray] | np.ndarray, kind: str, title: str) -> str:
    """Legacy ASCII VTK POLYDATA: ``points`` (n, 3) and ``cells`` (each an index array) as
    ``POLYGONS`` or ``LINES``; the header declares ``SPACE=RAS`` (Slicer's frame)."""
    if kind not in ("POLYGONS", "LINES"):
        raise ValueError(f"kind must be POLYGONS or LINES, got {kind!r}")
    pts = np.asarray(points, float)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise ValueError(f"points must be finite (n, 3), got shape {pts.shape}")
    cells = [np.asarray(c, np.int64) for c in cells]
    size = sum(len(c) + 1 for c in cells)
    lines = ["# vtk DataFile Version 3.0", f"{title} SPACE=RAS", "ASCII", "DATASET POLYDATA"]
    lines.append(f"POINTS {len(pts)} double")
    lines += [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in pts]
    lines.append(f"{kind} {len(cells)} {size}")
    lines += [" ".join(str(i) for i in (len(c), *c.tolist())) for c in cells]
    return "\n".join(lines) + "\n"


_MODEL = """ <ModelStorage id="vtkMRMLModelStorageNode{i}" name="{name}Storage" fileName="{file}" \
coordinateSystem="RAS" ></ModelStorage>
 <ModelDisplay id="vtkMRMLModelDisplayNode{i}" name="{name}Display" color="{color}" opacity="{opacity}" \
visibility="true" lineWidth="{width}" backfaceCulling="false" ></ModelDisplay>
 <Model id="vtkMRMLModelNode{i}" name="{name}" \
references="display:vtkMRMLModelDisplayNode{i};storage:vtkMRMLModelStorageNode{i};" \
displayNodeRef="vtkMRMLModelDisplayNode{i}" storageNodeRef="vtkMRMLModelStorageNode{i}" ></Model>
"""


def write_scene(cavity, path_points: np.ndarray, folder: str | Path) -> dict[str, Path]:
    """Write ``cavity.vtk``, ``path.vtk`` and ``scene.mrml`` into ``folder``; their paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    v, f = cavity_triangles(cavity)
    path = np.asarray(path_points, float)
    out = {"cavity": folder / CAVITY_FILE, "path": folder / PATH_FILE, "scene": folder / SCENE_FILE}
    out["cavity"].write_text(vtk_polydata(v, list(f), "POLYGONS", "softnav cavity S (mm, tracker frame)"))
    out["path"].write_text(vtk_polydata(path, [np.arange(len(path))], "LINES", "softnav reference path (mm)"))
    models = _MODEL.format(i=1, name="Cavity", file=CAVITY_FILE, color="0.9 0.75 0.6", opacity="0.3", width="1")
    models += _MODEL.format(i=2, name="Path", file=PATH_FILE, color="1 0 0", opacity="1", width="3")
    out["scene"].write_text(f'<MRML version="Slicer4.4.0" userTags="">\n{models}</MRML>\n')
    return out
