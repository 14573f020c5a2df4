"""A run as a ParaView time series (meshio): open ``run.pvd`` and scrub through time.

Files written into the folder:

* ``run.pvd`` -- the collection: one ``<DataSet timestep=t file=body_NNNNN.vtu>`` per frame;
* ``body_NNNNN.vtu`` -- the deformed robot (the FEM hexahedra of :class:`SweepBody`, or the
  :class:`ArcBody` tube's quads), point data ``displacement`` (FEM bodies), field
  ``time_s``;
* ``cavity.vtu`` -- the cavity surface (triangles; a sphere tessellated every 5 deg);
* ``trajectory.vtu`` -- the logged target path as one polyline;
* ``pointing.vtu`` -- the measured pointing points as one polyline (point data ``time_s``,
  ``error_mm``);
* ``pointing.pvd`` + ``pointing_NNNNN.vtu`` -- the pointing point and the tip ray per frame
  (a vertex and a line), so ParaView shows the current one while scrubbing.
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np


def sphere_surface(center, radius: float, step_deg: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """(points, triangles) of a latitude / longitude tessellation of a sphere."""
    lat = np.radians(np.arange(-90.0, 90.0 + 1e-9, step_deg))
    lon = np.radians(np.arange(0.0, 360.0, step_deg))
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    pts = np.asarray(center) + radius * np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], -1)
    nl, nn = la.shape
    idx = np.arange(nl * nn).reshape(nl, nn)
    a, b = idx[:-1], np.roll(idx, -1, axis=1)[:-1]
    c, d = idx[1:], np.roll(idx, -1, axis=1)[1:]
    tris = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return pts.reshape(-1, 3), tris


def write_collection(path: Path, entries: list[tuple[float, str]]) -> None:
    """A ParaView ``.pvd`` collection of (time, file) pairs."""
    lines = [
        '<?xml version="1.0"?>',
        '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
        "  <Collection>",
    ]
    lines += [f'    <DataSet timestep="{t:.6f}" group="" part="0" file={quoteattr(f)}/>' for t, f in entries]
    lines += ["  </Collection>", "</VTKFile>", ""]
    Path(path).write_text("\n".join(lines))


def write_pvd(folder: Path, steps: dict, cavity, body, frames: np.ndarray, progress=None) -> dict:
    """Write the series for log rows ``frames``; returns {what: path}."""
    import meshio

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    t = np.asarray(steps["time_s"], float)
    if hasattr(cavity, "radius_mm"):
        cpts, ctris = sphere_surface(cavity.center_mm, cavity.radius_mm)
    else:
        cpts, ctris = np.asarray(cavity.vertices), np.asarray(cavity.faces)
    meshio.write(folder / "cavity.vtu", meshio.Mesh(cpts, [("triangle", ctris)]))
    target = np.nan_to_num(np.asarray(steps["target_mm"], float))
    meshio.write(folder / "trajectory.vtu", _polyline(target, {"time_s": t}))
    pointing = np.asarray(steps["pointing_mm"], float)
    ok = np.all(np.isfinite(pointing), axis=1)
    meshio.write(
        folder / "pointing.vtu",
        _polyline(pointing[ok], {"time_s": t[ok], "error_mm": np.asarray(steps["error_mm"], float)[ok]}),
    )
    fem = hasattr(body, "mesh")
    entries, point_entries = [], []
    for n, k in enumerate(frames):
        k = int(k)
        u = np.asarray(steps["pressure_kpa"][k], float)
        pos, axis = np.asarray(steps["tip_position_mm"][k], float), np.asarray(steps["tip_axis"][k], float)
        if fem:
            disp = body.displacement(u)
            m = meshio.Mesh(
                body.points + disp,
                [("hexahedron20", np.asarray(body.mesh.hexes))],
                point_data={"displacement": disp},
                field_data={"time_s": np.array([t[k]])},
            )
        else:
            m = meshio.Mesh(
                body.deformed(u, pos, axis), [("quad", body.quads)], field_data={"time_s": np.array([t[k]])}
            )
        name = f"body_{n:05d}.vtu"
        meshio.write(folder / name, m)
        entries.append((float(t[k]), name))
        p = np.nan_to_num(pointing[k])
        pm = meshio.Mesh(
            np.vstack([p, np.nan_to_num(pos)]), [("vertex", np.array([[0]])), ("line", np.array([[1, 0]]))]
        )
        pname = f"pointing_{n:05d}.vtu"
        meshio.write(folder / pname, pm)
        point_entries.append((float(t[k]), pname))
        if progress is not None:
            progress.advance()
    write_collection(folder / "run.pvd", entries)
    write_collection(folder / "pointing.pvd", point_entries)
    return {"series": folder / "run.pvd", "cavity": folder / "cavity.vtu", "frames": len(entries)}


def _polyline(points: np.ndarray, point_data: dict):
    import meshio

    n = len(points)
    cells = (
        [("line", np.stack([np.arange(n - 1), np.arange(1, n)], 1))] if n > 1 else [("vertex", np.zeros((1, 1), int))]
    )
    return meshio.Mesh(points if n else np.zeros((1, 3)), cells, point_data=point_data if n else {})
