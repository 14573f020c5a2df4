"""Stage ``rom``: sweep.h5 (with displacement snapshots) -> rom.h5, the hyper-reduced model
(softnav.rom, docs/rom.md); stage ``truth_rom``: the same for the simulated robot
(``plant_config(cfg)`` on its truth sweep), read by the ``rom`` plant; and the loader of a
rom.h5 for a config (``softnav solve --rom``, the ``rom`` plant, the online Jacobian).

Both are implicit stages of a pipeline: ``rom`` runs when ``track`` needs it
(``controller.jacobian: online``), ``truth_rom`` when ``track`` or ``probe`` do
(``plant.model: rom``); ``softnav rom`` is the command of the first."""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softnav.config import Config
from softnav.stages.base import Flag, RunContext, Stage, Summary, flags, need

__all__ = ["RomStage", "RomSummary", "TruthRomStage", "build_rom_file", "load_rom"]


@dataclass(frozen=True)
class RomSummary(Summary):
    """A reduced model: the size of a cell's basis and the cells, fibre points and faces it
    integrates, the largest tip position and axis errors on the held-out validation points,
    the lattice's full FEM states and how the cells are sampled (``cells``)."""

    name: str
    basis_size: int
    hexes: int
    fibre_points: int
    faces: int
    validation_tip_error_max_mm: float
    validation_axis_error_max_deg: float
    seconds: float
    lattice_nodes: int = 0
    cells: str = "every element"

    def line(self) -> str:
        """The lattice, the basis size, the cells, the held-out errors and the build time."""
        return (
            f"{self.name}: local model on a lattice of {self.lattice_nodes} full FEM states (one per rotation "
            f"orbit), cell bases of up to {self.basis_size} modes, {self.cells}; held-out tip error max "
            f"{self.validation_tip_error_max_mm:.3f} mm, {self.validation_axis_error_max_deg:.3f} deg "
            f"({self.seconds:.1f} s) -> {self.output}"
        )


def _progress(enabled: bool | None, total: int):
    """A rich bar on a terminal (or when asked), else nothing."""
    if enabled is False or (enabled is None and not sys.stderr.isatty()):
        return lambda label: None, lambda: None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    prog = Progress(TextColumn("rom {task.fields[step]}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    prog.start()
    tid = prog.add_task("rom", total=total, step="")

    def update(label: str) -> None:
        prog.update(tid, advance=1, step=label)

    return update, prog.stop


class RomStage(Stage):
    """The reduced model of the config's robot from its sweep's snapshots."""

    name = "rom"
    output = "rom.h5"
    sections = ("robot", "solver", "sweep", "rom")
    inputs = ("sweep",)
    implicit = True

    command_help = """Reduced model of the FEM model from a sweep's snapshots: local bases on a lattice of
    full FEM states, ECSW per box (docs/rom.md)."""
    config_help = "Config YAML (robot, solver, sweep and rom: sections)."
    input_flags = flags(sweep=Flag(("--sweep",), "sweep.h5 of this config with displacement snapshots.", ...))
    output_flag = Flag(("-o", "--output"), "Output rom.h5 (the reduced model).", ...)

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> RomSummary:
        """rom.h5 of ``cfg`` from the snapshots of ``inputs["sweep"]`` (:func:`build_rom_file`)."""
        return build_rom_file(cfg, need(inputs, "sweep", self.name), output, ctx)


class TruthRomStage(Stage):
    """The simulated robot's own reduced model: ``softnav rom`` of ``plant_config(cfg)`` on
    the truth sweep (the ``rom`` plant, ``plant.model: rom``)."""

    name = "truth_rom"
    output = "truth_rom.h5"
    sections = ("robot", "solver", "sweep", "plant", "rom")
    inputs = ("truth",)
    implicit = True

    def key_sections(self, cfg: Config) -> dict[str, str]:
        """The ``rom`` stage's sections of ``plant_config(cfg)``, the simulated robot's."""
        from softnav.hashing import section_hashes
        from softnav.plant.fem_plant import plant_config

        return section_hashes(plant_config(cfg), RomStage.sections)

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> RomSummary:
        """rom.h5 of ``plant_config(cfg)`` from the snapshots of the truth sweep ``inputs["truth"]``."""
        from softnav.plant.fem_plant import plant_config

        return build_rom_file(plant_config(cfg), need(inputs, "truth", self.name), output, ctx)


def load_rom(cfg: Config, path: Path):
    """:func:`softnav.rom.load.load_rom`, imported when called: it loads the FEM model (numba,
    scipy), which the stage declarations, and so ``softnav --help``, do without."""
    from softnav.rom.load import load_rom as load

    return load(cfg, path)


def build_rom_file(cfg: Config, sweep_path: Path, output: Path, ctx: RunContext) -> RomSummary:
    """rom.h5 of ``cfg`` at ``output`` from the snapshots of ``sweep_path`` (softnav.rom.build)."""
    from softnav.hashing import file_hash
    from softnav.io import schema
    from softnav.mesh.build import build_mesh
    from softnav.rom.build import build_rom, rom_hash
    from softnav.rom.local import lattice_orbits

    n = cfg.robot.geometry.n_chambers
    # the lattice's solves, the box ECSW trainings, then the validation's
    steps = len(lattice_orbits(len(cfg.rom.lattice_levels), n, cfg.sweep.symmetry_copies))
    if cfg.rom.local_ecsw_tolerance is not None:
        from softnav.rom.box_ecsw import box_orbits

        steps += len(box_orbits(len(cfg.rom.lattice_levels), n, cfg.sweep.symmetry_copies))
    update, stop = _progress(ctx.progress, steps + cfg.rom.validation_points)
    try:
        from softnav.sweep.executors import cpu_count

        b = build_rom(cfg, sweep_path, progress=update, workers=ctx.workers or cpu_count())
    finally:
        stop()
    s = b.sample
    cell_basis = 2**n * (n + 1) - 1  # a box's basis: the other corners' states and every corner's dU/dp
    attrs = {
        "config_sha256": rom_hash(cfg),
        "sweep_sha256": file_hash(sweep_path),
        "mesh_sha256": schema.mesh_sha256(build_mesh(cfg.robot)),
        "element": b.element,  # the full model's solid element (softnav.rom.sampled.element_name)
        "law": cfg.robot.material.law,
        "n_chambers": cfg.robot.geometry.n_chambers,
        "basis_size": cell_basis,
        "ecsw_tolerance": float(cfg.rom.local_ecsw_tolerance or 0.0),
        "rotation_copies": bool(b.rotation_copies),
        "model_kind": "local",
        "errors_json": json.dumps(dict(b.errors, **{f"timing_{k}": v for k, v in b.timing.items()})),
    }
    arrays = {
        "basis": b.basis,
        "offset_mm": np.zeros(b.basis.shape[0]),
        "singular_values": b.singular_values,
        "hexes": s.hexes,
        "hex_weights": s.hex_w,
        "fibre_points": s.fibres,
        "fibre_point_weights": s.fibre_w,
        "validation_pressure_kpa": b.validation_pressure_kpa,
        "validation_tip_error_mm": b.validation_tip_error_mm,
        "validation_axis_error_deg": b.validation_axis_error_deg,
        "interior_pressure_kpa": b.interior_pressure_kpa,
        **b.lattice,
    }
    schema.write_rom(output, schema.RomData(arrays, list(s.faces), list(s.face_w), attrs))
    return RomSummary(
        output=Path(output),
        name=cfg.name,
        basis_size=cell_basis,
        hexes=len(s.hexes),
        fibre_points=len(s.fibres),
        faces=int(sum(len(f) for f in s.faces)),
        validation_tip_error_max_mm=float(b.errors["validation_tip_error_max_mm"]),
        validation_axis_error_max_deg=float(b.errors["validation_axis_error_max_deg"]),
        seconds=float(b.timing["total_s"]),
        lattice_nodes=int(b.errors.get("lattice_nodes_solved", 0)),
        cells=(
            "every element"
            if cfg.rom.local_ecsw_tolerance is None
            else f"ECSW {b.errors['box_cells_min']}-{b.errors['box_cells_max']} cells per box (all fibre points, faces)"
        ),
    )
