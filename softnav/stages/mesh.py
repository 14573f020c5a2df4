"""Stage ``mesh``: the robot's geometry -> mesh.h5 + mesh.vtu (ParaView) + mesh_summary.json."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from softnav.config import Config
from softnav.errors import InputError
from softnav.stages.base import Flag, RunContext, Stage, Summary

__all__ = ["MeshStage", "MeshSummary"]


@dataclass(frozen=True)
class MeshSummary(Summary):
    """A mesh: its element and node counts, the smallest scaled Jacobian, the volume error
    against the exact geometry (a fraction) and ``mesh_sha256``, the hash mesh.h5 stores."""

    name: str
    hexahedra: int
    wrap_faces: int
    nodes: int
    min_scaled_jacobian: float
    volume_error: float
    mesh_sha256: str

    def line(self) -> str:
        """The counts, the mesh quality (min scaled Jacobian, volume error in %) and both files."""
        return (
            f"{self.name}: {self.hexahedra} hexahedra, {self.wrap_faces} wrap faces, {self.nodes} nodes; "
            f"min scaled Jacobian {self.min_scaled_jacobian:.3f}; volume error {100 * self.volume_error:+.2f}% "
            f"vs exact geometry -> {self.output}/mesh.h5, {self.output}/mesh.vtu"
        )


class MeshStage(Stage):
    """Build the all-hexahedral mesh plus the wrap faces of ``cfg.robot``."""

    name = "mesh"
    output = "mesh"
    #: what the mesh is built from (not the material, element or u_max)
    sections = ("robot.geometry", "robot.divisions", "robot.wrapping", "robot.min_wall_mm")

    command_help = "Build the all-hexahedral mesh of the N-chamber actuator plus its strain wrap."
    config_help = "Config YAML (robot: geometry, divisions, material, wrapping)."
    output_flag = Flag(("-o", "--output"), "Output folder: mesh.h5, mesh.vtu, mesh_summary.json.", ...)

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> MeshSummary:
        """Build the mesh of ``cfg.robot`` and write mesh.h5, mesh.vtu and mesh_summary.json
        into the folder ``output``.

        Raises
        ------
        InputError
            An inverted element (min scaled Jacobian <= 0), before anything is written.
        """
        from softnav.io import schema
        from softnav.io.files import write_text
        from softnav.io.meshio_export import write_vtu
        from softnav.mesh.build import build_mesh, summary

        mesh = build_mesh(cfg.robot)
        info = summary(mesh, cfg.robot)
        if info["min_scaled_jacobian"] <= 0:
            raise InputError(
                f"robot.geometry / robot.divisions of config {cfg.name!r}: the mesh has an inverted element "
                f"(min scaled Jacobian {info['min_scaled_jacobian']:.3g}); nothing was written"
            )
        out = Path(output)
        out.mkdir(parents=True, exist_ok=True)
        digest = schema.write_mesh(out / "mesh.h5", mesh, self.config_sha256(cfg))
        tmp = schema.atomic_path(out / "mesh.vtu").with_suffix(".vtu")
        try:
            write_vtu(tmp, mesh)
            os.replace(tmp, out / "mesh.vtu")
        finally:
            tmp.unlink(missing_ok=True)
        write_text(out / "mesh_summary.json", json.dumps(dict(info, mesh_sha256=digest), indent=2))
        return MeshSummary(
            output=out,
            name=cfg.name,
            hexahedra=info["hexahedra"],
            wrap_faces=info["wrap_faces"],
            nodes=info["nodes"],
            min_scaled_jacobian=info["min_scaled_jacobian"],
            volume_error=info["volume_error"],
            mesh_sha256=digest,
        )
