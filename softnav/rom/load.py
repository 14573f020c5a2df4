"""Reading a reduced model back: rom.h5 of ``softnav rom`` -> the solvable model.

The one loader of rom.h5 for every user of a reduced model (the ``rom`` stage's solve,
the controller's online Jacobian, the rom plant): it checks the file was built from the
config's robot, solver, sweep and rom sections (``config_sha256``, softnav.rom.build.rom_hash).
"""

from __future__ import annotations

from pathlib import Path

from softnav.config import Config
from softnav.errors import InputError
from softnav.fem.model import Model
from softnav.io import schema
from softnav.mesh.build import build_mesh
from softnav.rom.basis import rotation_maps
from softnav.rom.build import rom_hash
from softnav.rom.local import Lattice, LocalRom, expand_boxes
from softnav.rom.sampled import element_name

__all__ = ["load_rom"]


def load_rom(cfg: Config, path: Path) -> tuple[LocalRom, Model, schema.RomData]:
    """(LocalRom, full Model, RomData) of ``cfg`` from rom.h5; a rom.h5 of another config
    or of another solid element (an earlier softnav's) is an InputError naming the file."""
    data = schema.read_rom(path)
    if str(data.attrs.get("config_sha256")) != rom_hash(cfg):
        raise InputError(
            f"{path}: a reduced model of another config (its config_sha256 differs from the robot, solver, sweep "
            f"and rom sections of {cfg.name!r}); build one with `softnav rom`"
        )
    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    element = element_name(model)
    if str(data.attrs.get("element")) != element:
        raise InputError(
            f"{path}: element = {data.attrs.get('element')!r}, the model's is {element!r} (a reduced model of "
            "an earlier softnav); build one with `softnav rom`"
        )
    a = data.arrays
    maps = rotation_maps(model.mesh.points, model.mesh.n_chambers) if data.attrs.get("rotation_copies") else None
    lat = Lattice(a["lattice_levels_kpa"], a["lattice_index"], a["lattice_u_mm"], a["lattice_du_mm_per_kpa"], maps)
    boxes = expand_boxes(a["box_index"], a["box_offsets"], a["box_cells"], a["box_weights"], model, maps)
    return LocalRom(model, lat, boxes), model, data
