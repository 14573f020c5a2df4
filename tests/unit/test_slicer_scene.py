"""The Slicer scene of docs/slicer/: regenerated from configs/ci.yaml it is the committed
one, and its files read back (meshio, an XML parser) as the cavity and the path."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from softnav.geometry.cavity import cavity_from_config
from softnav.stages.track import reference_path
from softnav.view.slicer import write_scene

DOCS = Path(__file__).resolve().parents[2] / "docs" / "slicer"


def read_polydata(path: Path) -> tuple[np.ndarray, list[list[int]], str]:
    """(points, cells, kind) of a legacy ASCII VTK POLYDATA file, read by the format's rules
    (VTK's "File Formats": a POINTS block, then one cell block of "n i0 .. i(n-1)" rows)."""
    lines = path.read_text().splitlines()
    assert lines[0].startswith("# vtk DataFile") and lines[2] == "ASCII" and lines[3] == "DATASET POLYDATA"
    n = int(lines[4].split()[1])
    points = np.array([[float(x) for x in line.split()] for line in lines[5 : 5 + n]])
    kind, count, size = lines[5 + n].split()
    cells = [[int(x) for x in line.split()] for line in lines[6 + n : 6 + n + int(count)]]
    assert all(c[0] == len(c) - 1 for c in cells) and sum(len(c) for c in cells) == int(size)
    return points, [c[1:] for c in cells], kind


def test_the_committed_scene_is_the_ci_configs(ci_config, tmp_path):
    cavity = cavity_from_config(ci_config.cavity)
    ref = reference_path(ci_config, cavity)
    out = write_scene(cavity, ref, tmp_path)
    for name, path in out.items():
        assert path.read_bytes() == (DOCS / path.name).read_bytes(), f"docs/slicer/{path.name} is stale ({name})"
    # the cavity: every vertex on the sphere |x - c| = r, closed (every edge in two triangles)
    points, cells, kind = read_polydata(DOCS / "cavity.vtk")
    c, r = np.asarray(cavity.center_mm), cavity.radius_mm
    assert kind == "POLYGONS" and np.allclose(np.linalg.norm(points - c, axis=1), r, rtol=1e-6)
    tri = np.array(cells)
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    assert np.all(np.unique(edges, axis=0, return_counts=True)[1] == 2)
    # the path: one polyline through the reference points, on S
    points, cells, kind = read_polydata(DOCS / "path.vtk")
    assert kind == "LINES" and cells == [list(range(len(ref)))]
    np.testing.assert_allclose(points, ref, atol=1e-6)
    assert np.allclose(np.linalg.norm(points - c, axis=1), r, atol=1e-5)
    # the scene: two models whose storage nodes name the two files, in RAS
    root = ET.parse(DOCS / "scene.mrml").getroot()
    storage = {s.get("id"): s.get("fileName") for s in root.iter("ModelStorage")}
    models = {m.get("name"): storage[m.get("storageNodeRef")] for m in root.iter("Model")}
    assert models == {"Cavity": "cavity.vtk", "Path": "path.vtk"}
    assert all("SPACE=RAS" in (DOCS / f).read_text().splitlines()[1] for f in models.values())
