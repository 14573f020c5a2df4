"""Stage ``mesh``: config -> mesh.h5 + mesh.vtu + summary."""

from __future__ import annotations

import json
import os
from pathlib import Path

from softnav.config import Config, section_hash
from softnav.io import schema
from softnav.io.meshio_export import write_vtu
from softnav.mesh.build import build_mesh, summary


def run(cfg: Config, out_dir: str | Path) -> dict:
    """Build the mesh of ``cfg.robot`` and write mesh.h5, mesh.vtu and mesh_summary.json."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mesh = build_mesh(cfg.robot)
    info = summary(mesh, cfg.robot)
    if info["min_scaled_jacobian"] <= 0:
        raise RuntimeError(f"inverted element in the mesh (min scaled Jacobian {info['min_scaled_jacobian']:.3g})")
    info["mesh_sha256"] = schema.write_mesh(out / "mesh.h5", mesh, section_hash(cfg.robot))
    tmp = schema.atomic_path(out / "mesh.vtu").with_suffix(".vtu")
    write_vtu(tmp, mesh)
    os.replace(tmp, out / "mesh.vtu")
    (out / "mesh_summary.json").write_text(json.dumps(info, indent=2))
    return info
